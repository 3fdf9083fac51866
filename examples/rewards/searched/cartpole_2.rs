// Candidate 00 of iter-02 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 8).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_ENVIRONNMENT_S_REWARD: f32 = 1.0;
const W_ENVIRONNMENT_S_REWARD_2: f32 = 0.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // environnment_s_reward = t.applied_force() * t.obs.pole_angular_velocity() - t.obs.pole_angular_velocity() + t.obs.pole_angular_velocity()
    let r_environnment_s_reward: f32 = (t.applied_force() * t.obs.pole_angular_velocity() - t.obs.pole_angular_velocity() + t.obs.pole_angular_velocity()).clamp(-5.0, 5.0);
    c.add("environnment_s_reward", r_environnment_s_reward);
    // environnment_s_reward_2 = t.applied_force() * t.obs.pole_angular_velocity() - t.obs.pole_angular_velocity() + t.obs.pole_angular_velocity()
    let r_environnment_s_reward_2: f32 = (t.applied_force() * t.obs.pole_angular_velocity() - t.obs.pole_angular_velocity() + t.obs.pole_angular_velocity()).clamp(-5.0, 5.0);
    c.add("environnment_s_reward_2", r_environnment_s_reward_2);
    W_ENVIRONNMENT_S_REWARD * r_environnment_s_reward - W_ENVIRONNMENT_S_REWARD_2 * r_environnment_s_reward_2
}
