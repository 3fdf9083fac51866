use dycot_engine::*;
use dycot_envs::{cartpole, TransitionFlags};

#[test]
fn smoke() {
    let c = Compiler::new(None, CompileLimits::default());
    let s = Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"upright\", 1.0 - t.pole_angle().abs());\n    c.add(\"centered\", -t.cart_position().abs());\n    c.get(\"upright\") + 0.1 * c.get(\"centered\")\n}\n");
    let compiled = match c.compile(&s, &cartpole::DESCRIPTOR) { Ok(c) => c, Err(e) => panic!("{e}") };
    eprintln!("compiled in {:.3}s, {} bytes", compiled.compile_seconds, compiled.wasm.len());
    let sb = Sandbox::new(Limits::default()).unwrap();
    eprintln!("pooling {}", sb.pooling());
    let m = sb.load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let mut b = TransitionBatch::new(m.layout());
    let f = TransitionFlags { episode_start: false, terminated: false, truncated: false };
    b.push(0, f, &[0.0, 0.0, 0.1, 0.0], &[1.0], &[0.5, 0.0, 0.2, 0.0], &[10.0, 1.0]);
    let (r, comps) = { let out = inst.evaluate(&b).unwrap(); (out.reward(0), out.components(0).to_vec()) };
    eprintln!("{} {:?} fuel {:?}", r, comps, inst.last_fuel());
    assert!((r - (0.8 - 0.05)).abs() < 1e-6);
}
