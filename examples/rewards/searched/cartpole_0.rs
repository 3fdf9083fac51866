// Candidate 01 of iter-02 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 6).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_TRAINING_ADAPTER: f32 = 4.0;
const W_FITNESS_HIGH_PERFORMANCE: f32 = 1.0;
const W_FITNESS_HIGH_PERFORMANCE_2: f32 = 0.18;
const W_FITNESS_HIGH_PERFORMANCE_3: f32 = 2.2;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // training_adapter = t.obs.cart_position().clamp(0.5, 2.0)
    let r_training_adapter: f32 = (t.obs.cart_position().max((0.5_f32).min(2.0_f32)).min((0.5_f32).max(2.0_f32))).clamp(-5.0, 5.0);
    c.add("training_adapter", r_training_adapter);
    // fitness_high_performance = t.obs.cart_position().clamp(0.5, 2.0)
    let r_fitness_high_performance: f32 = (t.obs.cart_position().max((0.5_f32).min(2.0_f32)).min((0.5_f32).max(2.0_f32))).clamp(-5.0, 5.0);
    c.add("fitness_high_performance", r_fitness_high_performance);
    // fitness_high_performance_2 = t.obs.cart_position().clamp(0.5, 2.0)
    let r_fitness_high_performance_2: f32 = (t.obs.cart_position().max((0.5_f32).min(2.0_f32)).min((0.5_f32).max(2.0_f32))).clamp(-5.0, 5.0);
    c.add("fitness_high_performance_2", r_fitness_high_performance_2);
    // fitness_high_performance_3 = t.obs.cart_position().clamp(0.5, 2.0)
    let r_fitness_high_performance_3: f32 = (t.obs.cart_position().max((0.5_f32).min(2.0_f32)).min((0.5_f32).max(2.0_f32))).clamp(-5.0, 5.0);
    c.add("fitness_high_performance_3", r_fitness_high_performance_3);
    W_TRAINING_ADAPTER * r_training_adapter + W_FITNESS_HIGH_PERFORMANCE * r_fitness_high_performance - W_FITNESS_HIGH_PERFORMANCE_2 * r_fitness_high_performance_2 + W_FITNESS_HIGH_PERFORMANCE_3 * r_fitness_high_performance_3
}
