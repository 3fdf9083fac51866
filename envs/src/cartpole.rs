//! CartPole-v1 with gymnasium's exact dynamics (Euler integration, f64 state, f32
//! observations, termination at |x| > 2.4 or |theta| > 12 degrees, 500-step limit).
//!
//! Deviation: the initial state is drawn from U(-0.05, 0.05)^4 like gymnasium, but with this
//! crate's generator, so a seed gives a different (equally distributed) start than numpy's.

use std::sync::LazyLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Env, StepOutcome};
use crate::render::Frame;
use dycot_interface::{ActionSpace, EnvDescriptor, Field, SuccessCriterion};

const GRAVITY: f64 = 9.8;
const MASS_CART: f64 = 1.0;
const MASS_POLE: f64 = 0.1;
const TOTAL_MASS: f64 = MASS_CART + MASS_POLE;
/// Half the pole's length.
const LENGTH: f64 = 0.5;
const POLE_MASS_LENGTH: f64 = MASS_POLE * LENGTH;
const FORCE_MAG: f64 = 10.0;
/// Seconds between state updates.
const TAU: f64 = 0.02;
const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
const X_THRESHOLD: f64 = 2.4;
const MAX_STEPS: u32 = 500;

/// The CartPole-v1 descriptor.
pub static DESCRIPTOR: LazyLock<EnvDescriptor> = LazyLock::new(|| EnvDescriptor {
    id: "cartpole".into(),
    reference: "CartPole-v1 (gymnasium 1.4.0)".into(),
    task: "A pole is attached by an unactuated joint to a cart that moves along a frictionless \
           track. Each step the agent pushes the cart left or right with a fixed force of 10 N. \
           The pole starts nearly upright; the goal is to keep it upright and the cart on the \
           track for as long as possible. The episode ends when the pole leans more than 12 \
           degrees (0.2095 rad) from vertical, when the cart leaves the track (|x| > 2.4 m), \
           or after 500 steps."
        .into(),
    observation: vec![
        Field::bounded(
            "cart_position",
            "cart position on the track, 0 = centre; the episode ends beyond +-2.4",
            "m",
            -4.8,
            4.8,
        ),
        Field::unbounded("cart_velocity", "cart velocity, positive to the right", "m/s"),
        Field::bounded(
            "pole_angle",
            "pole angle from vertical, positive = leaning right; the episode ends beyond +-0.2095",
            "rad",
            -0.418,
            0.418,
        ),
        Field::unbounded("pole_angular_velocity", "pole angular velocity, positive = rotating right", "rad/s"),
    ],
    action: ActionSpace::Discrete {
        n: 2,
        meanings: vec!["push cart to the left".to_string(), "push cart to the right".to_string()],
    },
    quantities: vec![
        Field::bounded("applied_force", "horizontal force applied to the cart this step", "N", -10.0, 10.0),
        Field::bounded("step_index", "steps taken in this episode, counting this one", "steps", 1.0, 500.0),
    ],
    max_episode_steps: MAX_STEPS,
    fitness: "number of steps the pole stayed up in the episode (the built-in return), at most 500".into(),
    success: SuccessCriterion {
        description: "the episode lasts at least 475 steps (gymnasium's reward threshold)".into(),
        fitness_threshold: 475.0,
    },
    fitness_key: None,
    builtin_reward: "+1 for every step, including the step on which the episode terminates".into(),
});

/// CartPole-v1.
#[derive(Debug, Clone)]
pub struct CartPole {
    /// `[x, x_dot, theta, theta_dot]` in f64, as gymnasium keeps it.
    state: [f64; 4],
    rng: ChaCha8Rng,
    steps: u32,
    episode_return: f64,
    done: bool,
}

impl Default for CartPole {
    fn default() -> Self {
        Self::new()
    }
}

impl CartPole {
    /// A CartPole whose generator is seeded with 0 until the first seeded reset.
    pub fn new() -> Self {
        CartPole { state: [0.0; 4], rng: ChaCha8Rng::seed_from_u64(0), steps: 0, episode_return: 0.0, done: false }
    }

    /// The internal f64 state `[x, x_dot, theta, theta_dot]`.
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// Puts the env into `state` as if an episode had just started there (golden replay).
    pub fn set_state(&mut self, state: [f64; 4]) {
        self.state = state;
        self.steps = 0;
        self.episode_return = 0.0;
        self.done = false;
    }

    /// The observation for the current state.
    pub fn observe(&self, obs: &mut [f32]) {
        for (o, s) in obs.iter_mut().zip(self.state) {
            *o = s as f32;
        }
    }
}

impl Env for CartPole {
    fn descriptor(&self) -> &'static EnvDescriptor {
        &DESCRIPTOR
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let mut s = [0.0; 4];
        for v in &mut s {
            *v = self.rng.random_range(-0.05..0.05);
        }
        self.set_state(s);
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome {
        let [x, x_dot, theta, theta_dot] = self.state;
        let force = if action[0] >= 0.5 { FORCE_MAG } else { -FORCE_MAG };
        let (sin_theta, cos_theta) = (theta.sin(), theta.cos());
        let temp = (force + POLE_MASS_LENGTH * (theta_dot * theta_dot) * sin_theta) / TOTAL_MASS;
        let theta_acc = (GRAVITY * sin_theta - cos_theta * temp)
            / (LENGTH * (4.0 / 3.0 - MASS_POLE * (cos_theta * cos_theta) / TOTAL_MASS));
        let x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos_theta / TOTAL_MASS;
        self.state = [x + TAU * x_dot, x_dot + TAU * x_acc, theta + TAU * theta_dot, theta_dot + TAU * theta_acc];

        let [x, _, theta, _] = self.state;
        let terminated =
            !(-X_THRESHOLD..=X_THRESHOLD).contains(&x) || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta);
        // Like gymnasium: the step that terminates still earns 1; steps after the end earn 0.
        let reward = if self.done { 0.0 } else { 1.0 };
        self.done |= terminated;
        self.steps += 1;
        self.episode_return += reward;
        self.observe(obs);
        quantities[0] = force as f32;
        quantities[1] = self.steps as f32;
        StepOutcome { reward, terminated, truncated: self.steps >= MAX_STEPS && !terminated }
    }

    fn fitness(&self) -> f64 {
        self.episode_return
    }

    fn elapsed_steps(&self) -> u32 {
        self.steps
    }

    fn render(&self, f: &mut Frame) {
        let [x, _, theta, _] = self.state;
        let (x, theta) = (x as f32, theta as f32);
        f.clear([255, 255, 255]);
        f.view(-3.0, 3.0, -0.6, 1.8);
        let track = X_THRESHOLD as f32;
        f.line((-track - 0.3, 0.0), (track + 0.3, 0.0), 0.02, [0, 0, 0]);
        for edge in [-track, track] {
            f.line((edge, -0.1), (edge, 0.1), 0.02, [200, 60, 60]);
        }
        f.rect(x, 0.0, 0.5, 0.3, 0.0, [40, 40, 40]);
        // The pole: length 2 * LENGTH, leaning right for positive theta.
        let len = 2.0 * LENGTH as f32;
        let (tip_x, tip_y) = (x + len * theta.sin(), 0.15 + len * theta.cos());
        f.line((x, 0.15), (tip_x, tip_y), 0.1, [202, 152, 101]);
        f.circle(x, 0.15, 0.05, [129, 132, 203]);
    }
}
