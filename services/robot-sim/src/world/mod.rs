//! The physical world: a rapier3d scene, a free-flying end effector with a two-finger gripper
//! driven by a Cartesian impedance controller, and a wrist force-torque sensor computed from the
//! contact impulses on the gripper. Nothing here is teleported once a scene is reset: the
//! controller pushes the hand with bounded forces, so contact can stop it.
//!
//! `config` holds the arm's gains and limits, `scene` what a scene is made of and the builder
//! that assembles it (objects, joints, the hand); this file the world and its step.

use miles::robot::{Gripper, RobotState, Wrench};
use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;

use crate::geometry::{from_rpose, from_rvec, to_rpose, to_rvec};

mod config;
mod scene;

pub use config::RobotConfig;
pub use scene::{
    BodyKind, Lighting, Material, PLACEMENT_V1, Part, Placement, Role, SceneBuilder, SceneObject,
    Texture,
};

/// Physics step, seconds.
pub const DT: f64 = 1.0 / 240.0;

/// Collision group of the robot's own colliders (so that scene queries can skip them).
pub const ROBOT_GROUP: Group = Group::GROUP_2;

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

    /// Moves an object (not a held one) to `pose` at rest, as the scene's builder would have
    /// placed it there.
    pub fn place_object(&mut self, idx: usize, pose: &Pose) {
        let o = &mut self.objects[idx];
        o.rest_pose = *pose;
        let rb = &mut self.phys.bodies[o.body];
        rb.set_position(to_rpose(pose), true);
        rb.set_linvel(Default::default(), true);
        rb.set_angvel(Default::default(), true);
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
        // From the body's pose, not the colliders' cached world poses: those lag a body moved
        // since the last step (`place_object`).
        let body_pose = *self.phys.bodies[body].position();
        for ch in colliders {
            let local = self.phys.colliders[ch]
                .position_wrt_parent()
                .copied()
                .unwrap_or_default();
            let world = body_pose * local;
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
