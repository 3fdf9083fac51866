// Numeric helpers of the AssemblyScript guest prelude: the same algorithms as the Rust
// prelude's `guest-sdk/rust/math.rs` (read it for the derivation), so a reward gives the same
// f32 results in either language. The host copies this file verbatim into every AssemblyScript
// reward module and routes snippet calls `Mathf.exp(x)`, `Mathf.expm1(x)` and `Mathf.tanh(x)`
// to the `__guest_*f` functions below (on tokens, see `dycot_engine::scan`). The standard
// library's versions are out-of-line calls; these inline into the reward, which matters under
// fuel metering. Semantics: evaluated in f64 and rounded once to f32 (error below 0.51 ulp),
// with NaN, infinity, overflow and underflow as the standard library gives them.
// `engine/tests/guest_math.rs` checks that the results are bit-identical to the Rust prelude's.

// 2^(j/32) for j = 0..32, correctly rounded f64 bit patterns.
const __GM_EXP2_J_32: usize = memory.data<u64>([
  0x3ff0000000000000, 0x3ff059b0d3158574, 0x3ff0b5586cf9890f, 0x3ff11301d0125b51,
  0x3ff172b83c7d517b, 0x3ff1d4873168b9aa, 0x3ff2387a6e756238, 0x3ff29e9df51fdee1,
  0x3ff306fe0a31b715, 0x3ff371a7373aa9cb, 0x3ff3dea64c123422, 0x3ff44e086061892d,
  0x3ff4bfdad5362a27, 0x3ff5342b569d4f82, 0x3ff5ab07dd485429, 0x3ff6247eb03a5585,
  0x3ff6a09e667f3bcd, 0x3ff71f75e8ec5f74, 0x3ff7a11473eb0187, 0x3ff82589994cce13,
  0x3ff8ace5422aa0db, 0x3ff93737b0cdc5e5, 0x3ff9c49182a3f090, 0x3ffa5503b23e255d,
  0x3ffae89f995ad3ad, 0x3ffb7f76f2fb5e47, 0x3ffc199bdd85529c, 0x3ffcb720dcef9069,
  0x3ffd5818dcfba487, 0x3ffdfc97337b9b5f, 0x3ffea4afa2a490da, 0x3fff50765b6e4540,
]);
// Adding 1.5·2^52 rounds x·32/ln2 to an integer m held in the low mantissa bits.
const __GM_SHIFT: f64 = 6755399441055744.0;
const __GM_INV_LN2_32: f64 = 46.16624130844683;
const __GM_LN2_32: f64 = 0.02166084939249829;

// 2^k · 2^(j/32) for m = 32k + j.
@inline function __gm_scale(m: i64): f64 {
  return reinterpret<f64>(load<u64>(__GM_EXP2_J_32 + (<usize>(m & 31) << 3)) + (<u64>(m >> 5) << 52));
}
// The m of x = m·ln2/32 + r, |r| ≤ ln2/64, held in z's low mantissa bits.
@inline function __gm_z(x: f64): f64 { return x * __GM_INV_LN2_32 + __GM_SHIFT; }
@inline function __gm_m(z: f64): i64 { return reinterpret<i64>(z) - reinterpret<i64>(__GM_SHIFT); }
// e^r − 1 by its Taylor series to r^4.
@inline function __gm_q(x: f64, z: f64): f64 {
  const r = x - (z - __GM_SHIFT) * __GM_LN2_32;
  return r + r * r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0)));
}
// Clamps an argument of exp/expm1 into [−110, 100]; beyond it the f32 result is the same.
@inline function __gm_arg(x: f32): f64 { return x > 100.0 ? 100.0 : x < -110.0 ? -110.0 : <f64>x; }
// e^x − 1 in f64 for x in [−110, 100] (scale − 1 is exact near scale = 1).
@inline function __gm_expm1(x: f64): f64 {
  const z = __gm_z(x);
  const scale = __gm_scale(__gm_m(z));
  return scale * __gm_q(x, z) + (scale - 1.0);
}

/** `Mathf.exp(x)`, inline. */
@inline function __guest_expf(x: f32): f32 {
  const a = __gm_arg(x);
  const z = __gm_z(a);
  const scale = __gm_scale(__gm_m(z));
  return <f32>(scale + scale * __gm_q(a, z));
}
/** `Mathf.expm1(x)`, inline. */
@inline function __guest_expm1f(x: f32): f32 {
  // Below 2^-25 in magnitude, e^x − 1 rounds to x itself (and NaN stays NaN).
  if (!(Mathf.abs(x) >= <f32>2.9802322e-8)) return x;
  return <f32>__gm_expm1(__gm_arg(x));
}
/** `Mathf.tanh(x)`, inline. */
@inline function __guest_tanhf(x: f32): f32 {
  const a = Mathf.abs(x);
  // Below 2^-13, tanh(x) rounds to x; above 10 it rounds to ±1; NaN stays NaN.
  if (!(a >= <f32>1.2207031e-4)) return x;
  if (a > <f32>10.0) return copysign<f32>(1.0, x);
  const e = __gm_expm1(2.0 * <f64>a);
  return copysign<f32>(<f32>(e / (e + 2.0)), x);
}
