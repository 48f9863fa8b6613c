//! How often evaluation protocol version 2's distractors are in the wrist camera's view, judged
//! by the simulator's ground truth (pixels each object fills at 128²; "in view" = at least 20).
//! Per task, over validation scenes (seeds from 11000) with the protocol's variation (objects
//! within ±8 cm / ±30°, three distractors in view, the grasp drawn): how many distractors found a
//! free spot, how many are in view at the demonstration's start (where B.1 brings the arm), and
//! at its bottlenecks (each stage's first frame) as the demonstrator passes them; and whether
//! the demonstrator still succeeds among them.
//!
//! `cargo run --release -p miles-robot-sim --example distractors_in_view -- [scenes]` (default 20);
//! `DISTRACTORS` (default 3) asks for another number.
use miles::robot::ImageEncoding;
use miles_robot_sim::demo::DemoRun;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::ALL_TASKS;
use miles_robot_sim::world::{RobotConfig, Role};

const IN_VIEW_PX: usize = 20;

fn main() {
    let scenes: u64 = std::env::args()
        .nth(1)
        .map_or(20, |s| s.parse().expect("a number of scenes"));
    let variation = Variation {
        distractors: std::env::var("DISTRACTORS").map_or(3, |v| v.parse().expect("a number")),
        ..Variation::protocol_v2()
    };
    println!(
        "| task | scenes | placed / asked | in view at the start | in view at a bottleneck | none in view at the start | demonstrator solved |"
    );
    println!("|---|---|---|---|---|---|---|");
    for task in ALL_TASKS {
        let (mut placed, mut at_start, mut at_bottleneck, mut none, mut solved) = (0, 0, 0, 0, 0);
        for seed in 11_000..11_000 + scenes {
            let mut ep = Episode::reset(task, seed, variation, RobotConfig::default());
            let distractors: Vec<usize> = (0..ep.world.objects.len())
                .filter(|&i| ep.world.objects[i].role == Role::Distractor)
                .collect();
            placed += distractors.len();
            let seen = |ep: &Episode| {
                let px = ep.pixels_in_view(128);
                distractors
                    .iter()
                    .map(|&i| px[i] >= IN_VIEW_PX)
                    .collect::<Vec<_>>()
            };
            let start = seen(&ep);
            at_start += start.iter().filter(|s| **s).count();
            none += usize::from(!start.contains(&true));
            let mut at_any = vec![false; distractors.len()];
            let mut run = DemoRun::new(&ep, 10.0, 64, ImageEncoding::Rgb8);
            let limit = ep.world.time_s + 120.0;
            let mut ok = true;
            while !run.is_finished() && ep.world.time_s < limit {
                match run.tick(&mut ep) {
                    Ok(Some(f)) if f.stage_start => {
                        for (a, s) in at_any.iter_mut().zip(seen(&ep)) {
                            *a |= s;
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        eprintln!(
                            "{} seed {seed}: the demonstrator failed: {e}",
                            task.info().name
                        );
                        ok = false;
                        break;
                    }
                }
            }
            at_bottleneck += at_any.iter().filter(|s| **s).count();
            let gt = ep.ground_truth();
            let good = gt.evaluation.success && !gt.disturbed;
            if ok && !good {
                eprintln!(
                    "{} seed {seed}: not solved ({:?}) {}",
                    task.info().name,
                    gt.evaluation,
                    gt.disturbance
                );
            }
            solved += usize::from(ok && good);
        }
        let pct = |n: usize, of: usize| 100.0 * n as f64 / of.max(1) as f64;
        println!(
            "| {} | {scenes} | {placed} / {} | {at_start} ({:.0}%) | {at_bottleneck} ({:.0}%) | {none} | {solved} / {scenes} |",
            task.info().name,
            u64::from(variation.distractors) * scenes,
            pct(at_start, placed),
            pct(at_bottleneck, placed),
        );
    }
}
