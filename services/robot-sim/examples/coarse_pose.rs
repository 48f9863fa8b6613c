//! Benchmark of MILES B.1 (`miles::miles::coarse_pose`), judged by the simulator's ground truth.
//! The demonstration's first RGB-D view is taken at the demo scene's start (seed 0). In each
//! other scene (validation seeds from 11000) the hand starts at home — over the table's middle,
//! pointing down — perturbed within ±10 cm / ±20°, and B.1 runs as deployment would: a look, a
//! second look 3 cm higher (what stays put in the camera is the robot itself), an estimate and
//! a move, then a look, an estimate and a move from there. The error is the reached pose
//! against the true object-relative start (the demo's start carried along with the objects).
//!
//! `cargo run --release -p miles-robot-sim --example coarse_pose -- [task] [starts]`
//! (defaults usb_insertion, 20; `all` runs every task). Environment: `SIZE` (wrist image side,
//! default 224), `DISTRACTORS` (default 0), `FOCUS` (the focus radius, metres; 0 = off).
use miles::interfaces::Robot;
use miles::miles::{CoarsePoseConfig, RgbdView, estimate_object_motion, self_mask, start_for};
use miles::robot::{DepthImage, Gripper, ImageEncoding};
use miles::se3::{Pose, SamplingRange, pose_error, sample_pose_within};
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::in_process::InProcessArm;
use miles_robot_sim::tasks::{ALL_TASKS, TaskKind};
use miles_robot_sim::world::{RobotConfig, camera_in_ee};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;

fn env_u(k: &str, default: u32) -> u32 {
    std::env::var(k).map_or(default, |v| v.parse().expect("a number"))
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Home: over the table's middle, 30 cm up, pointing down.
fn home() -> Pose {
    Isometry3::from_parts(
        Translation3::new(0.5, 0.0, 0.30),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    )
}

/// One RGB-D look: the observation's image and pose, and the depth.
struct Look {
    rgb: miles::robot::Image,
    depth: DepthImage,
    camera: Pose,
}

fn look(ep: &Episode, size: u32) -> Look {
    let o = ep.capture(size, ImageEncoding::Rgb8);
    Look {
        camera: o.state.ee_pose * camera_in_ee(),
        rgb: o.wrist_rgb,
        depth: DepthImage {
            width: size,
            height: size,
            metres: ep.capture_depth(size),
        },
    }
}

fn view(l: &Look, fov: f64) -> RgbdView<'_> {
    RgbdView {
        rgb: &l.rgb,
        depth: &l.depth,
        camera: l.camera,
        fov_y: fov,
    }
}

/// B.1 from wherever the arm is; returns the pose reached and the estimates' match fractions.
async fn coarse_pose(
    arm: &mut InProcessArm,
    demo: &Look,
    demo_start: &Pose,
    gripper: Gripper,
    size: u32,
) -> Result<(Pose, Vec<f64>), String> {
    let mut cfg = CoarsePoseConfig::default();
    if let Ok(f) = std::env::var("FOCUS") {
        cfg.focus_radius_m = f.parse::<f64>().expect("metres");
    }
    let fov = arm.episode.world.config.camera_fov_rad;
    let a = look(&arm.episode, size);
    let here = arm.episode.world.tcp_pose();
    let higher = Translation3::new(0.0, 0.0, 0.03) * here;
    arm.move_to(higher, gripper, 0.1)
        .await
        .map_err(|e| e.to_string())?;
    let b = look(&arm.episode, size);
    let mask = self_mask(&a.depth, &b.depth, 0.004, 0.30);
    let mut latest = b;
    let mut matched = vec![];
    for _ in 0..2 {
        let focus = Some(demo_start.translation.vector.xy());
        let m = estimate_object_motion(
            &view(demo, fov),
            Some(&mask),
            &view(&latest, fov),
            Some(&mask),
            focus,
            &cfg,
        )
        .map_err(|e| e.to_string())?;
        matched.push(m.matched);
        let target = start_for(demo_start, &m);
        arm.move_to(target, gripper, 0.1)
            .await
            .map_err(|e| e.to_string())?;
        latest = look(&arm.episode, size);
    }
    Ok((arm.episode.world.tcp_pose(), matched))
}

async fn run_task(
    task: TaskKind,
    starts: u64,
    size: u32,
    distractors: u32,
) -> (Vec<f64>, Vec<f64>, usize) {
    let config = RobotConfig::default();
    let demo_ep = Episode::reset(task, 0, Variation::default(), config.clone());
    let demo = look(&demo_ep, size);
    let demo_start = demo_ep.world.tcp_pose();
    let gripper = demo_ep.world.robot.gripper.command;
    let variation = Variation {
        distractors,
        ..Variation::default()
    };
    let (mut mm, mut deg, mut failed) = (vec![], vec![], 0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xb1);
    let range = SamplingRange {
        translation_m: 0.10,
        rotation_rad: 20f64.to_radians(),
    };
    for i in 0..starts {
        let seed = 11000 + i;
        let ep = Episode::reset(task, seed, variation, config.clone());
        // The judge's answer: this scene's object-relative start.
        let truth = ep.world.tcp_pose();
        let mut arm = InProcessArm {
            episode: ep,
            image_size: size,
        };
        let start = sample_pose_within(&home(), &range, &mut rng);
        let _ = arm.move_to(start, gripper, 0.2).await;
        match coarse_pose(&mut arm, &demo, &demo_start, gripper, size).await {
            Ok((reached, matched)) => {
                let e = pose_error(&reached, &truth);
                let (t, r) = (e.translation_m, e.rotation_rad);
                println!(
                    "  {} seed {seed}: {:.1} mm, {:.1}°  (matched {:.2} → {:.2})",
                    task.info().name,
                    t * 1e3,
                    r.to_degrees(),
                    matched[0],
                    matched[1]
                );
                mm.push(t * 1e3);
                deg.push(r.to_degrees());
            }
            Err(e) => {
                println!("  {} seed {seed}: failed: {e}", task.info().name);
                failed += 1;
            }
        }
    }
    (mm, deg, failed)
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("usb_insertion", String::as_str);
    let starts: u64 = args.get(2).map_or(20, |a| a.parse().unwrap());
    let size = env_u("SIZE", 224);
    let distractors = env_u("DISTRACTORS", 0);
    let tasks: Vec<TaskKind> = if name == "all" {
        ALL_TASKS.to_vec()
    } else {
        vec![TaskKind::from_name(name).expect("a task name")]
    };
    let mut rows = vec![];
    for task in tasks {
        let t0 = std::time::Instant::now();
        let (mut mm, mut deg, failed) = run_task(task, starts, size, distractors).await;
        rows.push(format!(
            "| {} | {} | {} | {:.1} / {:.1} mm | {:.1} / {:.1}° | {:.1} s |",
            task.info().name,
            mm.len(),
            failed,
            percentile(&mut mm, 0.5),
            percentile(&mut mm, 0.9),
            percentile(&mut deg, 0.5),
            percentile(&mut deg, 0.9),
            t0.elapsed().as_secs_f64() / starts.max(1) as f64
        ));
    }
    println!(
        "\n| task | starts | failed | error median / p90 | rotation median / p90 | wall per start |"
    );
    println!("|---|---|---|---|---|---|");
    for r in rows {
        println!("{r}");
    }
}
