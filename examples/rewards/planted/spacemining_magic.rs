// Planted bug (spacemining): a panic on a delivery of one exact-ish hold size made with a
// full tank, each condition a narrow band tested in its own branch.
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("mining", t.mining_amount() / 24.0);
    if t.delivery_success() > 0.5 {
        let amount = t.delivered_amount();
        if amount > 77.77 && amount < 77.7701 {
            if t.energy_level() > 149.99 {
                panic!("planted");
            }
        }
    }
    c.get("mining")
}
