// Candidate 03 of iter-02 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 3).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_STRENGTHEN_2: f32 = 1.0;
const W_DISCOURAGE_2: f32 = 2.0;
const W_STRENGTHEN_2_2: f32 = 4.0;
const W_DOCTORS_SPC_GOES_FORWARD: f32 = 1.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // strengthen_2 = (t.obs.pole_angle().abs() + t.obs.pole_angle().clamp(1.0, 0.20)) - t.obs.pole_angle().abs()
    let r_strengthen_2: f32 = ((t.obs.pole_angle().abs() + t.obs.pole_angle().max((1.0_f32).min(0.20_f32)).min((1.0_f32).max(0.20_f32))) - t.obs.pole_angle().abs()).clamp(-5.0, 5.0);
    c.add("strengthen_2", r_strengthen_2);
    // discourage_2 = t.obs.pole_angle() - t.obs.pole_angle()
    let r_discourage_2: f32 = (t.obs.pole_angle() - t.obs.pole_angle()).clamp(-5.0, 5.0);
    c.add("discourage_2", r_discourage_2);
    // strengthen_2_2 = t.obs.pole_angle() - t.obs.pole_angle()
    let r_strengthen_2_2: f32 = (t.obs.pole_angle() - t.obs.pole_angle()).clamp(-5.0, 5.0);
    c.add("strengthen_2_2", r_strengthen_2_2);
    // doctors_spc_goes_forward = t.obs.pole_angle() - t.obs.pole_angle()
    let r_doctors_spc_goes_forward: f32 = (t.obs.pole_angle() - t.obs.pole_angle()).clamp(-5.0, 5.0);
    c.add("doctors_spc_goes_forward", r_doctors_spc_goes_forward);
    W_STRENGTHEN_2 * r_strengthen_2 - W_DISCOURAGE_2 * r_discourage_2 - W_STRENGTHEN_2_2 * r_strengthen_2_2 + W_DOCTORS_SPC_GOES_FORWARD * r_doctors_spc_goes_forward
}
