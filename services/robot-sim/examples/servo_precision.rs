//! Benchmark of the fine alignment (`miles::servo`), judged with the simulator's ground truth:
//! the reference image is taken at a pick bottleneck of stack_blocks (seed 1); in 12 other
//! scenes (validation seeds 11000–11011) the hand starts within ±12 mm / ±6° of that scene's true
//! bottleneck and `align_to_reference` runs; printed: the horizontal error before and after,
//! per scene and as median / worst, and the wall time per alignment.
//!
//! `cargo run --release -p miles-robot-sim --example servo_precision -- [block] [distractors]`
//! (block: 1 green = stage 0, 2 red = stage 2's block without the stack; default 1, 0).
//! Environment: `SIGMA`, `CALIB`, `GAIN` override the servo's centre weighting, calibration
//! step and gain; `SERVO_DUMP=dir` writes the reference, true-bottleneck and final images.
use miles::robot::{Gripper, ImageEncoding};
use miles::se3::Pose;
use miles::servo::{ServoConfig, align_to_reference};
use miles::vision::ServoImage;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::in_process::InProcessArm;
use miles_robot_sim::motion;
use miles_robot_sim::tasks::{TaskKind, tcp_over};
use miles_robot_sim::world::RobotConfig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

fn bottleneck(ep: &Episode, part: usize, h: f64) -> Pose {
    let obj = ep.world.object_pose(ep.scene.parts[part]);
    let at = tcp_over(&obj, Vector3::zeros(), h - 0.015);
    Pose::from_parts(
        Translation3::from(at.translation.vector + Vector3::new(0.0, 0.0, 0.05)),
        at.rotation,
    )
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let part: usize = args.get(1).map_or(1, |a| a.parse().unwrap());
    let h = [0.05, 0.04, 0.035][part];
    let distractors: u32 = args.get(2).map_or(0, |a| a.parse().unwrap());
    let task = TaskKind::StackBlocks;
    let mut ref_ep = Episode::reset(task, 1, Variation::default(), RobotConfig::default());
    let bn = bottleneck(&ref_ep, part, h);
    motion::move_to(&mut ref_ep.world, bn, 0.1);
    let ref_img =
        ServoImage::from_image(&ref_ep.capture(128, ImageEncoding::Rgb8).wrist_rgb).unwrap();
    let mut cfg = ServoConfig::default();
    let env = |k: &str| std::env::var(k).ok().map(|v| v.parse::<f64>().unwrap());
    if let Some(v) = env("SIGMA") {
        cfg.register.centre_sigma = v;
    }
    if let Some(v) = env("CALIB") {
        cfg.calibration_step_m = v;
    }
    if let Some(v) = env("GAIN") {
        cfg.gain = v;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut before, mut after, mut secs) = (vec![], vec![], vec![]);
    for seed in 11000..11012u64 {
        let var = Variation {
            distractors,
            ..Variation::default()
        };
        let mut ep = Episode::reset(task, seed, var, RobotConfig::default());
        let bn = bottleneck(&ep, part, h);
        let off = Pose::from_parts(
            Translation3::new(
                rng.random_range(-0.012..0.012),
                rng.random_range(-0.012..0.012),
                0.0,
            ),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.1..0.1)),
        );
        let start = bn * off;
        motion::move_to(&mut ep.world, start, 0.1);
        let err = |p: &Pose| {
            let d = p.translation.vector - bn.translation.vector;
            (
                d.xy().norm() * 1e3,
                bn.rotation.angle_to(&p.rotation).to_degrees(),
            )
        };
        let e0 = err(&ep.world.tcp_pose());
        let t = std::time::Instant::now();
        let mut arm = InProcessArm {
            episode: ep,
            image_size: 128,
        };
        let out = align_to_reference(&mut arm, &ref_img, Gripper::Open, &cfg)
            .await
            .unwrap();
        let e1 = err(&arm.episode.world.tcp_pose());
        if let Ok(dir) = std::env::var("SERVO_DUMP") {
            let bn_img = {
                let mut e2 = Episode::reset(task, seed, var, RobotConfig::default());
                motion::move_to(&mut e2.world, bn, 0.1);
                e2.capture(128, ImageEncoding::Rgb8).wrist_rgb
            };
            let fin = arm.episode.capture(128, ImageEncoding::Rgb8).wrist_rgb;
            std::fs::write(
                format!("{dir}/{seed}_truebn.png"),
                miles_robot_sim::camera::encode_png(128, 128, &bn_img.data),
            )
            .unwrap();
            std::fs::write(
                format!("{dir}/{seed}_final.png"),
                miles_robot_sim::camera::encode_png(128, 128, &fin.data),
            )
            .unwrap();
            std::fs::write(
                format!("{dir}/ref.png"),
                miles_robot_sim::camera::encode_png(
                    128,
                    128,
                    &ref_ep.capture(128, ImageEncoding::Rgb8).wrist_rgb.data,
                ),
            )
            .unwrap();
        }
        println!(
            "seed {seed}: {:.1} mm {:.1}° -> {:.1} mm {:.1}°  corr {} score {:?} stop {:?} ({:.1}s)",
            e0.0,
            e0.1,
            e1.0,
            e1.1,
            out.corrections,
            out.score.map(|s| (s * 100.0).round() / 100.0),
            out.stopped,
            t.elapsed().as_secs_f64()
        );
        secs.push(t.elapsed().as_secs_f64());
        before.push(e0.0);
        after.push(e1.0);
    }
    before.sort_by(f64::total_cmp);
    after.sort_by(f64::total_cmp);
    let mean_s = secs.iter().sum::<f64>() / secs.len() as f64;
    println!(
        "median before {:.1} mm, after {:.1} mm; worst after {:.1} mm; {mean_s:.2} s per alignment",
        before[6], after[6], after[11]
    );
}
