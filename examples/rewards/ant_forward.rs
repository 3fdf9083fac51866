// Run forward: pay torso velocity along x, a small bonus for staying healthy, charge control.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("forward", t.x_velocity());
    c.add("healthy", 0.05 * t.healthy());
    c.add("control", -0.1 * t.ctrl_cost());
    c.get("forward") + c.get("healthy") + c.get("control")
}
