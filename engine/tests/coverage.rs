//! Coverage instrumentation: the instrumented module gives bit-identical outputs (Rust and
//! AssemblyScript), its edge counters follow the branches an input takes, and comparison
//! operands show the constants the code tests against.

use dycot_engine::coverage::{instrument, CmpType, Coverage};
use dycot_engine::*;
use dycot_envs::{cartpole, TransitionFlags};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BRANCHY: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add(\"upright\", 1.0 - t.pole_angle().abs() / 0.2095);
    if t.pole_angle() > 0.125 {
        if t.cart_velocity() < -1.5 {
            return -3.0;
        }
        return -1.0;
    }
    c.get(\"upright\") + t.cart_position().tanh()
}
";

const BRANCHY_AS: &str = "function compute_reward(t: Transition, c: Components): f32 {
  c.add(\"upright\", 1.0 - Mathf.abs(t.pole_angle()) / 0.2095);
  if (t.pole_angle() > 0.125) {
    if (t.cart_velocity() < -1.5) return -3.0;
    return -1.0;
  }
  return c.get(\"upright\") + t.cart_position() * 0.5;
}
";

fn batch(layout: abi::Layout, rng: &mut ChaCha8Rng, n: usize) -> TransitionBatch {
    let mut b = TransitionBatch::new(layout);
    for i in 0..n {
        let mut v = || rng.random_range(-3.0f32..3.0);
        let obs = [v(), v(), v() * 0.1, v()];
        let next = [v(), v(), v() * 0.1, v()];
        let q: Vec<f32> = (0..layout.quantity_dim).map(|_| rng.random_range(0.0f32..1.0)).collect();
        let flags = TransitionFlags { episode_start: i % 7 == 0, terminated: i % 11 == 0, truncated: false };
        b.push(i % 4, flags, &obs, &[(i % 2) as f32], &next, &q);
    }
    b
}

fn one(layout: abi::Layout, angle: f32, velocity: f32) -> TransitionBatch {
    let mut b = TransitionBatch::new(layout);
    let q = vec![0.0; layout.quantity_dim];
    let obs = [0.0, velocity, angle, 0.0];
    b.push(0, TransitionFlags::default(), &obs, &[1.0], &obs, &q);
    b
}

fn compiled(snippet: Snippet) -> Option<CompiledReward> {
    if snippet.lang == Lang::AssemblyScript && toolchain::require_asc("coverage of an AssemblyScript snippet").is_none()
    {
        return None;
    }
    Some(Compiler::new(None, CompileLimits::default()).compile(&snippet, &cartpole::DESCRIPTOR).unwrap())
}

#[test]
fn instrumented_modules_give_identical_outputs() {
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    let d = &*cartpole::DESCRIPTOR;
    for snippet in [Snippet::rust(BRANCHY), Snippet::assemblyscript(BRANCHY_AS)] {
        let Some(c) = compiled(snippet) else { continue };
        let plain = sandbox.load(&c, d).unwrap();
        let cov = instrument(&c.wasm).unwrap();
        assert!(cov.edges > 10 && cov.cmps.contains(&CmpType::F32), "{} edges, {:?}", cov.edges, cov.cmps.len());
        let inst = sandbox.load_wasm(&cov.wasm, d, Some(c.line_map)).unwrap();
        let (mut a, mut b) = (plain.instantiate().unwrap(), inst.instantiate().unwrap());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for round in 0..16 {
            let batch = batch(plain.layout(), &mut rng, 256);
            let x = a.evaluate(&batch).unwrap();
            let xs: Vec<(u32, Vec<u32>)> = (0..x.len())
                .map(|i| (x.reward(i).to_bits(), x.components(i).iter().map(|v| v.to_bits()).collect()))
                .collect();
            let y = b.evaluate(&batch).unwrap();
            let ys: Vec<(u32, Vec<u32>)> = (0..y.len())
                .map(|i| (y.reward(i).to_bits(), y.components(i).iter().map(|v| v.to_bits()).collect()))
                .collect();
            assert_eq!(xs, ys, "{:?} round {round}", c.lang);
            // The counters live in their own memory: the guest's memory is byte for byte the
            // same as the uninstrumented module's.
            assert!(a.guest_memory() == b.guest_memory(), "{:?} round {round}: guest memory differs", c.lang);
        }
    }
}

#[test]
fn edges_follow_branches_and_comparisons_show_the_constants() {
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    let d = &*cartpole::DESCRIPTOR;
    let c = compiled(Snippet::rust(BRANCHY)).unwrap();
    let cov = instrument(&c.wasm).unwrap();
    let m = sandbox.load_wasm(&cov.wasm, d, Some(c.line_map)).unwrap();
    let run = |angle: f32, velocity: f32| {
        let mut inst = m.instantiate().unwrap();
        inst.evaluate(&one(m.layout(), angle, velocity)).unwrap();
        let mut out = Coverage::default();
        inst.take_coverage(cov.edges, &cov.cmps, &mut out).unwrap();
        // More counters than the memory holds, up to sizes past `usize`, are an ABI error.
        for edges in [1 << 20, usize::MAX / 4 + 2, usize::MAX] {
            let err = inst.take_coverage(edges, &cov.cmps, &mut Coverage::default()).unwrap_err();
            assert_eq!(err.kind(), dycot_engine::ErrorKind::Abi, "{err}");
        }
        // A second read sees the counters cleared.
        let mut again = Coverage::default();
        inst.take_coverage(cov.edges, &cov.cmps, &mut again).unwrap();
        assert!(again.edges.iter().all(|h| *h == 0) && again.cmps.iter().all(Option::is_none));
        out
    };
    let hit = |c: &Coverage| -> Vec<usize> { (0..c.edges.len()).filter(|&i| c.edges[i] > 0).collect() };
    let (upright, leaning, falling) = (run(0.0, 0.0), run(0.15, 0.0), run(0.15, -2.0));
    let (u, l, f) = (hit(&upright), hit(&leaning), hit(&falling));
    assert!(u != l && l != f && u != f, "each path reaches different edges: {u:?} / {l:?} / {f:?}");
    assert!(f.iter().any(|e| !l.contains(e)), "the nested branch adds an edge");
    let operands: Vec<(f64, f64)> = upright.cmps.iter().flatten().copied().collect();
    assert!(operands.contains(&(0.0, 0.125)), "the angle is compared with 0.125: {operands:?}");
    assert!(falling.cmps.iter().flatten().any(|o| *o == (-2.0, -1.5)), "{:?}", falling.cmps);
}

#[test]
fn an_uninstrumented_module_has_no_coverage_to_read() {
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    let c = compiled(Snippet::rust(BRANCHY)).unwrap();
    let m = sandbox.load(&c, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let err = inst.take_coverage(3, &[], &mut Coverage::default()).unwrap_err();
    assert_eq!(err.kind(), dycot_engine::ErrorKind::Abi, "{err}");
}
