//! Benchmark of MILES' second half on an insertion — fine alignment at w_R, then the replay
//! with the contact search (`miles::miles::complete_from_waypoint`) — judged by the
//! simulator's ground truth, without a policy: the demonstration is recorded in the demo
//! scene (seed 0, 10 Hz, 128²); in each other scene (validation seeds from 11000) the hand starts at the true w_R (the
//! demo's w_R carried over with the fixture) perturbed like a policy's stop (±`OFF` mm across,
//! ±2 mm in height, ±`TURN`° of yaw), and the rest runs as deployment runs it. Printed per
//! scene: the start and post-alignment error against the true w_R, the searches, success, and
//! the simulated and wall time; then the success count and medians.
//!
//! `cargo run --release -p miles-robot-sim --example insertion -- [task] [R] [episodes]`
//! (defaults usb_insertion, 10, 12). Environment: `OFF` (mm, default 5), `TURN` (°, default 3),
//! `ALIGN=0` (no fine alignment), `SEARCH=0` (no contact search), `SERVO_TURN=0` (position only).
use miles::demonstration::Demonstration;
use miles::miles::{DeployConfig, complete_from_waypoint};
use miles::se3::{Pose, pose_error};
use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::in_process::InProcessArm;
use miles_robot_sim::motion;
use miles_robot_sim::tasks::TaskKind;
use miles_robot_sim::world::RobotConfig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

fn env_f(k: &str, default: f64) -> f64 {
    std::env::var(k).map_or(default, |v| v.parse().expect("a number"))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("usb_insertion", String::as_str);
    let task = TaskKind::from_name(name).expect("a task name");
    let r: usize = args.get(2).map_or(10, |a| a.parse().unwrap());
    let episodes: u64 = args.get(3).map_or(12, |a| a.parse().unwrap());
    let (off, turn) = (env_f("OFF", 5.0) * 1e-3, env_f("TURN", 3.0).to_radians());

    let mut demo_ep = Episode::reset(task, 0, Variation::default(), RobotConfig::default());
    let fixture_then = demo_ep.world.object_pose(demo_ep.scene.parts[0]);
    let frames = run_demonstration(&mut demo_ep, 10.0, 128).expect("the demonstration");
    let demo = Demonstration::from_observations(
        name,
        frames.into_iter().map(|f| f.observation).collect(),
        100,
    );
    println!("{name}: N = {}, R = {r}", demo.len());

    let mut cfg = DeployConfig {
        fine_align: env_f("ALIGN", 1.0) != 0.0,
        ..DeployConfig::default()
    };
    cfg.contact_search.enabled = env_f("SEARCH", 1.0) != 0.0;
    cfg.servo.turn = env_f("SERVO_TURN", 1.0) != 0.0;

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut aligned_mm, mut wall, mut sim) = (vec![], vec![], vec![]);
    let mut successes = 0;
    // Validation seeds (11000–19999): the test seeds are for the evaluation alone.
    for seed in 11000..11000 + episodes {
        let mut ep = Episode::reset(task, seed, Variation::default(), RobotConfig::default());
        let fixture = ep.world.object_pose(ep.scene.parts[0]);
        let true_wr = fixture * fixture_then.inverse() * demo.waypoints[r];
        let perturb = Pose::from_parts(
            Translation3::new(
                rng.random_range(-off..=off),
                rng.random_range(-off..=off),
                rng.random_range(-0.002..=0.002),
            ),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-turn..=turn)),
        );
        motion::move_to(&mut ep.world, true_wr * perturb, 0.1);
        let err = |p: &Pose| {
            let e = pose_error(p, &true_wr);
            let d = p.translation.vector - true_wr.translation.vector;
            (d.xy().norm() * 1e3, e.rotation_rad.to_degrees())
        };
        let e0 = err(&ep.world.tcp_pose());
        let (t_sim, t_wall) = (ep.world.time_s, std::time::Instant::now());
        let mut arm = InProcessArm {
            episode: ep,
            image_size: 128,
        };
        let done = complete_from_waypoint(&mut arm, &demo, r, &cfg)
            .await
            .expect("completion");
        let e1 = err(&done.start);
        let ok = arm.episode.evaluate().success;
        successes += usize::from(ok);
        let probes: Vec<String> = done
            .replay
            .searches
            .iter()
            .map(|s| format!("{}{}", s.probes, if s.found.is_some() { "✓" } else { "✗" }))
            .collect();
        let (ds, dw) = (
            arm.episode.world.time_s - t_sim,
            t_wall.elapsed().as_secs_f64(),
        );
        println!(
            "seed {seed}: start {:.1} mm {:.1}° -> aligned {:.2} mm {:.2}°  searches [{}] {}  {}  ({ds:.1} s sim, {dw:.1} s wall)",
            e0.0,
            e0.1,
            e1.0,
            e1.1,
            probes.join(" "),
            done.replay.aborted.as_deref().unwrap_or(""),
            if ok { "SUCCESS" } else { "fail" },
        );
        aligned_mm.push(e1.0);
        wall.push(dw);
        sim.push(ds);
    }
    println!(
        "{successes}/{episodes} inserted; after alignment median {:.2} mm; per episode median {:.1} s sim, {:.1} s wall",
        median(&mut aligned_mm),
        median(&mut sim),
        median(&mut wall)
    );
}
