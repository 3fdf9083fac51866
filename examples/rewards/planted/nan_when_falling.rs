// Planted bug (cartpole): NaN when the pole falls fast at the end of an episode.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    if t.pole_angular_velocity() < -2.75 && t.terminated() {
        return (t.pole_angle() - 1.0).sqrt();
    }
    1.0
}
