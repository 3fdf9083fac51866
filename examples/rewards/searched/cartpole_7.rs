// Candidate 00 of iter-00 of a CartPole search (structured mode, embedded SmolLM2-135M, seed 0).
// Assembled by the host from a structured answer: R = sum of w_i * r_i.
const W_PROPELLER: f32 = 1.0;
const W_DISCREET: f32 = 1.0;

fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    // propeller = t.obs.cart_position().abs() * 1.0
    let r_propeller: f32 = (t.obs.cart_position().abs() * 1.0_f32).clamp(-5.0, 5.0);
    c.add("propeller", r_propeller);
    // discreet = t.obs.cart_velocity().abs()
    let r_discreet: f32 = (t.obs.cart_velocity().abs()).clamp(-5.0, 5.0);
    c.add("discreet", r_discreet);
    W_PROPELLER * r_propeller + W_DISCREET * r_discreet
}
