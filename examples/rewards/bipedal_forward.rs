// Walk forward: pay forward velocity, charge effort, and charge a fall once.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("forward", 0.3 * t.forward_velocity());
    c.add("effort", -0.0005 * t.effort());
    c.add("fell", -10.0 * t.fell());
    c.get("forward") + c.get("effort") + c.get("fell")
}
