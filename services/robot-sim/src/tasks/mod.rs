//! The task suite, modelled on the MILES paper's tasks and its official task list, plus two
//! multi-stage tasks for Self-Replay. Each task places its objects from a seed, knows where a
//! demonstration starts, scripts a demonstration from ground truth (as a human would show it),
//! and judges success. Ground truth is only reachable through `SimControl`.

pub mod bin;
mod insertion;
mod pick;
pub mod stages;

use miles::robot::Gripper;
use miles::se3::Pose;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::world::{BodyKind, Material, Part, Role, SceneBuilder, SimWorld, Texture};

/// Static description of a task, as `ListTasks` reports it.
#[derive(Debug, Clone)]
pub struct TaskInfo {
    pub name: &'static str,
    pub description: &'static str,
    pub stages: &'static [&'static str],
    pub step_budget: u32,
    pub object_position_range_m: f64,
    pub object_yaw_range_rad: f64,
    pub starts_grasped: bool,
}

/// Every task of the suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    UsbInsertion,
    KeyInsertTwist,
    PlugInSocket,
    Screwdriver,
    OpenLid,
    BreadInToaster,
    PickAndPlace,
    StackBlocks,
    MarkerInBin,
}

pub const ALL_TASKS: [TaskKind; 9] = [
    TaskKind::UsbInsertion,
    TaskKind::KeyInsertTwist,
    TaskKind::PlugInSocket,
    TaskKind::Screwdriver,
    TaskKind::OpenLid,
    TaskKind::BreadInToaster,
    TaskKind::PickAndPlace,
    TaskKind::StackBlocks,
    TaskKind::MarkerInBin,
];

/// Objects are placed within ±3 cm and ±15° of their nominal pose.
pub const POSITION_RANGE: f64 = crate::world::PLACEMENT_V1.0;
pub const YAW_RANGE: f64 = crate::world::PLACEMENT_V1.1;

impl TaskKind {
    pub fn from_name(name: &str) -> Option<Self> {
        ALL_TASKS.iter().copied().find(|t| t.info().name == name)
    }

    pub fn names() -> Vec<&'static str> {
        ALL_TASKS.iter().map(|t| t.info().name).collect()
    }

    pub fn info(self) -> TaskInfo {
        let base = |name, description, stages, step_budget, starts_grasped| TaskInfo {
            name,
            description,
            stages,
            step_budget,
            object_position_range_m: POSITION_RANGE,
            object_yaw_range_rad: YAW_RANGE,
            starts_grasped,
        };
        match self {
            TaskKind::UsbInsertion => base(
                "usb_insertion",
                "Insert the grasped USB stick into its port (0.4 mm clearance per side; port instance 0 of 7, usb_insertion_i<k> for the others).",
                &["insert"],
                150,
                true,
            ),
            TaskKind::KeyInsertTwist => base(
                "key_insert_twist",
                "Insert the grasped key into the lock cylinder and turn it 90 degrees against its spring.",
                &["insert", "twist"],
                200,
                true,
            ),
            TaskKind::PlugInSocket => base(
                "plug_in_socket",
                "Plug the grasped three-pin plug into the socket (0.5 mm clearance per side).",
                &["insert"],
                150,
                true,
            ),
            TaskKind::Screwdriver => base(
                "screwdriver",
                "Put the grasped screwdriver's blade into the screw's slot and twist the screw 90 degrees.",
                &["insert", "twist"],
                200,
                true,
            ),
            TaskKind::OpenLid => base(
                "open_lid",
                "Grasp the lid's handle and lift the lid off the box by at least 5 cm.",
                &["grasp", "lift"],
                150,
                false,
            ),
            TaskKind::BreadInToaster => base(
                "bread_in_toaster",
                "Pick up the slice of bread and put it into the toaster's slot.",
                &["pick", "insert"],
                300,
                false,
            ),
            TaskKind::PickAndPlace => base(
                "pick_and_place",
                "Multi-stage: pick up the red cube and place it in the tray.",
                &["grasp cube", "place in tray"],
                300,
                false,
            ),
            TaskKind::StackBlocks => base(
                "stack_blocks",
                "Multi-stage: stack the green block on the blue one, then the red block on the green one.",
                &[
                    "grasp green",
                    "place on blue",
                    "grasp red",
                    "place on green",
                ],
                500,
                false,
            ),
            TaskKind::MarkerInBin => base(
                "marker_in_bin",
                "Drop the grasped marker into the bin (bin instance 0 of 7; marker_in_bin_i<k> for the others).",
                &["drop in bin"],
                150,
                true,
            ),
        }
    }

    /// How many object instances the task comes in (1: just itself). Instance 0 is the bare
    /// name; `<name>_i<k>` names instance k.
    pub fn instances(self) -> u8 {
        match self {
            TaskKind::MarkerInBin => bin::BIN_INSTANCES.len() as u8,
            TaskKind::UsbInsertion => insertion::USB_INSTANCES.len() as u8,
            _ => 1,
        }
    }

    /// Builds the scene of this task (instance 0) from a seed.
    pub fn build(self, b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
        self.build_instance(b, rng, 0)
    }

    /// Builds the scene of one of the task's instances from a seed.
    pub fn build_instance(
        self,
        b: &mut SceneBuilder,
        rng: &mut ChaCha8Rng,
        instance: u8,
    ) -> TaskScene {
        add_table(b);
        match self {
            TaskKind::UsbInsertion => insertion::usb(b, rng, instance),
            TaskKind::KeyInsertTwist => insertion::key(b, rng),
            TaskKind::PlugInSocket => insertion::plug(b, rng),
            TaskKind::Screwdriver => insertion::screwdriver(b, rng),
            TaskKind::OpenLid => pick::open_lid(b, rng),
            TaskKind::BreadInToaster => pick::bread(b, rng),
            TaskKind::PickAndPlace => pick::pick_and_place(b, rng),
            TaskKind::StackBlocks => pick::stack(b, rng),
            TaskKind::MarkerInBin => bin::marker_in_bin(b, rng, instance),
        }
    }

    /// The demonstration (instance 0), scripted from the current ground truth.
    pub fn demonstration(self, scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
        self.demonstration_of(scene, world, 0)
    }

    fn demonstration_of(self, scene: &TaskScene, world: &SimWorld, instance: u8) -> Vec<DemoStep> {
        match self {
            TaskKind::UsbInsertion | TaskKind::PlugInSocket => {
                insertion::insert_script(scene, world)
            }
            TaskKind::KeyInsertTwist | TaskKind::Screwdriver => {
                insertion::twist_script(scene, world)
            }
            TaskKind::OpenLid => pick::open_lid_script(scene, world),
            TaskKind::BreadInToaster => pick::bread_script(scene, world),
            TaskKind::PickAndPlace => pick::pick_and_place_script(scene, world),
            TaskKind::StackBlocks => pick::stack_script(scene, world),
            TaskKind::MarkerInBin => bin::marker_in_bin_script(scene, world, instance),
        }
    }

    /// Success, progress in [0, 1] and the stage the task is in (instance 0).
    pub fn evaluate(self, scene: &TaskScene, world: &SimWorld) -> Evaluation {
        self.evaluate_of(scene, world, 0)
    }

    fn evaluate_of(self, scene: &TaskScene, world: &SimWorld, instance: u8) -> Evaluation {
        match self {
            TaskKind::UsbInsertion | TaskKind::PlugInSocket => {
                insertion::evaluate_insert(scene, world)
            }
            TaskKind::KeyInsertTwist | TaskKind::Screwdriver => {
                insertion::evaluate_twist(scene, world)
            }
            TaskKind::OpenLid => pick::evaluate_lid(scene, world),
            TaskKind::BreadInToaster => pick::evaluate_bread(scene, world),
            TaskKind::PickAndPlace => pick::evaluate_pick_and_place(scene, world),
            TaskKind::StackBlocks => pick::evaluate_stack(scene, world),
            TaskKind::MarkerInBin => bin::evaluate_marker_in_bin(scene, world, instance),
        }
    }
}

/// A task the simulator serves: a scene of the suite, whole or one stage of it, with one of
/// its object instances.
///
/// `<parent>_s<n>` names stage n of a multi-stage task ([`stages`]): the parent's scene from
/// the same seed, the parent demonstration's slice for that stage, and that stage's own
/// success. `<family>_i<k>` names instance k ≥ 1 of a task with object instances
/// ([`TaskKind::instances`], MILES B.5): the same placement draws, another object. A bare
/// name is the whole task with instance 0, exactly as before stages and instances existed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Task {
    pub kind: TaskKind,
    pub stage: Option<u8>,
    pub instance: u8,
}

impl From<TaskKind> for Task {
    fn from(kind: TaskKind) -> Self {
        Self {
            kind,
            stage: None,
            instance: 0,
        }
    }
}

/// The names of instances 1–6 of the tasks with object instances (instance 0 is the bare
/// name), and what each family's instances are.
const BIN_INSTANCE_NAMES: [&str; 6] = [
    "marker_in_bin_i1",
    "marker_in_bin_i2",
    "marker_in_bin_i3",
    "marker_in_bin_i4",
    "marker_in_bin_i5",
    "marker_in_bin_i6",
];
const USB_INSTANCE_NAMES: [&str; 6] = [
    "usb_insertion_i1",
    "usb_insertion_i2",
    "usb_insertion_i3",
    "usb_insertion_i4",
    "usb_insertion_i5",
    "usb_insertion_i6",
];

fn instance_info(kind: TaskKind, k: u8) -> (&'static str, &'static str) {
    match kind {
        TaskKind::UsbInsertion => (
            USB_INSTANCE_NAMES[k as usize - 1],
            "Insert the grasped USB stick into its port (another port instance: its housing's size, height and colour and the hole's place on it differ).",
        ),
        _ => (
            BIN_INSTANCE_NAMES[k as usize - 1],
            "Drop the grasped marker into the bin (another bin instance: its size, height and colour differ).",
        ),
    }
}

/// `n` as written once: digits only, no sign, no leading zero.
fn canonical_number(n: &str) -> Option<u8> {
    (!n.starts_with('+') && (n == "0" || !n.starts_with('0')))
        .then(|| n.parse().ok())
        .flatten()
}

impl Task {
    /// A base task's name, or `<parent>_s<n>` for a stage of a multi-stage task.
    pub fn from_name(name: &str) -> Option<Self> {
        if let Some(kind) = TaskKind::from_name(name) {
            return Some(kind.into());
        }
        if let Some((family, k)) = name.rsplit_once("_i")
            && let Some(kind) = TaskKind::from_name(family)
        {
            // Instance 0 has the bare name only: one spelling per task.
            let instance = canonical_number(k)?;
            return (instance >= 1 && instance < kind.instances()).then_some(Self {
                kind,
                stage: None,
                instance,
            });
        }
        let (parent, n) = name.rsplit_once("_s")?;
        let kind = TaskKind::from_name(parent)?;
        let stage = canonical_number(n)?;
        (stage < stages::count(kind)).then_some(Self {
            kind,
            stage: Some(stage),
            instance: 0,
        })
    }

    /// Every task: the suite's, then the stages of its multi-stage tasks, then the other
    /// instances of its tasks with object instances.
    pub fn all() -> Vec<Self> {
        let mut all: Vec<Self> = ALL_TASKS.iter().map(|&k| k.into()).collect();
        for kind in ALL_TASKS {
            all.extend((0..stages::count(kind)).map(|n| Self {
                kind,
                stage: Some(n),
                instance: 0,
            }));
        }
        for kind in ALL_TASKS {
            all.extend((1..kind.instances()).map(|instance| Self {
                kind,
                stage: None,
                instance,
            }));
        }
        all
    }

    pub fn names() -> Vec<&'static str> {
        Self::all().iter().map(|t| t.info().name).collect()
    }

    pub fn info(self) -> TaskInfo {
        match (self.stage, self.instance) {
            (Some(n), _) => stages::info(self.kind, n),
            (None, 0) => self.kind.info(),
            (None, k) => {
                let (name, description) = instance_info(self.kind, k);
                TaskInfo {
                    name,
                    description,
                    ..self.kind.info()
                }
            }
        }
    }

    /// Builds the scene from a seed: the parent's scene with the stage's start.
    pub fn build(self, b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
        let scene = self.kind.build_instance(b, rng, self.instance);
        match self.stage {
            None => scene,
            Some(n) => stages::adapt(self.kind, n, scene, b),
        }
    }

    pub fn demonstration(self, scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
        match self.stage {
            None => self.kind.demonstration_of(scene, world, self.instance),
            Some(n) => stages::demonstration(self.kind, n, scene, world),
        }
    }

    pub fn evaluate(self, scene: &TaskScene, world: &SimWorld) -> Evaluation {
        match self.stage {
            None => self.kind.evaluate_of(scene, world, self.instance),
            Some(n) => stages::evaluate(self.kind, n, scene, world),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    pub success: bool,
    pub progress: f64,
    pub stage: u32,
}

/// What a built task remembers about its scene.
#[derive(Debug, Clone)]
pub struct TaskScene {
    /// Where the demonstration starts (tool centre point).
    pub start: Pose,
    /// Object grasped at the start, and the gripper opening it needs.
    pub held: Option<(usize, f64)>,
    /// Where that object's frame sits relative to the tool centre point when held: identity for
    /// the tools (their frame is the grasp), the object's grasp for a stage that starts with
    /// what the stage before picked up.
    pub held_in_hand: Pose,
    /// The task's objects, by role in the task (meaning depends on the task).
    pub parts: Vec<usize>,
    /// Task-specific geometry: a feature (hole or slot top, grasp point) in its object's frame,
    /// the held tool's tip in the tool frame, and the insertion depth the demonstration goes to.
    pub feature: Pose,
    pub tip: Vector3<f64>,
    pub depth: f64,
}

/// One step of a scripted demonstration.
#[derive(Debug, Clone)]
pub enum DemoStep {
    /// The interaction of stage `n` starts here (its bottleneck pose).
    Stage(u32),
    /// Move the tool centre point to a pose at a speed (m/s).
    Move {
        pose: Pose,
        speed: f64,
    },
    /// Move so that the held object reaches this pose.
    MoveHeld {
        object_pose: Pose,
        speed: f64,
    },
    /// Twist about the tool's own z axis by an angle (rad), in place.
    Twist {
        angle: f64,
        speed: f64,
    },
    /// Move straight up by this much (m), keeping orientation.
    Lift(f64),
    Gripper(Gripper),
    Wait(f64),
}

/// A tool pointing down (end-effector z = world -z) with the given yaw.
pub fn down(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

/// Yaw of a pose about world z.
pub fn yaw_of(p: &Pose) -> f64 {
    let x = p.rotation * Vector3::x();
    x.y.atan2(x.x)
}

pub fn pose_xyz_yaw(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// A nominal placement perturbed within the scene's placement range (the task's, unless the
/// episode's variation widens it). The draws are the same for every range, scaled.
pub fn randomised(b: &SceneBuilder, rng: &mut ChaCha8Rng, x: f64, y: f64, yaw: f64) -> Pose {
    let (p, r) = (b.placement.position_m, b.placement.yaw_rad);
    pose_xyz_yaw(
        x + rng.random_range(-1.0..=1.0) * p,
        y + rng.random_range(-1.0..=1.0) * p,
        0.0,
        yaw + rng.random_range(-1.0..=1.0) * r,
    )
}

/// A tool-centre-point pose over a point of an object frame, pointing down, aligned with the object.
pub fn tcp_over(object: &Pose, local: Vector3<f64>, height: f64) -> Pose {
    let p = object * nalgebra::Point3::from(local);
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z + height),
        down(yaw_of(object)),
    )
}

pub const WOOD: Material = Material {
    color: [0.62, 0.47, 0.33],
    texture: Texture::Grain {
        freq: 140.0,
        amp: 0.07,
    },
};

fn add_table(b: &mut SceneBuilder) {
    b.add_object(
        "table",
        Role::Fixture,
        BodyKind::Fixed,
        Isometry3::translation(0.5, 0.0, -0.02),
        vec![Part::cuboid([0.0, 0.0, 0.0], [0.6, 0.6, 0.02], WOOD)],
    );
}

/// A light bottle that topples when bumped: what a careless motion disturbs.
pub fn add_fragile(b: &mut SceneBuilder, near: &Pose, local_xy: [f64; 2]) -> usize {
    let p = near * nalgebra::Point3::new(local_xy[0], local_xy[1], 0.0);
    b.add_object(
        "bottle",
        Role::Fragile,
        BodyKind::Dynamic { mass: 0.04 },
        Isometry3::translation(p.x, p.y, 0.0),
        vec![
            Part::cylinder_z(
                [0.0, 0.0, 0.05],
                0.014,
                0.05,
                Material::noisy(0.15, 0.55, 0.3, 90.0, 0.15),
            ),
            Part::cylinder_z(
                [0.0, 0.0, 0.11],
                0.007,
                0.01,
                Material::plain(0.9, 0.9, 0.85),
            ),
        ],
    )
}

/// Unseen objects 16–24 cm from `around`, away from the task's path (protocol version 1).
pub fn add_distractors(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, around: &Pose, n: u32) {
    for i in 0..n {
        let ang = rng.random_range(0.0..std::f64::consts::TAU);
        let r = rng.random_range(0.16..0.24);
        let c = around.translation.vector;
        let (x, y) = (c.x + r * ang.cos(), c.y + r * ang.sin());
        let (part, ..) = distractor_part(rng, 0.015..0.05);
        add_distractor(b, rng, i, (x, y), part);
    }
}

/// Distractor `i`, fixed (so it never counts as disturbed), at (x, y) on the table, turned by a
/// random yaw.
fn add_distractor(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, i: u32, at: (f64, f64), part: Part) {
    b.add_object(
        &format!("distractor_{i}"),
        Role::Distractor,
        BodyKind::Fixed,
        pose_xyz_yaw(at.0, at.1, 0.0, rng.random_range(0.0..3.0)),
        vec![part],
    );
}

/// Distractors (protocol version 2) where the wrist camera sees them from the demonstration's
/// `start`: their tops inside that view (its central 80% across, below the palm that hides the
/// top quarter of the image), at least 3.5 cm clear of every other object's footprint and of
/// each other, 2–4 cm tall (the hand passes over them). A distractor that finds no free spot in
/// 400 draws is left out.
pub fn add_distractors_in_view(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, start: &Pose, n: u32) {
    const CLEARANCE: f64 = 0.035;
    let view = View::from_start(start);
    let mut taken: Vec<[f64; 4]> = footprints(b);
    for i in 0..n {
        let spot = (0..400).find_map(|_| {
            let (x, y) = view.draw_on_table(rng);
            let (part, radius, top) = distractor_part(rng, 0.01..0.02);
            let clear = taken.iter().all(|f| {
                let dx = x - x.clamp(f[0], f[2]);
                let dy = y - y.clamp(f[1], f[3]);
                dx.hypot(dy) > radius + CLEARANCE
            });
            (clear && view.sees(x, y, top)).then_some((x, y, part, radius))
        });
        let Some((x, y, part, radius)) = spot else {
            continue;
        };
        taken.push([x - radius, y - radius, x + radius, y + radius]);
        add_distractor(b, rng, i, (x, y), part);
    }
}

/// The wrist camera's view from a hand pose, for placing objects in it.
struct View {
    camera: Pose,
    /// tan of half the field of view.
    half: f64,
    /// Where the optical axis meets the table, and the half-width seen there.
    centre: Vector3<f64>,
    reach: f64,
}

impl View {
    fn from_start(start: &Pose) -> Self {
        let camera = start * crate::world::camera_in_ee();
        let half = (crate::world::RobotConfig::default().camera_fov_rad / 2.0).tan();
        let o = camera.translation.vector;
        let axis = camera.rotation * Vector3::z();
        let t = if axis.z < -1e-3 { -o.z / axis.z } else { 0.3 };
        Self {
            camera,
            half,
            centre: o + t * axis,
            reach: 0.8 * t * half,
        }
    }

    fn draw_on_table(&self, rng: &mut ChaCha8Rng) -> (f64, f64) {
        (
            self.centre.x + rng.random_range(-1.0..=1.0) * self.reach,
            self.centre.y + rng.random_range(-1.0..=1.0) * self.reach,
        )
    }

    /// Whether the point `top` above the table at (x, y) is inside the kept view: the central
    /// 80% across, from below the palm (the image's top 30%) to 90% down.
    fn sees(&self, x: f64, y: f64, top: f64) -> bool {
        let p = self.camera.inverse() * nalgebra::Point3::new(x, y, top);
        let (u, v) = (p.x / p.z / self.half, p.y / p.z / self.half);
        p.z > 0.0 && u.abs() < 0.8 && (-0.4..0.9).contains(&v)
    }
}

/// A distractor's shape (a box or an upright cylinder, half-height drawn from `half_height`),
/// the radius of the disc that covers its footprint, and its height.
fn distractor_part(rng: &mut ChaCha8Rng, half_height: std::ops::Range<f64>) -> (Part, f64, f64) {
    const PALETTE: [[f32; 3]; 5] = [
        [0.9, 0.8, 0.1],
        [0.6, 0.2, 0.7],
        [0.1, 0.6, 0.8],
        [0.9, 0.4, 0.6],
        [0.3, 0.3, 0.3],
    ];
    let col = PALETTE[rng.random_range(0..PALETTE.len())];
    let mat = Material::noisy(col[0], col[1], col[2], 60.0, 0.2);
    let h = rng.random_range(half_height);
    if rng.random_bool(0.5) {
        let (hx, hy) = (rng.random_range(0.012..0.03), rng.random_range(0.012..0.03));
        (
            Part::cuboid([0.0, 0.0, h], [hx, hy, h], mat),
            hx.hypot(hy),
            2.0 * h,
        )
    } else {
        let r = rng.random_range(0.01..0.025);
        (Part::cylinder_z([0.0, 0.0, h], r, h, mat), r, 2.0 * h)
    }
}

/// Every object's footprint on the table but the table's: `[min x, min y, max x, max y]` of
/// each collider, metres.
fn footprints(b: &SceneBuilder) -> Vec<[f64; 4]> {
    let mut out = Vec::new();
    for o in b.objects.iter().filter(|o| o.name != "table") {
        let body = &b.phys.bodies[o.body];
        for ch in body.colliders() {
            let c = &b.phys.colliders[*ch];
            let local = c.position_wrt_parent().copied().unwrap_or_default();
            let aabb = c.shape().compute_aabb(&(*body.position() * local));
            out.push([
                f64::from(aabb.mins.x),
                f64::from(aabb.mins.y),
                f64::from(aabb.maxs.x),
                f64::from(aabb.maxs.y),
            ]);
        }
    }
    out
}

/// Rotation of `body` relative to `base` about the base's z axis, radians in (-π, π].
pub fn relative_yaw(base: &Pose, body: &Pose) -> f64 {
    let r = base.rotation.inverse() * body.rotation;
    let x = r * Vector3::x();
    x.y.atan2(x.x)
}
