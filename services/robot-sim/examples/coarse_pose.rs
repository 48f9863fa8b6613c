//! Benchmark of MILES B.1 (`miles::miles::coarse_pose`), judged by the simulator's ground truth.
//! The demonstration's first RGB-D view is taken at the demo scene's start (seed 0). In each
//! other scene (validation seeds from 11000; objects placed within ±8 cm / ±30°) the hand starts at home — over the table's middle,
//! pointing down — perturbed within ±10 cm / ±20°, and B.1 runs as deployment would: a look, a
//! second look 3 cm higher (what stays put in the camera is the robot itself), an estimate and
//! a move, then a look, an estimate and a move from there. The error is the reached pose
//! against the true object-relative start (the demo's start carried along with the objects).
//!
//! `cargo run --release -p miles-robot-sim --example coarse_pose -- [task] [starts]`
//! (defaults usb_insertion, 20; `all` runs every task, stage tasks included: for
//! `bread_in_toaster_s1` the hand holds the bread from its perturbed home, as a chain of stage
//! policies reaches stage 1 after the pick). Environment: `SIZE` (wrist image side,
//! default 224), `DISTRACTORS` (default 0; placed in the view from the demo's start, `AWAY=1`: 16–24 cm
//! off as in protocol version 1), `FOCUS` (the focus width, metres; 0 = off),
//! `PLACEMENT=v1` (the tasks' own ±3 cm / ±15° instead of version 2's ±8 cm / ±30°),
//! `DEMO_TASK` (the demonstration's look from another task's scene: B.1 across object instances,
//! e.g. `DEMO_TASK=marker_in_bin_i2` on `marker_in_bin_i3`), `AMONG` (comma-separated tasks whose
//! demonstration looks B.1 chooses from, MILES B.5's `reach_nearest_demo_start`; the chosen one
//! is printed per start), `COLOUR_TOLERANCE` (B.1's colour gate; large = shape only).
use miles::interfaces::Robot;
use miles::miles::{ReachConfig, RgbdCamera, RgbdLook, reach_demo_start, reach_nearest_demo_start};
use miles::robot::Gripper;
use miles::se3::{Pose, SamplingRange, pose_error, sample_pose_within};
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::in_process::InProcessArm;
use miles_robot_sim::tasks::Task;
use miles_robot_sim::world::RobotConfig;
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

/// B.1 from wherever the arm is, against one demonstration's look or (several) the best
/// match among them; returns the pose reached, the rounds' match fractions and the chosen one.
async fn coarse_pose(
    arm: &mut InProcessArm,
    demos: &[(RgbdLook, Pose)],
    gripper: Gripper,
) -> Result<(Pose, Vec<f64>, usize), String> {
    let mut cfg = ReachConfig::default();
    if let Ok(f) = std::env::var("FOCUS") {
        cfg.estimate.focus_radius_m = f.parse::<f64>().expect("metres");
    }
    if let Ok(c) = std::env::var("COLOUR_TOLERANCE") {
        cfg.estimate.colour_tolerance = c.parse::<f64>().expect("a colour distance");
    }
    let (chosen, r) = if let [(look, start)] = demos {
        let r = reach_demo_start(arm, look, start, gripper, &cfg).await;
        (0, r.map_err(|e| e.to_string())?)
    } else {
        let candidates: Vec<(&RgbdLook, Pose)> = demos.iter().map(|(l, s)| (l, *s)).collect();
        let (i, r, _) = reach_nearest_demo_start(arm, &candidates, gripper, &cfg)
            .await
            .map_err(|e| e.to_string())?;
        (i, r)
    };
    Ok((
        r.pose,
        r.estimates.iter().map(|m| m.matched).collect(),
        chosen,
    ))
}

/// The demonstration's first look and start in `task`'s scene of seed 0.
async fn demo_look(task: Task, size: u32, config: &RobotConfig) -> (RgbdLook, Pose, Gripper) {
    let mut demo_arm = InProcessArm {
        episode: Episode::reset(task, 0, Variation::default(), config.clone()),
        image_size: size,
    };
    let look = demo_arm.look().await.expect("the demo's first look");
    let start = demo_arm.episode.world.tcp_pose();
    (look, start, demo_arm.episode.world.robot.gripper.command)
}

async fn run_task(
    task: Task,
    starts: u64,
    size: u32,
    distractors: u32,
) -> (Vec<f64>, Vec<f64>, usize) {
    let config = RobotConfig::default();
    let demo_tasks: Vec<Task> = match (std::env::var("AMONG"), std::env::var("DEMO_TASK")) {
        (Ok(among), _) => among
            .split(',')
            .map(|n| Task::from_name(n).expect("a task name"))
            .collect(),
        (_, Ok(name)) => vec![Task::from_name(&name).expect("a task name")],
        _ => vec![task],
    };
    let mut demos = vec![];
    let mut gripper = Gripper::Open;
    for t in &demo_tasks {
        let (look, start, g) = demo_look(*t, size, &config).await;
        demos.push((look, start));
        gripper = g;
    }
    // Evaluation protocol version 2 widens the placement to ±8 cm / ±30° (PLACEMENT=v1: the
    // task's own ±3 cm / ±15°); the demonstration's scene keeps the task's own.
    let placement = match std::env::var("PLACEMENT").as_deref() {
        Ok("v1") => None,
        _ => Variation::protocol_v2().placement,
    };
    // Protocol version 2's distractors stand in the view from the demo's start (AWAY=1: the
    // version-1 ones, 16–24 cm off).
    let variation = Variation {
        distractors,
        distractors_in_view: std::env::var("AWAY").is_err(),
        placement,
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
        match coarse_pose(&mut arm, &demos, gripper).await {
            Ok((reached, matched, chosen)) => {
                let e = pose_error(&reached, &truth);
                let (t, r) = (e.translation_m, e.rotation_rad);
                println!(
                    "  {} seed {seed}: {:.1} mm, {:.1}°  (matched {:.2} → {:.2}; demo of {})",
                    task.info().name,
                    t * 1e3,
                    r.to_degrees(),
                    matched[0],
                    matched[1],
                    demo_tasks[chosen].info().name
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
    let tasks: Vec<Task> = if name == "all" {
        Task::all()
    } else {
        vec![Task::from_name(name).expect("a task name")]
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
