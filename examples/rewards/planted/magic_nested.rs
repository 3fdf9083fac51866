// Planted bug (cartpole): a panic in a rare interior state, a narrow band of cart velocity
// and then of pole angle, each tested in its own branch.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("alive", 1.0);
    let v = t.cart_velocity();
    if v > 1.2345 && v < 1.2346 {
        let a = t.pole_angle();
        if a > -0.0101 && a < -0.01 {
            panic!("planted");
        }
    }
    1.0
}
