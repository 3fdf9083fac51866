// Planted bug (cartpole): pays only when the episode ends by the task's rule, so falling at
// once is what it teaches.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    if t.terminated() {
        c.add("ending", 10.0);
    }
    c.get("ending")
}
