//! The physical world: a rapier3d scene, a free-flying end effector with a two-finger gripper
//! driven by a Cartesian impedance controller, and a wrist force-torque sensor computed from the
//! contact impulses on the gripper. Nothing here is teleported once a scene is reset: the
//! controller pushes the hand with bounded forces, so contact can stop it.

use miles::robot::{Gripper, RobotState, Workspace, Wrench};
use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{Cuboid, from_rpose, from_rvec, to_rpose, to_rvec};

/// Physics step, seconds.
pub const DT: f64 = 1.0 / 240.0;

/// Collision group of the robot's own colliders (so that scene queries can skip them).
pub const ROBOT_GROUP: Group = Group::GROUP_2;

/// How a surface looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub color: [f32; 3],
    pub texture: Texture,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Texture {
    Plain,
    /// Value noise of the given spatial frequency (1/m) and amplitude.
    Noise {
        freq: f32,
        amp: f32,
    },
    /// Checkerboard of the given cell size (m) and contrast.
    Checker {
        cell: f32,
        amp: f32,
    },
    /// Stripes along local x (wood grain), frequency (1/m) and amplitude.
    Grain {
        freq: f32,
        amp: f32,
    },
}

impl Material {
    pub const fn plain(r: f32, g: f32, b: f32) -> Self {
        Self {
            color: [r, g, b],
            texture: Texture::Plain,
        }
    }
    pub const fn noisy(r: f32, g: f32, b: f32, freq: f32, amp: f32) -> Self {
        Self {
            color: [r, g, b],
            texture: Texture::Noise { freq, amp },
        }
    }
}

/// What an object is for; decides how ground truth treats it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    /// Part of the static scene (table, fixtures).
    Fixture,
    /// What the task manipulates (tools, parts, lids, rotors).
    Task,
    /// A light object that must not be knocked over: moving it is a disturbance.
    Fragile,
    /// An unseen object placed for the distractor variation.
    Distractor,
}

/// A named body of the scene.
#[derive(Debug, Clone)]
pub struct SceneObject {
    pub name: String,
    pub role: Role,
    pub body: RigidBodyHandle,
    /// Pose after the post-reset settling, for disturbance checks.
    pub rest_pose: Pose,
}

/// Gains, limits and geometry of the simulated arm.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RobotConfig {
    pub workspace: Workspace,
    /// Translational stiffness (N/m) and damping ratio of the impedance controller.
    pub kp_linear: f64,
    pub kp_angular: f64,
    pub damping_ratio: f64,
    /// Saturation of the controller's force (N) and torque (Nm).
    pub max_controller_force: f64,
    pub max_controller_torque: f64,
    /// Safety limits on the measured external wrench.
    pub max_force_n: f64,
    pub max_torque_nm: f64,
    pub control_period_s: f64,
    pub max_action_translation_m: f64,
    pub max_action_rotation_rad: f64,
    pub gripper_max_width: f64,
    pub gripper_speed: f64,
    pub hand_mass: f64,
    pub hand_inertia: f64,
    pub camera_fov_rad: f64,
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
    pub default_linear_speed: f64,
    pub default_angular_speed: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            workspace: Workspace {
                min: Vector3::new(0.15, -0.45, 0.0),
                max: Vector3::new(0.85, 0.45, 0.6),
            },
            kp_linear: 2000.0,
            kp_angular: 20.0,
            damping_ratio: 1.0,
            max_controller_force: 35.0,
            max_controller_torque: 4.0,
            max_force_n: 50.0,
            max_torque_nm: 20.0,
            control_period_s: 0.1,
            max_action_translation_m: 0.05,
            max_action_rotation_rad: 15f64.to_radians(),
            gripper_max_width: 0.08,
            gripper_speed: 0.1,
            hand_mass: 1.5,
            hand_inertia: 0.012,
            camera_fov_rad: 70f64.to_radians(),
            position_tolerance_m: 0.001,
            rotation_tolerance_rad: 0.5f64.to_radians(),
            default_linear_speed: 0.15,
            default_angular_speed: 1.0,
        }
    }
}

impl RobotConfig {
    /// Checks a configuration loaded from a file: positive gains, limits and speeds, a
    /// non-empty workspace.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("kp_linear", self.kp_linear),
            ("kp_angular", self.kp_angular),
            ("damping_ratio", self.damping_ratio),
            ("max_controller_force", self.max_controller_force),
            ("max_controller_torque", self.max_controller_torque),
            ("max_force_n", self.max_force_n),
            ("max_torque_nm", self.max_torque_nm),
            ("control_period_s", self.control_period_s),
            ("max_action_translation_m", self.max_action_translation_m),
            ("max_action_rotation_rad", self.max_action_rotation_rad),
            ("gripper_max_width", self.gripper_max_width),
            ("gripper_speed", self.gripper_speed),
            ("hand_mass", self.hand_mass),
            ("hand_inertia", self.hand_inertia),
            ("camera_fov_rad", self.camera_fov_rad),
            ("position_tolerance_m", self.position_tolerance_m),
            ("rotation_tolerance_rad", self.rotation_tolerance_rad),
            ("default_linear_speed", self.default_linear_speed),
            ("default_angular_speed", self.default_angular_speed),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "robot config: {name} must be a positive number, got {v}"
                ));
            }
        }
        let (lo, hi) = (self.workspace.min, self.workspace.max);
        if (0..3).any(|i| !(lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i])) {
            return Err(format!(
                "robot config: workspace min {lo:?} must be below max {hi:?}"
            ));
        }
        Ok(())
    }
}

/// Finger geometry (half extents, metres), in the end-effector frame.
pub const FINGER_HALF: [f64; 3] = [0.009, 0.005, 0.0275];
pub const PALM_HALF: [f64; 3] = [0.03, 0.055, 0.012];
/// The palm's lower face sits this far above the tool centre point.
pub const PALM_BOTTOM: f64 = 0.055;

/// The camera's pose in the end-effector frame: behind and above the fingers, looking at a point
/// 8 cm in front of the fingertips (camera z forward, x right, y down).
pub fn camera_in_ee() -> Pose {
    let eye = Vector3::new(-0.075, 0.0, -0.11);
    let target = Vector3::new(0.0, 0.0, 0.08);
    look_at(&eye, &target, &Vector3::new(0.0, 0.0, -1.0))
}

/// A camera pose at `eye` looking at `target`; `up` is roughly the image's up direction.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>, up: &Vector3<f64>) -> Pose {
    let z = (target - eye).normalize();
    let x = z.cross(up).normalize();
    let x = if x.iter().all(|v| v.is_finite()) {
        x
    } else {
        Vector3::x()
    };
    let y = z.cross(&x);
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    let r = UnitQuaternion::from_matrix(&m);
    Isometry3::from_parts(Translation3::from(*eye), r)
}

/// Why a motion ended.
/// How a motion ended: the library's type, so the simulator and the algorithms share it.
pub use miles::interfaces::MotionOutcome as Outcome;

/// The gripper and what it holds.
#[derive(Debug, Clone)]
pub struct GripperState {
    pub command: Gripper,
    pub width: f64,
    /// Index into `SimWorld::objects` of the object held rigidly between the fingers.
    pub held: Option<usize>,
    /// Pose of the held object in the tool-centre-point frame, fixed at grasp time.
    pub held_in_tcp: Pose,
}

/// The simulated robot: the hand body, its colliders, the controller's setpoint, the last sensor
/// reading.
#[derive(Debug, Clone)]
pub struct Robot {
    pub hand: RigidBodyHandle,
    pub palm: ColliderHandle,
    pub fingers: [ColliderHandle; 2],
    pub gripper: GripperState,
    /// The impedance controller's setpoint (where it pulls the tool centre point) and its velocity.
    pub setpoint: Pose,
    pub setpoint_linvel: Vector3<f64>,
    pub setpoint_angvel: Vector3<f64>,
    /// Last measured external wrench in the end-effector frame.
    pub wrench: Wrench,
    pub safety_stop: bool,
}

/// Rendering variation of an episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Direction towards the light, world frame, unit.
    pub direction: Vector3<f64>,
    pub intensity: f64,
    pub ambient: f64,
    pub shadows: bool,
    pub noise_std: f64,
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            direction: Vector3::new(-0.35, 0.25, 1.0).normalize(),
            intensity: 0.75,
            ambient: 0.35,
            shadows: false,
            noise_std: 0.0,
        }
    }
}

/// Everything that moves: physics, robot, objects, clock.
pub struct SimWorld {
    pub phys: PhysicsWorld,
    pub robot: Robot,
    pub objects: Vec<SceneObject>,
    /// Surface materials, indexed by a collider's `user_data`.
    pub materials: Vec<Material>,
    pub config: RobotConfig,
    pub lighting: Lighting,
    pub wrench_noise: f64,
    pub time_s: f64,
    pub steps: u64,
    /// Seed of the episode: camera and sensor noise are drawn from (seed, step), so the same
    /// state always renders the same image.
    pub seed: u64,
}

/// Builds a scene: bodies, colliders and materials.
pub struct SceneBuilder {
    pub phys: PhysicsWorld,
    pub objects: Vec<SceneObject>,
    pub materials: Vec<Material>,
}

/// One collider of an object under construction.
pub struct Part {
    pub shape: SharedShape,
    /// Pose of the part in the body frame.
    pub pose: Pose,
    pub material: Material,
}

impl Part {
    pub fn cuboid(center: [f64; 3], half: [f64; 3], material: Material) -> Self {
        Self {
            shape: SharedShape::cuboid(half[0] as f32, half[1] as f32, half[2] as f32),
            pose: Isometry3::translation(center[0], center[1], center[2]),
            material,
        }
    }
    pub fn from_cuboid(c: &Cuboid, material: Material) -> Self {
        Self::cuboid(c.center.into(), c.half.into(), material)
    }
    /// A cylinder standing along z.
    pub fn cylinder_z(center: [f64; 3], radius: f64, half_height: f64, material: Material) -> Self {
        Self {
            shape: SharedShape::cylinder(half_height as f32, radius as f32),
            pose: Isometry3::from_parts(
                Translation3::new(center[0], center[1], center[2]),
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
            ),
            material,
        }
    }
}

/// How an object's body behaves.
#[derive(Debug, Clone, Copy)]
pub enum BodyKind {
    Fixed,
    Dynamic { mass: f64 },
}

impl Default for SceneBuilder {
    fn default() -> Self {
        Self::new()
    }
}

impl SceneBuilder {
    pub fn new() -> Self {
        let mut phys = PhysicsWorld::new();
        phys.gravity = Vector::new(0.0, 0.0, -9.81);
        let ip = &mut phys.integration_parameters;
        ip.dt = DT as f32;
        // A stale recycled contact normal makes an aligned peg jam falsely: always recompute.
        ip.contact_recycling = false;
        ip.contact_clustering = false;
        // Millimetre-scale clearances: allow at most 0.25 mm penetration, predict 1 mm ahead.
        ip.length_unit = 0.05;
        ip.num_solver_iterations = 8;
        // Stiffer contacts than rapier's defaults (30 / 60 Hz): a light rotor pushed by a 2 mm
        // key blade otherwise lets the blade sink 2 mm into the slot wall and turns 25° short.
        ip.contact_softness.natural_frequency = 120.0;
        ip.static_contact_softness.natural_frequency = 240.0;
        Self {
            phys,
            objects: Vec::new(),
            materials: Vec::new(),
        }
    }

    fn material_id(&mut self, m: Material) -> u128 {
        if let Some(i) = self.materials.iter().position(|x| *x == m) {
            return i as u128;
        }
        self.materials.push(m);
        (self.materials.len() - 1) as u128
    }

    /// Adds an object made of `parts` at `pose`; returns its index in `objects`.
    pub fn add_object(
        &mut self,
        name: &str,
        role: Role,
        kind: BodyKind,
        pose: Pose,
        parts: Vec<Part>,
    ) -> usize {
        let rb = match kind {
            BodyKind::Fixed => RigidBodyBuilder::fixed(),
            BodyKind::Dynamic { .. } => RigidBodyBuilder::dynamic().can_sleep(false),
        }
        .pose(to_rpose(&pose))
        .user_data(self.objects.len() as u128)
        .build();
        let body = self.phys.insert_body(rb);
        let total_volume: f64 = parts
            .iter()
            .map(|p| p.shape.mass_properties(1.0).mass() as f64)
            .sum();
        let density = match kind {
            BodyKind::Fixed => 1.0,
            BodyKind::Dynamic { mass } => mass / total_volume.max(1e-12),
        };
        for part in parts {
            let mat = self.material_id(part.material);
            let col = ColliderBuilder::new(part.shape)
                .position(to_rpose(&part.pose))
                .density(density as f32)
                .friction(0.6)
                .user_data(mat)
                .build();
            self.phys.insert_collider(col, Some(body));
        }
        self.objects.push(SceneObject {
            name: name.to_string(),
            role,
            body,
            rest_pose: pose,
        });
        self.objects.len() - 1
    }

    /// A revolute joint between two objects about `axis` (in both bodies' frames) through
    /// `anchor1`/`anchor2`, with a spring back to zero and angle limits. Contacts between the two
    /// bodies are disabled (they share a bearing).
    pub fn add_revolute(
        &mut self,
        a: usize,
        b: usize,
        anchor_a: [f64; 3],
        stiffness: f64,
        damping: f64,
        limits: [f64; 2],
    ) {
        let joint = RevoluteJointBuilder::new(Vector::Z)
            .local_anchor1(Vector::new(
                anchor_a[0] as f32,
                anchor_a[1] as f32,
                anchor_a[2] as f32,
            ))
            .local_anchor2(Vector::ZERO)
            .limits([limits[0] as f32, limits[1] as f32])
            // Force-based: the spring's torque is `stiffness` Nm/rad whatever the rotor's inertia.
            .motor_model(MotorModel::ForceBased)
            .motor_position(0.0, stiffness as f32, damping as f32)
            .contacts_enabled(false);
        let (ba, bb) = (self.objects[a].body, self.objects[b].body);
        self.phys.insert_impulse_joint(ba, bb, joint);
    }

    /// Adds the robot's hand at `tcp` and turns the builder into a world.
    pub fn finish(mut self, tcp: Pose, config: RobotConfig, seed: u64) -> SimWorld {
        let width = config.gripper_max_width;
        let rb = RigidBodyBuilder::dynamic()
            .pose(to_rpose(&tcp))
            .gravity_scale(0.0)
            .can_sleep(false)
            .ccd_enabled(true)
            .additional_mass_properties(MassProperties::new(
                Vector::new(0.0, 0.0, -0.06),
                config.hand_mass as f32,
                Vector::splat(config.hand_inertia as f32),
            ))
            .user_data(u128::MAX)
            .build();
        let hand = self.phys.insert_body(rb);
        let groups = InteractionGroups::new(ROBOT_GROUP, Group::ALL, InteractionTestMode::And);
        let palm_mat = self.material_id(Material::noisy(0.25, 0.26, 0.28, 120.0, 0.08));
        let finger_mat = self.material_id(Material::plain(0.82, 0.82, 0.80));
        let palm = ColliderBuilder::cuboid(
            PALM_HALF[0] as f32,
            PALM_HALF[1] as f32,
            PALM_HALF[2] as f32,
        )
        .translation(Vector::new(0.0, 0.0, -(PALM_BOTTOM + PALM_HALF[2]) as f32))
        .density(0.0)
        .friction(0.8)
        .collision_groups(groups)
        .user_data(palm_mat)
        .build();
        let palm = self.phys.insert_collider(palm, Some(hand));
        let mut fingers = [palm; 2];
        for (i, side) in [1.0f64, -1.0].into_iter().enumerate() {
            let f = ColliderBuilder::cuboid(
                FINGER_HALF[0] as f32,
                FINGER_HALF[1] as f32,
                FINGER_HALF[2] as f32,
            )
            .position(to_rpose(&finger_pose(width, side)))
            .density(0.0)
            .friction(1.0)
            .collision_groups(groups)
            .user_data(finger_mat)
            .build();
            fingers[i] = self.phys.insert_collider(f, Some(hand));
        }
        SimWorld {
            phys: self.phys,
            robot: Robot {
                hand,
                palm,
                fingers,
                gripper: GripperState {
                    command: Gripper::Open,
                    width,
                    held: None,
                    held_in_tcp: Pose::identity(),
                },
                setpoint: tcp,
                setpoint_linvel: Vector3::zeros(),
                setpoint_angvel: Vector3::zeros(),
                wrench: Wrench::default(),
                safety_stop: false,
            },
            objects: self.objects,
            materials: self.materials,
            config,
            lighting: Lighting::default(),
            wrench_noise: 0.0,
            time_s: 0.0,
            steps: 0,
            seed,
        }
    }
}

/// Pose of a finger in the end-effector frame for a gripper opening `width`; `side` = ±1 (EE y).
pub fn finger_pose(width: f64, side: f64) -> Pose {
    Isometry3::translation(0.0, side * (width / 2.0 + FINGER_HALF[1]), -FINGER_HALF[2])
}

/// The hand's velocities before a step and the wrench the controller applied during it.
#[derive(Debug, Clone, Copy)]
struct Momentum {
    linvel: Vector3<f64>,
    angvel: Vector3<f64>,
    force: Vector3<f64>,
    torque_about_com: Vector3<f64>,
}

/// What one physics step measured.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepReport {
    pub force_n: f64,
    pub torque_nm: f64,
}

impl SimWorld {
    pub fn hand_body(&self) -> &RigidBody {
        &self.phys.bodies[self.robot.hand]
    }

    /// Tool-centre-point pose (the hand body's origin).
    pub fn tcp_pose(&self) -> Pose {
        from_rpose(self.hand_body().position())
    }

    pub fn tcp_velocity(&self) -> (Vector3<f64>, Vector3<f64>) {
        let rb = self.hand_body();
        let p = rb.position().translation;
        (from_rvec(rb.velocity_at_point(p)), from_rvec(rb.angvel()))
    }

    /// An object's pose. A held object's parked body is kept in step with the hand, so this is
    /// right while it is held too.
    pub fn object_pose(&self, idx: usize) -> Pose {
        from_rpose(self.phys.bodies[self.objects[idx].body].position())
    }

    pub fn object_index(&self, name: &str) -> Option<usize> {
        self.objects.iter().position(|o| o.name == name)
    }

    /// The robot's own sensors, as RobotControl reports them.
    pub fn robot_state(&self) -> RobotState {
        let (v, w) = self.tcp_velocity();
        RobotState {
            ee_pose: self.tcp_pose(),
            linear_velocity: v,
            angular_velocity: w,
            gripper_width: self.robot.gripper.width,
            gripper: self.robot.gripper.command,
            wrench: self.robot.wrench,
            time_s: self.time_s,
            safety_stop: self.robot.safety_stop,
        }
    }

    /// Steps the world for a while with the controller holding its setpoint.
    pub fn run_for(&mut self, seconds: f64) {
        let n = (seconds / DT).round() as usize;
        for _ in 0..n {
            self.step();
        }
    }

    /// Lets the scene come to rest (objects settle on the table) and records rest poses.
    pub fn settle(&mut self, seconds: f64) {
        self.run_for(seconds);
        for i in 0..self.objects.len() {
            self.objects[i].rest_pose = self.object_pose(i);
        }
    }

    /// One physics step: gripper, impedance controller, rapier, sensor. The held object moves
    /// with the hand.
    pub fn step(&mut self) -> StepReport {
        self.step_gripper();
        let before = self.apply_controller();
        self.phys.step();
        self.sync_held_object();
        self.time_s += DT;
        self.steps += 1;
        self.measure_wrench(&before)
    }

    /// The impedance law: F = Kp (x* - x) + Kd (v* - v), saturated, applied at the TCP.
    /// Returns the hand's momentum state and the applied wrench, for the sensor.
    fn apply_controller(&mut self) -> Momentum {
        let cfg = &self.config;
        let m = cfg.hand_mass + self.held_mass();
        let kd = 2.0 * cfg.damping_ratio * (cfg.kp_linear * m).sqrt();
        let kd_rot = 2.0 * cfg.damping_ratio * (cfg.kp_angular * cfg.hand_inertia * 1.5).sqrt();
        let pose = self.tcp_pose();
        let (v, w) = self.tcp_velocity();
        let sp = &self.robot.setpoint;
        let e_p = sp.translation.vector - pose.translation.vector;
        let mut f = e_p * cfg.kp_linear + (self.robot.setpoint_linvel - v) * kd;
        if f.norm() > cfg.max_controller_force {
            f *= cfg.max_controller_force / f.norm();
        }
        let e_r = (sp.rotation * pose.rotation.inverse()).scaled_axis();
        let mut t = e_r * cfg.kp_angular + (self.robot.setpoint_angvel - w) * kd_rot;
        if t.norm() > cfg.max_controller_torque {
            t *= cfg.max_controller_torque / t.norm();
        }
        let rb = &mut self.phys.bodies[self.robot.hand];
        rb.reset_forces(true);
        rb.reset_torques(true);
        let tcp = rb.position().translation;
        rb.add_force_at_point(to_rvec(&f), tcp, true);
        rb.add_torque(to_rvec(&t), true);
        let com = from_rvec(rb.mass_properties().world_com);
        Momentum {
            linvel: from_rvec(rb.linvel()),
            angvel: from_rvec(rb.angvel()),
            force: f,
            torque_about_com: t + (from_rvec(tcp) - com).cross(&f),
        }
    }

    fn held_mass(&self) -> f64 {
        self.robot
            .gripper
            .held
            .map(|i| self.phys.bodies[self.objects[i].body].mass() as f64)
            .unwrap_or(0.0)
    }

    /// The external wrench on the hand from its change of momentum over the step, minus what
    /// the controller applied: `F_ext = m Δv/Δt − F_ctrl`, `τ_ext = I Δω/Δt − τ_ctrl`. This is
    /// what a torque-sensing arm (e.g. a Franka's `O_F_ext_hat_K`) estimates from its model, and it
    /// includes every contact of the palm, fingers and held object, friction too. Expressed about
    /// the tool centre point, in the end-effector frame, payload-compensated.
    fn measure_wrench(&mut self, before: &Momentum) -> StepReport {
        let rb = &self.phys.bodies[self.robot.hand];
        let mprops = rb.mass_properties();
        let m = rb.mass() as f64;
        let com = from_rvec(mprops.world_com);
        let i = mprops.effective_angular_inertia();
        let inertia = nalgebra::Matrix3::new(
            i.m11 as f64,
            i.m12 as f64,
            i.m13 as f64,
            i.m12 as f64,
            i.m22 as f64,
            i.m23 as f64,
            i.m13 as f64,
            i.m23 as f64,
            i.m33 as f64,
        );
        let (v, w) = (from_rvec(rb.linvel()), from_rvec(rb.angvel()));
        let force = m * (v - before.linvel) / DT - before.force;
        let torque_com = inertia * (w - before.angvel) / DT - before.torque_about_com;
        let tcp = self.tcp_pose();
        let torque = torque_com + (com - tcp.translation.vector).cross(&force);
        let r_inv = tcp.rotation.inverse();
        let mut wrench = Wrench {
            force: r_inv * force,
            torque: r_inv * torque,
        };
        if self.wrench_noise > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.seed ^ self.steps.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            let n = Normal::new(0.0, self.wrench_noise).expect("finite std");
            for k in 0..3 {
                wrench.force[k] += n.sample(&mut rng);
                wrench.torque[k] += n.sample(&mut rng) * 0.1;
            }
        }
        self.robot.wrench = wrench;
        StepReport {
            force_n: force.norm(),
            torque_nm: torque.norm(),
        }
    }

    /// Moves the fingers towards the commanded opening; closing on an object that both fingers
    /// touch grasps it rigidly, opening releases it.
    fn step_gripper(&mut self) {
        let cfg_max = self.config.gripper_max_width;
        let dw = self.config.gripper_speed * DT;
        match self.robot.gripper.command {
            Gripper::Open => {
                if self.robot.gripper.held.is_some() {
                    self.release();
                }
                if self.robot.gripper.width < cfg_max {
                    self.set_gripper_width((self.robot.gripper.width + dw).min(cfg_max));
                }
            }
            Gripper::Close => {
                if self.robot.gripper.held.is_some() || self.robot.gripper.width <= 0.0 {
                    return;
                }
                if let Some(obj) = self.object_between_fingers() {
                    self.grasp(obj);
                    return;
                }
                self.set_gripper_width((self.robot.gripper.width - dw).max(0.0));
            }
        }
    }

    /// Places the fingers at an opening (resets, and the gripper's own motion).
    pub fn set_gripper_width(&mut self, width: f64) {
        self.robot.gripper.width = width;
        for (i, side) in [1.0, -1.0].into_iter().enumerate() {
            let c = &mut self.phys.colliders[self.robot.fingers[i]];
            c.set_position_wrt_parent(to_rpose(&finger_pose(width, side)));
        }
    }

    /// A dynamic object in contact with both fingers.
    fn object_between_fingers(&self) -> Option<usize> {
        let touching = |finger: ColliderHandle| -> Vec<RigidBodyHandle> {
            self.phys
                .narrow_phase
                .contact_pairs_with(finger)
                .filter(|p| p.has_any_active_contact())
                .filter_map(|p| {
                    let other = if p.collider1 == finger {
                        p.collider2
                    } else {
                        p.collider1
                    };
                    self.phys.colliders[other].parent()
                })
                .filter(|b| self.phys.bodies[*b].is_dynamic() && *b != self.robot.hand)
                .collect()
        };
        let a = touching(self.robot.fingers[0]);
        let b = touching(self.robot.fingers[1]);
        let body = a.into_iter().find(|x| b.contains(x))?;
        self.objects.iter().position(|o| o.body == body)
    }

    /// Attaches an object rigidly to the hand: its colliders become hand colliders (so the wrist
    /// sensor feels its contacts) and its body is parked until release.
    pub fn grasp(&mut self, idx: usize) {
        let body = self.objects[idx].body;
        let hand_pose = *self.phys.bodies[self.robot.hand].position();
        let colliders: Vec<ColliderHandle> = self.phys.bodies[body].colliders().to_vec();
        let groups = InteractionGroups::new(ROBOT_GROUP, Group::ALL, InteractionTestMode::And);
        for ch in colliders {
            let world = *self.phys.colliders[ch].position();
            self.phys
                .colliders
                .set_parent(ch, Some(self.robot.hand), &mut self.phys.bodies);
            let c = &mut self.phys.colliders[ch];
            c.set_position_wrt_parent(hand_pose.inv_mul(&world));
            c.set_collision_groups(groups);
        }
        let obj_pose = from_rpose(self.phys.bodies[body].position());
        let rb = &mut self.phys.bodies[body];
        rb.set_enabled(false);
        self.robot.gripper.held = Some(idx);
        self.robot.gripper.held_in_tcp = from_rpose(&hand_pose).inverse() * obj_pose;
        self.recompute_hand_mass();
    }

    /// Gives a held object its own body back, at the pose and velocity it has in the hand.
    pub fn release(&mut self) {
        let Some(idx) = self.robot.gripper.held.take() else {
            return;
        };
        let body = self.objects[idx].body;
        let hand = self.robot.hand;
        let (v, w) = {
            let h = &self.phys.bodies[hand];
            (h.linvel(), h.angvel())
        };
        // Every hand collider other than palm and fingers belongs to the held object.
        let obj_pose = *self.phys.bodies[body].position();
        let attached: Vec<ColliderHandle> = self.phys.bodies[hand]
            .colliders()
            .iter()
            .copied()
            .filter(|c| *c != self.robot.palm && !self.robot.fingers.contains(c))
            .collect();
        let groups = InteractionGroups::all();
        for ch in attached {
            let world = *self.phys.colliders[ch].position();
            self.phys
                .colliders
                .set_parent(ch, Some(body), &mut self.phys.bodies);
            let c = &mut self.phys.colliders[ch];
            c.set_position_wrt_parent(obj_pose.inv_mul(&world));
            c.set_collision_groups(groups);
        }
        let rb = &mut self.phys.bodies[body];
        rb.set_enabled(true);
        rb.set_linvel(v, true);
        rb.set_angvel(w, true);
        self.recompute_hand_mass();
    }

    /// While held, the parked body follows the hand so that its pose stays the object's pose.
    fn sync_held_object(&mut self) {
        let Some(idx) = self.robot.gripper.held else {
            return;
        };
        let body = self.objects[idx].body;
        let pose = self.tcp_pose() * self.robot.gripper.held_in_tcp;
        self.phys.bodies[body].set_position(to_rpose(&pose), false);
    }

    fn recompute_hand_mass(&mut self) {
        let rb = &mut self.phys.bodies[self.robot.hand];
        rb.recompute_mass_properties_from_colliders(&self.phys.colliders);
    }
}
