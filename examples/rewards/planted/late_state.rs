// Planted bug (cartpole): a State bug that needs a long episode (only balancing gets there).
#[derive(Default)]
struct State {
    steps: u32,
}

fn compute_reward(t: &Transition, state: &mut State, c: &mut Components) -> f32 {
    state.steps += 1;
    c.add("alive", 1.0);
    if state.steps > 300 {
        panic!("late in the episode");
    }
    1.0
}
