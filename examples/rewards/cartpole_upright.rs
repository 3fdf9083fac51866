// Keep the pole upright and the cart near the centre; a small bonus for calm motion.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let angle = t.pole_angle().abs() / 0.2095;
    let offset = t.cart_position().abs() / 2.4;
    c.add("upright", 1.0 - angle);
    c.add("centered", 0.5 * (1.0 - offset));
    c.add("calm", -0.05 * t.pole_angular_velocity().abs().min(5.0));
    if t.terminated() {
        c.add("failure", -1.0);
    }
    c.get("upright") + c.get("centered") + c.get("calm") + c.get("failure")
}
