//! Ant-v5 on rapier3d: gymnasium's MuJoCo ant (`ant.xml`) rebuilt body by body.
//!
//! Same as the reference: a torso sphere (r 0.25) with four legs, each an aux capsule rigidly
//! on the torso, a hip body (capsule of 0.2·√2 m) on a hinge about z (±30°) and an ankle body
//! (capsule of 0.4·√2 m) on a hinge about the leg's horizontal normal (30–70° or −70–−30°), all
//! capsules of radius 0.08, masses from the geometry at density 5, joint damping 1, actuators
//! of gear 150 on controls clipped to [−1, 1] in the reference's order (hip 4, ankle 4, hip 1, …),
//! an env step of 0.05 s (the reference's timestep 0.01 × frame skip 5), friction 1, walker parts that collide only with
//! the floor, reset noise (uniform ±0.1 on positions, normal 0.1 on velocities) around the
//! model's rest pose (torso at z 0.75, joints at 0), the 105-value observation (qpos without
//! x/y: 13, qvel: 14, external contact wrench of the 13 bodies × 6), the reward (healthy 1 +
//! forward velocity − 0.5·Σa² − 5e-4·Σ clip(wrench, −1, 1)²), termination when the torso's z
//! leaves [0.2, 1.0], 1000 steps.
//!
//! Deviations (rapier is not MuJoCo):
//! - Integration: MuJoCo takes 5 RK4 steps of 0.01 s per env step; here 2 rapier steps of
//!   0.025 s with one solver iteration each (5 × 0.01 s with 4 iterations ran at 1 850 steps/s,
//!   half MuJoCo's rate; this runs at 14 000). The validation trot below travels as far as on
//!   MuJoCo (24.3–24.7 m against 24.3–24.8 m in 1000 steps; 5 × 0.01 s gave 27–32 m).
//! - The legs are one rapier multibody (generalised coordinates like MuJoCo's) with MuJoCo's
//!   armature (1) and damping (1) per joint DoF; rapier integrates it with its own solver
//!   (MuJoCo: RK4). The actuators are joint motors whose force cap is the wanted torque and whose
//!   target speed is unreachable, so they act as pure torque sources like MuJoCo's `motor`.
//! - Contacts are rapier's (rigid, friction 1, no torsional or rolling friction); MuJoCo's are
//!   soft with `condim` 3 and margin 0.01.
//! - The contact wrench of a body is (torque about the body's centre of mass, force) of its
//!   floor contacts at the last substep, from rapier's normal impulses; MuJoCo's `cfrc_ext` is
//!   expressed about the subtree centre of mass and includes friction. Only the clipped values
//!   enter the reward, and contact forces are normally far above the clip, so the cost term is
//!   similar.
//! - The random generator is ChaCha8, not numpy's: noise has the reference's distribution, not
//!   its values.
//!
//! Validation against gymnasium 1.2 + MuJoCo 3 (installed in a venv on the same machine):
//! random play ends after 43–170 steps with returns −95 to −4 on the reference (seeds 0–9) and
//! after 50–1000 steps with returns −342 to −14 here (the rapier ant survives 1000 random steps
//! more often); a PD trot (tests/ant.rs) walks 24.3–24.7 m here and 24.3–24.8 m (seed 2: 10.3)
//! there; the reference runs 3 676 random steps per CPU-second here, this port 14 000 (3.8x).

use std::sync::LazyLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rapier3d::prelude::*;

use crate::env::{Env, StepOutcome};
use crate::render::Frame;
use dycot_interface::{ActionSpace, EnvDescriptor, Field, SuccessCriterion};

/// The reference's timestep and frame skip: one env step lasts 0.05 s.
const TIMESTEP: f32 = 0.01;
const FRAME_SKIP: u32 = 5;
const DT: f32 = TIMESTEP * FRAME_SKIP as f32;
/// Rapier steps per env step (of DT / 2 = 0.025 s each).
const PHYSICS_STEPS: u32 = 2;
/// Solver iterations per rapier step.
const SOLVER_ITERATIONS: usize = 1;
const GEAR: f32 = 150.0;
const JOINT_DAMPING: f32 = 1.0;
const ARMATURE: f32 = 1.0;
const DENSITY: f32 = 5.0;
const RADIUS: f32 = 0.08;
const TORSO_RADIUS: f32 = 0.25;
const TORSO_Z: f32 = 0.75;
const HEALTHY_Z: (f32, f32) = (0.2, 1.0);
const RESET_NOISE: f32 = 0.1;
const MAX_STEPS: u32 = 1000;
const CTRL_COST: f32 = 0.5;
const CONTACT_COST: f32 = 5e-4;
/// Motor target speed no joint reaches, so the motor's force cap is the torque applied.
const UNREACHABLE_SPEED: f32 = 1.0e4;
/// Damping of the force-based motors (large: the cap always binds).
const MOTOR_DAMPING: f32 = 1.0e4;

/// An (x, y) pair, or a (low, high) range.
type Pair = (f32, f32);

/// The four legs: planar direction, ankle axis, ankle range (degrees).
const LEGS: [(Pair, Pair, Pair); 4] = [
    ((1.0, 1.0), (-1.0, 1.0), (30.0, 70.0)),
    ((-1.0, 1.0), (1.0, 1.0), (-70.0, -30.0)),
    ((-1.0, -1.0), (-1.0, 1.0), (-70.0, -30.0)),
    ((1.0, -1.0), (1.0, 1.0), (30.0, 70.0)),
];

/// The reference's actuator order as (leg, joint) with joint 0 = hip, 1 = ankle.
const ACTUATORS: [(usize, usize); 8] = [(3, 0), (3, 1), (0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)];

macro_rules! obs_fields {
    ($($leg:literal),*) => {
        [
            Field::unbounded("torso_z", "height of the torso centre above the floor (healthy between 0.2 and 1.0)", "m"),
            Field::bounded("torso_qw", "torso orientation quaternion, w", "-", -1.0, 1.0),
            Field::bounded("torso_qx", "torso orientation quaternion, x", "-", -1.0, 1.0),
            Field::bounded("torso_qy", "torso orientation quaternion, y", "-", -1.0, 1.0),
            Field::bounded("torso_qz", "torso orientation quaternion, z", "-", -1.0, 1.0),
            $(
                Field::bounded(concat!("hip", $leg, "_angle"), concat!("hip angle of leg ", $leg, " about the vertical"), "rad", -0.52, 0.52),
                Field::bounded(concat!("ankle", $leg, "_angle"), concat!("ankle angle of leg ", $leg), "rad", -1.22, 1.22),
            )*
            Field::unbounded("torso_vx", "torso velocity along x, the forward direction", "m/s"),
            Field::unbounded("torso_vy", "torso velocity along y", "m/s"),
            Field::unbounded("torso_vz", "torso vertical velocity", "m/s"),
            Field::unbounded("torso_wx", "torso angular velocity about its own x axis", "rad/s"),
            Field::unbounded("torso_wy", "torso angular velocity about its own y axis", "rad/s"),
            Field::unbounded("torso_wz", "torso angular velocity about its own z axis", "rad/s"),
            $(
                Field::unbounded(concat!("hip", $leg, "_speed"), concat!("hip angular velocity of leg ", $leg), "rad/s"),
                Field::unbounded(concat!("ankle", $leg, "_speed"), concat!("ankle angular velocity of leg ", $leg), "rad/s"),
            )*
        ]
    };
}

/// The observation: 27 named state values, then the 78 contact-wrench values.
fn observation() -> Vec<Field> {
    let contact =
        "external contact wrench on one body: torque about its centre of mass (x, y, z), then force (x, y, z); mostly 0 off the floor";
    let mut all: Vec<Field> = obs_fields!("1", "2", "3", "4").into();
    all.extend(CONTACT_NAMES.iter().map(|name| Field::unbounded(*name, contact, "N*m or N")));
    all
}

macro_rules! wrench_names {
    ($($body:literal),*) => {
        [$(concat!($body, "_contact_tx"), concat!($body, "_contact_ty"), concat!($body, "_contact_tz"), concat!($body, "_contact_fx"), concat!($body, "_contact_fy"), concat!($body, "_contact_fz")),*]
    };
}

const CONTACT_NAMES: [&str; 78] = wrench_names!(
    "torso",
    "leg1_root",
    "leg1_thigh",
    "leg1_shin",
    "leg2_root",
    "leg2_thigh",
    "leg2_shin",
    "leg3_root",
    "leg3_thigh",
    "leg3_shin",
    "leg4_root",
    "leg4_thigh",
    "leg4_shin"
);

fn actions() -> Vec<Field> {
    vec![
        Field::bounded("hip4", "torque of the hip of leg 4 (share of 150 N*m)", "-", -1.0, 1.0),
        Field::bounded("ankle4", "torque of the ankle of leg 4", "-", -1.0, 1.0),
        Field::bounded("hip1", "torque of the hip of leg 1", "-", -1.0, 1.0),
        Field::bounded("ankle1", "torque of the ankle of leg 1", "-", -1.0, 1.0),
        Field::bounded("hip2", "torque of the hip of leg 2", "-", -1.0, 1.0),
        Field::bounded("ankle2", "torque of the ankle of leg 2", "-", -1.0, 1.0),
        Field::bounded("hip3", "torque of the hip of leg 3", "-", -1.0, 1.0),
        Field::bounded("ankle3", "torque of the ankle of leg 3", "-", -1.0, 1.0),
    ]
}

/// Indices of the per-step quantities.
pub mod q {
    /// Forward (x) velocity of the torso over the step.
    pub const X_VELOCITY: usize = 0;
    /// Sideways (y) velocity.
    pub const Y_VELOCITY: usize = 1;
    /// Torso x position.
    pub const X_POSITION: usize = 2;
    /// Torso height.
    pub const TORSO_HEIGHT: usize = 3;
    /// z component of the torso's up axis.
    pub const UPRIGHTNESS: usize = 4;
    /// 0.5·Σa².
    pub const CTRL_COST: usize = 5;
    /// 5e-4·Σ clip(wrench)².
    pub const CONTACT_COST: usize = 6;
    /// 1 while the torso height is in the healthy range.
    pub const HEALTHY: usize = 7;
    /// Distance of the torso from the start, in the floor plane.
    pub const DISTANCE_FROM_ORIGIN: usize = 8;
}

fn quantities() -> Vec<Field> {
    vec![
        Field::unbounded("x_velocity", "forward velocity of the torso over this step (the main reward term)", "m/s"),
        Field::unbounded("y_velocity", "sideways velocity of the torso over this step", "m/s"),
        Field::unbounded("x_position", "torso x position (the ant starts near 0)", "m"),
        Field::bounded(
            "torso_height",
            "torso height above the floor; the episode ends outside [0.2, 1.0]",
            "m",
            0.0,
            2.0,
        ),
        Field::bounded(
            "uprightness",
            "z component of the torso's up axis: 1 upright, 0 on its side, -1 upside down",
            "-",
            -1.0,
            1.0,
        ),
        Field::bounded("ctrl_cost", "0.5 * sum of squared actions this step", "-", 0.0, 4.0),
        Field::unbounded("contact_cost", "5e-4 * sum of squared clipped contact wrenches this step", "-"),
        Field::bounded("healthy", "1 while the torso height is within [0.2, 1.0]", "flag", 0.0, 1.0),
        Field::unbounded("distance_from_origin", "horizontal distance of the torso from where it started", "m"),
    ]
}

/// The Ant descriptor.
pub static DESCRIPTOR: LazyLock<EnvDescriptor> = LazyLock::new(|| EnvDescriptor {
    id: "ant".into(),
    reference: "gymnasium Ant-v5 (MuJoCo, ant.xml); here on rapier3d".into(),
    task: "A four-legged robot (a ball torso with four two-jointed legs: a hip turning about the \
           vertical and an ankle lifting the shin) must walk forward along +x as fast as \
           possible for 1000 steps (50 s) while keeping its torso between 0.2 and 1.0 m above \
           the floor; falling out of that range ends the episode. Actions are eight joint \
           torques in [-1, 1]. Observations are the torso height, orientation and velocities, \
           the joint angles and speeds, and the contact forces on every body."
        .into(),
    observation: observation(),
    action: ActionSpace::Continuous { dims: actions() },
    quantities: quantities(),
    max_episode_steps: MAX_STEPS,
    fitness:
        "the built-in return of the episode (healthy bonus + forward velocity - control and contact costs, summed)"
            .into(),
    success: SuccessCriterion {
        description: "the episode's built-in return reaches 3000 (steady walking for the full 1000 steps)".into(),
        fitness_threshold: 3000.0,
    },
    fitness_key: None,
    builtin_reward: "1 (while healthy) + x velocity - 0.5 * sum(a^2) - 5e-4 * sum(clip(contact wrench, -1, 1)^2)"
        .into(),
});

/// One leg's bodies and joints.
struct Leg {
    hip_body: RigidBodyHandle,
    ankle_body: RigidBodyHandle,
    /// The hip and ankle joints of the multibody.
    joints: [MultibodyJointHandle; 2],
}

/// Ant-v5 on rapier3d.
pub struct Ant {
    world: PhysicsWorld,
    rng: ChaCha8Rng,
    torso: Option<RigidBodyHandle>,
    legs: Vec<Leg>,
    /// Collider → body index of the reference's 13 bodies.
    body_of: Vec<(ColliderHandle, usize)>,
    floor: Option<ColliderHandle>,
    wrench: [f32; 78],
    start_xy: (f32, f32),
    steps: u32,
    episode_return: f64,
}

impl Default for Ant {
    fn default() -> Self {
        Self::new()
    }
}

fn unit(x: f32, y: f32, z: f32) -> Vector {
    Vector::new(x, y, z).normalize()
}

impl Ant {
    /// An ant whose generator is seeded with 0 until the first seeded reset.
    pub fn new() -> Self {
        Ant {
            world: PhysicsWorld::new(),
            rng: ChaCha8Rng::seed_from_u64(0),
            torso: None,
            legs: Vec::new(),
            body_of: Vec::new(),
            floor: None,
            wrench: [0.0; 78],
            start_xy: (0.0, 0.0),
            steps: 0,
            episode_return: 0.0,
        }
    }

    fn capsule(a: Vector, b: Vector) -> ColliderBuilder {
        ColliderBuilder::capsule_from_endpoints(a, b, RADIUS)
            .density(DENSITY)
            .friction(1.0)
            .collision_groups(InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And))
    }

    /// Builds the model in the pose `qpos` (x, y, z, quaternion w x y z, 8 joint angles in tree
    /// order) with velocities `qvel` (linear 3 world, angular 3 local, 8 joint speeds).
    fn build(&mut self, qpos: &[f32; 15], qvel: &[f32; 14]) {
        self.world = PhysicsWorld::new();
        self.world.gravity = Vector::new(0.0, 0.0, -9.81);
        self.world.integration_parameters.dt = DT / PHYSICS_STEPS as f32;
        self.world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
        let floor = self.world.insert_body(RigidBodyBuilder::fixed());
        // MuJoCo's floor is a 40 m plane; a slab 200 m across stands in for it.
        let ground = ColliderBuilder::cuboid(100.0, 100.0, 0.5)
            .translation(Vector::new(0.0, 0.0, -0.5))
            .friction(1.0)
            .collision_groups(InteractionGroups::new(Group::GROUP_1, Group::ALL, InteractionTestMode::And));
        self.floor = Some(self.world.insert_collider(ground, Some(floor)));
        self.body_of.clear();
        self.legs.clear();

        let rot = glam_quat(qpos[3], qpos[4], qpos[5], qpos[6]);
        let pos = Vector::new(qpos[0], qpos[1], qpos[2]);
        let torso = self.world.insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(pos, rot)));
        let c = self.world.insert_collider(
            ColliderBuilder::ball(TORSO_RADIUS)
                .density(DENSITY)
                .friction(1.0)
                .collision_groups(InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And)),
            Some(torso),
        );
        self.body_of.push((c, 0));
        for (k, ((dx, dy), (ax, ay), (lo, hi))) in LEGS.iter().enumerate() {
            let d = Vector::new(*dx, *dy, 0.0);
            let root = self.world.insert_collider(Self::capsule(Vector::ZERO, 0.2 * d), Some(torso));
            self.body_of.push((root, 1 + 3 * k));
            // Bodies at the rest pose; the joint angles are set in generalised coordinates below.
            let hip_pos = pos + rot * (0.2 * d);
            let hip = self.world.insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(hip_pos, rot)));
            let hc = self.world.insert_collider(Self::capsule(Vector::ZERO, 0.2 * d), Some(hip));
            self.body_of.push((hc, 2 + 3 * k));
            let ankle = self
                .world
                .insert_body(RigidBodyBuilder::dynamic().pose(Pose::from_parts(hip_pos + rot * (0.2 * d), rot)));
            let ac = self.world.insert_collider(Self::capsule(Vector::ZERO, 0.4 * d), Some(ankle));
            self.body_of.push((ac, 3 + 3 * k));
            let motor = |b: RevoluteJointBuilder| {
                b.motor_model(MotorModel::ForceBased)
                    .motor_velocity(0.0, MOTOR_DAMPING)
                    .motor_max_force(0.0)
                    .contacts_enabled(false)
            };
            let hip_joint = motor(
                RevoluteJointBuilder::new(Vector::Z)
                    .local_anchor1(0.2 * d)
                    .local_anchor2(Vector::ZERO)
                    .limits([-30f32.to_radians(), 30f32.to_radians()]),
            );
            let hj = self.world.insert_multibody_joint(torso, hip, hip_joint).expect("a tree");
            let ankle_joint = motor(
                RevoluteJointBuilder::new(unit(*ax, *ay, 0.0))
                    .local_anchor1(0.2 * d)
                    .local_anchor2(Vector::ZERO)
                    .limits([lo.to_radians(), hi.to_radians()]),
            );
            let aj = self.world.insert_multibody_joint(hip, ankle, ankle_joint).expect("a tree");
            self.legs.push(Leg { hip_body: hip, ankle_body: ankle, joints: [hj, aj] });
        }
        self.torso = Some(torso);
        // Armature, damping, initial joint angles and velocities, in generalised coordinates.
        let handles: Vec<[MultibodyJointHandle; 2]> = self.legs.iter().map(|l| l.joints).collect();
        let (mb, _) = self.world.multibody_joints.get_mut(handles[0][0]).expect("inserted");
        let n = mb.ndofs();
        let mut disp = vec![0.0; n];
        let mut links = Vec::new();
        for (k, js) in handles.iter().enumerate() {
            for (j, h) in js.iter().enumerate() {
                let (_, link) = self.world.multibody_joints.get(*h).expect("inserted");
                links.push((k, j, link));
            }
        }
        let (mb, _) = self.world.multibody_joints.get_mut(handles[0][0]).expect("inserted");
        let mut dofs = Vec::new();
        for (k, j, link) in links {
            let dof = mb.link(link).expect("link").assembly_id();
            mb.armature_mut()[dof] = ARMATURE;
            mb.damping_mut()[dof] = JOINT_DAMPING;
            disp[dof] = qpos[7 + 2 * k + j];
            dofs.push((dof, qvel[6 + 2 * k + j]));
        }
        mb.apply_displacements(&disp);
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
        let root_w = rot * Vector::new(qvel[3], qvel[4], qvel[5]);
        let mut v = mb.generalized_velocity_mut();
        for (i, x) in [qvel[0], qvel[1], qvel[2], root_w.x, root_w.y, root_w.z].into_iter().enumerate() {
            v[i] = x;
        }
        for (dof, w) in dofs {
            v[dof] = w;
        }
    }

    fn torso(&self) -> &RigidBody {
        &self.world.bodies[self.torso.expect("reset first")]
    }

    /// (angle, speed) of joint `j` (0 hip, 1 ankle) of leg `k`, from the multibody's
    /// generalised coordinates.
    fn joint(&self, k: usize, j: usize) -> (f32, f32) {
        let (mb, link) = self.world.multibody_joints.get(self.legs[k].joints[j]).expect("inserted");
        let l = mb.link(link).expect("link");
        (l.joint().coords()[3], mb.joint_velocity(l)[0])
    }

    /// The actuators: gear 150 on the clipped controls, as a motor that always saturates (a
    /// velocity target it cannot reach, its force capped at the torque wanted).
    fn set_actuators(&mut self, ctrl: &[f32; 8]) {
        for (i, (k, j)) in ACTUATORS.iter().enumerate() {
            let tau = GEAR * ctrl[i];
            let handle = self.legs[*k].joints[*j];
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(handle) {
                if let Some(l) = mb.link_mut(link) {
                    l.joint.data.set_motor_velocity(JointAxis::AngX, UNREACHABLE_SPEED * tau.signum(), MOTOR_DAMPING);
                    l.joint.data.set_motor_max_force(JointAxis::AngX, tau.abs());
                }
            }
        }
    }

    /// The floor-contact wrench of every reference body at the last substep.
    fn contact_wrench(&mut self) {
        self.wrench = [0.0; 78];
        let floor = self.floor.expect("built");
        for (c, b) in &self.body_of {
            let Some(pair) = self.world.narrow_phase.contact_pair(*c, floor) else { continue };
            if !pair.has_any_active_contact() {
                continue;
            }
            let sign = if pair.collider1 == *c { -1.0 } else { 1.0 };
            let force = pair.total_impulse() * (sign / self.world.integration_parameters.dt);
            let pose1 = *self.world.colliders[pair.collider1].position();
            let points: Vec<Vector> = pair
                .manifolds()
                .iter()
                .flat_map(|m| m.points.iter().map(move |p| pose1.transform_point(p.local_p1)))
                .collect();
            let body = self.world.colliders[*c].parent().expect("attached");
            let com = self.world.bodies[body].center_of_mass();
            let at = if points.is_empty() { com } else { points.iter().copied().sum::<Vector>() / points.len() as f32 };
            let torque = (at - com).cross(force);
            for (i, v) in [torque.x, torque.y, torque.z, force.x, force.y, force.z].into_iter().enumerate() {
                self.wrench[6 * b + i] += v;
            }
        }
    }

    fn observe(&self, obs: &mut [f32]) {
        let t = self.torso();
        let (p, r) = (t.translation(), *t.rotation());
        obs[0] = p.z;
        obs[1..5].copy_from_slice(&[r.w, r.x, r.y, r.z]);
        for k in 0..4 {
            obs[5 + 2 * k] = self.joint(k, 0).0;
            obs[6 + 2 * k] = self.joint(k, 1).0;
        }
        let (v, w) = (t.linvel(), r.inverse() * t.angvel());
        obs[13..19].copy_from_slice(&[v.x, v.y, v.z, w.x, w.y, w.z]);
        for k in 0..4 {
            obs[19 + 2 * k] = self.joint(k, 0).1;
            obs[20 + 2 * k] = self.joint(k, 1).1;
        }
        obs[27..105].copy_from_slice(&self.wrench);
    }

    /// Torso position (x, y, z).
    pub fn torso_position(&self) -> (f32, f32, f32) {
        let p = self.torso().translation();
        (p.x, p.y, p.z)
    }
}

fn glam_quat(w: f32, x: f32, y: f32, z: f32) -> Rotation {
    let q = Rotation::from_xyzw(x, y, z, w);
    if q.length() > 1e-6 {
        q.normalize()
    } else {
        Rotation::IDENTITY
    }
}

impl Env for Ant {
    fn descriptor(&self) -> &'static EnvDescriptor {
        &DESCRIPTOR
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let mut qpos = [0.0f32; 15];
        qpos[2] = TORSO_Z;
        qpos[3] = 1.0;
        for v in &mut qpos {
            *v += self.rng.random_range(-RESET_NOISE..RESET_NOISE);
        }
        let mut qvel = [0.0f32; 14];
        for v in &mut qvel {
            let n: f32 = StandardNormal.sample(&mut self.rng);
            *v = RESET_NOISE * n;
        }
        self.build(&qpos, &qvel);
        self.start_xy = (qpos[0], qpos[1]);
        self.wrench = [0.0; 78];
        self.steps = 0;
        self.episode_return = 0.0;
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32], quantities: &mut [f32]) -> StepOutcome {
        let mut ctrl = [0.0f32; 8];
        for (c, a) in ctrl.iter_mut().zip(action) {
            *c = if a.is_finite() { a.clamp(-1.0, 1.0) } else { 0.0 };
        }
        let before = self.torso().translation();
        self.set_actuators(&ctrl);
        for _ in 0..PHYSICS_STEPS {
            self.world.step();
        }
        self.contact_wrench();
        self.observe(obs);
        let t = self.torso();
        let after = t.translation();
        let up = (*t.rotation() * Vector::Z).z;
        let (vx, vy) = ((after.x - before.x) / DT, (after.y - before.y) / DT);
        let finite = obs.iter().all(|v| v.is_finite());
        let healthy = finite && (HEALTHY_Z.0..=HEALTHY_Z.1).contains(&after.z);
        let ctrl_cost = CTRL_COST * action.iter().map(|a| if a.is_finite() { a * a } else { 0.0 }).sum::<f32>();
        let contact_cost = CONTACT_COST * self.wrench.iter().map(|w| w.clamp(-1.0, 1.0).powi(2)).sum::<f32>();
        let reward = vx + if healthy { 1.0 } else { 0.0 } - ctrl_cost - contact_cost;
        quantities[q::X_VELOCITY] = vx;
        quantities[q::Y_VELOCITY] = vy;
        quantities[q::X_POSITION] = after.x;
        quantities[q::TORSO_HEIGHT] = after.z;
        quantities[q::UPRIGHTNESS] = up;
        quantities[q::CTRL_COST] = ctrl_cost;
        quantities[q::CONTACT_COST] = contact_cost;
        quantities[q::HEALTHY] = if healthy { 1.0 } else { 0.0 };
        quantities[q::DISTANCE_FROM_ORIGIN] =
            ((after.x - self.start_xy.0).powi(2) + (after.y - self.start_xy.1).powi(2)).sqrt();
        if !finite {
            obs.iter_mut().for_each(|v| *v = if v.is_finite() { *v } else { 0.0 });
        }
        self.steps += 1;
        let reward = f64::from(reward);
        self.episode_return += reward;
        StepOutcome { reward, terminated: !healthy, truncated: self.steps >= MAX_STEPS && healthy }
    }

    fn fitness(&self) -> f64 {
        self.episode_return
    }

    fn elapsed_steps(&self) -> u32 {
        self.steps
    }

    /// A side view (x forward, z up) following the torso, with the floor and a shadow.
    fn render(&self, f: &mut Frame) {
        let (x, _, _) = self.torso_position();
        f.clear([235, 240, 250]);
        f.view(x - 2.0, x + 2.0, -0.4, 1.8);
        f.polygon(&[(x - 3.0, 0.0), (x + 3.0, 0.0), (x + 3.0, -1.0), (x - 3.0, -1.0)], [200, 215, 200]);
        let mut mark = (x - 3.0).floor();
        while mark < x + 3.0 {
            f.line((mark, 0.0), (mark, -0.05), 0.01, [90, 110, 90]);
            mark += 0.5;
        }
        // Shins behind (y > 0 drawn darker), capsules as thick lines between their ends.
        for (k, leg) in self.legs.iter().enumerate() {
            let (dx, dy) = LEGS[k].0;
            let d = Vector::new(dx, dy, 0.0);
            for (body, len) in [(leg.hip_body, 0.2), (leg.ankle_body, 0.4)] {
                let b = &self.world.bodies[body];
                let a = b.translation();
                let e = a + *b.rotation() * (len * d);
                let shade = if dy > 0.0 { [150, 110, 70] } else { [205, 155, 100] };
                f.line((a.x, a.z), (e.x, e.z), 2.0 * RADIUS, shade);
            }
        }
        let t = self.torso().translation();
        f.circle(t.x, t.z, TORSO_RADIUS, [205, 155, 100]);
    }
}
