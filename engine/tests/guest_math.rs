//! The Rust prelude's inline math (`guest-sdk/rust/math.rs`): accurate to ~0.5 ulp against
//! an f64 reference, std's special values, and bit-identical inside wasm.

// `!(x >= t)` in the guest math sends NaN down the slow path on purpose.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
#[path = "../../guest-sdk/rust/math.rs"]
mod guest_math;

use dycot_engine::*;
use dycot_envs::{cartpole, TransitionFlags};
use guest_math::{GuestMath, GuestMinMax, EXP2_J_32};

/// |got − want| in units of the f32 spacing at `want` (subnormal spacing below the normal range).
fn ulps(got: f32, want: f64) -> f64 {
    if got.is_infinite() && want.abs() > f32::MAX as f64 {
        return 0.0;
    }
    let e = want.abs().max(f32::MIN_POSITIVE as f64).log2().floor();
    let spacing = 2f64.powf(e - 23.0);
    (got as f64 - want).abs() / spacing
}

/// Every `step`-th f32 bit pattern in [lo, hi] (both signs are covered by the caller's range).
fn sweep(lo: f32, hi: f32, step: u32) -> Vec<f32> {
    let mut out = Vec::new();
    for bits in (0..0x7f80_0000u32).step_by(step as usize) {
        for x in [f32::from_bits(bits), -f32::from_bits(bits)] {
            if x >= lo && x <= hi {
                out.push(x);
            }
        }
    }
    out
}

#[test]
fn table_holds_2_to_the_j_over_32() {
    for (j, bits) in EXP2_J_32.iter().enumerate() {
        let want = 2f64.powf(j as f64 / 32.0);
        let got = f64::from_bits(*bits);
        assert!((got - want).abs() <= want * f64::EPSILON, "j = {j}: {got} vs {want}");
    }
}

#[test]
fn exp_exp_m1_and_tanh_are_within_half_an_ulp() {
    // (name, ours, f64 reference, low, high, std's f32 version)
    type Case = (&'static str, fn(f32) -> f32, fn(f64) -> f64, f32, f32, fn(f32) -> f32);
    let cases: [Case; 3] = [
        ("exp", |x| x.guest_exp_(), f64::exp, -110.0, 100.0, f32::exp),
        ("exp_m1", |x| x.guest_exp_m1_(), f64::exp_m1, -110.0, 100.0, f32::exp_m1),
        ("tanh", |x| x.guest_tanh_(), f64::tanh, -20.0, 20.0, f32::tanh),
    ];
    for (name, ours, reference, lo, hi, std) in cases {
        let xs = sweep(lo, hi, 1999);
        assert!(xs.len() > 500_000, "{name}: {} inputs", xs.len());
        let mut worst = (0.0f64, 0.0f32);
        for &x in &xs {
            let got = ours(x);
            let err = ulps(got, reference(x as f64));
            if err > worst.0 {
                worst = (err, x);
            }
            // Close to the host's own libm too (glibc documents up to 2 ulp for tanhf).
            assert!(ulps(got, std(x) as f64) <= 2.0, "{name}({x:e}) = {got:e}, std {:e}", std(x));
        }
        assert!(worst.0 <= 0.505, "{name}: {} ulp at x = {:e}", worst.0, worst.1);
    }
}

#[test]
fn special_values_match_std() {
    let specials = [
        0.0,
        -0.0,
        f32::MIN_POSITIVE,
        -f32::MIN_POSITIVE,
        1e-45,
        -1e-45,
        1e-30,
        3e-8,
        1.2e-4,
        1.0,
        -1.0,
        9.0,
        9.02,
        10.0,
        88.72,
        88.73,
        89.0,
        -87.3,
        -103.9,
        -104.0,
        -110.0,
        -200.0,
        1e30,
        -1e30,
        f32::MAX,
        f32::MIN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
    ];
    for x in specials {
        for (name, got, want) in [
            ("exp", x.guest_exp_(), x.exp()),
            ("exp_m1", x.guest_exp_m1_(), x.exp_m1()),
            ("tanh", x.guest_tanh_(), x.tanh()),
        ] {
            if want.is_nan() {
                assert!(got.is_nan(), "{name}({x:e}) = {got:e}, want NaN");
            } else if want == 0.0 || want.is_infinite() {
                assert!(
                    got == want && got.is_sign_negative() == want.is_sign_negative(),
                    "{name}({x:e}) = {got:e}, want {want:e}"
                );
            } else {
                assert!(ulps(got, want as f64) <= 1.0, "{name}({x:e}) = {got:e}, want {want:e}");
            }
        }
    }
    assert_eq!(f32::NAN.guest_min_(2.0), 2.0);
    assert_eq!(3.0f32.guest_max_(f32::NAN), 3.0);
    assert_eq!((-0.5f64).guest_exp_(), (-0.5f64).exp());
    assert_eq!(f64::NAN.guest_max_(-1.0), -1.0);
    assert_eq!(3usize.guest_min_(2), 2);
}

/// `min`/`max` follow Rust's rule case by case: a NaN argument yields the other, otherwise the
/// smaller (larger) one, and of two equal values (`0.0` and `-0.0` included) the argument `o`.
#[test]
fn min_and_max_follow_the_rule_for_every_pair() {
    let values = [f32::NAN, -f32::NAN, f32::NEG_INFINITY, -1.5, -0.0, 0.0, 1e-45, 2.0, f32::INFINITY];
    for a in values {
        for b in values {
            let (min, max) = (a.guest_min_(b), a.guest_max_(b));
            let (want_min, want_max) = if a.is_nan() {
                (b, b)
            } else if b.is_nan() {
                (a, a)
            } else {
                (if a < b { a } else { b }, if a > b { a } else { b })
            };
            for (got, want, what) in [(min, want_min, "min"), (max, want_max, "max")] {
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "{a:?}.{what}({b:?}) = {got:?}, want {want:?}"
                );
            }
            let (a64, b64) = (f64::from(a), f64::from(b));
            let got = a64.guest_min_(b64);
            assert!(got.is_nan() == (a.is_nan() && b.is_nan()) && (got.is_nan() || got == f64::from(min)));
        }
    }
}

/// The same functions compiled into a reward module give bit-identical values in wasm.
#[test]
fn wasm_results_are_bit_identical_to_native() {
    let snippet = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let x = t.cart_position();
    c.add(\"e\", x.exp());
    c.add(\"m\", x.exp_m1());
    c.add(\"h\", x.tanh());
    c.add(\"lo\", x.min(t.pole_angle()));
    c.add(\"hi\", t.pole_angle().max(x));
    0.0
}
";
    let dir = tempfile::tempdir().unwrap();
    let compiler = Compiler::new(Some(dir.path().to_path_buf()), CompileLimits::default());
    let compiled = compiler.compile(&Snippet::rust(snippet), &cartpole::DESCRIPTOR).unwrap();
    let m = Sandbox::new(Limits::default()).unwrap().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();

    let mut xs = sweep(-120.0, 120.0, 100_003);
    xs.extend([0.0, -0.0, 1e-45, f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 88.73, -103.9]);
    let flags = TransitionFlags { episode_start: false, terminated: false, truncated: false };
    for chunk in xs.chunks(4096) {
        let mut b = TransitionBatch::new(m.layout());
        for &x in chunk {
            b.push(0, flags, &[0.0; 4], &[1.0], &[x, 0.0, f32::NAN, 0.0], &[0.0, 0.0]);
        }
        let out = inst.evaluate_unchecked(&b).unwrap();
        for (i, &x) in chunk.iter().enumerate() {
            let c = out.components(i);
            for (name, got, want) in [
                ("exp", c[0], 0.0 + x.guest_exp_()),
                ("exp_m1", c[1], 0.0 + x.guest_exp_m1_()),
                ("tanh", c[2], 0.0 + x.guest_tanh_()),
                ("min", c[3], 0.0 + x.guest_min_(f32::NAN)),
                ("max", c[4], 0.0 + f32::NAN.guest_max_(x)),
            ] {
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "{name}({x:e}): wasm {got:e}, native {want:e}"
                );
            }
        }
    }
}

/// The AssemblyScript prelude's math (`guest-sdk/assemblyscript/math.ts`, to which
/// `Mathf.exp`/`expm1`/`tanh` are routed) gives the Rust prelude's results, bit for bit.
#[test]
fn assemblyscript_math_is_bit_identical_to_the_rust_prelude() {
    let Some(_) = toolchain::require_asc("assemblyscript_math_is_bit_identical_to_the_rust_prelude") else { return };
    let snippet = "function compute_reward(t: Transition, c: Components): f32 {
  const x = t.cart_position();
  c.add(\"e\", Mathf.exp(x));
  c.add(\"m\", Mathf.expm1(x));
  c.add(\"h\", Mathf.tanh(x));
  return 0;
}
";
    let dir = tempfile::tempdir().unwrap();
    let compiler = Compiler::new(Some(dir.path().to_path_buf()), CompileLimits::default());
    let compiled = compiler.compile(&Snippet::assemblyscript(snippet), &cartpole::DESCRIPTOR).unwrap();
    let m = Sandbox::new(Limits::default()).unwrap().load(&compiled, &cartpole::DESCRIPTOR).unwrap();
    let mut inst = m.instantiate().unwrap();

    let mut xs = sweep(-120.0, 120.0, 100_003);
    xs.extend([0.0, -0.0, 1e-45, 2.9802322e-8, -1.2207031e-4, 10.0, f32::MAX, f32::MIN, f32::INFINITY]);
    xs.extend([f32::NEG_INFINITY, f32::NAN, 88.73, -103.9]);
    let flags = TransitionFlags { episode_start: false, terminated: false, truncated: false };
    for chunk in xs.chunks(4096) {
        let mut b = TransitionBatch::new(m.layout());
        for &x in chunk {
            b.push(0, flags, &[0.0; 4], &[1.0], &[x, 0.0, 0.0, 0.0], &[0.0, 0.0]);
        }
        let out = inst.evaluate_unchecked(&b).unwrap();
        for (i, &x) in chunk.iter().enumerate() {
            let c = out.components(i);
            for (name, got, want) in
                [("exp", c[0], x.guest_exp_()), ("expm1", c[1], x.guest_exp_m1_()), ("tanh", c[2], x.guest_tanh_())]
            {
                assert!(
                    got.to_bits() == (0.0 + want).to_bits() || (got.is_nan() && want.is_nan()),
                    "{name}({x:e}): AssemblyScript {got:e}, Rust prelude {want:e}"
                );
            }
        }
    }
}
