//! Small dense networks with hand-written backward passes, and Adam.
//!
//! The networks are tiny (SB3's MlpPolicy: two hidden layers of 64 tanh units), so gradients
//! are written out by hand over nalgebra matrices; `tests/ppo.rs` checks every one
//! against finite differences. Batches are columns: an input batch is `in_dim × B`.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

/// tanh in place over a slice, branch-free so that the loop vectorises (glibc's `tanhf` +
/// `expm1f` calls took ~60% of a CartPole training run). In f64: e^{2|x|} − 1 = 2^k·q + (2^k − 1)
/// with q = e^r − 1, |r| ≤ ln2/2, by its Taylor series to r^8 (relative error 2e-10), then
/// tanh = (e − 1)/((e − 1) + 2), rounded once to f32 with the sign of x. NaN stays NaN.
///
/// On x86-64 CPUs with AVX2 the same loop runs 4 lanes wide instead of SSE2's 2. No FMA is
/// enabled, so both paths perform the same IEEE operations and give bit-identical results.
pub fn tanh_in_place(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { tanh_avx2(v) };
        return;
    }
    tanh_loop(v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn tanh_avx2(v: &mut [f32]) {
    tanh_loop(v)
}

#[inline(always)]
fn tanh_loop(v: &mut [f32]) {
    const SHIFT: f64 = 6755399441055744.0; // 1.5·2^52: adding it rounds to an integer in the low bits
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2: f64 = std::f64::consts::LN_2;
    for x in v {
        let a = x.abs() as f64;
        // tanh(10) rounds to 1 in f32; the clamp keeps 2^k in range.
        let y = 2.0 * if a > 10.0 { 10.0 } else { a };
        let z = y * LOG2E + SHIFT;
        let k = (z.to_bits() as i64).wrapping_sub(SHIFT.to_bits() as i64);
        let r = y - (z - SHIFT) * LN2;
        let scale = f64::from_bits((k.wrapping_add(1023) as u64) << 52);
        let q = r
            * (1.0
                + r * (1.0 / 2.0
                    + r * (1.0 / 6.0
                        + r * (1.0 / 24.0
                            + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0 + r * (1.0 / 40320.0))))))));
        let em1 = scale * q + (scale - 1.0);
        *x = ((em1 / (em1 + 2.0)) as f32).copysign(*x);
    }
}

/// `op(a) · op(b)` where `op` transposes when asked, by matrixmultiply's sgemm straight over
/// nalgebra's column-major storage (a transpose is a stride swap, never a copy). nalgebra's own
/// product falls back to column-by-column gemv whenever a dimension is ≤ 5, which the 4-wide
/// CartPole input and the 1-to-8-wide heads always hit.
pub fn matmul(a: &DMatrix<f32>, transpose_a: bool, b: &DMatrix<f32>, transpose_b: bool) -> DMatrix<f32> {
    // (rows, cols, row stride, column stride) of op(x).
    let view = |x: &DMatrix<f32>, t: bool| {
        let (r, c) = x.shape();
        if t {
            (c, r, r as isize, 1isize)
        } else {
            (r, c, 1isize, r as isize)
        }
    };
    let (m, k, rsa, csa) = view(a, transpose_a);
    let (k2, n, rsb, csb) = view(b, transpose_b);
    assert_eq!(k, k2, "matmul: inner dimensions {k} and {k2} differ");
    let mut c = DMatrix::<f32>::zeros(m, n);
    if m > 0 && n > 0 && k > 0 {
        // SAFETY: the pointers come from live matrices of exactly the shapes and strides given
        // (column-major, checked above), and `c` is a distinct m × n matrix.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                csb,
                0.0,
                c.as_mut_ptr(),
                1,
                m as isize,
            );
        }
    }
    c
}

/// A fully connected layer `y = W x + b`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear {
    /// Weights, `out × in`.
    pub w: DMatrix<f32>,
    /// Bias, `out`.
    pub b: DVector<f32>,
}

impl Linear {
    /// Orthogonal weights scaled by `gain`, zero bias (SB3's `init_weights`).
    pub fn orthogonal(input: usize, output: usize, gain: f32, rng: &mut impl Rng) -> Self {
        let (rows, cols) = if output >= input { (output, input) } else { (input, output) };
        let a = DMatrix::<f64>::from_fn(rows, cols, |_, _| rng.sample::<f64, _>(StandardNormal));
        let qr = a.qr();
        let (mut q, r) = (qr.q(), qr.r());
        // Make the decomposition unique (as torch does): scale columns by the sign of diag(R).
        for j in 0..cols {
            if r[(j, j)] < 0.0 {
                q.column_mut(j).neg_mut();
            }
        }
        let q = if output >= input { q } else { q.transpose() };
        Linear { w: q.map(|v| v as f32 * gain), b: DVector::zeros(output) }
    }

    /// Input width.
    pub fn input(&self) -> usize {
        self.w.ncols()
    }

    /// Output width.
    pub fn output(&self) -> usize {
        self.w.nrows()
    }

    fn forward(&self, x: &DMatrix<f32>) -> DMatrix<f32> {
        // One column (acting in the rollout) is a gemv, which nalgebra does well without
        // sgemm's packing; batches go through sgemm.
        let mut y = if x.ncols() == 1 { &self.w * x } else { matmul(&self.w, false, x, false) };
        for mut col in y.column_iter_mut() {
            col += &self.b;
        }
        y
    }
}

/// A tanh MLP with a linear output layer.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    /// Layers in order; all but the last are followed by tanh.
    pub layers: Vec<Linear>,
}

/// What the backward pass needs from a forward pass: each layer's input.
#[derive(Debug, Clone)]
pub struct MlpTape {
    inputs: Vec<DMatrix<f32>>,
}

/// Gradients of an [`Mlp`]'s parameters, same shapes as the layers.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpGrad {
    /// Per layer, `dW` and `db`.
    pub layers: Vec<Linear>,
}

impl Mlp {
    /// SB3's MlpPolicy body plus head: hidden layers with gain √2, the head with `head_gain`.
    pub fn new(input: usize, hidden: &[usize], output: usize, head_gain: f32, rng: &mut impl Rng) -> Self {
        let mut layers = Vec::new();
        let mut width = input;
        for &h in hidden {
            layers.push(Linear::orthogonal(width, h, std::f32::consts::SQRT_2, rng));
            width = h;
        }
        layers.push(Linear::orthogonal(width, output, head_gain, rng));
        Mlp { layers }
    }

    /// Input width.
    pub fn input(&self) -> usize {
        self.layers[0].input()
    }

    /// Output width.
    pub fn output(&self) -> usize {
        self.layers.last().expect("an MLP has layers").output()
    }

    /// Forward pass over a batch (`input × B`), keeping what backward needs.
    pub fn forward(&self, x: &DMatrix<f32>) -> (DMatrix<f32>, MlpTape) {
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let mut y = layer.forward(&h);
            inputs.push(h);
            if i + 1 < self.layers.len() {
                tanh_in_place(y.as_mut_slice());
            }
            h = y;
        }
        (h, MlpTape { inputs })
    }

    /// Forward pass without a tape.
    pub fn predict(&self, x: &DMatrix<f32>) -> DMatrix<f32> {
        let mut h = self.layers[0].forward(x);
        for layer in &self.layers[1..] {
            tanh_in_place(h.as_mut_slice());
            h = layer.forward(&h);
        }
        h
    }

    /// Gradients of the parameters given `dout` = dLoss/dOutput (`output × B`).
    pub fn backward(&self, tape: &MlpTape, dout: DMatrix<f32>) -> MlpGrad {
        let n = self.layers.len();
        let mut grads: Vec<Linear> = Vec::with_capacity(n);
        let mut delta = dout;
        for i in (0..n).rev() {
            let x = &tape.inputs[i];
            let dw = matmul(&delta, false, x, true);
            let db = delta.column_sum();
            if i > 0 {
                // x = tanh(z) of the previous layer, so dz = (W^T delta) * (1 - x^2).
                let mut dx = matmul(&self.layers[i].w, true, &delta, false);
                dx.zip_apply(x, |d, a| *d *= 1.0 - a * a);
                delta = dx;
            }
            grads.push(Linear { w: dw, b: db });
        }
        grads.reverse();
        MlpGrad { layers: grads }
    }
}

/// A flat view over parameter tensors, so optimisers and clipping treat every tensor alike.
pub trait Params {
    /// Visits every parameter slice in a fixed order.
    fn visit(&self, f: &mut dyn FnMut(&[f32]));
    /// Visits every parameter slice mutably, in the same order.
    fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32]));
}

macro_rules! layered_params {
    ($t:ty) => {
        impl Params for $t {
            fn visit(&self, f: &mut dyn FnMut(&[f32])) {
                for l in &self.layers {
                    f(l.w.as_slice());
                    f(l.b.as_slice());
                }
            }
            fn visit_mut(&mut self, f: &mut dyn FnMut(&mut [f32])) {
                for l in &mut self.layers {
                    f(l.w.as_mut_slice());
                    f(l.b.as_mut_slice());
                }
            }
        }
    };
}
layered_params!(Mlp);
layered_params!(MlpGrad);

/// Flattens any [`Params`] into one vector (for optimisers, clipping, tests).
pub fn flatten(p: &dyn Params) -> Vec<f32> {
    let mut v = Vec::new();
    p.visit(&mut |s| v.extend_from_slice(s));
    v
}

/// Writes a flat vector back into `p` (inverse of [`flatten`]).
pub fn unflatten(p: &mut dyn Params, flat: &[f32]) {
    let mut at = 0;
    p.visit_mut(&mut |s| {
        s.copy_from_slice(&flat[at..at + s.len()]);
        at += s.len();
    });
    assert_eq!(at, flat.len(), "flat vector does not match the parameters");
}

/// Adam (as torch.optim.Adam), over a flat parameter vector.
#[derive(Debug, Clone)]
pub struct Adam {
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator epsilon (SB3 uses 1e-5 for PPO).
    pub eps: f32,
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    /// Adam for `n` parameters.
    pub fn new(n: usize, eps: f32) -> Self {
        Adam { beta1: 0.9, beta2: 0.999, eps, m: vec![0.0; n], v: vec![0.0; n], t: 0 }
    }

    /// One step: `params -= lr * m̂ / (√v̂ + eps)`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f32) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t);
        let bc2 = 1.0 - self.beta2.powi(self.t);
        let step = lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        for (((p, g), m), v) in params.iter_mut().zip(grads).zip(&mut self.m).zip(&mut self.v) {
            *m = self.beta1 * *m + (1.0 - self.beta1) * g;
            *v = self.beta2 * *v + (1.0 - self.beta2) * g * g;
            *p -= step * *m / ((*v).sqrt() / bc2_sqrt + self.eps);
        }
    }

    /// Number of steps taken.
    pub fn steps(&self) -> i32 {
        self.t
    }

    /// The optimiser state as flat vectors (for checkpoints).
    pub fn state(&self) -> (&[f32], &[f32], i32) {
        (&self.m, &self.v, self.t)
    }
}

#[cfg(test)]
mod tests {
    use super::{matmul, tanh_in_place, tanh_loop};
    use nalgebra::DMatrix;

    #[test]
    fn matmul_matches_nalgebra_for_every_transpose_and_small_shapes() {
        let m = |r: usize, c: usize, s: f32| {
            DMatrix::<f32>::from_fn(r, c, |i, j| ((i * 7 + j * 3) as f32 * 0.37 + s).sin())
        };
        for (r, k, c) in [(1, 1, 1), (2, 64, 64), (64, 4, 64), (64, 64, 1), (8, 64, 3), (3, 5, 2)] {
            let (a, b) = (m(r, k, 0.1), m(k, c, 0.7));
            let want = &a * &b;
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a2 = if ta { a.transpose() } else { a.clone() };
                let b2 = if tb { b.transpose() } else { b.clone() };
                let got = matmul(&a2, ta, &b2, tb);
                assert_eq!(got.shape(), want.shape());
                assert!(
                    got.iter().zip(want.iter()).all(|(g, w)| (g - w).abs() <= 1e-4 * (1.0 + w.abs())),
                    "{r}x{k}x{c} {ta} {tb}"
                );
            }
        }
    }

    #[test]
    fn wide_and_generic_tanh_agree_bit_for_bit() {
        let xs: Vec<f32> = (0..20_000).map(|i| (i as f32 - 10_000.0) * 1.3e-3).chain([f32::NAN, -0.0, 1e-40]).collect();
        let (mut wide, mut generic) = (xs.clone(), xs.clone());
        tanh_in_place(&mut wide);
        tanh_loop(&mut generic);
        assert!(wide.iter().zip(&generic).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())));
    }

    #[test]
    fn tanh_is_within_an_ulp_of_f64_tanh() {
        let mut xs: Vec<f32> = (0..0x7f80_0000u32)
            .step_by(4999)
            .map(f32::from_bits)
            .filter(|x| *x <= 30.0)
            .flat_map(|x| [x, -x])
            .collect();
        xs.extend([0.0, -0.0, f32::MIN_POSITIVE, 1e-45, 9.0, 10.0, 11.0, f32::MAX, f32::INFINITY, f32::NEG_INFINITY]);
        let mut got = xs.clone();
        tanh_in_place(&mut got);
        for (x, t) in xs.iter().zip(&got) {
            let want = (*x as f64).tanh();
            let ulp = (want.abs().max(f32::MIN_POSITIVE as f64).log2().floor() - 23.0).exp2();
            assert!((*t as f64 - want).abs() <= ulp, "tanh({x:e}) = {t:e}, want {want:e}");
            assert_eq!(t.is_sign_negative(), x.is_sign_negative(), "sign of tanh({x:e})");
        }
        let mut nan = [f32::NAN];
        tanh_in_place(&mut nan);
        assert!(nan[0].is_nan());
    }
}
