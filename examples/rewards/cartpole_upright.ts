// The same reward as cartpole_upright.rs, in AssemblyScript.
function compute_reward(t: Transition, c: Components): f32 {
  const angle = Mathf.abs(t.pole_angle()) / 0.2095;
  const offset = Mathf.abs(t.cart_position()) / 2.4;
  c.add("upright", 1.0 - angle);
  c.add("centered", 0.5 * (1.0 - offset));
  c.add("calm", -0.05 * Mathf.min(Mathf.abs(t.pole_angular_velocity()), 5.0));
  if (t.terminated()) {
    c.add("failure", -1.0);
  }
  return c.get("upright") + c.get("centered") + c.get("calm") + c.get("failure");
}
