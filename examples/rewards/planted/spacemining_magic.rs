// Planted bug (spacemining): a panic on one delivery of an exact-ish hold size, a state the
// env reaches only by mining and flying home.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("mining", t.mining_amount() / 24.0);
    if t.delivery_success() > 0.5 {
        let amount = t.delivered_amount();
        if amount > 77.7 && amount < 77.8 {
            panic!("planted");
        }
    }
    c.get("mining")
}
