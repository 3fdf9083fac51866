// Candidate 01 of iter-01 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 4).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_FITNESS: f32 = 1.0;
const W_FITNESS_TEACHES: f32 = 2.0;
const W_FITNESS_TEACHES_THEORY: f32 = 2.0;
const W_FITNESS_TEACHES_CORNER_P: f32 = 4.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // fitness = (0.5 + t.step_index().powi(2))
    let r_fitness: f32 = ((0.5_f32 + t.step_index().powi(2))).clamp(-5.0, 5.0);
    c.add("fitness", r_fitness);
    // fitness_teaches = t.step_index().powi(2)
    let r_fitness_teaches: f32 = (t.step_index().powi(2)).clamp(-5.0, 5.0);
    c.add("fitness_teaches", r_fitness_teaches);
    // fitness_teaches_theory = t.step_index().powi(2)
    let r_fitness_teaches_theory: f32 = (t.step_index().powi(2)).clamp(-5.0, 5.0);
    c.add("fitness_teaches_theory", r_fitness_teaches_theory);
    // fitness_teaches_corner_p = t.step_index().powi(2)
    let r_fitness_teaches_corner_p: f32 = (t.step_index().powi(2)).clamp(-5.0, 5.0);
    c.add("fitness_teaches_corner_p", r_fitness_teaches_corner_p);
    W_FITNESS * r_fitness + W_FITNESS_TEACHES * r_fitness_teaches + W_FITNESS_TEACHES_THEORY * r_fitness_teaches_theory - W_FITNESS_TEACHES_CORNER_P * r_fitness_teaches_corner_p
}
