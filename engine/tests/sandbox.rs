//! Every failure class of untrusted reward code, each followed by a good reward evaluated
//! correctly in the same process and sandbox.

use std::sync::OnceLock;

use dycot_engine::*;
use dycot_envs::{cartpole, TransitionFlags, VecEnv};

const GOOD: &str = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add(\"upright\", 1.0 - t.pole_angle().abs());
    c.add(\"centered\", -t.cart_position().abs());
    c.get(\"upright\") + 0.1 * c.get(\"centered\")
}
";

fn compiler() -> &'static Compiler {
    static C: OnceLock<(Compiler, tempfile::TempDir)> = OnceLock::new();
    &C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        (Compiler::new(Some(dir.path().to_path_buf()), CompileLimits::default()), dir)
    })
    .0
}

fn sandbox() -> &'static Sandbox {
    static S: OnceLock<Sandbox> = OnceLock::new();
    S.get_or_init(|| Sandbox::new(Limits::default()).unwrap())
}

fn flags(start: bool) -> TransitionFlags {
    TransitionFlags { episode_start: start, terminated: false, truncated: false }
}

fn one_batch(m: &RewardModule) -> TransitionBatch {
    let mut b = TransitionBatch::new(m.layout());
    b.push(0, flags(false), &[0.0, 0.0, 0.1, 0.0], &[1.0], &[0.5, 0.0, 0.2, 0.0], &[10.0, 1.0]);
    b
}

/// Compiles, loads and evaluates one batch; returns the first error.
fn run(snippet: Snippet) -> Result<Vec<f32>, RewardError> {
    let compiled = compiler().compile(&snippet, &cartpole::DESCRIPTOR)?;
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR)?;
    let mut inst = m.instantiate()?;
    let b = one_batch(&m);
    let out = inst.evaluate(&b)?;
    Ok(out.rewards().collect())
}

/// After a failure, the same process still evaluates a good reward exactly.
fn still_healthy() {
    let r = run(Snippet::rust(GOOD)).expect("good reward after a failure");
    assert!((r[0] - 0.75).abs() < 1e-6, "{r:?}");
}

fn expect_trap(src: Snippet, kind: TrapKind) -> (String, Option<u32>) {
    match run(src) {
        Err(RewardError::Trap { trap, detail, line }) if trap == kind => {
            still_healthy();
            (detail, line)
        }
        other => panic!("expected a {kind:?} trap, got {other:?}"),
    }
}

fn rust_reward(body: &str) -> Snippet {
    Snippet::rust(format!("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n{body}\n}}\n"))
}

#[test]
fn infinite_loop_runs_out_of_fuel() {
    let (detail, _) = expect_trap(
        rust_reward("    let mut x = t.pole_angle();\n    loop { x = x * 1.0001 + 1.0; if x.is_nan() { return x; } }"),
        TrapKind::Fuel,
    );
    assert!(detail.contains("fuel"), "{detail}");
}

#[test]
fn memory_bomb_hits_the_memory_limit() {
    let (detail, _) =
        expect_trap(rust_reward("    let v = vec![t.pole_angle(); 1 << 28];\n    v[v.len() - 1]"), TrapKind::Memory);
    assert!(detail.contains("limit"), "{detail}");
}

#[test]
fn growing_allocation_loop_hits_the_memory_limit() {
    let src = "    let mut v: Vec<Vec<f32>> = Vec::new();\n    for i in 0..100000 { let mut chunk = Vec::with_capacity(1 << 20); chunk.push(i as f32); v.push(chunk); }\n    v.len() as f32 * t.pole_angle()";
    expect_trap(rust_reward(src), TrapKind::Memory);
}

#[test]
fn deep_recursion_is_a_stack_overflow() {
    let src = "fn down(x: f32) -> f32 { if x > 1e30 { x } else { down(x + 1.0).sin() + 1.0 } }
fn compute_reward(t: &Transition, c: &mut Components) -> f32 { down(t.pole_angle()) }
";
    expect_trap(Snippet::rust(src), TrapKind::StackOverflow);
}

#[test]
fn deep_recursion_with_large_locals_is_a_stack_overflow_too() {
    let src = "fn down(x: f32, n: usize) -> f32 { let mut buf = [x; 256]; buf[n % 256] += 1.0; if x > 1e30 { buf[3] } else { down(buf[n % 7], n + 1) * 0.5 + buf[(n * 3) % 256] } }
fn compute_reward(t: &Transition, c: &mut Components) -> f32 { down(t.pole_angle(), t.env_index()) }
";
    // Filling the buffers costs fuel; give enough that the stack, not the fuel, runs out.
    let sb = Sandbox::new(Limits { fuel_per_transition: Some(200_000_000), ..Limits::default() }).unwrap();
    let compiled = compiler().compile(&Snippet::rust(src), &cartpole::DESCRIPTOR).unwrap();
    let m = sb.load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    match m.instantiate().unwrap().evaluate(&one_batch(&m)) {
        Err(RewardError::Trap { trap: TrapKind::StackOverflow, .. }) => {}
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn panic_reports_message_and_snippet_line() {
    let src = rust_reward("    let xs = [1.0f32, 2.0];\n    let i = t.env_index() + 5;\n    xs[i]");
    let (detail, line) = expect_trap(src, TrapKind::Panic);
    assert_eq!(line, Some(4), "{detail}");
    assert!(detail.contains("index out of bounds"), "{detail}");
    let (detail, line) = expect_trap(
        rust_reward("    if t.pole_angle() > 0.0 {\n        panic!(\"leaning right\");\n    }\n    0.0"),
        TrapKind::Panic,
    );
    assert_eq!(line, Some(3));
    assert!(detail.contains("leaning right"), "{detail}");
}

#[test]
fn nan_inf_and_huge_outputs_are_invalid() {
    for (body, kind, what) in [
        ("    (t.pole_angle() - 1.0).sqrt()", InvalidKind::Nan, "reward"),
        ("    1.0 / (t.pole_angle() - t.pole_angle())", InvalidKind::Inf, "reward"),
        ("    1e30 * t.pole_angle()", InvalidKind::Magnitude, "reward"),
        ("    c.add(\"bad\", f32::NAN);\n    1.0", InvalidKind::Nan, "bad"),
    ] {
        match run(rust_reward(body)) {
            Err(RewardError::InvalidOutput { invalid, what: w, transition, .. }) => {
                assert_eq!((invalid, w.as_str(), transition), (kind, what, 0), "{body}")
            }
            other => panic!("{body}: {other:?}"),
        }
        still_healthy();
    }
}

fn abi_module(import: bool, version: i32, hash: i64) -> Vec<u8> {
    let imp = if import { r#"(import "env" "read_file" (func $rf (param i32) (result i32)))"# } else { "" };
    abi_module_with(imp, "", version, hash)
}

fn abi_module_with(imp: &str, extra: &str, version: i32, hash: i64) -> Vec<u8> {
    wat::parse_str(format!(
        r#"(module {imp}
          (memory (export "memory") 2) {extra}
          (func (export "dycot_abi_version") (result i32) i32.const {version})
          (func (export "dycot_layout_hash") (result i64) i64.const {hash})
          (func (export "dycot_component_count") (result i32) i32.const 0)
          (func (export "dycot_component_names") (result i32) i32.const 0)
          (func (export "dycot_component_names_len") (result i32) i32.const 0)
          (func (export "dycot_reserve") (param i32) (result i32) i32.const 1024)
          (func (export "dycot_output") (result i32) i32.const 65536)
          (func (export "dycot_message") (result i32) i32.const 0)
          (func (export "dycot_message_len") (result i32) i32.const 0)
          (func (export "dycot_compute") (param i32) (result i32) i32.const 0))"#
    ))
    .unwrap()
}

fn expect_abi(wasm: &[u8], needle: &str) {
    match sandbox().load_wasm(wasm, &cartpole::DESCRIPTOR, None) {
        Err(RewardError::Abi { detail }) => assert!(detail.contains(needle), "{detail}"),
        other => panic!("expected an ABI error with `{needle}`, got {other:?}"),
    }
    still_healthy();
}

#[test]
fn modules_with_imports_wrong_version_or_layout_are_refused_at_load() {
    let hash = dycot_engine::abi::Layout::of(&cartpole::DESCRIPTOR).hash;
    // The hand-written module itself is fine...
    let m = sandbox().load_wasm(&abi_module(false, 1, hash), &cartpole::DESCRIPTOR, None).unwrap();
    assert!(m.components().is_empty());
    // ...but not with an import, another ABI version or another env's layout.
    expect_abi(&abi_module(true, 1, hash), "imports function `env.read_file`");
    expect_abi(&abi_module(false, 2, hash), "ABI v2");
    expect_abi(&abi_module(false, 1, hash ^ 1), "another env layout");
    expect_abi(b"\0asm\x01\0\0\0garbage", "not a valid wasm module");
    expect_abi(&wat::parse_str("(module (memory (export \"memory\") 1))").unwrap(), "dycot_abi_version");
}

/// A second memory would be a second memory limit: only the fuzzer's fixed-size coverage
/// memory is allowed beside the guest's.
#[test]
fn a_second_memory_is_refused_unless_it_is_a_small_fixed_coverage_memory() {
    let hash = dycot_engine::abi::Layout::of(&cartpole::DESCRIPTOR).hash;
    let with = |extra: &str| abi_module_with("", extra, 1, hash);
    sandbox().load_wasm(&with(r#"(memory (export "dycot_cov") 1 1)"#), &cartpole::DESCRIPTOR, None).unwrap();
    expect_abi(&with("(memory 1)"), "2 memories");
    expect_abi(&with(r#"(memory (export "dycot_cov") 1)"#), "fixed-size `dycot_cov`");
    expect_abi(&with(r#"(memory (export "dycot_cov") 3 3)"#), "at most 2 pages");
    expect_abi(&with(r#"(memory (export "dycot_cov") 1 1) (memory 1)"#), "3 or more memories");
    // The guest's own memory under the coverage memory's name would let a coverage read
    // clear it.
    let both = abi_module_with("", r#"(export "dycot_cov" (memory 0))"#, 1, hash);
    expect_abi(&both, "its only memory as `dycot_cov`");
    // An initial size over the memory limit is the same ABI error with or without pooling.
    let limit_pages = Limits::default().memory_bytes / 65536;
    let big = wat::parse_str(format!("(module (memory (export \"memory\") {}))", limit_pages + 1)).unwrap();
    for pooling in [true, false] {
        let sb = Sandbox::with_pooling(Limits::default(), pooling).unwrap();
        match sb.load_wasm(&big, &cartpole::DESCRIPTOR, None) {
            Err(RewardError::Abi { detail }) => assert!(detail.contains("bytes of initial memory"), "{detail}"),
            other => panic!("pooling {pooling}: {other:?}"),
        }
    }
}

#[test]
fn include_str_of_a_host_file_is_rejected_before_compiling() {
    let src = rust_reward("    let secret = include_str!(\"/etc/passwd\");\n    secret.len() as f32");
    match run(src) {
        Err(RewardError::Rejected { construct, line, .. }) => {
            assert_eq!((construct.as_str(), line), ("include_str!", 2))
        }
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn compile_errors_point_at_snippet_lines() {
    match run(rust_reward("    let a = t.pole_angle();\n    a + undefined_name")) {
        Err(RewardError::Compile { diagnostics }) => {
            let d = diagnostics.iter().find(|d| d.level == Level::Error).unwrap();
            assert_eq!(d.line, Some(3), "{diagnostics:?}");
            assert_eq!(d.code.as_deref(), Some("E0425"));
        }
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn compile_errors_name_the_method_the_snippet_wrote() {
    // `.exp()` is routed to the prelude's inline `guest_exp_`; the diagnostic must not say so.
    match run(rust_reward("    let k: i32 = 3;\n    k.exp() as f32")) {
        Err(RewardError::Compile { diagnostics }) => {
            let d = diagnostics.iter().find(|d| d.level == Level::Error).unwrap();
            assert_eq!(d.line, Some(3), "{diagnostics:?}");
            assert!(d.message.contains("`exp`") && !d.message.contains("guest_"), "{}", d.message);
        }
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn compile_time_infinite_const_loop_is_stopped() {
    let src = "const fn spin() -> u64 { let mut i = 0u64; loop { i = i.wrapping_add(1); if i == 0 { break; } } i }
const X: u64 = spin();
fn compute_reward(t: &Transition, c: &mut Components) -> f32 { X as f32 }
";
    match run(Snippet::rust(src)) {
        // rustc's const evaluator gives up with an error after its step limit, pointing at
        // the loop (current rustc) or at the constant (1.63).
        Err(RewardError::Compile { diagnostics }) => {
            assert!(diagnostics.iter().any(|d| matches!(d.line, Some(1 | 2))), "{diagnostics:?}")
        }
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn macro_expansion_bomb_hits_a_compiler_limit() {
    let src = "macro_rules! b { () => {1.0}; ($x:tt $($r:tt)*) => { b!($($r)*) + b!($($r)*) }; }
fn compute_reward(t: &Transition, c: &mut Components) -> f32 { b!(a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a a) }
";
    // The scanner refuses macro definitions; with it off, the jailed compiler's limits stop the bomb.
    let limited = Compiler::new(
        None,
        CompileLimits {
            timeout: std::time::Duration::from_secs(20),
            memory_bytes: 768 << 20,
            ..CompileLimits::default()
        },
    )
    .skip_scan();
    match limited.compile(&Snippet::rust(src), &cartpole::DESCRIPTOR) {
        Err(RewardError::CompilerLimit { resource, .. }) => {
            assert!(matches!(resource, LimitResource::Memory | LimitResource::Time))
        }
        other => panic!("{other:?}"),
    }
    still_healthy();
}

#[test]
fn wall_clock_deadline_stops_code_when_fuel_is_off() {
    let sb = Sandbox::new(Limits {
        fuel_per_transition: None,
        deadline: Some(std::time::Duration::from_millis(100)),
        ..Limits::default()
    })
    .unwrap();
    let compiled = compiler()
        .compile(
            &rust_reward(
                "    let mut x = t.pole_angle();\n    loop { x = x * 1.0001 + 1.0; if x.is_nan() { return x; } }",
            ),
            &cartpole::DESCRIPTOR,
        )
        .unwrap();
    let m = sb.load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let t0 = std::time::Instant::now();
    match inst.evaluate(&one_batch(&m)) {
        Err(RewardError::Trap { trap: TrapKind::Deadline, .. }) => {}
        other => panic!("{other:?}"),
    }
    assert!(t0.elapsed() < std::time::Duration::from_secs(5));
    // The trapped instance refuses more work (the caller's mistake, not the module's); a new
    // one from the same module works.
    assert!(matches!(inst.evaluate(&one_batch(&m)), Err(RewardError::Misuse { .. })));
    assert!(matches!(inst.input_mut(1).map(|_| ()), Err(RewardError::Misuse { .. })));
    still_healthy();
}

#[test]
fn second_compile_is_a_cache_hit() {
    let s = rust_reward("    c.add(\"cache_probe\", 2.0);\n    t.cart_velocity()");
    let a = compiler().compile(&s, &cartpole::DESCRIPTOR).unwrap();
    let b = compiler().compile(&s, &cartpole::DESCRIPTOR).unwrap();
    assert!(!a.cache_hit && b.cache_hit, "{} {}", a.cache_hit, b.cache_hit);
    assert_eq!(a.hash, b.hash);
    assert_eq!(a.wasm, b.wasm);
    assert_eq!(b.compile_seconds, 0.0);
}

#[test]
fn abi_round_trip_every_field_reaches_the_guest() {
    // Each accessor is weighted by a distinct power of two so the sum identifies every field.
    let src = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add(\"obs\", t.obs.cart_position() + 2.0 * t.obs.cart_velocity() + 4.0 * t.obs.pole_angle() + 8.0 * t.obs.pole_angular_velocity());
    c.add(\"next\", t.next.cart_position() + 2.0 * t.next.cart_velocity() + 4.0 * t.next.pole_angle() + 8.0 * t.pole_angular_velocity());
    c.add(\"action\", t.action.index() as f32);
    c.add(\"quantities\", t.applied_force() + 100.0 * t.step_index());
    c.add(\"flags\", t.env_index() as f32 * 8.0 + t.episode_start() as u8 as f32 + 2.0 * t.terminated() as u8 as f32 + 4.0 * t.truncated() as u8 as f32);
    0.0
}
";
    let compiled = compiler().compile(&Snippet::rust(src), &cartpole::DESCRIPTOR).unwrap();
    assert_eq!(compiled.components, ["obs", "next", "action", "quantities", "flags"]);
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    assert_eq!(m.components(), compiled.components.as_slice());
    let mut inst = m.instantiate().unwrap();
    let mut b = TransitionBatch::new(m.layout());
    b.push(
        3,
        TransitionFlags { episode_start: true, terminated: false, truncated: true },
        &[1.0, 2.0, 3.0, 4.0],
        &[1.0],
        &[0.5, 0.25, 0.125, 1.0],
        &[-10.0, 7.0],
    );
    b.push(
        0,
        TransitionFlags { episode_start: false, terminated: true, truncated: false },
        &[0.0; 4],
        &[0.0],
        &[0.0; 4],
        &[10.0, 2.0],
    );
    let out = inst.evaluate(&b).unwrap();
    assert_eq!(out.components(0), &[1.0 + 4.0 + 12.0 + 32.0, 0.5 + 0.5 + 0.5 + 8.0, 1.0, 690.0, 24.0 + 1.0 + 4.0]);
    assert_eq!(out.components(1), &[0.0, 0.0, 0.0, 210.0, 2.0]);
}

#[test]
fn per_env_state_persists_and_resets_at_episode_start() {
    let src = "#[derive(Default)]
struct State { steps: f32 }
fn compute_reward(t: &Transition, state: &mut State, c: &mut Components) -> f32 {
    state.steps += 1.0;
    state.steps
}
";
    let compiled = compiler().compile(&Snippet::rust(src), &cartpole::DESCRIPTOR).unwrap();
    assert!(compiled.has_state);
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let mut b = TransitionBatch::new(m.layout());
    let z = [0.0f32; 4];
    for (env, start) in [(0, true), (1, true), (0, false), (0, false), (1, false), (0, true)] {
        b.push(env, flags(start), &z, &[0.0], &z, &[0.0, 0.0]);
    }
    let r: Vec<f32> = inst.evaluate(&b).unwrap().rewards().collect();
    assert_eq!(r, [1.0, 1.0, 2.0, 3.0, 2.0, 1.0]);
    // State carries across batches too.
    b.clear();
    b.push(1, flags(false), &z, &[0.0], &z, &[0.0, 0.0]);
    assert_eq!(inst.evaluate(&b).unwrap().reward(0), 3.0);
}

const AS_GOOD: &str = "function compute_reward(t: Transition, c: Components): f32 {
  c.add(\"upright\", 1.0 - Mathf.abs(t.pole_angle()));
  c.add(\"centered\", -Mathf.abs(t.cart_position()));
  return c.get(\"upright\") + 0.1 * c.get(\"centered\");
}
";

#[test]
fn rust_and_assemblyscript_agree_on_real_transitions() {
    let rust = compiler().compile(&Snippet::rust(GOOD), &cartpole::DESCRIPTOR).unwrap();
    let asc = compiler().compile(&Snippet::assemblyscript(AS_GOOD), &cartpole::DESCRIPTOR).unwrap();
    assert_eq!(rust.components, asc.components);
    let (mr, ma) =
        (sandbox().load(&rust, &cartpole::DESCRIPTOR).unwrap(), sandbox().load(&asc, &cartpole::DESCRIPTOR).unwrap());
    let (mut ir, mut ia) = (mr.instantiate().unwrap(), ma.instantiate().unwrap());
    let mut venv = VecEnv::new(8, 42, || Box::new(cartpole::CartPole::new()));
    let mut batch = TransitionBatch::new(mr.layout());
    let mut rng = 12345u64;
    for _ in 0..200 {
        let actions: Vec<f32> = (0..8)
            .map(|_| {
                rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1);
                (rng >> 63) as f32
            })
            .collect();
        let obs = venv.obs.clone();
        venv.step(&actions).unwrap();
        for i in 0..8 {
            batch.push(
                i,
                venv.flags[i],
                &obs[i * 4..i * 4 + 4],
                &actions[i..i + 1],
                &venv.next_obs[i * 4..i * 4 + 4],
                &venv.quantities[i * 2..i * 2 + 2],
            );
        }
    }
    let a: Vec<Vec<f32>> = {
        let o = ir.evaluate(&batch).unwrap();
        (0..o.len()).map(|i| [&[o.reward(i)][..], o.components(i)].concat()).collect()
    };
    let b: Vec<Vec<f32>> = {
        let o = ia.evaluate(&batch).unwrap();
        (0..o.len()).map(|i| [&[o.reward(i)][..], o.components(i)].concat()).collect()
    };
    assert_eq!(a.len(), 1600);
    for (x, y) in a.iter().zip(&b) {
        for (p, q) in x.iter().zip(y) {
            assert!((p - q).abs() <= 1e-6, "{x:?} vs {y:?}");
        }
    }
}

#[test]
fn assemblyscript_failures_are_typed_too() {
    let abort = "function compute_reward(t: Transition, c: Components): f32 {\n  if (t.pole_angle() > 0) {\n    abort(\"leaning right\");\n  }\n  return 0;\n}\n";
    let (detail, line) = expect_trap(Snippet::assemblyscript(abort), TrapKind::Panic);
    assert_eq!(line, Some(3), "{detail}");
    assert!(detail.contains("leaning right"));
    let spin = "function compute_reward(t: Transition, c: Components): f32 {\n  let x: f32 = 0;\n  while (x >= 0) { x = x + 1; }\n  return x;\n}\n";
    expect_trap(Snippet::assemblyscript(spin), TrapKind::Fuel);
    match run(Snippet::assemblyscript(
        "function compute_reward(t: Transition, c: Components): f32 {\n  return t.no_such_field();\n}\n",
    )) {
        Err(RewardError::Compile { diagnostics }) => {
            assert!(diagnostics.iter().any(|d| d.line == Some(2)), "{diagnostics:?}")
        }
        other => panic!("{other:?}"),
    }
    match run(Snippet::assemblyscript(
        "import { f } from \"./host\";\nfunction compute_reward(t: Transition, c: Components): f32 { return 0; }\n",
    )) {
        Err(RewardError::Rejected { construct, line, .. }) => assert_eq!((construct.as_str(), line), ("import", 1)),
        other => panic!("{other:?}"),
    }
    still_healthy();
}

/// Garbage a reward makes per transition is collected between batches (the minimal runtime
/// collects at the end of a batch when the heap grew), while `State` objects survive: 300 MiB
/// of short-lived arrays pass through one instance under the 64 MiB memory limit.
#[test]
fn assemblyscript_garbage_is_collected_between_batches() {
    let src = "class State { steps: i32 = 0; trail: Array<f32> = new Array<f32>(); }
function compute_reward(t: Transition, state: State, c: Components): f32 {
  const v = new Array<f32>(64);
  v[7] = t.pole_angle();
  state.steps += 1;
  if (state.trail.length < 8) state.trail.push(<f32>state.steps);
  return v[7] + <f32>(state.steps % 100000) + <f32>state.trail.length;
}
";
    let compiled = compiler().compile(&Snippet::assemblyscript(src), &cartpole::DESCRIPTOR).unwrap();
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let n = 4096;
    let mut b = TransitionBatch::new(m.layout());
    for i in 0..n {
        b.push(0, flags(i == 0), &[0.0; 4], &[1.0], &[0.0; 4], &[0.0, 0.0]);
    }
    let mut later = TransitionBatch::new(m.layout());
    for _ in 0..n {
        later.push(0, flags(false), &[0.0; 4], &[1.0], &[0.0; 4], &[0.0, 0.0]);
    }
    inst.evaluate(&b).unwrap();
    for batch in 1..300 {
        let out = inst.evaluate(&later).unwrap_or_else(|e| panic!("batch {batch}: {e}"));
        let steps = ((batch * n + n) % 100_000) as f32;
        assert_eq!(out.reward(n - 1), steps + 8.0, "batch {batch}");
    }
}

#[test]
fn records_written_in_place_give_the_same_outputs_without_a_copy() {
    let compiled = compiler().compile(&Snippet::rust(GOOD), &cartpole::DESCRIPTOR).unwrap();
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut venv = VecEnv::new(4, 3, || Box::new(cartpole::CartPole::new()));
    let mut b = TransitionBatch::new(m.layout());
    for step in 0..50 {
        let obs = venv.obs.clone();
        let actions: Vec<f32> = (0..4).map(|i| ((step + i) % 2) as f32).collect();
        venv.step(&actions).unwrap();
        for i in 0..4 {
            b.push(
                i,
                venv.flags[i],
                &obs[i * 4..i * 4 + 4],
                &actions[i..i + 1],
                &venv.next_obs[i * 4..i * 4 + 4],
                &venv.quantities[i * 2..i * 2 + 2],
            );
        }
    }
    let mut copied = m.instantiate().unwrap();
    let expected: Vec<f32> = copied.evaluate(&b).unwrap().rewards().collect();
    let mut inst = m.instantiate().unwrap();
    // A guard nobody wrote to is refused: evaluating needs records written for this batch.
    match inst.input_mut(10).unwrap().evaluate() {
        Err(RewardError::Misuse { detail }) => assert!(detail.contains("written"), "{detail}"),
        other => panic!("an unwritten buffer was evaluated: {other:?}"),
    }
    let mut records = inst.input_mut(b.len()).unwrap();
    assert_eq!(records.records(), b.len());
    records.copy_from_slice(b.words());
    let got: Vec<f32> = records.evaluate().unwrap().rewards().collect();
    assert_eq!(got, expected);
    // Each evaluation takes a fresh guard: the records of the last batch are not evaluated again.
    assert!(matches!(inst.input_mut(b.len()).unwrap().evaluate(), Err(RewardError::Misuse { .. })));
    // A NaN written in place is caught by the same output checks.
    let stride = m.layout().stride();
    let mut records = inst.input_mut(1).unwrap();
    records[6] = f32::NAN;
    assert!(records.evaluate().is_ok(), "a NaN observation the reward ignores is fine");
    let nan_reward = compiler()
        .compile(
            &Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { t.obs.pole_angle() }\n"),
            &cartpole::DESCRIPTOR,
        )
        .unwrap();
    let m2 = sandbox().load(&nan_reward, &cartpole::DESCRIPTOR).unwrap();
    let mut i2 = m2.instantiate().unwrap();
    let mut input = i2.input_mut(1).unwrap();
    assert_eq!(input.len(), stride);
    input.fill(0.0);
    input[6] = f32::NAN; // obs pole_angle: header 4 words, then obs[2]
    assert!(matches!(input.evaluate(), Err(RewardError::InvalidOutput { .. })));
    assert!(i2.input_mut(1).unwrap().evaluate_unchecked().is_err(), "unwritten, checked or not");
    let mut input = i2.input_mut(1).unwrap();
    input[6] = f32::NAN;
    assert!(input.evaluate_unchecked().unwrap().reward(0).is_nan(), "unchecked lets NaN through");
}

#[test]
fn caller_mistakes_are_misuse_not_abi_violations() {
    let compiled = compiler().compile(&Snippet::rust(GOOD), &cartpole::DESCRIPTOR).unwrap();
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();
    let misuse = |r: Result<(), RewardError>, what: &str| match r {
        Err(e @ RewardError::Misuse { .. }) => {
            assert_eq!(e.kind(), ErrorKind::Misuse);
            let v = serde_json::to_value(&e).unwrap();
            assert_eq!(v["kind"], "misuse", "{what}: {v}");
            assert!(e.to_string().starts_with("misuse of the reward API: "), "{what}: {e}");
        }
        other => panic!("{what}: expected a misuse error, got {other:?}"),
    };
    // Over the batch limit.
    misuse(inst.input_mut(1_000_000).map(|_| ()), "batch too large");
    let mut big = TransitionBatch::new(m.layout());
    let zeros = vec![0.0; m.layout().stride()];
    for _ in 0..(Limits::default().max_batch + 1) {
        big.push_record(&zeros);
    }
    misuse(inst.evaluate(&big).map(|_| ()), "evaluating a batch too large");
    // A batch for another env's layout.
    let other = dycot_engine::abi::Layout::of(dycot_envs::descriptor("spacemining").unwrap());
    let mut wrong = TransitionBatch::new(other);
    wrong.push_record(&vec![0.0; other.stride()]);
    misuse(inst.evaluate(&wrong).map(|_| ()), "wrong layout");
    misuse(inst.evaluate_unchecked(&wrong).map(|_| ()), "wrong layout, unchecked");
    // The instance still works after those refusals.
    assert!(inst.evaluate(&one_batch(&m)).is_ok());
}

/// Every accessor kind reads its own word of the record, in both languages: the prelude's
/// views (AssemblyScript classes read at constant offsets from the record) and Rust's slices.
#[test]
fn every_accessor_reads_its_word_in_rust_and_assemblyscript() {
    let rust = r#"fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("o0", t.obs.cart_position());
    c.add("o3", t.obs.pole_angular_velocity());
    c.add("oi", t.obs.get(2));
    c.add("n1", t.cart_velocity());
    c.add("n2", t.next.pole_angle());
    c.add("ni", t.next.get(3));
    c.add("a", t.action.index() as f32);
    c.add("q0", t.applied_force());
    c.add("q1", t.step_index());
    c.add("env", t.env_index() as f32);
    c.add("flags", if t.episode_start() { 1.0 } else { 0.0 } + if t.terminated() { 2.0 } else { 0.0 } + if t.truncated() { 4.0 } else { 0.0 });
    c.get("o0") + c.get("q1")
}
"#;
    let asc = r#"function compute_reward(t: Transition, c: Components): f32 {
  c.add("o0", t.obs.cart_position());
  c.add("o3", t.obs.pole_angular_velocity());
  c.add("oi", t.obs.get(2));
  c.add("n1", t.cart_velocity());
  c.add("n2", t.next.pole_angle());
  c.add("ni", t.next.get(3));
  c.add("a", <f32>t.action.index());
  c.add("q0", t.applied_force());
  c.add("q1", t.step_index());
  c.add("env", <f32>t.env_index());
  c.add("flags", (t.episode_start() ? 1.0 : 0.0) + (t.terminated() ? 2.0 : 0.0) + (t.truncated() ? 4.0 : 0.0));
  return c.get("o0") + c.get("q1");
}
"#;
    let mut outputs = Vec::new();
    for snippet in [Snippet::rust(rust), Snippet::assemblyscript(asc)] {
        let compiled = compiler().compile(&snippet, &cartpole::DESCRIPTOR).unwrap();
        let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
        let mut b = TransitionBatch::new(m.layout());
        for k in 0..5usize {
            let f = k as f32 * 100.0;
            let fl = TransitionFlags { episode_start: k % 2 == 0, terminated: k == 1, truncated: k == 3 };
            let (obs, next) = ([f + 1.0, f + 2.0, f + 3.0, f + 4.0], [f + 5.0, f + 6.0, f + 7.0, f + 8.0]);
            b.push(k % 3, fl, &obs, &[(k % 2) as f32], &next, &[f + 9.0, f + 10.0]);
        }
        let mut inst = m.instantiate().unwrap();
        let o = inst.evaluate(&b).unwrap();
        outputs.push((0..o.len()).map(|i| [&[o.reward(i)][..], o.components(i)].concat()).collect::<Vec<_>>());
    }
    for (k, row) in outputs[0].iter().enumerate() {
        let f = k as f32 * 100.0;
        let flags = [1.0, 2.0, 1.0, 4.0, 1.0][k];
        let want = [
            2.0 * f + 11.0,
            f + 1.0,
            f + 4.0,
            f + 3.0,
            f + 6.0,
            f + 7.0,
            f + 8.0,
            (k % 2) as f32,
            f + 9.0,
            f + 10.0,
            (k % 3) as f32,
            flags,
        ];
        assert_eq!(row, &want, "Rust, transition {k}");
    }
    assert_eq!(outputs[0], outputs[1], "Rust and AssemblyScript read different words");
}

/// A snippet cannot make a view of its own (the scanner refuses `new` of one), and an index
/// out of range of a view (a negative one too) aborts.
#[test]
fn assemblyscript_views_refuse_construction_and_stray_indices() {
    for view in ["Obs", "Action", "Transition", "Components"] {
        let make = format!("function compute_reward(t: Transition, c: Components): f32 {{\n  const o = new {view}();\n  return 0;\n}}\n");
        match run(Snippet::assemblyscript(make)) {
            Err(RewardError::Rejected { construct, line, .. }) => {
                assert_eq!((construct, line), (format!("new {view}"), 2))
            }
            other => panic!("{other:?}"),
        }
    }
    for index in ["-1", "4"] {
        let src = format!(
            "function compute_reward(t: Transition, c: Components): f32 {{\n  const i: i32 = {index};\n  return t.obs.get(i) + t.action.get(i);\n}}\n"
        );
        let (detail, _) = expect_trap(Snippet::assemblyscript(src), TrapKind::Panic);
        assert!(detail.contains("observation index out of range"), "{detail}");
    }
}

/// The glue's per-transition loads take their record offsets as constants
/// (`f32.load offset=K p`): rustc's loop strength reduction would rewrite them as an `i32.add`
/// of a running pointer per load, which wasm cannot fold (the compiler passes
/// `-Cllvm-args=-disable-lsr`; README "The sandbox and the fuzzer").
#[test]
fn the_glue_loop_reads_record_words_at_constant_offsets() {
    let src = rust_reward(
        "t.cart_position() + t.cart_velocity() * t.pole_angle() - t.next.pole_angle() * t.next.cart_velocity() + t.applied_force()",
    );
    let compiled = compiler().compile(&src, &cartpole::DESCRIPTOR).unwrap();
    let mut compute = None;
    let mut bodies = Vec::new();
    for payload in wasmparser::Parser::new(0).parse_all(&compiled.wasm) {
        match payload.unwrap() {
            wasmparser::Payload::ExportSection(exports) => {
                for e in exports {
                    let e = e.unwrap();
                    if e.name == "dycot_compute" && e.kind == wasmparser::ExternalKind::Func {
                        compute = Some(e.index as usize);
                    }
                }
            }
            wasmparser::Payload::CodeSectionEntry(body) => bodies.push(body),
            _ => {}
        }
    }
    // Reward modules import nothing, so function indices are code-section indices.
    let body = &bodies[compute.expect("dycot_compute is exported")];
    let (mut with_offset, mut without) = (0, 0);
    for op in body.get_operators_reader().unwrap() {
        if let wasmparser::Operator::F32Load { memarg } = op.unwrap() {
            if memarg.offset > 0 {
                with_offset += 1;
            } else {
                without += 1;
            }
        }
    }
    // Eight of its twelve `f32.load`s take an offset; with the pass on, four did.
    assert!(with_offset >= 6, "{with_offset} loads with an offset, {without} without");
}
