//! BipedalWalker-v3 on rapier2d: gymnasium's morphology, units, controls, terrain, lidar,
//! observation and reward, on another physics engine.
//!
//! Same as the reference: the hull polygon and the two legs of upper/lower boxes (sizes over
//! `SCALE` = 30), densities 5 (hull) and 1 (legs), hip limits [-0.8, 1.1] and knee limits
//! [-1.6, -0.1], torque control (motor speed ±4 rad/s at the hips and ±6 at the knees in the
//! action's sign, torque limit 80·|a|), 50 steps per second, gravity 10, the normal terrain
//! generator (start pad of 20 flat steps, then grass whose slope follows a damped random walk;
//! 200 steps of 14/30 m), walker parts that collide only with the terrain, a random horizontal
//! push on the hull at reset, 10 lidar rays over 1.5 rad to 160/30 m that see only the terrain,
//! lower-leg ground-contact flags, the 24-value observation in the same order and scaling, the
//! reward (130·Δx/SCALE − 5·Δ|hull angle| − 0.00035·80·Σ|a|, −100 on hull contact or leaving at
//! the left), success at the far end, 1600 steps.
//!
//! Deviations (rapier is not Box2D):
//! - Motors: Box2D solves a velocity constraint whose impulse is capped by the torque limit;
//!   here rapier's force-based velocity motor with a large damping (1e4) and the same cap
//!   (80·|a|). A one-hinge test checks the semantics over an env step: capped, it gives exactly
//!   τ·dt/I; uncapped, it reaches the target speed.
//! - Integration: 2 rapier steps of 0.01 s with 8 solver substeps per env step (Box2D: one step
//!   of 0.02 s with 180/60 velocity/position iterations). Chosen by the scripted walker among
//!   the settings tried: 1 × 0.02 s with 16 or 32 substeps (it falls after 7-28 m on every seed),
//!   2 × 0.01 s with 8 (8 of 10 seeds at the finish) or 16 (5 of 10), 4 × 0.01/2 s with 4.
//! - Friction: Box2D mixes friction as sqrt(f1·f2) (terrain 2.5, legs 0.2, hull 0.1); rapier
//!   has no geometric-mean rule, so each walker collider carries the mixed value (0.707, 0.5)
//!   with the `Min` rule.
//! - Contacts are rapier's soft contacts, not Box2D's rigid ones; feet sink and slide slightly
//!   differently.
//! - Start pose: the reference creates the legs 0.53 m below their hip anchors and Box2D's
//!   position correction assembles the chain during reset; rapier would close the gap at once
//!   and throw the walker up, so the chain starts assembled in the joint angles gymnasium's
//!   reset ends in (`RESET_HIPS`, `RESET_KNEES`, measured), lower foot on the pad. Started
//!   with straight legs instead, the scripted walker's first step goes the other way in its
//!   state machine and every episode falls backwards within 90 steps.
//! - The random generator is ChaCha8 (numpy's PCG64 sequence is not reproduced): terrains and
//!   pushes have the reference's distribution, not its values.
//! - Joint angles are computed from the bodies' rotations (wrapped to [-π, π]); the hull angle
//!   is rapier's wrapped angle, where Box2D's is continuous (only differs after a full turn,
//!   which ends the episode anyway).
//!
//! Validation against the reference (gymnasium 1.2 with Box2D, installed in a venv on the same machine,
//! tests/bipedal.rs): the scripted walker ([`Heuristic`], a port of `BipedalWalkerHeuristics`)
//! scores 305, -71, 160, -32, 34, -29, 315, -19, -31, 295 on seeds 0-9 there (mean 93, 3 at or
//! above 250) and 65, 112, 296, 296, -51, 303, 300, 297, 303, 297 here (mean 222, 8 at or above
//! 250; the others fall after 19-63 m): it walks, more reliably than on Box2D. Random play:
//! returns -127 to -75 there, -122 to -62 here, most episodes falling within 50-160 steps on
//! both, some sitting out the 1600 steps on both.

use std::sync::LazyLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use crate::env::{Env, StepOutcome};
use crate::render::Frame;
use dycot_interface::{ActionSpace, EnvDescriptor, Field, SuccessCriterion};

const FPS: f32 = 50.0;
const SCALE: f32 = 30.0;
const MOTORS_TORQUE: f32 = 80.0;
const SPEED_HIP: f32 = 4.0;
const SPEED_KNEE: f32 = 6.0;
const LIDAR_RANGE: f32 = 160.0 / SCALE;
const INITIAL_RANDOM: f32 = 5.0;
const HULL_POLY: [(f32, f32); 5] = [(-30.0, 9.0), (6.0, 9.0), (34.0, 1.0), (34.0, -8.0), (-30.0, -8.0)];
const LEG_DOWN: f32 = -8.0 / SCALE;
const LEG_W: f32 = 8.0 / SCALE;
const LEG_H: f32 = 34.0 / SCALE;
const VIEWPORT_W: f32 = 600.0;
const VIEWPORT_H: f32 = 400.0;
const TERRAIN_STEP: f32 = 14.0 / SCALE;
const TERRAIN_LENGTH: usize = 200;
const TERRAIN_HEIGHT: f32 = VIEWPORT_H / SCALE / 4.0;
const TERRAIN_GRASS: usize = 10;
const TERRAIN_STARTPAD: usize = 20;
const FRICTION: f32 = 2.5;
const MAX_STEPS: u32 = 1600;
/// Hip and knee angles (legs 1, 2) that gymnasium's reset leaves the walker in (gymnasium 1.2,
/// Box2D 2.3, the same for seeds 0-3 to 0.001 rad).
const RESET_HIPS: [f32; 2] = [0.042, 0.082];
const RESET_KNEES: [f32; 2] = [-0.140, -0.146];

/// Damping of the force-based velocity motors: large, so the motor reaches its target speed
/// within the step unless the torque cap binds (Box2D's motor semantics; checked in a test).
const MOTOR_DAMPING: f32 = 1.0e4;
/// Rapier steps per env step (of 0.01 s each).
const PHYSICS_STEPS: u32 = 2;
/// Solver iterations (substeps) per rapier step.
const SOLVER_ITERATIONS: usize = 8;

macro_rules! leg_fields {
    ($($n:literal),*) => {
        [
            Field::bounded("hull_angle", "hull angle, positive = nose up (counter-clockwise)", "rad", -std::f64::consts::PI, std::f64::consts::PI),
            Field::unbounded("hull_angular_velocity", "hull angular velocity scaled as 2*omega/50", "-"),
            Field::unbounded("hull_velocity_x", "forward velocity scaled as 0.12*vx; about 0.29 is a brisk walk", "-"),
            Field::unbounded("hull_velocity_y", "vertical velocity scaled as 0.08*vy", "-"),
            $(
                Field::bounded(concat!("hip", $n, "_angle"), concat!("hip joint angle of leg ", $n, ", positive = leg swung forward"), "rad", -0.8, 1.1),
                Field::unbounded(concat!("hip", $n, "_speed"), concat!("hip joint speed of leg ", $n, " over 4 rad/s"), "-"),
                Field::bounded(concat!("knee", $n, "_angle"), concat!("knee joint angle of leg ", $n, " plus 1 (0.9 = straight)"), "rad", -0.6, 0.9),
                Field::unbounded(concat!("knee", $n, "_speed"), concat!("knee joint speed of leg ", $n, " over 6 rad/s"), "-"),
                Field::bounded(concat!("leg", $n, "_contact"), concat!("1 when the foot of leg ", $n, " touches the ground"), "flag", 0.0, 1.0),
            )*
            Field::bounded("lidar0", "lidar ray 0 (straight down): hit distance over 5.33 m, 1 = nothing hit", "-", 0.0, 1.0),
            Field::bounded("lidar1", "lidar ray 1 (0.15 rad forward of down): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar2", "lidar ray 2 (0.3 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar3", "lidar ray 3 (0.45 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar4", "lidar ray 4 (0.6 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar5", "lidar ray 5 (0.75 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar6", "lidar ray 6 (0.9 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar7", "lidar ray 7 (1.05 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar8", "lidar ray 8 (1.2 rad): hit distance over 5.33 m", "-", 0.0, 1.0),
            Field::bounded("lidar9", "lidar ray 9 (1.35 rad, nearly forward): hit distance over 5.33 m", "-", 0.0, 1.0),
        ]
    };
}

fn observation() -> Vec<Field> {
    leg_fields!("1", "2").into()
}

fn actions() -> Vec<Field> {
    vec![
        Field::bounded(
            "hip1",
            "torque of the hip of leg 1 (sign = direction, magnitude = share of 80 N·m)",
            "-",
            -1.0,
            1.0,
        ),
        Field::bounded("knee1", "torque of the knee of leg 1", "-", -1.0, 1.0),
        Field::bounded("hip2", "torque of the hip of leg 2", "-", -1.0, 1.0),
        Field::bounded("knee2", "torque of the knee of leg 2", "-", -1.0, 1.0),
    ]
}

/// Indices of the per-step quantities.
pub mod q {
    /// Hull x position.
    pub const HULL_X: usize = 0;
    /// Hull y position.
    pub const HULL_Y: usize = 1;
    /// Forward velocity.
    pub const FORWARD_VELOCITY: usize = 2;
    /// Forward progress this step.
    pub const PROGRESS: usize = 3;
    /// Σ clipped |action|.
    pub const EFFORT: usize = 4;
    /// The hull touched the ground or the walker left at the left edge.
    pub const FELL: usize = 5;
    /// Distance to the finish.
    pub const DISTANCE_TO_GOAL: usize = 6;
}

fn quantities() -> Vec<Field> {
    vec![
        Field::unbounded(
            "hull_x",
            "hull x position from the start of the terrain (the walker starts at 4.7, the finish is at 88.7)",
            "m",
        ),
        Field::unbounded("hull_y", "hull height above the terrain's base line (the terrain lies around 3.3)", "m"),
        Field::unbounded("forward_velocity", "hull forward velocity", "m/s"),
        Field::unbounded("progress", "forward distance the hull moved this step", "m"),
        Field::bounded("effort", "sum over the four joints of the clipped |action| this step", "-", 0.0, 4.0),
        Field::bounded(
            "fell",
            "1 if the hull touched the ground or the walker left at the left edge (the episode ends)",
            "flag",
            0.0,
            1.0,
        ),
        Field::unbounded("distance_to_goal", "distance from the hull to the finish line", "m"),
    ]
}

/// The BipedalWalker descriptor.
pub static DESCRIPTOR: LazyLock<EnvDescriptor> = LazyLock::new(|| {
    EnvDescriptor {
    id: "bipedal_walker".into(),
    reference: "gymnasium BipedalWalker-v3 (Box2D), normal terrain; here on rapier2d".into(),
    task: "A two-legged robot (a hull with two legs, each with a hip and a knee motor) must walk \
           forward to the right across slightly uneven grass terrain to the far end, about 84 m \
           away, within 1600 steps (32 s), without the hull touching the ground. Actions are \
           four torques in [-1, 1] (hip and knee of each leg). Observations are the hull angle \
           and velocities, joint angles and speeds, foot contacts and 10 lidar distances ahead.".into(),
    observation: observation(),
    action: ActionSpace::Continuous { dims: actions() },
    quantities: quantities(),
    max_episode_steps: MAX_STEPS,
    fitness: "the built-in return of the episode: about 300 for walking to the end efficiently, -100 for a fall".into(),
    success: SuccessCriterion { description: "the episode's built-in return reaches 300 (the task's 'solved' level)".into(), fitness_threshold: 300.0 },
    fitness_key: None,
    builtin_reward: "130 * (hull x progress) / 30 - 5 * (change of |hull angle|) - 0.028 * sum |a|; -100 when the hull touches the ground or the walker leaves at the left".into(),
}
});

struct Body {
    handle: RigidBodyHandle,
    collider: ColliderHandle,
}

/// BipedalWalker-v3 on rapier2d.
pub struct BipedalWalker {
    world: PhysicsWorld,
    rng: ChaCha8Rng,
    terrain_x: Vec<f32>,
    terrain_y: Vec<f32>,
    terrain: Option<ColliderHandle>,
    hull: Option<Body>,
    /// upper0, lower0, upper1, lower1 (gymnasium's `legs` order).
    legs: Vec<Body>,
    /// hip0, knee0, hip1, knee1.
    joints: Vec<ImpulseJointHandle>,
    prev_shaping: Option<f32>,
    steps: u32,
    episode_return: f64,
    lidar: [f32; 10],
}

impl Default for BipedalWalker {
    fn default() -> Self {
        Self::new()
    }
}

fn wrap(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a < -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

impl BipedalWalker {
    /// A walker whose generator is seeded with 0 until the first seeded reset.
    pub fn new() -> Self {
        BipedalWalker {
            world: PhysicsWorld::new(),
            rng: ChaCha8Rng::seed_from_u64(0),
            terrain_x: Vec::new(),
            terrain_y: Vec::new(),
            terrain: None,
            hull: None,
            legs: Vec::new(),
            joints: Vec::new(),
            prev_shaping: None,
            steps: 0,
            episode_return: 0.0,
            lidar: [1.0; 10],
        }
    }

    /// The terrain's vertices (x, y).
    pub fn terrain(&self) -> impl Iterator<Item = (f32, f32)> + '_ {
        self.terrain_x.iter().copied().zip(self.terrain_y.iter().copied())
    }

    /// Hull position (x, y).
    pub fn hull_position(&self) -> (f32, f32) {
        let t = self.world.bodies[self.hull.as_ref().expect("reset first").handle].translation();
        (t.x, t.y)
    }

    fn generate_terrain(&mut self) {
        let mut velocity = 0.0f32;
        let mut y = TERRAIN_HEIGHT;
        let mut counter = TERRAIN_STARTPAD;
        let mut oneshot = false;
        self.terrain_x.clear();
        self.terrain_y.clear();
        for i in 0..TERRAIN_LENGTH {
            self.terrain_x.push(i as f32 * TERRAIN_STEP);
            if !oneshot {
                let sign = if TERRAIN_HEIGHT > y {
                    1.0
                } else if TERRAIN_HEIGHT < y {
                    -1.0
                } else {
                    0.0
                };
                velocity = 0.8 * velocity + 0.01 * sign;
                if i > TERRAIN_STARTPAD {
                    velocity += self.rng.random_range(-1.0f32..1.0) / SCALE;
                }
                y += velocity;
            }
            oneshot = false;
            self.terrain_y.push(y);
            counter -= 1;
            if counter == 0 {
                counter = self.rng.random_range(TERRAIN_GRASS / 2..TERRAIN_GRASS);
                oneshot = true;
            }
        }
    }

    fn build(&mut self) {
        self.world = PhysicsWorld::new();
        self.world.gravity = Vector::new(0.0, -10.0);
        self.world.integration_parameters.dt = 1.0 / FPS / PHYSICS_STEPS as f32;
        // The hull is ~20x heavier than a leg segment: a short joint chain under load needs
        // more solver work than rapier's default (Box2D runs 180 velocity iterations here).
        self.world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
        self.generate_terrain();
        let ground = self.world.insert_body(RigidBodyBuilder::fixed());
        let points: Vec<Vector> = self.terrain().map(|(x, y)| Vector::new(x, y)).collect();
        let terrain = ColliderBuilder::polyline(points, None)
            .friction(FRICTION)
            .collision_groups(InteractionGroups::new(Group::GROUP_1, Group::ALL, InteractionTestMode::And));
        self.terrain = Some(self.world.insert_collider(terrain, Some(ground)));

        let walker_groups = InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And);
        let init_x = TERRAIN_STEP * TERRAIN_STARTPAD as f32 / 2.0;
        let hull_pts: Vec<Vector> = HULL_POLY.iter().map(|(x, y)| Vector::new(x / SCALE, y / SCALE)).collect();
        let hull_collider = ColliderBuilder::convex_hull(&hull_pts)
            .expect("the hull polygon is convex")
            .density(5.0)
            .friction((0.1 * FRICTION).sqrt())
            .friction_combine_rule(CoefficientCombineRule::Min)
            .restitution(0.0)
            .collision_groups(walker_groups);
        // The reference creates the legs 2·|LEG_DOWN| below where the hips anchor them and lets
        // Box2D's slow position correction close the gap during reset. Rapier would close it in
        // one step and throw the walker up, so the chain starts assembled in the joint angles
        // gymnasium's reset ends in (hips 0.04 / 0.08, knees -0.14 / -0.15 rad, measured), with
        // the lower foot on the start pad.
        let (hull_x, hull_y) = (init_x, TERRAIN_HEIGHT);
        let chain = |upper_angle: f32, knee: f32| {
            let hip = Vector::new(hull_x, hull_y + LEG_DOWN);
            let (su, cu) = upper_angle.sin_cos();
            let upper_c = hip + Vector::new(su * LEG_H / 2.0, -cu * LEG_H / 2.0);
            let knee_at = hip + Vector::new(su * LEG_H, -cu * LEG_H);
            let lower_angle = upper_angle + knee;
            let (sl, cl) = lower_angle.sin_cos();
            let lower_c = knee_at + Vector::new(sl * LEG_H / 2.0, -cl * LEG_H / 2.0);
            // Lowest corner of the lower box.
            let half_w = 0.8 * LEG_W / 2.0;
            let foot = knee_at.y - cl * LEG_H - sl.abs() * half_w;
            (upper_c, lower_c, lower_angle, foot)
        };
        let poses = [chain(RESET_HIPS[0], RESET_KNEES[0]), chain(RESET_HIPS[1], RESET_KNEES[1])];
        let lift = TERRAIN_HEIGHT + 0.005 - poses.iter().map(|p| p.3).fold(f32::INFINITY, f32::min);
        let up = Vector::new(0.0, lift);
        let hull_y = hull_y + lift;
        let (hh, hc) =
            self.world.insert(RigidBodyBuilder::dynamic().translation(Vector::new(hull_x, hull_y)), hull_collider);
        let push = self.rng.random_range(-INITIAL_RANDOM..INITIAL_RANDOM);
        // Box2D's force on the first step is an impulse of F·dt.
        self.world.bodies[hh].apply_impulse(Vector::new(push / FPS, 0.0), true);
        self.legs.clear();
        self.joints.clear();
        let leg_friction = (0.2 * FRICTION).sqrt();
        for (leg, i) in [-1.0f32, 1.0].into_iter().enumerate() {
            let (upper_c, lower_c, lower_angle, _) = poses[leg];
            let upper = ColliderBuilder::cuboid(LEG_W / 2.0, LEG_H / 2.0)
                .density(1.0)
                .friction(leg_friction)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .restitution(0.0)
                .collision_groups(walker_groups);
            let (uh, uc) = self
                .world
                .insert(RigidBodyBuilder::dynamic().translation(upper_c + up).rotation(RESET_HIPS[leg]), upper);
            let hip = RevoluteJointBuilder::new()
                .local_anchor1(Vector::new(0.0, LEG_DOWN))
                .local_anchor2(Vector::new(0.0, LEG_H / 2.0))
                .limits([-0.8, 1.1])
                .motor_model(MotorModel::ForceBased)
                .motor_velocity(i, MOTOR_DAMPING)
                .motor_max_force(MOTORS_TORQUE)
                .contacts_enabled(false);
            self.joints.push(self.world.insert_impulse_joint(hh, uh, hip));
            let lower = ColliderBuilder::cuboid(0.8 * LEG_W / 2.0, LEG_H / 2.0)
                .density(1.0)
                .friction(leg_friction)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .restitution(0.0)
                .collision_groups(walker_groups);
            let (lh, lc) =
                self.world.insert(RigidBodyBuilder::dynamic().translation(lower_c + up).rotation(lower_angle), lower);
            let knee = RevoluteJointBuilder::new()
                .local_anchor1(Vector::new(0.0, -LEG_H / 2.0))
                .local_anchor2(Vector::new(0.0, LEG_H / 2.0))
                .limits([-1.6, -0.1])
                .motor_model(MotorModel::ForceBased)
                .motor_velocity(1.0, MOTOR_DAMPING)
                .motor_max_force(MOTORS_TORQUE)
                .contacts_enabled(false);
            self.legs.push(Body { handle: uh, collider: uc });
            self.joints.push(self.world.insert_impulse_joint(uh, lh, knee));
            self.legs.push(Body { handle: lh, collider: lc });
        }
        self.hull = Some(Body { handle: hh, collider: hc });
    }

    /// (angle, speed) of joint `j` (hip0, knee0, hip1, knee1): body B relative to body A.
    fn joint_state(&self, j: usize) -> (f32, f32) {
        let (a, b) = self.joint_bodies(j);
        let (ra, rb) = (&self.world.bodies[a], &self.world.bodies[b]);
        (wrap(rb.rotation().angle() - ra.rotation().angle()), rb.angvel() - ra.angvel())
    }

    fn touching_ground(&self, c: ColliderHandle) -> bool {
        let t = self.terrain.expect("built");
        self.world.narrow_phase.contact_pair(c, t).is_some_and(|p| p.has_any_active_contact())
    }

    fn set_motor(&mut self, j: usize, speed: f32, a: f32) {
        let target = if a == 0.0 { 0.0 } else { speed * a.signum() };
        if let Some(joint) = self.world.impulse_joints.get_mut(self.joints[j], true) {
            if let Some(rev) = joint.data.as_revolute_mut() {
                rev.set_motor_velocity(target, MOTOR_DAMPING);
                rev.set_motor_max_force(MOTORS_TORQUE * a.abs().clamp(0.0, 1.0));
            }
        }
    }

    fn joint_bodies(&self, j: usize) -> (RigidBodyHandle, RigidBodyHandle) {
        let hull = self.hull.as_ref().expect("built").handle;
        match j {
            0 => (hull, self.legs[0].handle),
            1 => (self.legs[0].handle, self.legs[1].handle),
            2 => (hull, self.legs[2].handle),
            _ => (self.legs[2].handle, self.legs[3].handle),
        }
    }

    fn advance(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome {
        for (j, a) in action.iter().enumerate().take(4) {
            let a = if a.is_finite() { *a } else { 0.0 };
            self.set_motor(j, if j % 2 == 0 { SPEED_HIP } else { SPEED_KNEE }, a);
        }
        let x_before = self.hull_position().0;
        for _ in 0..PHYSICS_STEPS {
            self.world.step();
        }
        let hull = self.hull.as_ref().expect("built");
        let rb = &self.world.bodies[hull.handle];
        let (pos, vel, angle, angvel) = (rb.translation(), rb.linvel(), rb.rotation().angle(), rb.angvel());
        let qp = self.world.query_pipeline_with_filter(QueryFilter::only_fixed());
        for (i, l) in self.lidar.iter_mut().enumerate() {
            let a = 1.5 * i as f32 / 10.0;
            let ray = Ray::new(pos, Vector::new(a.sin(), -a.cos()));
            *l = qp.cast_ray(&ray, LIDAR_RANGE, true).map_or(1.0, |(_, toi)| (toi / LIDAR_RANGE).clamp(0.0, 1.0));
        }
        let contact = [self.touching_ground(self.legs[1].collider), self.touching_ground(self.legs[3].collider)];
        let game_over = self.touching_ground(hull.collider);
        let (j0, j1, j2, j3) = (self.joint_state(0), self.joint_state(1), self.joint_state(2), self.joint_state(3));
        let state = [
            angle,
            2.0 * angvel / FPS,
            0.3 * vel.x * (VIEWPORT_W / SCALE) / FPS,
            0.3 * vel.y * (VIEWPORT_H / SCALE) / FPS,
            j0.0,
            j0.1 / SPEED_HIP,
            j1.0 + 1.0,
            j1.1 / SPEED_KNEE,
            if contact[0] { 1.0 } else { 0.0 },
            j2.0,
            j2.1 / SPEED_HIP,
            j3.0 + 1.0,
            j3.1 / SPEED_KNEE,
            if contact[1] { 1.0 } else { 0.0 },
        ];
        obs[..14].copy_from_slice(&state);
        obs[14..24].copy_from_slice(&self.lidar);

        let shaping = 130.0 * pos.x / SCALE - 5.0 * state[0].abs();
        let mut reward = self.prev_shaping.map_or(0.0, |p| shaping - p);
        self.prev_shaping = Some(shaping);
        let effort: f32 =
            action.iter().take(4).map(|a| if a.is_finite() { a.abs().clamp(0.0, 1.0) } else { 0.0 }).sum();
        reward -= 0.00035 * MOTORS_TORQUE * effort;
        let fell = game_over || pos.x < 0.0;
        if fell {
            reward = -100.0;
        }
        let finish = (TERRAIN_LENGTH - TERRAIN_GRASS) as f32 * TERRAIN_STEP;
        let terminated = fell || pos.x > finish;
        quantities[q::HULL_X] = pos.x;
        quantities[q::HULL_Y] = pos.y;
        quantities[q::FORWARD_VELOCITY] = vel.x;
        quantities[q::PROGRESS] = pos.x - x_before;
        quantities[q::EFFORT] = effort;
        quantities[q::FELL] = if fell { 1.0 } else { 0.0 };
        quantities[q::DISTANCE_TO_GOAL] = finish - pos.x;
        StepOutcome { reward: f64::from(reward), terminated, truncated: false }
    }
}

impl Env for BipedalWalker {
    fn descriptor(&self) -> &'static EnvDescriptor {
        &DESCRIPTOR
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.build();
        self.prev_shaping = None;
        // Like gymnasium: reset returns the observation of one step with zero torques.
        let mut q = [0.0; 7];
        self.advance(&[0.0; 4], obs, &mut q);
        self.steps = 0;
        self.episode_return = 0.0;
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome {
        let mut out = self.advance(action, obs, quantities);
        self.steps += 1;
        self.episode_return += out.reward;
        out.truncated = self.steps >= MAX_STEPS && !out.terminated;
        out
    }

    fn fitness(&self) -> f64 {
        self.episode_return
    }

    fn elapsed_steps(&self) -> u32 {
        self.steps
    }

    fn render(&self, f: &mut Frame) {
        let (hx, _) = self.hull_position();
        let x0 = hx - VIEWPORT_W / SCALE / 5.0;
        f.clear([215, 215, 255]);
        f.view(x0, x0 + VIEWPORT_W / SCALE, 0.0, VIEWPORT_H / SCALE);
        let pts: Vec<(f32, f32)> = self.terrain().collect();
        for w in pts.windows(2) {
            f.polygon(&[w[0], w[1], (w[1].0, 0.0), (w[0].0, 0.0)], [102, 153, 76]);
            f.line(w[0], w[1], 0.05, [76, 230, 76]);
        }
        let flag = (TERRAIN_LENGTH - TERRAIN_GRASS) as f32 * TERRAIN_STEP;
        f.line((flag, TERRAIN_HEIGHT), (flag, TERRAIN_HEIGHT + 1.5), 0.05, [0, 0, 0]);
        let hull = &self.world.bodies[self.hull.as_ref().expect("reset first").handle];
        let (p, r) = (hull.translation(), hull.rotation().angle());
        for (i, l) in self.lidar.iter().enumerate() {
            let a = 1.5 * i as f32 / 10.0;
            let d = l * LIDAR_RANGE;
            f.line((p.x, p.y), (p.x + a.sin() * d, p.y - a.cos() * d), 0.02, [255, 80, 80]);
        }
        for (k, leg) in self.legs.iter().enumerate() {
            let b = &self.world.bodies[leg.handle];
            let (t, a) = (b.translation(), b.rotation().angle());
            let w = if k % 2 == 0 { LEG_W } else { 0.8 * LEG_W };
            let shade = if k < 2 { [128, 51, 102] } else { [178, 101, 152] };
            f.rect(t.x, t.y, w, LEG_H, a, shade);
        }
        let (s, c) = r.sin_cos();
        let poly: Vec<(f32, f32)> = HULL_POLY
            .iter()
            .map(|(x, y)| (x / SCALE, y / SCALE))
            .map(|(x, y)| (p.x + x * c - y * s, p.y + x * s + y * c))
            .collect();
        f.polygon(&poly, [127, 51, 229]);
    }
}

/// gymnasium's scripted walker (`BipedalWalkerHeuristics`): a three-state gait machine with
/// PD targets for hips and knees, a hull-levelling term and vertical damping.
#[derive(Debug, Clone)]
pub struct Heuristic {
    state: u8,
    moving_leg: usize,
    supporting_knee_angle: f32,
}

impl Default for Heuristic {
    fn default() -> Self {
        Heuristic { state: Self::STAY_ON_ONE_LEG, moving_leg: 0, supporting_knee_angle: Self::SUPPORT_KNEE_ANGLE }
    }
}

impl Heuristic {
    const STAY_ON_ONE_LEG: u8 = 1;
    const PUT_OTHER_DOWN: u8 = 2;
    const PUSH_OFF: u8 = 3;
    const SPEED: f32 = 0.29;
    const SUPPORT_KNEE_ANGLE: f32 = 0.1;

    /// The action for observation `s`.
    pub fn act(&mut self, s: &[f32]) -> [f32; 4] {
        let supporting_leg = 1 - self.moving_leg;
        let moving_base = 4 + 5 * self.moving_leg;
        let supporting_base = 4 + 5 * supporting_leg;
        let mut hip_targ: [Option<f32>; 2] = [None, None];
        let mut knee_targ: [Option<f32>; 2] = [None, None];
        if self.state == Self::STAY_ON_ONE_LEG {
            hip_targ[self.moving_leg] = Some(1.1);
            knee_targ[self.moving_leg] = Some(-0.6);
            self.supporting_knee_angle += 0.03;
            if s[2] > Self::SPEED {
                self.supporting_knee_angle += 0.03;
            }
            self.supporting_knee_angle = self.supporting_knee_angle.min(Self::SUPPORT_KNEE_ANGLE);
            knee_targ[supporting_leg] = Some(self.supporting_knee_angle);
            if s[supporting_base] < 0.10 {
                self.state = Self::PUT_OTHER_DOWN;
            }
        }
        if self.state == Self::PUT_OTHER_DOWN {
            hip_targ[self.moving_leg] = Some(0.1);
            knee_targ[self.moving_leg] = Some(Self::SUPPORT_KNEE_ANGLE);
            knee_targ[supporting_leg] = Some(self.supporting_knee_angle);
            if s[moving_base + 4] != 0.0 {
                self.state = Self::PUSH_OFF;
                self.supporting_knee_angle = s[moving_base + 2].min(Self::SUPPORT_KNEE_ANGLE);
            }
        }
        if self.state == Self::PUSH_OFF {
            knee_targ[self.moving_leg] = Some(self.supporting_knee_angle);
            knee_targ[supporting_leg] = Some(1.0);
            if s[supporting_base + 2] > 0.88 || s[2] > 1.2 * Self::SPEED {
                self.state = Self::STAY_ON_ONE_LEG;
                self.moving_leg = 1 - self.moving_leg;
            }
        }
        // The reference tests targets for truthiness, so a target of exactly 0 counts as none.
        let on = |t: Option<f32>| t.filter(|v| *v != 0.0);
        let mut hip_todo = [0.0f32; 2];
        let mut knee_todo = [0.0f32; 2];
        if let Some(t) = on(hip_targ[0]) {
            hip_todo[0] = 0.9 * (t - s[4]) - 0.25 * s[5];
        }
        if let Some(t) = on(hip_targ[1]) {
            hip_todo[1] = 0.9 * (t - s[9]) - 0.25 * s[10];
        }
        if let Some(t) = on(knee_targ[0]) {
            knee_todo[0] = 4.0 * (t - s[6]) - 0.25 * s[7];
        }
        if let Some(t) = on(knee_targ[1]) {
            knee_todo[1] = 4.0 * (t - s[11]) - 0.25 * s[12];
        }
        for h in &mut hip_todo {
            *h -= 0.9 * (0.0 - s[0]) - 1.5 * s[1];
        }
        for k in &mut knee_todo {
            *k -= 15.0 * s[3];
        }
        [hip_todo[0], knee_todo[0], hip_todo[1], knee_todo[1]].map(|a| (0.5 * a).clamp(-1.0, 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The velocity motor keeps Box2D's semantics over one env step: capped, it delivers
    /// exactly the torque cap; uncapped, it reaches the target speed.
    #[test]
    fn the_joint_motor_behaves_like_box2d() {
        let spin = |target: f32, cap: f32| {
            let mut w = PhysicsWorld::new();
            w.gravity = Vector::new(0.0, 0.0);
            w.integration_parameters.dt = 1.0 / FPS / PHYSICS_STEPS as f32;
            w.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
            let (h, _) = w.insert(RigidBodyBuilder::fixed(), ColliderBuilder::cuboid(0.5, 0.1));
            let (l, _) = w.insert(
                RigidBodyBuilder::dynamic().translation(Vector::new(0.0, -LEG_H / 2.0)),
                ColliderBuilder::cuboid(LEG_W / 2.0, LEG_H / 2.0).density(1.0),
            );
            let j = RevoluteJointBuilder::new()
                .local_anchor1(Vector::new(0.0, 0.0))
                .local_anchor2(Vector::new(0.0, LEG_H / 2.0))
                .contacts_enabled(false)
                .motor_model(MotorModel::ForceBased)
                .motor_velocity(target, MOTOR_DAMPING)
                .motor_max_force(cap);
            w.insert_impulse_joint(h, l, j);
            for _ in 0..PHYSICS_STEPS {
                w.step();
            }
            (w.bodies[l].angvel(), w.bodies[l].mass())
        };
        let (omega, m) = spin(4.0, 1.0);
        // Inertia about the hinge: box about its centre plus m·(h/2)².
        let inertia = m * (LEG_W * LEG_W + LEG_H * LEG_H) / 12.0 + m * (LEG_H / 2.0).powi(2);
        assert!((omega - 1.0 / FPS / inertia).abs() < 0.01 * omega, "{omega}");
        assert!((spin(4.0, 100.0).0 - 4.0).abs() < 0.01);
        assert!((spin(-0.1, 100.0).0 + 0.1).abs() < 0.001);
    }
}
