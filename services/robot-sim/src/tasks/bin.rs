//! Markers in bins (MILES B.5, the official code's `bin_generalization`): the marker starts in
//! the hand; drop it into the bin. The bin comes in [`BIN_INSTANCES`] — openings, heights, wall
//! thicknesses and colours that differ — so that a policy trained on some instances can be
//! tried on ones it never saw. Instances 0–4 are for training; 5 lies inside their range (a
//! new colour, a middle size), 6 outside it (the narrowest and tallest).
//!
//! Instance parameters come from this const table, never from the scene's random draws: one
//! seed gives every instance the same placement.

use miles::se3::Pose;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand_chacha::ChaCha8Rng;

use super::{DemoStep, Evaluation, TaskScene, add_fragile, down, randomised, yaw_of};
use crate::geometry::{Rect, plate_with_holes};
use crate::world::{BodyKind, Material, Part, Role, SceneBuilder, SimWorld};

/// One bin: its inner opening (full sizes, m), wall height and thickness, and colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BinShape {
    pub opening_m: [f64; 2],
    pub height_m: f64,
    pub wall_m: f64,
    pub colour: [f32; 3],
}

const fn bin(ox: f64, oy: f64, h: f64, w: f64, colour: [f32; 3]) -> BinShape {
    BinShape {
        opening_m: [ox, oy],
        height_m: h,
        wall_m: w,
        colour,
    }
}

/// The seven bins: 0–4 train, 5 held out within their range, 6 held out beyond it.
pub const BIN_INSTANCES: [BinShape; 7] = [
    bin(0.08, 0.08, 0.06, 0.006, [0.15, 0.3, 0.8]),
    bin(0.10, 0.07, 0.05, 0.008, [0.85, 0.35, 0.1]),
    bin(0.12, 0.09, 0.08, 0.006, [0.2, 0.65, 0.25]),
    bin(0.07, 0.10, 0.07, 0.010, [0.9, 0.8, 0.15]),
    bin(0.06, 0.06, 0.09, 0.006, [0.55, 0.25, 0.7]),
    bin(0.09, 0.085, 0.07, 0.007, [0.1, 0.6, 0.6]),
    bin(0.055, 0.055, 0.11, 0.006, [0.85, 0.85, 0.8]),
];

/// The marker: 10 cm long, held 2 cm from its top; its frame is the grasp, +z along the
/// marker towards the tip (down when held as the demonstrator holds it).
const MARKER_RADIUS_M: f64 = 0.008;
const MARKER_HALF_LENGTH_M: f64 = 0.05;
const MARKER_CENTRE_M: f64 = 0.03;
const MARKER_TIP_M: f64 = MARKER_CENTRE_M + MARKER_HALF_LENGTH_M;

/// How far below the rim the demonstrator lets go of the marker's tip: deeper in the taller
/// bins, so that the marker drops in upright.
fn release_depth(shape: &BinShape) -> f64 {
    (0.35 * shape.height_m).max(0.02)
}

/// The bin's parts in its frame: a floor and four walls around the opening.
fn bin_parts(shape: &BinShape) -> Vec<Part> {
    let m = Material::noisy(
        shape.colour[0],
        shape.colour[1],
        shape.colour[2],
        110.0,
        0.08,
    );
    let (hx, hy) = (
        shape.opening_m[0] / 2.0 + shape.wall_m,
        shape.opening_m[1] / 2.0 + shape.wall_m,
    );
    let floor = 0.004;
    let mut parts = vec![Part::cuboid(
        [0.0, 0.0, floor / 2.0],
        [hx, hy, floor / 2.0],
        m,
    )];
    let opening = Rect::new(0.0, 0.0, shape.opening_m[0] / 2.0, shape.opening_m[1] / 2.0);
    parts.extend(
        plate_with_holes(hx, hy, floor, shape.height_m - floor, &[opening])
            .iter()
            .map(|c| Part::from_cuboid(c, m)),
    );
    parts
}

/// The held marker's pose with its tip `height` above the middle of the bin's rim.
fn marker_over(bin: &Pose, shape: &BinShape, height: f64) -> Pose {
    let rim = bin * Point3::new(0.0, 0.0, shape.height_m);
    Isometry3::from_parts(
        Translation3::new(rim.x, rim.y, rim.z + height + MARKER_TIP_M),
        down(yaw_of(bin)),
    )
}

pub fn marker_in_bin(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, instance: u8) -> TaskScene {
    let shape = BIN_INSTANCES[instance as usize];
    let bin_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    // A light bin: a careless motion near its rim shoves it.
    let bin = b.add_object(
        "bin",
        Role::Task,
        BodyKind::Dynamic { mass: 0.2 },
        bin_pose,
        bin_parts(&shape),
    );
    // Above and a little behind the opening, as the insertion tasks start.
    let over = marker_over(&bin_pose, &shape, 0.06);
    let start = Translation3::from(bin_pose.rotation * Vector3::new(-0.02, 0.01, 0.0)) * over;
    let marker = b.add_object(
        "marker",
        Role::Task,
        BodyKind::Dynamic { mass: 0.015 },
        start,
        vec![Part::cylinder_z(
            [0.0, 0.0, MARKER_CENTRE_M],
            MARKER_RADIUS_M,
            MARKER_HALF_LENGTH_M,
            Material::noisy(0.1, 0.1, 0.12, 200.0, 0.05),
        )],
    );
    let bottle = add_fragile(b, &bin_pose, [0.0, 0.13]);
    TaskScene {
        start,
        held: Some((marker, 2.0 * MARKER_RADIUS_M)),
        held_in_hand: Isometry3::identity(),
        parts: vec![bin, marker, bottle],
        feature: Isometry3::translation(0.0, 0.0, shape.height_m),
        tip: Vector3::new(0.0, 0.0, MARKER_TIP_M),
        depth: release_depth(&shape),
    }
}

/// Over the opening, down until the tip is below the rim, let go, wait, lift away.
pub fn marker_in_bin_script(scene: &TaskScene, world: &SimWorld, instance: u8) -> Vec<DemoStep> {
    let shape = BIN_INSTANCES[instance as usize];
    let bin = world.object_pose(scene.parts[0]);
    vec![
        DemoStep::Stage(0),
        DemoStep::MoveHeld {
            object_pose: marker_over(&bin, &shape, 0.02),
            speed: 0.05,
        },
        DemoStep::MoveHeld {
            object_pose: marker_over(&bin, &shape, -scene.depth),
            speed: 0.02,
        },
        DemoStep::Gripper(miles::robot::Gripper::Open),
        DemoStep::Wait(0.5),
        DemoStep::Lift(0.08),
    ]
}

/// Success: the marker's middle inside the bin's opening, below the rim plus a quarter of the
/// marker's length, and the hand no longer holding it.
pub fn evaluate_marker_in_bin(scene: &TaskScene, world: &SimWorld, instance: u8) -> Evaluation {
    let shape = BIN_INSTANCES[instance as usize];
    let bin = world.object_pose(scene.parts[0]);
    let marker = world.object_pose(scene.parts[1]);
    let middle = bin.inverse() * marker * Point3::new(0.0, 0.0, MARKER_CENTRE_M);
    let inside = middle.x.abs() < shape.opening_m[0] / 2.0
        && middle.y.abs() < shape.opening_m[1] / 2.0
        && middle.z < shape.height_m + MARKER_HALF_LENGTH_M / 2.0;
    let held = world.robot.gripper.held == Some(scene.parts[1]);
    let tip = bin.inverse() * marker * Point3::new(0.0, 0.0, MARKER_TIP_M);
    let tip_in = tip.x.abs() < shape.opening_m[0] / 2.0
        && tip.y.abs() < shape.opening_m[1] / 2.0
        && tip.z < shape.height_m;
    Evaluation {
        success: inside && !held,
        progress: if inside && !held {
            1.0
        } else if tip_in {
            0.5
        } else {
            0.0
        },
        stage: 0,
    }
}
