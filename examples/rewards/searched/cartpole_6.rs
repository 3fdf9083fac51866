// Candidate 02 of iter-02 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 4).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_RECOGNIZE_COMPONENTS: f32 = 1.0;
const W_DISCOURAGE: f32 = 1.0;
const W_RECOGNIZE_COMPONENTS_2: f32 = 0.01;
const W_RECOGNIZE_COMPONENTS_2_2: f32 = 0.01;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // recognize_components = (t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0
    let r_recognize_components: f32 = ((t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0_f32).clamp(-5.0, 5.0);
    c.add("recognize_components", r_recognize_components);
    // discourage = (t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity()
    let r_discourage: f32 = ((t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity()).clamp(-5.0, 5.0);
    c.add("discourage", r_discourage);
    // recognize_components_2 = (t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0
    let r_recognize_components_2: f32 = ((t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0_f32).clamp(-5.0, 5.0);
    c.add("recognize_components_2", r_recognize_components_2);
    // recognize_components_2_2 = (t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0
    let r_recognize_components_2_2: f32 = ((t.obs.pole_angle() * t.obs.pole_angular_velocity()) + t.obs.pole_angular_velocity() + 2.0_f32).clamp(-5.0, 5.0);
    c.add("recognize_components_2_2", r_recognize_components_2_2);
    W_RECOGNIZE_COMPONENTS * r_recognize_components - W_DISCOURAGE * r_discourage + W_RECOGNIZE_COMPONENTS_2 * r_recognize_components_2 + W_RECOGNIZE_COMPONENTS_2_2 * r_recognize_components_2_2
}
