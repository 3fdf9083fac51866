//! SpaceMining, the paper's out-of-distribution task, ported from its reference specification
//! (`shared/reference/spacemining-spec.md`): a 2-D mining robot mines asteroids, brings ore to
//! the mothership, manages energy and dodges drifting obstacles.
//!
//! Numeric types follow the reference as numpy evaluates it (NEP 50: a Python float combined
//! with an f32 value is f32): positions, resources and inventory are f64; the agent velocity,
//! the thrust, and their products with constants are f32; energy is f32 after the first step
//! (150 minus an f32 cost); observations are f32. This is finer than the spec's wording
//! ("energy f64, velocity updates in f64") and reproduces the golden files to about 1e-5. Deviation: reset draws use this crate's generator, so a seed
//! gives a different (equally distributed) layout than numpy's; golden replays restore the
//! recorded state instead.

use std::sync::LazyLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Env, StepOutcome};
use crate::render::Frame;
use dycot_interface::{ActionSpace, EnvDescriptor, Field, SuccessCriterion};

const MAX_STEPS: u32 = 2000;
const GRID: f64 = 80.0;
const MAX_ASTEROIDS_FOR_SCORE: f64 = 18.0;
const MAX_RESOURCE_FOR_SCORE: f64 = 40.0;
const OBSERVATION_RADIUS: f64 = 15.0;
const DT: f64 = 0.1;
const MASS: f64 = 3.0;
const MAX_FORCE: f32 = 20.0;
const DRAG: f64 = 0.02;
const GRAVITY: f64 = 0.01;
const ENERGY_RATE: f64 = 0.05;
const MAX_OBS_ASTEROIDS: usize = 15;
const MAX_INVENTORY: f64 = 100.0;
const MINING_RANGE: f64 = 8.0;
const MOTHERSHIP: [f64; 2] = [40.0, 40.0];
const FULL_ENERGY: f64 = 150.0;
const DELIVERY_RANGE: f64 = 12.0;
const COLLISION_RANGE: f64 = 1.5;
const MAX_COLLISIONS: u32 = 8;
const DEPLETED: f64 = 0.1;

macro_rules! asteroid_fields {
    ($($i:literal)*) => {
        [$(
            Field::bounded(concat!("asteroid_", $i, "_dx"), concat!("x offset from the agent to visible asteroid slot ", $i, " (0 when the slot is empty)"), "m", -15.0, 15.0),
            Field::bounded(concat!("asteroid_", $i, "_dy"), concat!("y offset from the agent to visible asteroid slot ", $i, " (0 when the slot is empty)"), "m", -15.0, 15.0),
            Field::bounded(concat!("asteroid_", $i, "_resources"), concat!("ore left on visible asteroid slot ", $i, " (0 when the slot is empty)"), "units", 0.0, 40.0),
        )*]
    };
}

fn observation() -> Vec<Field> {
    let mut out = vec![
        Field::bounded("agent_x", "agent x position in the field", "m", 5.0, 75.0),
        Field::bounded("agent_y", "agent y position in the field", "m", 5.0, 75.0),
        Field::unbounded("velocity_x", "agent velocity along x", "m/s"),
        Field::unbounded("velocity_y", "agent velocity along y", "m/s"),
        Field::bounded("energy", "energy left; 0 ends the episode, a delivery refills it to 150", "units", 0.0, 150.0),
        Field::bounded("inventory", "ore carried, to be delivered to the mothership", "units", 0.0, 100.0),
    ];
    out.extend(asteroid_fields!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14));
    out.push(Field::bounded("mothership_dx", "x offset from the agent to the mothership", "m", -80.0, 80.0));
    out.push(Field::bounded("mothership_dy", "y offset from the agent to the mothership", "m", -80.0, 80.0));
    out
}

/// Index of each named per-step quantity in [`DESCRIPTOR`]`.quantities`.
mod q {
    pub const MINING_SUCCESS: usize = 0;
    pub const MINING_AMOUNT: usize = 1;
    pub const DELIVERY_SUCCESS: usize = 2;
    pub const DELIVERED_AMOUNT: usize = 3;
    pub const OBSTACLE_COLLISIONS: usize = 4;
    pub const BOUNDARY_COLLISION: usize = 5;
    pub const ENERGY_DEPLETED: usize = 6;
    pub const TRIED_DEPLETED: usize = 7;
    pub const DIST_MOTHERSHIP: usize = 8;
    pub const DIST_NEAREST: usize = 9;
    pub const ENERGY: usize = 10;
    pub const INVENTORY: usize = 11;
    pub const COLLISION_COUNT: usize = 12;
    pub const CUMULATIVE_MINED: usize = 13;
    pub const ASTEROIDS_LEFT: usize = 14;
    pub const RESOURCES_LEFT: usize = 15;
    pub const STEP_INDEX: usize = 16;
    pub const FITNESS: usize = 17;
    pub const COUNT: usize = 18;
}

/// The SpaceMining descriptor.
pub static DESCRIPTOR: LazyLock<EnvDescriptor> = LazyLock::new(|| EnvDescriptor {
    id: "spacemining".into(),
    reference: "SpaceMining (space_mining reference environment)".into(),
    task: "A mining robot flies in a square 80 x 80 m field (it is kept inside [5, 75] on each axis; \
           hitting that boundary bounces it back). It controls its thrust along x and y and can switch \
           its mining laser on. 8-12 asteroids carry 25-40 units of ore each; while mining within 8 m of \
           an asteroid the robot extracts 60% of the ore left per step (one asteroid per step) into its \
           hold, which carries at most 100 units. Ore only counts once delivered: flying within 12 m of \
           the mothership at (40, 40) unloads the hold and refills energy to 150. Every step costs \
           energy (more with thrust, and 0.5 more while mining); at 0 energy the episode ends. 4-7 \
           obstacles drift through the field; touching one (within 1.5 m) knocks the robot away, and \
           8 collisions end the episode. The robot only sees asteroids within 15 m. The episode also \
           ends when every asteroid is depleted, or after 2000 steps. Goal: mine and deliver as much \
           ore as possible while keeping energy up and avoiding collisions."
        .into(),
    observation: observation(),
    action: ActionSpace::Continuous {
        dims: vec![
            Field::bounded("thrust_x", "thrust along x, times 20 N", "-", -1.0, 1.0),
            Field::bounded("thrust_y", "thrust along y, times 20 N", "-", -1.0, 1.0),
            Field::bounded("mine", "mining laser: on when above 0.5", "-", 0.0, 1.0),
        ],
    },
    quantities: vec![
        Field::bounded("mining_success", "1 if ore was extracted this step", "flag", 0.0, 1.0),
        Field::bounded("mining_amount", "ore extracted this step", "units", 0.0, 24.0),
        Field::bounded("delivery_success", "1 if ore was delivered to the mothership this step", "flag", 0.0, 1.0),
        Field::bounded("delivered_amount", "ore delivered this step", "units", 0.0, 100.0),
        Field::bounded("obstacle_collisions", "obstacles hit this step", "count", 0.0, 7.0),
        Field::bounded("boundary_collision", "1 if the robot hit the field boundary this step", "flag", 0.0, 1.0),
        Field::bounded("energy_depleted", "1 if energy ran out this step (the episode ends)", "flag", 0.0, 1.0),
        Field::bounded(
            "tried_depleted_asteroid",
            "1 if the robot tried to mine an asteroid with no ore left",
            "flag",
            0.0,
            1.0,
        ),
        Field::bounded("distance_to_mothership", "distance from the robot to the mothership", "m", 0.0, 100.0),
        Field::bounded(
            "distance_to_nearest_asteroid",
            "distance to the nearest visible asteroid with ore; 15 when none is visible",
            "m",
            0.0,
            15.0,
        ),
        Field::bounded("energy_level", "energy after this step", "units", 0.0, 150.0),
        Field::bounded("inventory_level", "ore carried after this step", "units", 0.0, 100.0),
        Field::bounded("collision_count", "obstacle collisions so far in the episode", "count", 0.0, 8.0),
        Field::bounded("cumulative_mined", "ore mined so far in the episode", "units", 0.0, 500.0),
        Field::bounded("asteroids_left", "asteroids that still carry ore", "count", 0.0, 12.0),
        Field::bounded("resources_left", "ore left on all asteroids", "units", 0.0, 480.0),
        Field::bounded("step_index", "steps taken in this episode, counting this one", "steps", 1.0, 2000.0),
        Field::unbounded("fitness_score", "the task's fitness score after this step (the true success measure)", "-"),
    ],
    max_episode_steps: MAX_STEPS,
    fitness: "the reference fitness score at the end of the episode: rewards ore carried, energy, \
              depletion of the asteroids, closeness to ore and home, and time survived"
        .into(),
    success: SuccessCriterion {
        description: "the episode ends with a fitness score of at least 3000 (a strong policy reaches about 3000)"
            .into(),
        fitness_threshold: 3000.0,
    },
    fitness_key: None,
    builtin_reward:
        "50 per mining step + 100 per delivery - 20 per obstacle hit - 10 per boundary hit - 0.1 * (energy - 10) + 0.01"
            .into(),
});

/// The full state of a SpaceMining episode (what golden files record after reset).
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Agent position (f64).
    pub position: [f64; 2],
    /// Agent velocity (f32, as in the reference).
    pub velocity: [f32; 2],
    /// Energy.
    pub energy: f64,
    /// Ore carried.
    pub inventory: f64,
    /// Asteroid positions.
    pub asteroids: Vec<[f64; 2]>,
    /// Ore left per asteroid.
    pub resources: Vec<f64>,
    /// Obstacle positions.
    pub obstacles: Vec<[f64; 2]>,
    /// Obstacle velocities.
    pub obstacle_velocities: Vec<[f64; 2]>,
}

/// What one step did, beyond the state (the env's per-step info).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepInfo {
    /// Ore was extracted.
    pub mining_success: bool,
    /// Ore extracted.
    pub mining_amount: f64,
    /// Ore was delivered.
    pub delivery_success: bool,
    /// Ore delivered.
    pub delivered_amount: f64,
    /// Obstacles hit this step.
    pub obstacle_collisions: u32,
    /// The boundary was hit.
    pub boundary_collision: bool,
    /// Energy ran out.
    pub energy_depleted: bool,
    /// A depleted asteroid was tried.
    pub tried_depleted_asteroid: bool,
    /// Fitness score after the step.
    pub fitness_score: f64,
}

/// SpaceMining.
#[derive(Debug, Clone)]
pub struct SpaceMining {
    s: State,
    rng: ChaCha8Rng,
    steps: u32,
    collision_count: u32,
    cumulative_mined: f64,
    last: StepInfo,
}

impl Default for SpaceMining {
    fn default() -> Self {
        Self::new()
    }
}

fn norm(v: [f64; 2]) -> f64 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

impl SpaceMining {
    /// A SpaceMining env whose generator is seeded with 0 until the first seeded reset.
    pub fn new() -> Self {
        let s = State {
            position: [0.0; 2],
            velocity: [0.0; 2],
            energy: FULL_ENERGY,
            inventory: 0.0,
            asteroids: Vec::new(),
            resources: Vec::new(),
            obstacles: Vec::new(),
            obstacle_velocities: Vec::new(),
        };
        SpaceMining {
            s,
            rng: ChaCha8Rng::seed_from_u64(0),
            steps: 0,
            collision_count: 0,
            cumulative_mined: 0.0,
            last: StepInfo::default(),
        }
    }

    /// The current state.
    pub fn state(&self) -> &State {
        &self.s
    }

    /// Collisions so far in the episode.
    pub fn collision_count(&self) -> u32 {
        self.collision_count
    }

    /// Ore mined so far in the episode.
    pub fn cumulative_mined(&self) -> f64 {
        self.cumulative_mined
    }

    /// What the last step did.
    pub fn last_info(&self) -> &StepInfo {
        &self.last
    }

    /// Starts an episode from `state` (golden replay).
    pub fn set_state(&mut self, state: State) {
        self.s = state;
        self.steps = 0;
        self.collision_count = 0;
        self.cumulative_mined = 0.0;
        self.last = StepInfo { fitness_score: self.fitness_score(), ..StepInfo::default() };
    }

    /// The 53-value observation.
    pub fn observe(&self, obs: &mut [f32]) {
        let s = &self.s;
        obs.fill(0.0);
        obs[0] = s.position[0] as f32;
        obs[1] = s.position[1] as f32;
        obs[2] = s.velocity[0];
        obs[3] = s.velocity[1];
        obs[4] = s.energy as f32;
        obs[5] = s.inventory as f32;
        let mut slot = 0;
        for (a, r) in s.asteroids.iter().zip(&s.resources) {
            if slot == MAX_OBS_ASTEROIDS {
                break;
            }
            let rel = sub(*a, s.position);
            if *r >= DEPLETED && norm(rel) <= OBSERVATION_RADIUS {
                obs[6 + 3 * slot] = rel[0] as f32;
                obs[7 + 3 * slot] = rel[1] as f32;
                obs[8 + 3 * slot] = *r as f32;
                slot += 1;
            }
        }
        let home = sub(MOTHERSHIP, s.position);
        obs[51] = home[0] as f32;
        obs[52] = home[1] as f32;
    }

    /// Distances from the agent to every asteroid that still carries ore.
    fn ore_distances(&self) -> impl Iterator<Item = f64> + '_ {
        let s = &self.s;
        s.asteroids.iter().zip(&s.resources).filter(|(_, r)| **r >= DEPLETED).map(|(a, _)| norm(sub(*a, s.position)))
    }

    /// The reference fitness score of the current state.
    pub fn fitness_score(&self) -> f64 {
        let s = &self.s;
        let depletion = 1.0 - s.resources.iter().sum::<f64>() / (MAX_RESOURCE_FOR_SCORE * MAX_ASTEROIDS_FOR_SCORE);
        let d_min = self.ore_distances().fold(f64::INFINITY, f64::min);
        let nearest = if d_min.is_finite() { 1.0 - (d_min / GRID).min(1.0) } else { 0.0 };
        let home = 1.0 - (norm(sub(s.position, MOTHERSHIP)) / GRID).min(1.0);
        let carrying = if s.inventory > 0.0 { 1.0 } else { 0.0 };
        let steps = f64::from(self.steps);
        let rate = if self.steps > 0 { 1000.0 * depletion / steps.max(1.0) } else { 0.0 };
        50.0 * s.inventory
            + 300.0 * s.energy / 100.0
            + 200.0 * depletion
            + 100.0 * nearest * (1.0 - depletion)
            + 100.0 * home * carrying
            + 500.0 * depletion
            + rate
            + 0.5 * steps
    }

    fn write_quantities(&self, q: &mut [f32]) {
        let s = &self.s;
        let l = &self.last;
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        let nearest_visible =
            self.ore_distances().filter(|d| *d <= OBSERVATION_RADIUS).fold(OBSERVATION_RADIUS, f64::min);
        let mut v = [0f32; q::COUNT];
        v[q::MINING_SUCCESS] = b(l.mining_success);
        v[q::MINING_AMOUNT] = l.mining_amount as f32;
        v[q::DELIVERY_SUCCESS] = b(l.delivery_success);
        v[q::DELIVERED_AMOUNT] = l.delivered_amount as f32;
        v[q::OBSTACLE_COLLISIONS] = l.obstacle_collisions as f32;
        v[q::BOUNDARY_COLLISION] = b(l.boundary_collision);
        v[q::ENERGY_DEPLETED] = b(l.energy_depleted);
        v[q::TRIED_DEPLETED] = b(l.tried_depleted_asteroid);
        v[q::DIST_MOTHERSHIP] = norm(sub(s.position, MOTHERSHIP)) as f32;
        v[q::DIST_NEAREST] = nearest_visible as f32;
        v[q::ENERGY] = s.energy as f32;
        v[q::INVENTORY] = s.inventory as f32;
        v[q::COLLISION_COUNT] = self.collision_count as f32;
        v[q::CUMULATIVE_MINED] = self.cumulative_mined as f32;
        v[q::ASTEROIDS_LEFT] = s.resources.iter().filter(|r| **r > DEPLETED).count() as f32;
        v[q::RESOURCES_LEFT] = s.resources.iter().sum::<f64>() as f32;
        v[q::STEP_INDEX] = self.steps as f32;
        v[q::FITNESS] = l.fitness_score as f32;
        q.copy_from_slice(&v);
    }
}

impl Env for SpaceMining {
    fn descriptor(&self) -> &'static EnvDescriptor {
        &DESCRIPTOR
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let r = &mut self.rng;
        let position = [r.random_range(0.0..GRID), r.random_range(0.0..GRID)];
        let n = r.random_range(8..=12);
        let asteroids: Vec<[f64; 2]> =
            (0..n).map(|_| [r.random_range(15.0..65.0), r.random_range(15.0..65.0)]).collect();
        let resources: Vec<f64> = (0..n).map(|_| r.random_range(25.0..40.0)).collect();
        let m = r.random_range(4..=7);
        let obstacles: Vec<[f64; 2]> =
            (0..m).map(|_| [r.random_range(20.0..60.0), r.random_range(20.0..60.0)]).collect();
        let obstacle_velocities: Vec<[f64; 2]> =
            (0..m).map(|_| [r.random_range(-0.2..0.2), r.random_range(-0.2..0.2)]).collect();
        self.set_state(State {
            position,
            velocity: [0.0; 2],
            energy: FULL_ENERGY,
            inventory: 0.0,
            asteroids,
            resources,
            obstacles,
            obstacle_velocities,
        });
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome {
        self.steps += 1;
        let thrust = [action[0] * MAX_FORCE, action[1] * MAX_FORCE];
        let mine = action[2] > 0.5;
        let mut info = StepInfo::default();

        if self.s.energy <= 0.0 {
            self.last = StepInfo { fitness_score: self.fitness_score(), ..info };
            self.observe(obs);
            self.write_quantities(quantities);
            return StepOutcome { reward: 0.0, terminated: true, truncated: false };
        }
        let mut terminated = false;
        let s = &mut self.s;

        // Motion: thrust, drag and a weak pull towards the mothership.
        let to_home = sub(MOTHERSHIP, s.position);
        let d_home = norm(to_home);
        let gravity =
            if d_home > 0.0 { [GRAVITY * to_home[0] / d_home, GRAVITY * to_home[1] / d_home] } else { [0.0; 2] };
        for k in 0..2 {
            // f32 operands combine with Python floats in f32 (numpy's NEP 50), so thrust and
            // drag terms are f32; adding the f64 gravity promotes the sum to f64; the in-place
            // update rounds the velocity back to f32; `velocity * dt` is again f32.
            let acc = thrust[k] / MASS as f32;
            let drag = -(DRAG as f32) * s.velocity[k] / MASS as f32;
            let total = f64::from(acc + drag) + gravity[k];
            s.velocity[k] = (f64::from(s.velocity[k]) + total * DT) as f32;
            s.position[k] += f64::from(s.velocity[k] * DT as f32);
        }

        // Field boundary.
        for k in 0..2 {
            if s.position[k] < 5.0 || s.position[k] > 75.0 {
                s.position[k] = s.position[k].clamp(5.0, 75.0);
                s.velocity[k] *= -0.3f32;
                info.boundary_collision = true;
            }
        }

        // Energy.
        // The reference computes this in f32 (thrust is f32, and Python floats combine with
        // numpy f32 scalars as f32), so energy carries f32 rounding after every step.
        let mut used = (ENERGY_RATE * 0.5) as f32 + 0.01f32 * (thrust[0].abs() + thrust[1].abs());
        if mine {
            used += 0.5;
        }
        s.energy = f64::from(s.energy as f32 - used);
        if s.energy <= 0.0 {
            s.energy = 0.0;
            info.energy_depleted = true;
            terminated = true;
        }

        // Obstacles knock the robot away; each collision moves it before the next check.
        for o in &s.obstacles {
            let away = sub(s.position, *o);
            let d = norm(away);
            if d < COLLISION_RANGE {
                info.obstacle_collisions += 1;
                self.collision_count += 1;
                if d > 0.0 {
                    let u = [away[0] / d, away[1] / d];
                    for (k, uk) in u.into_iter().enumerate() {
                        s.velocity[k] = (f64::from(s.velocity[k]) + 5.0 * uk) as f32;
                        s.position[k] += 2.0 * uk;
                    }
                }
            }
        }
        if self.collision_count >= MAX_COLLISIONS {
            terminated = true;
        }

        // Mining: the first asteroid in range with ore.
        if mine && s.energy > 0.0 && s.inventory < MAX_INVENTORY {
            for (a, r) in s.asteroids.iter().zip(s.resources.iter_mut()) {
                if norm(sub(s.position, *a)) >= MINING_RANGE {
                    continue;
                }
                if *r <= DEPLETED {
                    info.tried_depleted_asteroid = true;
                    continue;
                }
                let amount = (0.6 * *r).min(MAX_INVENTORY - s.inventory);
                if amount > 0.0 {
                    *r -= amount;
                    s.inventory += amount;
                    self.cumulative_mined += amount;
                    for v in &mut s.velocity {
                        *v *= 0.8f32;
                    }
                    info.mining_success = true;
                    info.mining_amount = amount;
                    break;
                }
            }
        }

        // Delivery.
        if norm(sub(s.position, MOTHERSHIP)) < DELIVERY_RANGE && s.inventory > 0.0 {
            info.delivered_amount = s.inventory;
            info.delivery_success = true;
            s.inventory = 0.0;
            s.energy = FULL_ENERGY;
        }

        // Obstacles drift and bounce off the field's edges (without clamping).
        for (o, v) in s.obstacles.iter_mut().zip(s.obstacle_velocities.iter_mut()) {
            for k in 0..2 {
                o[k] += v[k] * DT;
                if o[k] < 0.0 || o[k] > GRID {
                    v[k] = -v[k];
                }
            }
        }

        let truncated = self.steps >= MAX_STEPS;
        if s.resources.iter().all(|r| *r <= DEPLETED) {
            terminated = true;
        }
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        let reward = 50.0 * b(info.mining_success) + 100.0 * b(info.delivery_success)
            - 20.0 * f64::from(info.obstacle_collisions)
            - 10.0 * b(info.boundary_collision)
            - 0.1 * (s.energy - 10.0)
            + 0.01;
        info.fitness_score = self.fitness_score();
        self.last = info;
        self.observe(obs);
        self.write_quantities(quantities);
        StepOutcome { reward, terminated, truncated: truncated && !terminated }
    }

    fn fitness(&self) -> f64 {
        self.last.fitness_score
    }

    fn elapsed_steps(&self) -> u32 {
        self.steps
    }

    fn render(&self, f: &mut Frame) {
        let s = &self.s;
        let g = GRID as f32;
        f.clear([8, 10, 28]);
        f.view(-2.0, g + 2.0, -2.0, g + 2.0);
        f.polygon(&[(0.0, 0.0), (g, 0.0), (g, g), (0.0, g)], [16, 20, 48]);
        let p = |v: [f64; 2]| (v[0] as f32, v[1] as f32);
        let home = p(MOTHERSHIP);
        f.ring(home.0, home.1, DELIVERY_RANGE as f32, 0.2, [60, 90, 160]);
        f.circle(home.0, home.1, 3.0, [90, 140, 255]);
        for (a, r) in s.asteroids.iter().zip(&s.resources) {
            let (x, y) = p(*a);
            let share = (*r / MAX_RESOURCE_FOR_SCORE).clamp(0.0, 1.0) as f32;
            let shade = if *r < DEPLETED { [90, 90, 90] } else { [200, (120.0 + 100.0 * share) as u8, 40] };
            f.circle(x, y, 0.8 + 1.2 * share, shade);
        }
        for o in &s.obstacles {
            let (x, y) = p(*o);
            f.circle(x, y, COLLISION_RANGE as f32, [220, 50, 50]);
        }
        let (ax, ay) = p(s.position);
        f.ring(ax, ay, OBSERVATION_RADIUS as f32, 0.15, [60, 60, 90]);
        f.ring(ax, ay, MINING_RANGE as f32, 0.15, [70, 120, 70]);
        f.circle(ax, ay, 1.2, [240, 240, 240]);
        // Energy (green) and inventory (yellow) bars along the top edge.
        let e = (s.energy / FULL_ENERGY).clamp(0.0, 1.0) as f32;
        let inv = (s.inventory / MAX_INVENTORY).clamp(0.0, 1.0) as f32;
        f.rect(e * g / 2.0, g + 1.2, e * g, 0.8, 0.0, [60, 200, 90]);
        f.rect(g - inv * g / 2.0, g + 1.2, inv * g, 0.8, 0.0, [230, 200, 50]);
    }
}
