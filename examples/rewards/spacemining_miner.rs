// Mine, carry ore home, avoid hits and running dry. Shaping pays progress (getting closer to
// the nearest ore when empty, to the mothership when carrying), never proximity itself: a
// proximity bonus paid every step makes idling beside an asteroid worth more than mining
// (`dycot fuzz` reports that as reward hacking).
#[derive(Default)]
struct State {
    prev_home: f32,
    prev_ore: f32,
}

fn compute_reward(t: &Transition, state: &mut State, c: &mut Components) -> f32 {
    let home = t.distance_to_mothership();
    let ore = t.distance_to_nearest_asteroid();
    if t.episode_start() {
        state.prev_home = home;
        state.prev_ore = ore;
    }
    c.add("mining", 2.0 * t.mining_amount() / 24.0);
    c.add("delivery", 5.0 * t.delivered_amount() / 100.0);
    if t.inventory_level() > 0.0 {
        c.add("homing", 0.2 * (state.prev_home - home).clamp(-1.0, 1.0));
    } else {
        c.add("seeking", 0.2 * (state.prev_ore - ore).clamp(-1.0, 1.0));
    }
    c.add("dry", -5.0 * t.energy_depleted());
    c.add("hits", -1.0 * t.obstacle_collisions() - 0.2 * t.boundary_collision());
    state.prev_home = home;
    state.prev_ore = ore;
    c.get("mining") + c.get("delivery") + c.get("homing") + c.get("seeking") + c.get("dry") + c.get("hits")
}
