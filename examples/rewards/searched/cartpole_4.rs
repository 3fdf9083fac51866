// Candidate 00 of iter-02 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 5).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_MOTIVATION_MOTIVATION_1: f32 = 1.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // motivation_motivation_1 = (1.00 + t.applied_force()) / t.applied_force()
    let r_motivation_motivation_1: f32 = ((1.00_f32 + t.applied_force()) / t.applied_force()).clamp(-5.0, 5.0);
    c.add("motivation_motivation_1", r_motivation_motivation_1);
    W_MOTIVATION_MOTIVATION_1 * r_motivation_motivation_1
}
