//! What a scene is made of — materials, objects and their roles, lighting — and the builder
//! that assembles a world from them, the hand included.

use miles::robot::{Gripper, Wrench};
use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::{
    DT, FINGER_HALF, GripperState, PALM_BOTTOM, PALM_HALF, ROBOT_GROUP, Robot, RobotConfig,
    SimWorld, finger_pose,
};
use crate::geometry::{Cuboid, to_rpose};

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

/// Builds a scene: bodies, colliders and materials.
pub struct SceneBuilder {
    pub phys: PhysicsWorld,
    pub objects: Vec<SceneObject>,
    pub materials: Vec<Material>,
    /// How far the task's objects are placed from their nominal poses.
    pub placement: Placement,
}

/// Half-ranges of an object placement: position (per axis, metres) and yaw (radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub position_m: f64,
    pub yaw_rad: f64,
}

/// The tasks' own range (evaluation protocol version 1): ±3 cm, ±15°.
pub const PLACEMENT_V1: (f64, f64) = (0.03, 0.2618);

impl Default for Placement {
    fn default() -> Self {
        Self {
            position_m: PLACEMENT_V1.0,
            yaw_rad: PLACEMENT_V1.1,
        }
    }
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
            placement: Placement::default(),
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
