//! Insertion tasks with the tool already in the hand (as in the MILES paper): USB stick, three-pin
//! plug, key (insert + twist against a sprung lock) and screwdriver (insert in slot + twist). The USB
//! port comes in [`USB_INSTANCES`] (MILES B.5: housings and hole placements that differ).

use miles::se3::Pose;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand_chacha::ChaCha8Rng;

use super::{DemoStep, Evaluation, TaskScene, add_fragile, down, randomised, relative_yaw, yaw_of};
use crate::geometry::{Rect, plate_with_holes};
use crate::world::{BodyKind, Material, Part, Role, SceneBuilder, SimWorld};

const PLASTIC_GREY: Material = Material::noisy(0.35, 0.37, 0.40, 150.0, 0.1);
const PORT_BLACK: Material = Material::noisy(0.12, 0.12, 0.13, 200.0, 0.1);
const METAL: Material = Material::noisy(0.72, 0.72, 0.75, 300.0, 0.06);
const BRASS: Material = Material::noisy(0.78, 0.62, 0.25, 220.0, 0.08);
const WHITE: Material = Material::noisy(0.92, 0.92, 0.9, 120.0, 0.04);
const BLUE: Material = Material::noisy(0.15, 0.3, 0.8, 100.0, 0.08);

fn holed(hx: f64, hy: f64, z0: f64, thickness: f64, holes: &[Rect], m: Material) -> Vec<Part> {
    plate_with_holes(hx, hy, z0, thickness, holes)
        .iter()
        .map(|c| Part::from_cuboid(c, m))
        .collect()
}

/// Where the demonstration starts: above and a little behind the feature, pointing down.
fn start_over(fixture: &Pose, feature_top: f64, tip: f64) -> Pose {
    let p = fixture * Point3::new(-0.02, 0.01, feature_top);
    Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z + tip + 0.06),
        down(yaw_of(fixture)),
    )
}

/// One USB port fixture (MILES B.5's control family, `usb_insertion_i<k>`): the housing's half
/// sizes (its height sets the port plate's, and so the feature top's, height above the table)
/// and colour, and where the port's hole sits on the plate. The plate, the hole's size (0.4 mm
/// clearance per side) and its depth are every instance's: the insertion itself is alike, the
/// scene around it differs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PortShape {
    pub housing_half_m: [f64; 3],
    pub colour: [f32; 3],
    pub hole_offset_m: [f64; 2],
}

const fn port(housing_half_m: [f64; 3], colour: [f32; 3], hole_offset_m: [f64; 2]) -> PortShape {
    PortShape {
        housing_half_m,
        colour,
        hole_offset_m,
    }
}

/// The seven ports: 0 is usb_insertion's own; 0–4 train, 5 held out within their range, 6
/// beyond it (the largest and tallest housing, the hole furthest off centre).
pub const USB_INSTANCES: [PortShape; 7] = [
    port([0.03, 0.025, 0.015], [0.35, 0.37, 0.40], [0.0, 0.0]),
    port([0.035, 0.03, 0.01], [0.85, 0.85, 0.82], [0.006, 0.0]),
    port([0.028, 0.022, 0.02], [0.7, 0.15, 0.12], [-0.006, 0.004]),
    port([0.04, 0.028, 0.0125], [0.2, 0.55, 0.25], [0.0, -0.005]),
    port([0.032, 0.032, 0.0225], [0.85, 0.75, 0.2], [0.008, 0.006]),
    port([0.033, 0.027, 0.016], [0.1, 0.55, 0.55], [-0.004, -0.003]),
    port([0.045, 0.036, 0.03], [0.4, 0.2, 0.5], [-0.009, 0.007]),
];

/// The port plate over the housing: its half sizes and thickness (every instance's).
const PORT_PLATE_M: [f64; 3] = [0.02, 0.015, 0.015];

pub fn usb(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, instance: u8) -> TaskScene {
    let shape = &USB_INSTANCES[instance as usize];
    let port_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    let [hx, hy, hz] = shape.housing_half_m;
    let [px, py, thickness] = PORT_PLATE_M;
    let top = 2.0 * hz + thickness;
    let [cr, cg, cb] = shape.colour;
    let mut parts = vec![Part::cuboid(
        [0.0, 0.0, hz],
        [hx, hy, hz],
        Material::noisy(cr, cg, cb, 150.0, 0.1),
    )];
    let [ox, oy] = shape.hole_offset_m;
    parts.extend(holed(
        px,
        py,
        2.0 * hz,
        thickness,
        &[Rect::new(ox, oy, 0.0064, 0.00265)],
        PORT_BLACK,
    ));
    let port = b.add_object("usb_port", Role::Fixture, BodyKind::Fixed, port_pose, parts);
    let tip = 0.015;
    let start = start_over(&port_pose, top, tip);
    let stick = b.add_object(
        "usb_stick",
        Role::Task,
        BodyKind::Dynamic { mass: 0.02 },
        start,
        vec![
            Part::cuboid([0.0, 0.0, -0.012], [0.008, 0.004, 0.015], BLUE),
            Part::cuboid([0.0, 0.0, 0.009], [0.006, 0.00225, 0.006], METAL),
        ],
    );
    let bottle = add_fragile(b, &port_pose, [0.0, 0.09]);
    TaskScene {
        start,
        held: Some((stick, 0.008)),
        held_in_hand: Isometry3::identity(),
        parts: vec![port, stick, bottle],
        feature: Isometry3::translation(ox, oy, top),
        tip: Vector3::new(0.0, 0.0, tip),
        depth: 0.011,
    }
}

pub fn plug(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let socket_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    let top = 0.048;
    // Pins in the socket frame: earth (3 x 6 mm) and live/neutral (6 x 3 mm), 0.5 mm clearance.
    let pins = [
        (0.0, 0.009, 0.0015, 0.003),
        (-0.011, -0.007, 0.003, 0.0015),
        (0.011, -0.007, 0.003, 0.0015),
    ];
    let holes: Vec<Rect> = pins
        .iter()
        .map(|&(x, y, hx, hy)| Rect::new(x, y, hx + 0.0005, hy + 0.0005))
        .collect();
    let mut parts = vec![Part::cuboid(
        [0.0, 0.0, 0.015],
        [0.035, 0.035, 0.015],
        PLASTIC_GREY,
    )];
    parts.extend(holed(0.028, 0.028, 0.03, 0.018, &holes, WHITE));
    let socket = b.add_object("socket", Role::Fixture, BodyKind::Fixed, socket_pose, parts);
    let tip = 0.014;
    let start = start_over(&socket_pose, top, tip);
    // The tool frame is the end-effector frame: its y axis is the socket's -y.
    let mut plug_parts = vec![Part::cuboid(
        [0.0, 0.0, -0.012],
        [0.02, 0.015, 0.012],
        WHITE,
    )];
    for &(x, y, hx, hy) in &pins {
        plug_parts.push(Part::cuboid([x, -y, 0.007], [hx, hy, 0.007], BRASS));
    }
    let plug = b.add_object(
        "plug",
        Role::Task,
        BodyKind::Dynamic { mass: 0.05 },
        start,
        plug_parts,
    );
    let bottle = add_fragile(b, &socket_pose, [0.02, 0.095]);
    TaskScene {
        start,
        held: Some((plug, 0.03)),
        held_in_hand: Isometry3::identity(),
        parts: vec![socket, plug, bottle],
        feature: Isometry3::translation(0.0, 0.0, top),
        tip: Vector3::new(0.0, 0.0, tip),
        depth: 0.012,
    }
}

/// A sprung rotor with a slot on a fixed base: the lock cylinder, or the screw head.
struct Rotor {
    outer: f64,
    slot: Rect,
    slot_depth: f64,
    base_height: f64,
    stiffness: f64,
    mass: f64,
}

fn add_rotor(
    b: &mut SceneBuilder,
    base_pose: &Pose,
    base_parts: Vec<Part>,
    r: &Rotor,
    names: [&str; 2],
) -> (usize, usize, f64) {
    let base = b.add_object(
        names[0],
        Role::Fixture,
        BodyKind::Fixed,
        *base_pose,
        base_parts,
    );
    let floor = 0.002;
    let mut parts = vec![Part::cuboid(
        [0.0, 0.0, floor / 2.0],
        [r.outer, r.outer, floor / 2.0],
        BRASS,
    )];
    parts.extend(holed(
        r.outer,
        r.outer,
        floor,
        r.slot_depth,
        &[r.slot],
        BRASS,
    ));
    let top = floor + r.slot_depth;
    // A red index mark shows how far the rotor has turned.
    parts.push(Part::cuboid(
        [r.outer * 0.7, r.outer * 0.7, top + 0.0005],
        [0.002, 0.002, 0.0005],
        Material::plain(0.85, 0.1, 0.1),
    ));
    let rotor_pose = base_pose * Isometry3::translation(0.0, 0.0, r.base_height);
    let rotor = b.add_object(
        names[1],
        Role::Task,
        BodyKind::Dynamic { mass: r.mass },
        rotor_pose,
        parts,
    );
    let lim = 100f64.to_radians();
    b.add_revolute(
        base,
        rotor,
        [0.0, 0.0, r.base_height],
        r.stiffness,
        r.stiffness * 0.1,
        [-lim, lim],
    );
    (base, rotor, top)
}

pub fn key(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let base_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    let rotor = Rotor {
        outer: 0.015,
        slot: Rect::new(0.0, 0.0, 0.00525, 0.0013),
        slot_depth: 0.015,
        base_height: 0.04,
        stiffness: 0.08,
        mass: 0.05,
    };
    let base_parts = vec![Part::cuboid(
        [0.0, 0.0, 0.02],
        [0.03, 0.03, 0.02],
        PLASTIC_GREY,
    )];
    let (base, rotor_obj, top) =
        add_rotor(b, &base_pose, base_parts, &rotor, ["lock", "lock_cylinder"]);
    let tip = 0.015;
    let start = start_over(&base_pose, rotor.base_height + top, tip);
    let key = b.add_object(
        "key",
        Role::Task,
        BodyKind::Dynamic { mass: 0.015 },
        start,
        vec![
            Part::cuboid([0.0, 0.0, -0.008], [0.009, 0.0015, 0.009], BRASS),
            Part::cuboid([0.0, 0.0, 0.008], [0.005, 0.001, 0.007], METAL),
        ],
    );
    let bottle = add_fragile(b, &base_pose, [0.0, 0.09]);
    TaskScene {
        start,
        held: Some((key, 0.003)),
        held_in_hand: Isometry3::identity(),
        parts: vec![base, rotor_obj, key, bottle],
        feature: Isometry3::translation(0.0, 0.0, top),
        tip: Vector3::new(0.0, 0.0, tip),
        depth: 0.010,
    }
}

pub fn screwdriver(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> TaskScene {
    let base_pose = randomised(b, rng, 0.5, 0.0, 0.0);
    let rotor = Rotor {
        outer: 0.011,
        slot: Rect::new(0.0, 0.0, 0.007, 0.0009),
        slot_depth: 0.004,
        base_height: 0.04,
        stiffness: 0.06,
        mass: 0.02,
    };
    let base_parts = vec![Part::cuboid(
        [0.0, 0.0, 0.02],
        [0.04, 0.04, 0.02],
        super::WOOD,
    )];
    let (base, rotor_obj, top) =
        add_rotor(b, &base_pose, base_parts, &rotor, ["wood_block", "screw"]);
    let tip = 0.042;
    let start = start_over(&base_pose, rotor.base_height + top, tip);
    let tool = b.add_object(
        "screwdriver",
        Role::Task,
        BodyKind::Dynamic { mass: 0.04 },
        start,
        vec![
            Part::cuboid(
                [0.0, 0.0, -0.015],
                [0.007, 0.007, 0.02],
                Material::noisy(0.85, 0.2, 0.1, 80.0, 0.1),
            ),
            Part::cylinder_z([0.0, 0.0, 0.02], 0.0025, 0.015, METAL),
            Part::cuboid([0.0, 0.0, 0.0385], [0.006, 0.0006, 0.0035], METAL),
        ],
    );
    let bottle = add_fragile(b, &base_pose, [0.0, 0.09]);
    TaskScene {
        start,
        held: Some((tool, 0.014)),
        held_in_hand: Isometry3::identity(),
        parts: vec![base, rotor_obj, tool, bottle],
        feature: Isometry3::translation(0.0, 0.0, top),
        tip: Vector3::new(0.0, 0.0, tip),
        depth: 0.003,
    }
}

/// The held tool's pose that puts its tip `height` above the feature of `object` (negative: below).
fn tool_over(object: &Pose, feature: &Pose, tip: &Vector3<f64>, height: f64) -> Pose {
    let f = object * feature;
    Isometry3::from_parts(
        Translation3::from(f.translation.vector + Vector3::new(0.0, 0.0, tip.z + height)),
        down(yaw_of(object)),
    )
}

/// Tip depth below the feature and lateral offset, in the feature object's frame.
fn tip_in(object: &Pose, feature: &Pose, tool: &Pose, tip: &Vector3<f64>) -> (f64, Vector3<f64>) {
    let tip_world = tool * Point3::from(*tip);
    let local = (object * feature).inverse() * tip_world;
    (-local.z, local.coords)
}

pub fn insert_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let fixture = world.object_pose(scene.parts[0]);
    vec![
        DemoStep::Stage(0),
        DemoStep::MoveHeld {
            object_pose: tool_over(&fixture, &scene.feature, &scene.tip, 0.008),
            speed: 0.05,
        },
        DemoStep::MoveHeld {
            object_pose: tool_over(&fixture, &scene.feature, &scene.tip, -scene.depth),
            speed: 0.012,
        },
        DemoStep::Wait(0.3),
    ]
}

pub fn evaluate_insert(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let fixture = world.object_pose(scene.parts[0]);
    let tool = world.object_pose(scene.parts[1]);
    let (depth, lateral) = tip_in(&fixture, &scene.feature, &tool, &scene.tip);
    let aligned = lateral.x.abs() < 0.002 && lateral.y.abs() < 0.002;
    Evaluation {
        success: aligned && depth >= 0.75 * scene.depth,
        progress: (depth / scene.depth).clamp(0.0, 1.0),
        stage: 0,
    }
}

pub fn twist_script(scene: &TaskScene, world: &SimWorld) -> Vec<DemoStep> {
    let rotor = world.object_pose(scene.parts[1]);
    vec![
        DemoStep::Stage(0),
        DemoStep::MoveHeld {
            object_pose: tool_over(&rotor, &scene.feature, &scene.tip, 0.008),
            speed: 0.05,
        },
        DemoStep::MoveHeld {
            object_pose: tool_over(&rotor, &scene.feature, &scene.tip, -scene.depth),
            speed: 0.012,
        },
        DemoStep::Stage(1),
        DemoStep::Twist {
            angle: std::f64::consts::FRAC_PI_2,
            speed: 0.6,
        },
        DemoStep::Wait(0.3),
    ]
}

pub fn evaluate_twist(scene: &TaskScene, world: &SimWorld) -> Evaluation {
    let base = world.object_pose(scene.parts[0]);
    let rotor = world.object_pose(scene.parts[1]);
    let tool = world.object_pose(scene.parts[2]);
    let angle = relative_yaw(&base, &rotor).abs();
    let (depth, _) = tip_in(&rotor, &scene.feature, &tool, &scene.tip);
    let inserted = depth >= 0.5 * scene.depth;
    let turned = angle.to_degrees() >= 80.0;
    Evaluation {
        success: inserted && turned,
        progress: 0.5 * (depth / scene.depth).clamp(0.0, 1.0)
            + 0.5 * (angle / std::f64::consts::FRAC_PI_2).clamp(0.0, 1.0),
        stage: u32::from(inserted),
    }
}
