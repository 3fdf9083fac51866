//! Sandbox speed: ns per transition of a typical shaping reward (24-float observation,
//! exp/tanh/sqrt terms) natively and in wasm under each limit configuration, snippet compile
//! time, and instance creation time (beside wasmtime's own floor: an instance of a module with
//! nothing but a memory of the guest's size). Prints one JSON object.
//!
//! Two native baselines: with std's `exp`/`tanh` (glibc, what native Rust code gets) and with
//! the guest prelude's inline versions (`guest-sdk/rust/math.rs`), which leaves only the
//! sandbox's own cost in the ratio.
//!
//! `cargo run --release --example bench_sandbox`; `DYCOT_BENCH_SPIN=wasm` (or `native`,
//! `instantiate`) runs only that loop for 10 s (`DYCOT_BENCH_SPIN_SECONDS`) instead, for
//! `perf record` or for timing two builds in turn; `DYCOT_BENCH_SPIN=as`
//! times only the AssemblyScript reward against native std; `DYCOT_BENCH_SPIN=compile` compiles
//! the Rust reward jailed and unjailed in turn, then the AssemblyScript one 15 times on one warm
//! worker. For trying asc's settings: `DYCOT_BENCH_DUMP_AS_SOURCE=FILE` writes the assembled
//! AssemblyScript program, and `DYCOT_BENCH_AS_AB=a.wasm,b.wasm,…` times modules built from it
//! in turn (9 rounds).

use std::time::{Duration, Instant};

use dycot_engine::{CompileLimits, Compiler, Limits, RewardModule, Sandbox, Snippet, TransitionBatch};
use dycot_envs::{ActionSpace, EnvDescriptor, Field, SuccessCriterion, TransitionFlags};
use rand::{Rng, SeedableRng};

/// BipedalWalker's observation layout (24 values), as a benchmark env built at run time.
fn bench_env() -> EnvDescriptor {
    let fields =
        |names: &[&str]| names.iter().map(|n| Field::unbounded(*n, "benchmark field", "-")).collect::<Vec<_>>();
    EnvDescriptor {
        id: "bench24".into(),
        reference: "benchmark layout shaped like BipedalWalker-v3".into(),
        task: "benchmark".into(),
        observation: fields(&[
            "hull_angle",
            "hull_angular_velocity",
            "vel_x",
            "vel_y",
            "hip1_angle",
            "hip1_speed",
            "knee1_angle",
            "knee1_speed",
            "leg1_contact",
            "hip2_angle",
            "hip2_speed",
            "knee2_angle",
            "knee2_speed",
            "leg2_contact",
            "lidar0",
            "lidar1",
            "lidar2",
            "lidar3",
            "lidar4",
            "lidar5",
            "lidar6",
            "lidar7",
            "lidar8",
            "lidar9",
        ]),
        action: ActionSpace::Continuous { dims: fields(&["hip1", "knee1", "hip2", "knee2"]) },
        quantities: fields(&["progress", "fell"]),
        max_episode_steps: 1600,
        fitness: "benchmark".into(),
        success: SuccessCriterion { description: "benchmark".into(), fitness_threshold: 0.0 },
        fitness_key: None,
        builtin_reward: "benchmark".into(),
    }
}

const SNIPPET: &str = r#"fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("forward", 2.0 * t.vel_x().tanh());
    c.add("upright", (-4.0 * t.hull_angle() * t.hull_angle()).exp());
    let a = t.action.values();
    let torque = a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3];
    c.add("energy", -0.05 * torque.sqrt());
    let mut lidar_min = 1.0f32;
    for i in 14..24 {
        lidar_min = lidar_min.min(t.next.get(i));
    }
    c.add("clearance", 0.1 * (lidar_min - 0.2).tanh());
    c.add("gait", 0.05 * (t.leg1_contact() - t.leg2_contact()).abs());
    c.add("progress", t.progress() - 0.5 * (t.next.hull_angular_velocity() - t.obs.hull_angular_velocity()).abs());
    c.get("forward") + c.get("upright") + c.get("energy") + c.get("clearance") + c.get("gait") + c.get("progress")
}
"#;

const SNIPPET_AS: &str = r#"function compute_reward(t: Transition, c: Components): f32 {
  c.add("forward", 2.0 * Mathf.tanh(t.vel_x()));
  c.add("upright", Mathf.exp(-4.0 * t.hull_angle() * t.hull_angle()));
  const a = t.action;
  const torque = a.get(0) * a.get(0) + a.get(1) * a.get(1) + a.get(2) * a.get(2) + a.get(3) * a.get(3);
  c.add("energy", -0.05 * Mathf.sqrt(torque));
  let lidar_min: f32 = 1.0;
  for (let i = 14; i < 24; i++) {
    lidar_min = Mathf.min(lidar_min, t.next.get(i));
  }
  c.add("clearance", 0.1 * Mathf.tanh(lidar_min - 0.2));
  c.add("gait", 0.05 * Mathf.abs(t.leg1_contact() - t.leg2_contact()));
  c.add("progress", t.progress() - 0.5 * Mathf.abs(t.next.hull_angular_velocity() - t.obs.hull_angular_velocity()));
  return c.get("forward") + c.get("upright") + c.get("energy") + c.get("clearance") + c.get("gait") + c.get("progress");
}
"#;

// `!(x >= t)` in the guest math sends NaN down the slow path on purpose.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
#[path = "../guest-sdk/rust/math.rs"]
#[allow(dead_code)]
mod guest_math;
use guest_math::GuestMath;

/// Which `exp`/`tanh` the native baseline calls.
trait Math {
    fn exp(x: f32) -> f32;
    fn tanh(x: f32) -> f32;
}
/// std's (glibc's libm): what a native Rust reward gets from `x.exp()`.
struct StdMath;
impl Math for StdMath {
    #[inline(always)]
    fn exp(x: f32) -> f32 {
        x.exp()
    }
    #[inline(always)]
    fn tanh(x: f32) -> f32 {
        x.tanh()
    }
}
/// The guest prelude's inline versions, natively: isolates the sandbox's own cost.
struct InlineMath;
impl Math for InlineMath {
    #[inline(always)]
    fn exp(x: f32) -> f32 {
        x.guest_exp_()
    }
    #[inline(always)]
    fn tanh(x: f32) -> f32 {
        x.guest_tanh_()
    }
}

/// The same reward, native. Writes reward + 6 components per transition like the guest.
#[inline(never)]
fn native_batch<M: Math>(words: &[f32], stride: usize, out: &mut [f32]) {
    for (rec, o) in words.chunks_exact(stride).zip(out.chunks_exact_mut(7)) {
        let obs = &rec[4..28];
        let a = &rec[28..32];
        let next = &rec[32..56];
        let q = &rec[56..58];
        let forward = 2.0 * M::tanh(next[2]);
        let upright = M::exp(-4.0 * next[0] * next[0]);
        let torque = a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3];
        let energy = -0.05 * torque.sqrt();
        let mut lidar_min = 1.0f32;
        for v in &next[14..24] {
            lidar_min = lidar_min.min(*v);
        }
        let clearance = 0.1 * M::tanh(lidar_min - 0.2);
        let gait = 0.05 * (next[8] - next[13]).abs();
        let progress = q[0] - 0.5 * (next[1] - obs[1]).abs();
        o[1..].copy_from_slice(&[forward, upright, energy, clearance, gait, progress]);
        o[0] = forward + upright + energy + clearance + gait + progress;
    }
}

fn batch(module: &RewardModule, n: usize, seed: u64) -> TransitionBatch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut b = TransitionBatch::new(module.layout());
    let mut v = |k: usize| (0..k).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    for i in 0..n {
        let flags = TransitionFlags { episode_start: i % 500 == 0, terminated: false, truncated: false };
        b.push(i % 16, flags, &v(24), &v(4), &v(24), &v(2));
    }
    b
}

/// The floor under `instantiate_us.pooling`: µs per instantiate-and-drop of a module that holds
/// nothing but a memory of `pages` pages (the guest's initial size), in a wasmtime engine set up
/// as the sandbox's pooling engine (fuel, epochs, 1 MiB kept resident, PAGEMAP_SCAN where the
/// kernel has it). Median of 7 runs of 20000.
fn wasmtime_floor_us(pages: u64) -> f64 {
    let mut pool = wasmtime::PoolingAllocationConfig::new();
    pool.total_core_instances(256)
        .max_memories_per_module(2)
        .total_memories(512)
        .total_tables(256)
        .max_memory_size(Limits::default().memory_bytes)
        .linear_memory_keep_resident(1 << 20)
        .table_keep_resident(1 << 20)
        .pagemap_scan(wasmtime::Enabled::Auto);
    let mut config = wasmtime::Config::new();
    config
        .consume_fuel(true)
        .epoch_interruption(true)
        .allocation_strategy(wasmtime::InstanceAllocationStrategy::Pooling(pool));
    let engine = wasmtime::Engine::new(&config).unwrap();
    let wasm = wat::parse_str(format!("(module (memory (export \"memory\") {pages}))")).unwrap();
    let module = wasmtime::Module::new(&engine, wasm).unwrap();
    let pre = wasmtime::Linker::<()>::new(&engine).instantiate_pre(&module).unwrap();
    let n = 20_000;
    median(
        (0..7)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..n {
                    let mut store = wasmtime::Store::new(&engine, ());
                    store.set_fuel(1 << 20).unwrap();
                    store.set_epoch_deadline(1 << 20);
                    std::hint::black_box(pre.instantiate(&mut store).unwrap());
                }
                t.elapsed().as_secs_f64() * 1e6 / n as f64
            })
            .collect(),
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Median over 7 runs of ns per transition, evaluating `total` transitions in batches of `n`.
fn wasm_ns(module: &RewardModule, n: usize, total: usize) -> f64 {
    let mut inst = module.instantiate().unwrap();
    let b = batch(module, n, 1);
    let calls = (total / n).max(1);
    inst.evaluate(&b).unwrap();
    median(
        (0..7)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..calls {
                    std::hint::black_box(inst.evaluate(&b).unwrap().reward(0));
                }
                t.elapsed().as_nanos() as f64 / (calls * n) as f64
            })
            .collect(),
    )
}

fn main() {
    let total = 1 << 20;
    let compiler = Compiler::new(None, CompileLimits::default());
    let bench = bench_env();
    let env = &bench;
    let compiled = compiler.compile(&Snippet::rust(SNIPPET), env).expect("benchmark snippet compiles");
    if let Some(path) = std::env::var_os("DYCOT_BENCH_DUMP") {
        std::fs::write(path, compiled.wasm.as_slice()).unwrap();
        return;
    }
    if let Some(path) = std::env::var_os("DYCOT_BENCH_DUMP_RUST_SOURCE") {
        let info = Compiler::scan(&Snippet::rust(SNIPPET)).unwrap();
        std::fs::write(path, dycot_engine::snippet::assemble_rust(env, &info, SNIPPET).source).unwrap();
        return;
    }
    if let Some(path) = std::env::var_os("DYCOT_BENCH_DUMP_AS_SOURCE") {
        let info = Compiler::scan(&Snippet::assemblyscript(SNIPPET_AS)).unwrap();
        let a = dycot_engine::snippet::assemble_assemblyscript(env, &info, SNIPPET_AS);
        std::fs::write(path, a.source).unwrap();
        return;
    }
    if let Ok(list) = std::env::var("DYCOT_BENCH_AS_AB") {
        // Modules built from the AS benchmark reward by other asc settings (see
        // DYCOT_BENCH_DUMP_AS_SOURCE), timed in turn: ns per transition, median of 9 rounds.
        let base = compiler.compile(&Snippet::assemblyscript(SNIPPET_AS), env).expect("AS benchmark snippet compiles");
        let sb = Sandbox::new(Limits::default()).unwrap();
        let modules: Vec<(String, RewardModule)> = list
            .split(',')
            .map(|p| {
                let wasm = std::fs::read(p).expect("a wasm file");
                let c = dycot_engine::CompiledReward { wasm: std::sync::Arc::new(wasm), ..base.clone() };
                (p.to_string(), sb.load(&c, env).expect("the module loads"))
            })
            .collect();
        let mut times = vec![Vec::new(); modules.len()];
        for _ in 0..9 {
            for (k, (_, m)) in modules.iter().enumerate() {
                times[k].push(wasm_ns(m, 1024, total / 4));
            }
        }
        for ((p, _), t) in modules.iter().zip(times) {
            eprintln!("{p}: {:.1} ns per transition", median(t));
        }
        return;
    }
    if std::env::var("DYCOT_BENCH_SPIN").as_deref() == Ok("as") {
        // The AssemblyScript reward against native std only (for trying asc's settings).
        let compiled_as =
            compiler.compile(&Snippet::assemblyscript(SNIPPET_AS), env).expect("AS benchmark snippet compiles");
        let sb = Sandbox::new(Limits::default()).unwrap();
        let m = sb.load(&compiled_as, env).unwrap();
        let b = batch(&m, 1024, 1);
        let mut out = vec![0f32; 1024 * 7];
        let (mut wasm, mut native) = (Vec::new(), Vec::new());
        for _ in 0..7 {
            wasm.push(wasm_ns(&m, 1024, total / 4));
            let t = Instant::now();
            for _ in 0..total / 4 / 1024 {
                native_batch::<StdMath>(std::hint::black_box(b.words()), m.layout().stride(), &mut out);
                std::hint::black_box(&out);
            }
            native.push(t.elapsed().as_nanos() as f64 / (total / 4) as f64);
        }
        let (w, n) = (median(wasm), median(native));
        eprintln!(
            "as: {w:.1} ns, native std {n:.1} ns per transition: {:.2}x ({} bytes)",
            w / n,
            compiled_as.wasm.len()
        );
        return;
    }
    if std::env::var("DYCOT_BENCH_SPIN").as_deref() == Ok("compile") {
        // What the jail adds to a Rust compile: distinct snippets, jailed and unjailed in turn.
        let unjailed = Compiler::new(None, CompileLimits::default()).with_jail(dycot_engine::JailMode::Unjailed);
        let (mut jailed_s, mut unjailed_s) = (Vec::new(), Vec::new());
        for i in 0..10 {
            for (c, times) in [(&compiler, &mut jailed_s), (&unjailed, &mut unjailed_s)] {
                let s = Snippet::rust(format!("// spin {i} {}\n{SNIPPET}", times.len()));
                let t = Instant::now();
                c.compile(&s, env).expect("benchmark snippet compiles");
                times.push(t.elapsed().as_secs_f64());
            }
        }
        eprintln!("compile: jailed median {:.3} s, unjailed median {:.3} s", median(jailed_s), median(unjailed_s));
        let warm: Vec<String> = (0..15)
            .map(|i| {
                let s = Snippet::assemblyscript(format!("// spin {i}\n{SNIPPET_AS}"));
                let t = Instant::now();
                compiler.compile(&s, env).expect("AS benchmark snippet compiles");
                format!("{:.3}", t.elapsed().as_secs_f64())
            })
            .collect();
        eprintln!("AssemblyScript on one warm worker, in turn: {}", warm.join(" "));
        return;
    }
    if let Ok(what) = std::env::var("DYCOT_BENCH_SPIN") {
        // Profiling aid: one loop for 10 s, `wasm`, `native` or `instantiate` (and drop), for
        // `perf record`.
        let sb = Sandbox::new(Limits::default()).unwrap();
        let m = sb.load(&compiled, env).unwrap();
        let b = batch(&m, 1024, 1);
        let mut inst = m.instantiate().unwrap();
        let mut out = vec![0f32; 1024 * 7];
        let seconds = std::env::var("DYCOT_BENCH_SPIN_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(10.0);
        let t = Instant::now();
        let mut calls = 0u64;
        while t.elapsed() < Duration::from_secs_f64(seconds) {
            if what == "wasm" {
                std::hint::black_box(inst.evaluate(&b).unwrap().reward(0));
            } else if what == "instantiate" {
                drop(std::hint::black_box(m.instantiate().unwrap()));
            } else {
                native_batch::<InlineMath>(std::hint::black_box(b.words()), m.layout().stride(), &mut out);
                std::hint::black_box(&out);
            }
            calls += 1;
        }
        let per = if what == "instantiate" { 1 } else { 1024 };
        eprintln!(
            "{what}: {:.1} ns per {}",
            t.elapsed().as_nanos() as f64 / (calls * per) as f64,
            if per == 1 { "instance" } else { "transition" }
        );
        return;
    }

    let configs = [
        ("fuel_and_epoch", Limits::default()),
        ("epoch_only", Limits { fuel_per_transition: None, ..Limits::default() }),
        ("fuel_only", Limits { deadline: None, ..Limits::default() }),
        ("no_cpu_limit", Limits { fuel_per_transition: None, deadline: None, ..Limits::default() }),
    ];
    let mut wasm = serde_json::Map::new();
    let mut check_module = None;
    for (name, limits) in configs {
        let sb = Sandbox::new(limits).unwrap();
        let m = sb.load(&compiled, env).unwrap();
        let row = serde_json::json!({
            "per_call_1": wasm_ns(&m, 1, total / 16),
            "batched_64": wasm_ns(&m, 64, total),
            "batched_1024": wasm_ns(&m, 1024, total),
        });
        wasm.insert(name.to_string(), row);
        check_module.get_or_insert((sb, m));
    }

    // The same reward in AssemblyScript, default limits.
    let t = Instant::now();
    let compiled_as =
        compiler.compile(&Snippet::assemblyscript(SNIPPET_AS), env).expect("AS benchmark snippet compiles");
    let as_compile_s = t.elapsed().as_secs_f64();
    let as_ns = {
        let sb = Sandbox::new(Limits::default()).unwrap();
        wasm_ns(&sb.load(&compiled_as, env).unwrap(), 1024, total)
    };

    // Host-side cost of one call (copy in, call, copy out, validate) with a trivial reward.
    let trivial = compiler
        .compile(&Snippet::rust("fn compute_reward(t: &Transition, c: &mut Components) -> f32 { t.vel_x() }\n"), env)
        .unwrap();
    let host_overhead = {
        let sb = Sandbox::new(Limits::default()).unwrap();
        wasm_ns(&sb.load(&trivial, env).unwrap(), 1024, total)
    };

    // Native, on the same records, and a cross-check that both compute the same numbers.
    let (_sb, m) = check_module.unwrap();
    let b = batch(&m, 1024, 1);
    let stride = m.layout().stride();
    let mut out = vec![0f32; 1024 * 7];
    let native_ns = |inline: bool, n: usize, out: &mut [f32]| {
        let t = Instant::now();
        for _ in 0..n / 1024 {
            if inline {
                native_batch::<InlineMath>(std::hint::black_box(b.words()), stride, out);
            } else {
                native_batch::<StdMath>(std::hint::black_box(b.words()), stride, out);
            }
            std::hint::black_box(&out);
        }
        t.elapsed().as_nanos() as f64 / n as f64
    };
    let native_inline = median((0..7).map(|_| native_ns(true, total, &mut out)).collect());
    let native = median((0..7).map(|_| native_ns(false, total, &mut out)).collect());
    let mut inst = m.instantiate().unwrap();
    let o = inst.evaluate(&b).unwrap();
    let max_diff = (0..1024).map(|i| (o.reward(i) - out[i * 7]).abs()).fold(0f32, f32::max);

    // Compile time: distinct snippets (a comment changes the hash), then a cache hit.
    let dir = std::env::temp_dir().join(format!("dycot-bench-cache-{}", std::process::id()));
    let cached = Compiler::new(Some(dir.clone()), CompileLimits::default());
    let compile_s: Vec<f64> = (0..9)
        .map(|i| {
            let s = Snippet::rust(format!("// variant {i} {}\n{SNIPPET}", std::process::id()));
            let t = Instant::now();
            let c = cached.compile(&s, env).unwrap();
            assert!(!c.cache_hit);
            t.elapsed().as_secs_f64()
        })
        .collect();
    let hit = {
        let s = Snippet::rust(format!("// variant 0 {}\n{SNIPPET}", std::process::id()));
        let t = Instant::now();
        let c = cached.compile(&s, env).unwrap();
        assert!(c.cache_hit);
        t.elapsed().as_secs_f64()
    };
    let _ = std::fs::remove_dir_all(&dir);

    // AssemblyScript compile time, cold (a node process per snippet) against one warm worker,
    // interleaved over distinct snippets; the warm worker's first compile includes its start.
    let cold = Compiler::new(None, CompileLimits::default()).cold_asc();
    let warm = Compiler::new(None, CompileLimits::default());
    let timed = |c: &Compiler, i: usize| {
        let s = Snippet::assemblyscript(format!("// variant {i} {}\n{SNIPPET_AS}", std::process::id()));
        let t = Instant::now();
        c.compile(&s, env).expect("AS benchmark snippet compiles");
        t.elapsed().as_secs_f64()
    };
    let warm_first = timed(&warm, 0);
    let (mut as_cold, mut as_warm) = (Vec::new(), Vec::new());
    for i in 1..=9 {
        as_cold.push(timed(&cold, i));
        as_warm.push(timed(&warm, i));
    }
    let as_cold_median = median(as_cold.clone());
    let as_warm_median = median(as_warm.clone());
    // The same worker's next 10 compiles, back to back: node's JIT has finished optimizing
    // asc and binaryen by then (its first jobs ran 0.6, 0.4, 0.4 s, then 0.2-0.3 s).
    let as_steady_median = median((10..20).map(|i| timed(&warm, i)).collect());

    let instantiate_us = |pooling: bool| {
        let sb = Sandbox::with_pooling(Limits::default(), pooling).unwrap();
        let m = sb.load(&compiled, env).unwrap();
        for _ in 0..100 {
            drop(m.instantiate().unwrap());
        }
        let n = 2000;
        let t = Instant::now();
        for _ in 0..n {
            drop(std::hint::black_box(m.instantiate().unwrap()));
        }
        (t.elapsed() / n, sb.pooling())
    };
    // The two halves of `instantiate_us.pooling`, apart: 100 instances made (timed), then
    // dropped (timed), 20 times; µs per instance, median over the 20.
    let (create_us, drop_us) = {
        let sb = Sandbox::new(Limits::default()).unwrap();
        let m = sb.load(&compiled, env).unwrap();
        let (mut create, mut dropped) = (Vec::new(), Vec::new());
        for _ in 0..20 {
            let t = Instant::now();
            let live: Vec<_> = (0..100).map(|_| m.instantiate().unwrap()).collect();
            create.push(t.elapsed().as_secs_f64() * 1e6 / 100.0);
            let t = Instant::now();
            drop(std::hint::black_box(live));
            dropped.push(t.elapsed().as_secs_f64() * 1e6 / 100.0);
        }
        (median(create), median(dropped))
    };
    // A fresh instance as the fuzzer uses one: instantiated, 256 transitions evaluated (the
    // guest's first buffers allocated, its pages touched), dropped.
    let instantiate_and_evaluate_us = {
        let sb = Sandbox::new(Limits::default()).unwrap();
        let m = sb.load(&compiled, env).unwrap();
        let b = batch(&m, 256, 1);
        let n = 2000;
        let t = Instant::now();
        for _ in 0..n {
            let mut inst = m.instantiate().unwrap();
            std::hint::black_box(inst.evaluate(&b).unwrap().reward(0));
        }
        (t.elapsed() / n).as_secs_f64() * 1e6
    };
    let (pool_t, pooled) = instantiate_us(true);
    let (demand_t, _) = instantiate_us(false);
    let guest_pages = wasmtime::Module::new(&wasmtime::Engine::default(), compiled.wasm.as_slice())
        .unwrap()
        .get_export("memory")
        .and_then(|e| e.memory().map(|m| m.minimum()))
        .unwrap();
    let floor_us = wasmtime_floor_us(guest_pages);
    let us = |d: Duration| d.as_secs_f64() * 1e6;

    // Interleaved: native and each wasm configuration measured back to back in every round, the
    // ratio taken per round and the median reported, so that drift of a shared machine between
    // the sequential measurements above does not enter the ratio.
    let rounds = 11;
    let slice = total / 4;
    let limited: Vec<(&str, RewardModule, Sandbox)> = [
        ("fuel_and_epoch", Limits::default()),
        ("epoch_only", Limits { fuel_per_transition: None, ..Limits::default() }),
    ]
    .into_iter()
    .map(|(name, limits)| {
        let sb = Sandbox::new(limits).unwrap();
        (name, sb.load(&compiled, env).unwrap(), sb)
    })
    .collect();
    let mut per_round: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    let mut per_round_inline: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for _ in 0..rounds {
        let native_std_ns = native_ns(false, slice, &mut out);
        let native_inline_ns = native_ns(true, slice, &mut out);
        let mut record = |key: String, ns: f64| {
            per_round.entry(key.clone()).or_default().push(ns / native_std_ns);
            per_round_inline.entry(key).or_default().push(ns / native_inline_ns);
        };
        for (name, module, _) in &limited {
            for n in [64usize, 1024] {
                let mut inst = module.instantiate().unwrap();
                let wb = batch(module, n, 1);
                inst.evaluate(&wb).unwrap();
                let t = Instant::now();
                for _ in 0..slice / n {
                    std::hint::black_box(inst.evaluate(&wb).unwrap().reward(0));
                }
                record(format!("{name}_batched_{n}"), t.elapsed().as_nanos() as f64 / slice as f64);
                // Records written straight into guest memory (`input_mut`), as the PPO rollout
                // writes them: one write per call, no batch built on the side.
                let t = Instant::now();
                for _ in 0..slice / n {
                    let mut records = inst.input_mut(n).unwrap();
                    records.copy_from_slice(wb.words());
                    std::hint::black_box(records.evaluate().unwrap().reward(0));
                }
                record(format!("{name}_batched_{n}_in_place"), t.elapsed().as_nanos() as f64 / slice as f64);
            }
        }
    }
    let medians = |m: std::collections::BTreeMap<String, Vec<f64>>| -> serde_json::Map<String, serde_json::Value> {
        m.into_iter().map(|(k, v)| (k, median(v).into())).collect()
    };
    let interleaved = medians(per_round);
    let interleaved_inline = medians(per_round_inline);

    let default_1024 = wasm["fuel_and_epoch"]["batched_1024"].as_f64().unwrap();
    let epoch_1024 = wasm["epoch_only"]["batched_1024"].as_f64().unwrap();
    let report = serde_json::json!({
        "benchmark": "sandbox",
        "reward": "24-float obs shaping reward: tanh, exp, sqrt, min over 10 lidar values, 6 components",
        "transitions_per_measurement": total,
        "native_ns_per_transition": native,
        "native_inline_math_ns_per_transition": native_inline,
        "wasm_ns_per_transition": wasm,
        "ratio_wasm_batched_1024_to_native": {
            "fuel_and_epoch": default_1024 / native,
            "epoch_only": epoch_1024 / native,
        },
        "ratio_to_native_interleaved_median_of_11_rounds": interleaved,
        "ratio_to_native_inline_math_interleaved_median_of_11_rounds": interleaved_inline,
        "max_abs_diff_wasm_vs_native": max_diff,
        "trivial_reward_batched_1024_ns": host_overhead,
        "assemblyscript": {
            "batched_1024_fuel_and_epoch_ns": as_ns,
            "ratio_to_native": as_ns / native,
            "compile_seconds": as_compile_s,
            "compile_seconds_cold_median_of_9": as_cold_median,
            "compile_seconds_warm_median_of_9": as_warm_median,
            "compile_seconds_warm_steady_median_of_10": as_steady_median,
            "compile_seconds_warm_first_with_worker_start": warm_first,
            "cold_to_warm_ratio": as_cold_median / as_warm_median,
            "warm_workers_started": warm.asc_workers_started(),
        },
        "fuel_per_transition": inst.last_fuel().map(|f| f as f64 / 1024.0),
        "compile_seconds": { "median": median(compile_s.clone()), "min": compile_s.iter().cloned().fold(f64::MAX, f64::min), "max": compile_s.iter().cloned().fold(0.0, f64::max), "cache_hit": hit },
        "instantiate_us": { "pooling": us(pool_t), "pooling_active": pooled, "on_demand": us(demand_t), "wasmtime_floor_memory_only": floor_us, "pooling_create_only": create_us, "pooling_drop_only": drop_us, "guest_memory_pages": guest_pages },
        "instantiate_evaluate_256_drop_us": instantiate_and_evaluate_us,
        "wasm_module_bytes": compiled.wasm.len(),
    });
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
}
