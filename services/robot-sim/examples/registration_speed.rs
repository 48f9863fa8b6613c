//! Benchmark of the fine alignment's image registration (`miles::vision::register`), the part
//! of a MILES or Self-Replay episode that costs the most CPU: a 128² wrist image of
//! usb_insertion (seed 3) registered against the view after a small hand move (4 mm, −3 mm,
//! 3°), with and without a mask, `runs` times; prints the wall time (p50, min) and the result
//! in full so that a faster registration can be checked to return the very same numbers.
//!
//! `cargo run --release -p miles-robot-sim --example registration_speed -- [runs]` (default 20)
use std::time::Instant;

use miles::robot::ImageEncoding;
use miles::se3::Pose;
use miles::vision::{RegisterConfig, ServoImage, register};
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::motion;
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .map_or(20, |a| a.parse().expect("runs"));
    let mut ep = Episode::reset(
        TaskKind::UsbInsertion,
        3,
        Variation::default(),
        RobotConfig::default(),
    );
    let wrist = |ep: &Episode| {
        ServoImage::from_image(&ep.capture(128, ImageEncoding::Rgb8).wrist_rgb).expect("image")
    };
    let reference = wrist(&ep);
    let here = ep.world.tcp_pose();
    let step = Pose::from_parts(
        Translation3::new(0.004, -0.003, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3f64.to_radians()),
    );
    motion::move_to(&mut ep.world, here * step, 0.1);
    let live = wrist(&ep);
    // A mask as the servo's calibration leaves it: a band at the bottom (the fingers) left out.
    let mask: Vec<bool> = (0..128 * 128).map(|i| i / 128 < 112).collect();
    let cfg = RegisterConfig::default();
    for (name, m) in [("no mask", None), ("masked", Some(mask.as_slice()))] {
        let mut times = Vec::with_capacity(runs);
        let mut result = None;
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            result = register(&reference, &live, m, &cfg);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        let r = result.expect("the images overlap");
        println!(
            "register 128², {name}: p50 {:.1} ms, min {:.1} ms over {} runs; shift u {:?} v {:?} theta {:?} score {:?}",
            times[times.len() / 2],
            times[0],
            times.len(),
            r.shift.u,
            r.shift.v,
            r.shift.theta,
            r.score
        );
    }
}
