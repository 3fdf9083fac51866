// Candidate 03 of iter-01 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 5).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_MOTIVATION_MOTIVATION_1: f32 = 1.0;
const W_DESIR_DESIRE_2: f32 = 1.0;
const W_MOTIVATION_MOTIVATION_1_: f32 = 1.0;
const W_DESIR_DESIRE_2_2: f32 = 1.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // motivation_motivation_1 = t.obs.cart_position().abs() * 1.0 / 1.0
    let r_motivation_motivation_1: f32 = (t.obs.cart_position().abs() * 1.0_f32 / 1.0_f32).clamp(-5.0, 5.0);
    c.add("motivation_motivation_1", r_motivation_motivation_1);
    // desir_desire_2 = t.step_index() * 1.0 / 1.0
    let r_desir_desire_2: f32 = (t.step_index() * 1.0_f32 / 1.0_f32).clamp(-5.0, 5.0);
    c.add("desir_desire_2", r_desir_desire_2);
    // motivation_motivation_1_ = t.obs.cart_position().abs() * 1.0 / 1.0
    let r_motivation_motivation_1_: f32 = (t.obs.cart_position().abs() * 1.0_f32 / 1.0_f32).clamp(-5.0, 5.0);
    c.add("motivation_motivation_1_", r_motivation_motivation_1_);
    // desir_desire_2_2 = t.step_index() * 1.0 / 1.0
    let r_desir_desire_2_2: f32 = (t.step_index() * 1.0_f32 / 1.0_f32).clamp(-5.0, 5.0);
    c.add("desir_desire_2_2", r_desir_desire_2_2);
    -W_MOTIVATION_MOTIVATION_1 * r_motivation_motivation_1 + W_DESIR_DESIRE_2 * r_desir_desire_2 + W_MOTIVATION_MOTIVATION_1_ * r_motivation_motivation_1_ + W_DESIR_DESIRE_2_2 * r_desir_desire_2_2
}
