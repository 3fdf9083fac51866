//! Episodes drawn frame by frame: under a trained policy (deterministic actions) or random
//! actions, for `dycot render`, `eval --render` and a run's best-policy GIF.

use dycot_envs::EnvDescriptor;

/// Frames of one episode of env `env` (seed `seed`) under `policy` (deterministic) or, without
/// one, uniformly random actions; at most `max_frames` frames, evenly spaced. Returns the
/// frames and the episode's fitness.
pub fn render_episode(
    env: &'static EnvDescriptor,
    policy: Option<&super::TrainedPolicy>,
    seed: u64,
    max_frames: usize,
    size: (u32, u32),
) -> (Vec<dycot_envs::render::Frame>, f64) {
    use rand::SeedableRng;
    let (od, ad, qd) = (env.obs_dim(), env.action_dim(), env.quantity_dim());
    let mut e = dycot_envs::instantiate(env);
    let (mut obs, mut q, mut act) = (vec![0f32; od], vec![0f32; qd], vec![0f32; ad]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7e4d);
    // The first frame, one every `every` steps and the last frame: at most `max_frames`.
    let every = (env.max_episode_steps as usize).div_ceil(max_frames.saturating_sub(2).max(1)).max(1);
    let draw = |e: &dyn dycot_envs::Env| {
        let mut f = dycot_envs::render::Frame::new(size.0, size.1);
        e.render(&mut f);
        f
    };
    e.reset(Some(seed), &mut obs);
    let mut frames = vec![draw(e.as_ref())];
    for step in 1.. {
        match policy {
            Some(p) => {
                let mut x = obs.clone();
                p.norm.obs(&mut x);
                let acted = p.model.act(&nalgebra::DMatrix::from_column_slice(od, 1, &x), true, &mut rng);
                p.model.env_action(acted.actions.as_slice(), &mut act);
            }
            None => env.action.sample(&mut rng, &mut act),
        }
        let out = e.step(&act, &mut obs, &mut q);
        let done = out.terminated || out.truncated;
        if step % every == 0 || done {
            frames.push(draw(e.as_ref()));
        }
        if done {
            break;
        }
    }
    (frames, e.fitness())
}

/// The frame size episodes of `env` are drawn at: wide for the side views, square for the
/// top views.
pub fn frame_size(env: &EnvDescriptor) -> (u32, u32) {
    match env.id.as_str() {
        "cartpole" => (480, 240),
        "bipedal_walker" => (480, 320),
        _ => (360, 360),
    }
}
