//! The env worker's wire format: little-endian binary frames over the worker's stdin and
//! stdout, one request and one reply at a time (no JSON per step).
//!
//! Requests (host to worker), each a tag byte and its payload:
//! - `H` hello: `u32` length, then that many bytes of JSON (`{"version", "env", "n",
//!   "descriptor"}`); sent once.
//! - `A` reset all: `u64` seed (env `i` is reset with `seed + i`).
//! - `R` reset one: `u32` env index, `u8` 1 if a seed follows (0: continue its generator),
//!   `u64` seed.
//! - `S` step: `n × action_dim` `f32` actions, row-major.
//! - `Q` quit.
//!
//! Replies: `O` and the payload, or `E`, a `u8` kind ([`ERROR_EXCEPTION`] or
//! [`ERROR_SHAPE`]), a `u32` length and that many bytes of UTF-8 (the message; at most
//! [`MAX_ERROR_BYTES`]).
//! - hello: `u32` × 5: version, n, observation size, action size, quantity count, as the
//!   worker finds them in the env's spaces;
//! - reset all: `n × obs_dim` `f32`; reset one: `obs_dim` `f32`;
//! - step: `n × obs_dim` `f32` observations reached, `n × obs_dim` `f32` observations each env
//!   now stands at (after an auto-reset), `n × quantity_dim` `f32` quantities, `n` `f64`
//!   built-in rewards, `n` `u8` flags (bit 0 terminated, bit 1 truncated), `n` `f64` episode
//!   fitness (read where the episode ended, NaN elsewhere).
//!
//! The worker's own `python/dycot/envworker.py` is the other side.

use super::EnvError;

/// The protocol version both sides speak.
pub const VERSION: u32 = 1;

/// Error kind: the env raised an exception.
pub const ERROR_EXCEPTION: u8 = 0;
/// Error kind: the env's spaces or values do not have the descriptor's shape.
pub const ERROR_SHAPE: u8 = 1;

/// Longest error message a worker may send, in bytes.
pub const MAX_ERROR_BYTES: usize = 64 * 1024;

/// What one env's step produced: its built-in reward, whether it terminated, whether it was
/// truncated, and the fitness of the episode it ended.
pub type Stepped = (f64, bool, bool, Option<f64>);

/// The sizes of one batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shape {
    /// Envs in the batch.
    pub n: usize,
    /// Observation values per env.
    pub obs_dim: usize,
    /// `f32` values per action.
    pub action_dim: usize,
    /// Quantities per env.
    pub quantity_dim: usize,
}

impl Shape {
    /// Bytes of a step reply after its status byte.
    pub fn step_reply_len(&self) -> usize {
        let Shape { n, obs_dim, quantity_dim, .. } = *self;
        4 * (2 * n * obs_dim + n * quantity_dim) + 8 * n + n + 8 * n
    }
}

/// The hello request.
pub fn hello(json: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(5 + json.len());
    out.push(b'H');
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(json.as_bytes());
    out
}

/// The reset-all request.
pub fn reset_all(seed: u64) -> Vec<u8> {
    let mut out = vec![b'A'];
    out.extend_from_slice(&seed.to_le_bytes());
    out
}

/// The reset-one request.
pub fn reset_one(i: usize, seed: Option<u64>) -> Vec<u8> {
    let mut out = vec![b'R'];
    out.extend_from_slice(&(i as u32).to_le_bytes());
    out.push(u8::from(seed.is_some()));
    out.extend_from_slice(&seed.unwrap_or(0).to_le_bytes());
    out
}

/// Writes the step request for `actions` into `out` (cleared first).
pub fn step(actions: &[f32], out: &mut Vec<u8>) {
    out.clear();
    out.push(b'S');
    out.extend(actions.iter().flat_map(|a| a.to_le_bytes()));
}

/// Reads the hello reply's five numbers and checks them against `expected`.
pub fn check_hello(payload: &[u8], expected: Shape) -> Result<(), EnvError> {
    if payload.len() != 20 {
        return Err(EnvError::Protocol(format!("a hello reply of {} bytes (20 expected)", payload.len())));
    }
    let word = |k: usize| u32::from_le_bytes(payload[4 * k..4 * k + 4].try_into().expect("4 bytes")) as usize;
    if word(0) != VERSION as usize {
        return Err(EnvError::Protocol(format!(
            "protocol version {} (this host speaks {VERSION}): the worker's `dycot` package and this binary differ",
            word(0)
        )));
    }
    let got = Shape { n: word(1), obs_dim: word(2), action_dim: word(3), quantity_dim: word(4) };
    let mut wrong = Vec::new();
    for (what, g, e) in [
        ("envs", got.n, expected.n),
        ("observation values", got.obs_dim, expected.obs_dim),
        ("action values", got.action_dim, expected.action_dim),
        ("quantities", got.quantity_dim, expected.quantity_dim),
    ] {
        if g != e {
            wrong.push(format!("{g} {what} where the descriptor has {e}"));
        }
    }
    if wrong.is_empty() {
        Ok(())
    } else {
        Err(EnvError::Shape(wrong.join(", ")))
    }
}

/// Largest magnitude of a value a worker may send: beyond it sums and statistics (returns,
/// fitness means, the observation normaliser) overflow.
pub const MAX_MAGNITUDE: f64 = 1e30;

fn in_range(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_MAGNITUDE
}

/// Copies `bytes` (little-endian `f32`s) into `out`, refusing values that are not finite or
/// beyond [`MAX_MAGNITUDE`].
pub fn read_f32s(bytes: &[u8], out: &mut [f32], what: &str) -> Result<(), EnvError> {
    debug_assert_eq!(bytes.len(), 4 * out.len());
    for (k, (o, b)) in out.iter_mut().zip(bytes.chunks_exact(4)).enumerate() {
        let v = f32::from_le_bytes(b.try_into().expect("4 bytes"));
        if !in_range(f64::from(v)) {
            return Err(EnvError::Protocol(format!("{what} value {k} is {v} (at most ±1e30)")));
        }
        *o = v;
    }
    Ok(())
}

/// Decodes a step reply's payload into the batch's buffers, checking every value.
pub fn read_step(
    payload: &[u8],
    shape: Shape,
    next_obs: &mut [f32],
    obs: &mut [f32],
    quantities: &mut [f32],
) -> Result<Vec<Stepped>, EnvError> {
    let Shape { n, obs_dim: od, quantity_dim: qd, .. } = shape;
    if payload.len() != shape.step_reply_len() {
        return Err(EnvError::Protocol(format!(
            "a step reply of {} bytes ({} expected)",
            payload.len(),
            shape.step_reply_len()
        )));
    }
    let (a, rest) = payload.split_at(4 * n * od);
    let (b, rest) = rest.split_at(4 * n * od);
    let (c, rest) = rest.split_at(4 * n * qd);
    let (rewards, rest) = rest.split_at(8 * n);
    let (flags, fitness) = rest.split_at(n);
    read_f32s(a, next_obs, "an observation")?;
    read_f32s(b, obs, "a reset observation")?;
    read_f32s(c, quantities, "a quantity")?;
    let f64_at = |bytes: &[u8], i: usize| f64::from_le_bytes(bytes[8 * i..8 * i + 8].try_into().expect("8 bytes"));
    (0..n)
        .map(|i| {
            let reward = f64_at(rewards, i);
            if !in_range(reward) {
                return Err(EnvError::Protocol(format!("env {i}'s reward is {reward} (at most ±1e30)")));
            }
            if flags[i] > 3 {
                return Err(EnvError::Protocol(format!("env {i}'s flags byte is {}", flags[i])));
            }
            let (terminated, truncated) = (flags[i] & 1 != 0, flags[i] & 2 != 0);
            let fitness = (terminated || truncated).then(|| f64_at(fitness, i));
            if let Some(f) = fitness.filter(|f| !in_range(*f)) {
                return Err(EnvError::Protocol(format!("env {i}'s episode fitness is {f} (at most ±1e30)")));
            }
            Ok((reward, terminated, truncated, fitness))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reply(shape: Shape, flags: &[u8], fitness: &[f64], obs_value: f32) -> Vec<u8> {
        let Shape { n, obs_dim, quantity_dim, .. } = shape;
        let mut out = Vec::new();
        for _ in 0..2 * n * obs_dim {
            out.extend_from_slice(&obs_value.to_le_bytes());
        }
        for k in 0..n * quantity_dim {
            out.extend_from_slice(&(k as f32).to_le_bytes());
        }
        for i in 0..n {
            out.extend_from_slice(&(i as f64 + 0.5).to_le_bytes());
        }
        out.extend_from_slice(flags);
        for f in fitness {
            out.extend_from_slice(&f.to_le_bytes());
        }
        out
    }

    const SHAPE: Shape = Shape { n: 2, obs_dim: 3, action_dim: 1, quantity_dim: 1 };

    #[test]
    fn a_step_reply_decodes_into_the_batch() {
        let (mut next, mut obs, mut q) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 2]);
        let r = reply(SHAPE, &[0, 2], &[f64::NAN, 7.0], 1.5);
        let out = read_step(&r, SHAPE, &mut next, &mut obs, &mut q).unwrap();
        assert_eq!(out, vec![(0.5, false, false, None), (1.5, false, true, Some(7.0))]);
        assert_eq!((next, obs, q), (vec![1.5; 6], vec![1.5; 6], vec![0.0, 1.0]));
    }

    #[test]
    fn bad_frames_are_typed_errors() {
        let (mut next, mut obs, mut q) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 2]);
        let mut go = |r: &[u8]| read_step(r, SHAPE, &mut next, &mut obs, &mut q).unwrap_err().to_string();
        let good = reply(SHAPE, &[0, 1], &[0.0, 1.0], 0.0);
        assert!(go(&good[1..]).contains("bytes"));
        assert!(go(&reply(SHAPE, &[0, 9], &[0.0, 1.0], 0.0)).contains("flags byte is 9"));
        assert!(go(&reply(SHAPE, &[0, 1], &[0.0, f64::INFINITY], 0.0)).contains("fitness is inf"));
        assert!(go(&reply(SHAPE, &[0, 1], &[0.0, -1e31], 0.0)).contains("at most ±1e30"));
        assert!(go(&reply(SHAPE, &[0, 0], &[0.0, 0.0], 3e38)).contains("observation value 0 is"));
        assert!(go(&reply(SHAPE, &[0, 0], &[0.0, 0.0], f32::NAN)).contains("NaN"));
    }

    #[test]
    fn the_hello_reply_names_each_wrong_size() {
        let words = |w: [u32; 5]| w.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        assert!(check_hello(&words([1, 2, 3, 1, 1]), SHAPE).is_ok());
        let e = check_hello(&words([1, 2, 4, 1, 0]), SHAPE).unwrap_err();
        assert!(matches!(e, EnvError::Shape(_)), "{e}");
        assert_eq!(
            e.to_string(),
            "the env does not match its descriptor: 4 observation values where the descriptor has 3, 0 quantities where the descriptor has 1"
        );
        assert!(check_hello(&words([2, 2, 3, 1, 1]), SHAPE).unwrap_err().to_string().contains("version 2"));
        assert!(check_hello(&[0; 3], SHAPE).is_err());
    }
}
