// Numeric helpers of the Rust guest prelude. The host copies this file verbatim into every
// Rust reward module and routes snippet calls `x.min(y)`, `x.max(y)`, `x.exp()`, `x.tanh()`
// and `x.exp_m1()` to the `guest_*_` methods below (on tokens, see `dycot_engine::scan`). On wasm32 the std versions of these are out-of-line libm calls; the
// versions here inline into the reward, which matters under fuel metering, where every call
// spills and re-checks the fuel counter.
//
// Semantics are kept: `min`/`max` ignore a NaN argument like std's; `exp`, `exp_m1` and `tanh`
// are evaluated in f64 and rounded once to f32 (error below 0.51 ulp, std's libm allows 1 ulp),
// with the same NaN, infinity, overflow and underflow results. `engine/tests/guest_math.rs`
// checks all of it natively and inside wasm. Must compile with Rust 1.63 (Debian's wasm
// toolchain).

/// `min`/`max` with Rust's semantics (a NaN argument yields the other one), written so that
/// they compile to one inline select instead of libm calls on wasm: a NaN `self` fails the
/// comparison and yields `o`, a NaN `o` yields `self`.
pub trait GuestMinMax: Sized {
    /// `self.min(o)`.
    fn guest_min_(self, o: Self) -> Self;
    /// `self.max(o)`.
    fn guest_max_(self, o: Self) -> Self;
}

macro_rules! guest_float_minmax {
    ($($t:ty)*) => { $(impl GuestMinMax for $t {
        #[inline(always)]
        fn guest_min_(self, o: $t) -> $t { if self < o || o.is_nan() { self } else { o } }
        #[inline(always)]
        fn guest_max_(self, o: $t) -> $t { if self > o || o.is_nan() { self } else { o } }
    })* }
}
guest_float_minmax!(f32 f64);

macro_rules! guest_ord_minmax {
    ($($t:ty)*) => { $(impl GuestMinMax for $t {
        #[inline(always)] fn guest_min_(self, o: $t) -> $t { core::cmp::min(self, o) }
        #[inline(always)] fn guest_max_(self, o: $t) -> $t { core::cmp::max(self, o) }
    })* }
}
guest_ord_minmax!(i8 i16 i32 i64 i128 isize u8 u16 u32 u64 u128 usize);

/// `exp`, `exp_m1` and `tanh` for `f32` (inline, see the file head) and `f64` (std).
pub trait GuestMath: Sized {
    /// `self.exp()`.
    fn guest_exp_(self) -> Self;
    /// `self.exp_m1()`.
    fn guest_exp_m1_(self) -> Self;
    /// `self.tanh()`.
    fn guest_tanh_(self) -> Self;
}

/// 2^(j/32) for j = 0..32, correctly rounded f64 bit patterns.
pub const EXP2_J_32: [u64; 32] = [
    0x3ff0000000000000,
    0x3ff059b0d3158574,
    0x3ff0b5586cf9890f,
    0x3ff11301d0125b51,
    0x3ff172b83c7d517b,
    0x3ff1d4873168b9aa,
    0x3ff2387a6e756238,
    0x3ff29e9df51fdee1,
    0x3ff306fe0a31b715,
    0x3ff371a7373aa9cb,
    0x3ff3dea64c123422,
    0x3ff44e086061892d,
    0x3ff4bfdad5362a27,
    0x3ff5342b569d4f82,
    0x3ff5ab07dd485429,
    0x3ff6247eb03a5585,
    0x3ff6a09e667f3bcd,
    0x3ff71f75e8ec5f74,
    0x3ff7a11473eb0187,
    0x3ff82589994cce13,
    0x3ff8ace5422aa0db,
    0x3ff93737b0cdc5e5,
    0x3ff9c49182a3f090,
    0x3ffa5503b23e255d,
    0x3ffae89f995ad3ad,
    0x3ffb7f76f2fb5e47,
    0x3ffc199bdd85529c,
    0x3ffcb720dcef9069,
    0x3ffd5818dcfba487,
    0x3ffdfc97337b9b5f,
    0x3ffea4afa2a490da,
    0x3fff50765b6e4540,
];

/// e^x in f64 as `(scale, q)` with e^x = scale·(1 + q), for x in [−110, 100] (NaN propagates):
/// x = (32k + j)·ln2/32 + r with |r| ≤ ln2/64, scale = 2^k · 2^(j/32), and q = e^r − 1 by its
/// Taylor series to r^4 (relative truncation error r^4/120 ≤ 1.2e-10 of q, 1.2e-12 of e^r).
#[inline(always)]
fn guest_exp_parts(x: f64) -> (f64, f64) {
    // Adding 1.5·2^52 rounds x·32/ln2 to an integer m held in the low mantissa bits.
    const SHIFT: f64 = 6755399441055744.0;
    const INV_LN2_32: f64 = 46.16624130844683;
    const LN2_32: f64 = 0.02166084939249829;
    let z = x * INV_LN2_32 + SHIFT;
    let m = (z.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
    let r = x - (z - SHIFT) * LN2_32;
    let scale = f64::from_bits(EXP2_J_32[(m & 31) as usize].wrapping_add(((m >> 5) as u64) << 52));
    let q = r + r * r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0)));
    (scale, q)
}

/// Clamps an f32 argument of `exp`/`exp_m1` into the range of [`guest_exp_parts`]; beyond it
/// the result rounds to inf, 0 or −1 in f32 all the same.
#[inline(always)]
fn guest_exp_arg(x: f32) -> f64 {
    if x > 100.0 {
        100.0
    } else if x < -110.0 {
        -110.0
    } else {
        x as f64
    }
}

impl GuestMath for f32 {
    #[inline(always)]
    fn guest_exp_(self) -> f32 {
        let (scale, q) = guest_exp_parts(guest_exp_arg(self));
        (scale + scale * q) as f32
    }
    #[inline(always)]
    fn guest_exp_m1_(self) -> f32 {
        // Below 2^-25 in magnitude, e^x − 1 rounds to x itself (and NaN stays NaN).
        if !(self.abs() >= 2.9802322e-8) {
            return self;
        }
        let (scale, q) = guest_exp_parts(guest_exp_arg(self));
        // scale − 1 is exact near scale = 1 (Sterbenz), so small results keep their digits.
        (scale * q + (scale - 1.0)) as f32
    }
    #[inline(always)]
    fn guest_tanh_(self) -> f32 {
        let a = self.abs();
        // Below 2^-13, tanh(x) = x − x³/3 rounds to x; above 10 it rounds to ±1; NaN stays NaN.
        if !(a >= 1.2207031e-4) {
            return self;
        }
        if a > 10.0 {
            return 1.0f32.copysign(self);
        }
        let (scale, q) = guest_exp_parts(2.0 * a as f64);
        let e = scale * q + (scale - 1.0);
        ((e / (e + 2.0)) as f32).copysign(self)
    }
}

impl GuestMath for f64 {
    #[inline(always)]
    fn guest_exp_(self) -> f64 {
        self.exp()
    }
    #[inline(always)]
    fn guest_exp_m1_(self) -> f64 {
        self.exp_m1()
    }
    #[inline(always)]
    fn guest_tanh_(self) -> f64 {
        self.tanh()
    }
}
