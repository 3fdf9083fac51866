//! Scripted policies that succeed at an env, as references for judging rewards (what a good
//! reward must prefer over degenerate play).

/// A scripted policy: `(step in episode, observation, action out)`.
pub type Scripted = Box<dyn FnMut(u32, &[f32], &mut [f32]) + Send>;

/// The scripted reference policy of env `id`, with a name saying what it is; `None` where no
/// env-specific controller is written yet.
pub fn scripted(id: &str) -> Option<(&'static str, Scripted)> {
    match id {
        "cartpole" => Some(("cartpole balance controller (push toward the pole's lean)", Box::new(cartpole))),
        "ant" => Some(("ant open-loop trot (sinusoidal PD targets)", Box::new(ant_trot))),
        "bipedal_walker" => {
            let mut h = crate::bipedal::Heuristic::default();
            let walk = move |t: u32, obs: &[f32], action: &mut [f32]| {
                if t == 0 {
                    h = crate::bipedal::Heuristic::default();
                }
                action.copy_from_slice(&h.act(obs));
            };
            Some(("bipedal walker gait heuristic (gymnasium's scripted walker)", Box::new(walk)))
        }
        "spacemining" => Some((
            "space mining heuristic (mine the nearest asteroid until the hold is full, refuel at the mothership)",
            Box::new(space_mining),
        )),
        _ => None,
    }
}

/// Pushes the cart under the pole: right when the pole leans or falls right.
fn cartpole(_t: u32, obs: &[f32], action: &mut [f32]) {
    action[0] = if obs[2] + 0.5 * obs[3] > 0.0 { 1.0 } else { 0.0 };
}

/// Flies to the nearest visible asteroid with ore and mines it until the hold is full;
/// returns to the mothership only to refill energy (a delivery empties the hold, and the
/// task's fitness counts the ore held at the end), and not at all in the last steps; drifts
/// toward the field's centre when nothing is in sight. Thrust is a PD law on the offset.
fn space_mining(t: u32, obs: &[f32], action: &mut [f32]) {
    let (vx, vy, energy, inventory) = (obs[2], obs[3], obs[4], obs[5]);
    let (mdx, mdy) = (obs[51], obs[52]);
    let nearest = (0..15)
        .map(|k| (obs[6 + 3 * k], obs[7 + 3 * k], obs[8 + 3 * k]))
        .filter(|(_, _, ore)| *ore > 0.0)
        .min_by(|a, b| (a.0.hypot(a.1)).total_cmp(&b.0.hypot(b.1)));
    let refuel = energy < 45.0 && t < 1700;
    let (tx, ty, mine) = match nearest {
        _ if refuel => (mdx, mdy, false),
        // A full hold: hold still and keep it.
        _ if inventory >= 99.0 => (0.0, 0.0, false),
        Some((dx, dy, _)) => (dx, dy, dx.hypot(dy) < 6.0),
        // The mothership's offset points at the centre of the field.
        None => (mdx + 10.0, mdy + 10.0, false),
    };
    let steer = |d: f32, v: f32| (0.15 * d - 0.6 * v).clamp(-1.0, 1.0);
    action[0] = steer(tx, vx);
    action[1] = steer(ty, vy);
    action[2] = if mine { 1.0 } else { 0.0 };
}

/// A trot from sinusoidal joint targets (1 Hz) held by a PD loop: diagonal legs (1, 3) and
/// (2, 4) in antiphase, each hip sweeping the foot back while the ankle presses it down, then
/// swinging forward with the foot lifted. On gymnasium's Ant-v5 (MuJoCo) it walks 10 to 25 m
/// forward in 1000 steps.
pub fn ant_trot(t: u32, obs: &[f32], torque: &mut [f32]) {
    let phase = t as f32 * 0.05 * std::f32::consts::TAU;
    // + hip rotation sweeps the foot back for legs 1, 2 and forward for 3, 4; + ankle rotation
    // presses the foot down for legs 1, 4 and lifts it for 2, 3.
    let back = [1.0, 1.0, -1.0, -1.0];
    let down = [1.0, -1.0, -1.0, 1.0];
    let offset = [0.0, std::f32::consts::PI, 0.0, std::f32::consts::PI];
    let (kp, kd) = (0.5, 0.05);
    for k in 0..4 {
        let (s, c) = (phase + offset[k]).sin_cos();
        let (hip_target, ankle_target) = (0.4 * back[k] * s, down[k] * (0.87 + 0.3 * c));
        // Actuator order: hip4, ankle4, hip1, ankle1, hip2, ankle2, hip3, ankle3.
        let slot = [2, 4, 6, 0][k];
        torque[slot] = (kp * (hip_target - obs[5 + 2 * k]) - kd * obs[19 + 2 * k]).clamp(-1.0, 1.0);
        torque[slot + 1] = (kp * (ankle_target - obs[6 + 2 * k]) - kd * obs[20 + 2 * k]).clamp(-1.0, 1.0);
    }
}
