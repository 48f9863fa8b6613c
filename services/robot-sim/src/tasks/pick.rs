//! Tasks that grasp from the table: lifting a lid by its handle, bread into a toaster, and the two
//! multi-stage tasks for Self-Replay (pick-and-place into a tray, stacking three blocks).

use miles::robot::Gripper;
use miles::se3::Pose;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{DemoStep, Evaluation, TaskScene, add_fragile, randomised, tcp_over, yaw_of};
use crate::geometry::{Rect, plate_with_holes};
use crate::world::{BodyKind, Material, Part, Role, SceneBuilder, SimWorld};

const BOX_TEAL: Material = Material::noisy(0.15, 0.5, 0.55, 90.0, 0.1);
const LID_BLUE: Material = Material::noisy(0.2, 0.3, 0.75, 90.0, 0.08);
const CHROME: Material = Material::noisy(0.7, 0.72, 0.75, 200.0, 0.06);
const BREAD: Material = Material::noisy(0.86, 0.7, 0.45, 160.0, 0.18);
const CRUST: Material = Material::noisy(0.55, 0.33, 0.15, 160.0, 0.15);
const RED: Material = Material::noisy(0.8, 0.12, 0.1, 120.0, 0.08);
const GREEN: Material = Material::noisy(0.15, 0.65, 0.2, 120.0, 0.08);
const BLUE: Material = Material::noisy(0.15, 0.25, 0.8, 120.0, 0.08);
const TRAY: Material = Material::noisy(0.85, 0.85, 0.8, 90.0, 0.06);

fn cube(half: f64, m: Material) -> Vec<Part> {
    vec![Part::cuboid([0.0, 0.0, half], [half, half, half], m)]
}

/// A TCP pose straight above the current one (same orientation).
fn lifted(p: &Pose, dz: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::from(p.translation.vector + Vector3::new(0.0, 0.0, dz)),
        p.rotation,
    )
}

/// A pose of a held object: position `at` (its frame origin, world), upright with yaw.
fn object_at(at: Vector3<f64>, yaw: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::from(at),
        nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// How the demonstrator grasps an object whose frame is at its bottom centre.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    /// The object's height.
    pub height_m: f64,
    /// How far under its top the fingertips close.
    pub below_top_m: f64,
    /// The fingers' opening on it.
    pub width_m: f64,
}

impl Grasp {
    /// The tool-centre-point pose that grasps the object at `obj`.
    pub fn tcp(&self, obj: &Pose) -> Pose {
        tcp_over(obj, Vector3::zeros(), self.height_m - self.below_top_m)
    }
}

/// The slice of bread, gripped by its crust (its thickness 14 mm).
pub const BREAD_GRASP: Grasp = Grasp {
    height_m: 0.091,
    below_top_m: 0.025,
    width_m: 0.014,
};

/// pick_and_place's 4 cm cube.
pub const CUBE_GRASP: Grasp = Grasp {
    height_m: 0.04,
    below_top_m: 0.015,
    width_m: 0.04,
};

/// Grasp an object of height `h` (frame at its bottom centre) at `grip_below_top` under its top.
fn grasp_steps(obj: &Pose, h: f64, grip_below_top: f64, stage: u32) -> Vec<DemoStep> {
    let at = Grasp {
        height_m: h,
        below_top_m: grip_below_top,
        width_m: 0.0,
    }
    .tcp(obj);
    vec![
        DemoStep::Stage(stage),
        DemoStep::Move {
            pose: lifted(&at, 0.05),
            speed: 0.08,
        },
        DemoStep::Move {
            pose: at,
            speed: 0.03,
        },
        DemoStep::Gripper(Gripper::Close),
        DemoStep::Wait(0.2),
    ]
}

/// Carry the held object to `goal` (its frame pose) from above, release, retreat.
fn place_steps(goal: &Pose, approach: f64, stage: u32) -> Vec<DemoStep> {
    let above = Isometry3::from_parts(
        Translation3::from(goal.translation.vector + Vector3::new(0.0, 0.0, approach)),
        goal.rotation,
    );
    vec![
        DemoStep::Stage(stage),
        DemoStep::MoveHeld {
            object_pose: above,
            speed: 0.08,
        },
        DemoStep::MoveHeld {
            object_pose: *goal,
            speed: 0.025,
        },
        DemoStep::Gripper(Gripper::Open),
        DemoStep::Wait(0.3),
        DemoStep::Lift(0.06),
    ]
}

pub fn open_lid(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let box_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    let bx = b.add_object(
        "box",
        Role::Fixture,
        BodyKind::Fixed,
        box_pose,
        vec![Part::cuboid([0.0, 0.0, 0.03], [0.06, 0.06, 0.03], BOX_TEAL)],
    );
    let lid_pose = box_pose * Isometry3::translation(0.0, 0.0, 0.06);
    let lid = b.add_object(
        "lid",
        Role::Task,
        BodyKind::Dynamic { mass: 0.15 },
        lid_pose,
        vec![
            Part::cuboid([0.0, 0.0, 0.005], [0.064, 0.064, 0.005], LID_BLUE),
            // A rim under the lid's edge keeps it seated on the box.
            Part::cuboid([0.0, 0.0625, -0.004], [0.064, 0.0015, 0.004], LID_BLUE),
            Part::cuboid([0.0, -0.0625, -0.004], [0.064, 0.0015, 0.004], LID_BLUE),
            Part::cuboid([0.0, 0.0, 0.0225], [0.02, 0.008, 0.0125], CHROME),
        ],
    );
    let bottle = add_fragile(b, &box_pose, [0.02, 0.11]);
    let start = tcp_over(&lid_pose, Vector3::new(-0.02, 0.01, 0.0), 0.12);
    TaskScene {
        start,
        held: None,
        held_in_hand: Isometry3::identity(),
        parts: vec![bx, lid, bottle],
        feature: Isometry3::identity(),
        tip: Vector3::zeros(),
        depth: 0.0,
    }
}

pub fn open_lid_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let lid = world.object_pose(scene.parts[1]);
    // Fingertips 4 mm above the lid's plate, around the handle.
    let at = tcp_over(&lid, Vector3::zeros(), 0.014);
    vec![
        DemoStep::Stage(0),
        DemoStep::Move {
            pose: lifted(&at, 0.04),
            speed: 0.08,
        },
        DemoStep::Move {
            pose: at,
            speed: 0.025,
        },
        DemoStep::Gripper(Gripper::Close),
        DemoStep::Wait(0.2),
        DemoStep::Stage(1),
        DemoStep::Move {
            pose: lifted(&at, 0.10),
            speed: 0.05,
        },
        DemoStep::Wait(0.3),
    ]
}

pub fn evaluate_lid(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let bx = world.object_pose(scene.parts[0]);
    let lid = world.object_pose(scene.parts[1]);
    let rise = lid.translation.z - (bx.translation.z + 0.06);
    let held = world.robot.gripper.held == Some(scene.parts[1]);
    Evaluation {
        success: rise >= 0.05,
        progress: (rise / 0.05).clamp(0.0, 1.0),
        stage: u32::from(held),
    }
}

pub fn bread(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let toaster_pose = randomised(b, rng, 0.55, 0.06, 0.0);
    let mut parts = vec![Part::cuboid([0.0, 0.0, 0.01], [0.09, 0.06, 0.01], CHROME)];
    parts.extend(
        plate_with_holes(0.09, 0.06, 0.02, 0.08, &[Rect::new(0.0, 0.0, 0.055, 0.013)])
            .iter()
            .map(|c| Part::from_cuboid(c, CHROME)),
    );
    let toaster = b.add_object(
        "toaster",
        Role::Fixture,
        BodyKind::Fixed,
        toaster_pose,
        parts,
    );
    let offset = Point3::new(
        rng.random_range(-0.01..=0.01),
        -0.16 + rng.random_range(-0.01..=0.01),
        0.0,
    );
    let p = toaster_pose * offset;
    let bread_pose = object_at(Vector3::new(p.x, p.y, 0.0), yaw_of(&toaster_pose));
    let bread = b.add_object(
        "bread",
        Role::Task,
        BodyKind::Dynamic { mass: 0.05 },
        bread_pose,
        vec![
            Part::cuboid([0.0, 0.0, 0.044], [0.044, 0.007, 0.044], BREAD),
            Part::cuboid([0.0, 0.0, 0.0895], [0.045, 0.0075, 0.0015], CRUST),
        ],
    );
    let bottle = add_fragile(b, &toaster_pose, [0.13, -0.05]);
    let start = tcp_over(&bread_pose, Vector3::new(-0.02, 0.0, 0.0), 0.17);
    TaskScene {
        start,
        held: None,
        held_in_hand: Isometry3::identity(),
        parts: vec![toaster, bread, bottle],
        feature: Isometry3::translation(0.0, 0.0, 0.10),
        tip: Vector3::zeros(),
        depth: 0.06,
    }
}

pub fn bread_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let toaster = world.object_pose(scene.parts[0]);
    let bread = world.object_pose(scene.parts[1]);
    let g = BREAD_GRASP;
    let mut steps = grasp_steps(&bread, g.height_m, g.below_top_m, 0);
    steps.push(DemoStep::Lift(0.12));
    steps.extend(bread_place_steps(scene, &toaster));
    steps
}

/// The bread carried into the slot of the toaster at `toaster` (stage 1).
pub fn bread_place_steps(scene: &TaskScene, toaster: &Pose) -> Vec<DemoStep> {
    let slot_top = toaster * scene.feature;
    let goal = object_at(
        slot_top.translation.vector - Vector3::new(0.0, 0.0, scene.depth),
        yaw_of(toaster),
    );
    place_steps(&goal, scene.depth + 0.03, 1)
}

pub fn evaluate_bread(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let toaster = world.object_pose(scene.parts[0]);
    let bread = world.object_pose(scene.parts[1]);
    let centre = bread * Point3::new(0.0, 0.0, 0.045);
    let local = toaster.inverse() * centre;
    let in_slot = local.x.abs() < 0.055 && local.y.abs() < 0.013 && local.z < 0.10;
    let held = world.robot.gripper.held == Some(scene.parts[1]);
    let depth = (0.10 + 0.045 - local.z).max(0.0);
    Evaluation {
        success: in_slot && !held,
        progress: if in_slot { (depth / 0.1).min(1.0) } else { 0.0 },
        stage: u32::from(held || in_slot),
    }
}

pub fn pick_and_place(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let cube_pose = randomised(b, rng, 0.45, -0.08, 0.0);
    let tray_pose = randomised(b, rng, 0.52, 0.10, 0.0);
    let c = b.add_object(
        "red_cube",
        Role::Task,
        BodyKind::Dynamic { mass: 0.08 },
        cube_pose,
        cube(0.02, RED),
    );
    let mut parts = vec![Part::cuboid([0.0, 0.0, 0.0025], [0.07, 0.07, 0.0025], TRAY)];
    parts.extend(
        plate_with_holes(0.07, 0.07, 0.005, 0.025, &[Rect::new(0.0, 0.0, 0.05, 0.05)])
            .iter()
            .map(|c| Part::from_cuboid(c, TRAY)),
    );
    let tray = b.add_object("tray", Role::Fixture, BodyKind::Fixed, tray_pose, parts);
    let bottle = add_fragile(b, &cube_pose, [0.1, -0.07]);
    let start = tcp_over(&cube_pose, Vector3::new(-0.02, 0.01, 0.0), 0.12);
    TaskScene {
        start,
        held: None,
        held_in_hand: Isometry3::identity(),
        parts: vec![c, tray, bottle],
        feature: Isometry3::translation(0.0, 0.0, 0.005),
        tip: Vector3::zeros(),
        depth: 0.0,
    }
}

pub fn pick_and_place_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let cube = world.object_pose(scene.parts[0]);
    let tray = world.object_pose(scene.parts[1]);
    let g = CUBE_GRASP;
    let mut steps = grasp_steps(&cube, g.height_m, g.below_top_m, 0);
    steps.push(DemoStep::Lift(0.08));
    steps.extend(tray_place_steps(scene, &tray));
    steps
}

/// The cube carried onto the floor of the tray at `tray` (stage 1).
pub fn tray_place_steps(scene: &TaskScene, tray: &Pose) -> Vec<DemoStep> {
    let floor = tray * scene.feature;
    let goal = object_at(
        floor.translation.vector + Vector3::new(0.0, 0.0, 0.006),
        yaw_of(tray),
    );
    place_steps(&goal, 0.07, 1)
}

pub fn evaluate_pick_and_place(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let cube = world.object_pose(scene.parts[0]);
    let tray = world.object_pose(scene.parts[1]);
    let local = tray.inverse() * cube * Point3::origin();
    let inside = local.x.abs() < 0.035 && local.y.abs() < 0.035 && local.z < 0.02;
    let held = world.robot.gripper.held == Some(scene.parts[0]);
    Evaluation {
        success: inside && !held,
        progress: if inside {
            1.0
        } else if held {
            0.5
        } else {
            0.0
        },
        stage: u32::from(held || inside),
    }
}

pub fn stack(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let blue_pose = randomised(b, rng, 0.52, 0.0, 0.0);
    let place = |rng: &mut ChaCha8Rng, dx: f64, dy: f64| {
        let p = blue_pose
            * Point3::new(
                dx + rng.random_range(-0.01..=0.01),
                dy + rng.random_range(-0.01..=0.01),
                0.0,
            );
        object_at(
            Vector3::new(p.x, p.y, 0.0),
            yaw_of(&blue_pose) + rng.random_range(-0.1..=0.1),
        )
    };
    let green_pose = place(rng, -0.08, -0.09);
    let red_pose = place(rng, 0.06, -0.10);
    let blue = b.add_object(
        "blue_block",
        Role::Task,
        BodyKind::Dynamic { mass: 0.3 },
        blue_pose,
        cube(0.025, BLUE),
    );
    let green = b.add_object(
        "green_block",
        Role::Task,
        BodyKind::Dynamic { mass: 0.08 },
        green_pose,
        cube(0.02, GREEN),
    );
    let red = b.add_object(
        "red_block",
        Role::Task,
        BodyKind::Dynamic { mass: 0.06 },
        red_pose,
        cube(0.0175, RED),
    );
    let bottle = add_fragile(b, &blue_pose, [0.02, 0.11]);
    let start = tcp_over(&green_pose, Vector3::new(-0.02, 0.01, 0.0), 0.12);
    TaskScene {
        start,
        held: None,
        held_in_hand: Isometry3::identity(),
        parts: vec![blue, green, red, bottle],
        feature: Isometry3::identity(),
        tip: Vector3::zeros(),
        depth: 0.0,
    }
}

pub fn stack_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let blue = world.object_pose(scene.parts[0]);
    let green = world.object_pose(scene.parts[1]);
    let red = world.object_pose(scene.parts[2]);
    let yaw = yaw_of(&blue);
    let mut steps = grasp_steps(&green, 0.04, 0.015, 0);
    steps.push(DemoStep::Lift(0.08));
    let on_blue = object_at(
        blue.translation.vector + Vector3::new(0.0, 0.0, 0.05 + 0.003),
        yaw,
    );
    steps.extend(place_steps(&on_blue, 0.05, 1));
    steps.extend(grasp_steps(&red, 0.035, 0.012, 2));
    steps.push(DemoStep::Lift(0.1));
    let on_green = object_at(
        blue.translation.vector + Vector3::new(0.0, 0.0, 0.09 + 0.003),
        yaw,
    );
    steps.extend(place_steps(&on_green, 0.05, 3));
    steps
}

/// `top` rests on `bottom` (frames at bottom centres; `h` = bottom's height).
fn stacked(bottom: &Pose, top: &Pose, h: f64) -> bool {
    let d = top.translation.vector - bottom.translation.vector;
    d.xy().norm() < 0.012 && (d.z - h).abs() < 0.006
}

pub fn evaluate_stack(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let blue = world.object_pose(scene.parts[0]);
    let green = world.object_pose(scene.parts[1]);
    let red = world.object_pose(scene.parts[2]);
    let held = world.robot.gripper.held;
    let g_on_b = stacked(&blue, &green, 0.05) && held != Some(scene.parts[1]);
    let r_on_g = stacked(&green, &red, 0.04) && held != Some(scene.parts[2]);
    let stage = if r_on_g && g_on_b {
        4
    } else if held == Some(scene.parts[2]) {
        3
    } else if g_on_b {
        2
    } else if held == Some(scene.parts[1]) {
        1
    } else {
        0
    };
    Evaluation {
        success: g_on_b && r_on_g,
        progress: stage as f64 / 4.0,
        stage: stage.min(3),
    }
}
