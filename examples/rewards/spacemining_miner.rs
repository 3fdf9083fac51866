// Mine, carry ore home, keep energy up, avoid hits. Keeps the previous distance home per env
// to reward progress towards the mothership while carrying ore.
#[derive(Default)]
struct State {
    prev_home: f32,
}

fn compute_reward(t: &Transition, state: &mut State, c: &mut Components) -> f32 {
    let home = t.distance_to_mothership();
    if t.episode_start() {
        state.prev_home = home;
    }
    c.add("mining", 2.0 * t.mining_amount() / 24.0);
    c.add("delivery", 5.0 * t.delivered_amount() / 100.0);
    if t.inventory_level() > 0.0 {
        c.add("homing", 0.5 * (state.prev_home - home).clamp(-1.0, 1.0));
    } else {
        c.add("seeking", 0.1 * (1.0 - t.distance_to_nearest_asteroid() / 15.0));
    }
    c.add("energy", -0.5 * (1.0 - t.energy_level() / 150.0).max(0.0).powi(2));
    c.add("hits", -1.0 * t.obstacle_collisions() - 0.2 * t.boundary_collision());
    state.prev_home = home;
    c.get("mining") + c.get("delivery") + c.get("homing") + c.get("seeking") + c.get("energy") + c.get("hits")
}
