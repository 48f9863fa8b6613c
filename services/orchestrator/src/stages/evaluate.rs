//! MILES evaluation: MILES Algorithm 8 on held-out seeds, every method on the same episodes —
//! the MILES policy, open-loop replay of the demonstration, and BC on the demonstration alone —
//! with the judge measuring between the policy's phase and the replay. Writes
//! `<run>/evaluation.{json,md,png}`.

use std::time::Instant;

use miles::demonstration::Demonstration;
use miles::interfaces::Robot;
use miles::miles::{
    ContactSearchConfig, complete_from_waypoint, replay_demo_actions, run_policy_until_identity,
};
use miles::se3::sample_pose_within;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::collect::CollectionSummary;
use super::demo::load_demo;
use crate::clients::{GrpcPolicy, Services, load_model};
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::judge::{DemoGroundTruth, object_error, stop_error_vs_demo};
use crate::report::{
    self, EvaluationReport, MethodResult, evaluation_markdown, mean, median, wilson,
};
use crate::run_dir::{RunDir, read_json, write_json};

#[derive(Clone, Copy)]
enum Method<'a> {
    Miles(&'a str, usize),
    BcDemo(&'a str),
    Replay,
}

struct EpisodeResult {
    success: bool,
    steps: usize,
    wall_s: f64,
    loop_hz: f64,
    progress: f64,
    object_error: Option<(f64, f64)>,
    stop_error: Option<(f64, f64)>,
    /// Where the fine alignment left the hand against w_R (mm, degrees), if it ran.
    aligned_error: Option<(f64, f64)>,
    /// Contact-search probes during the replay (0: the replay was never blocked).
    probes: usize,
}

/// One evaluation episode: reset (new object placement), start perturbed within the
/// collection range, run, then the judge's ground truth.
async fn episode(
    cfg: &JobConfig,
    svc: &mut Services,
    demo: &Demonstration,
    demo_objects: &DemoGroundTruth,
    method: Method<'_>,
    seed: u64,
) -> Result<EpisodeResult, JobError> {
    svc.sim
        .reset(&cfg.task, seed, cfg.evaluation.variation.to_pb())
        .await?;
    let start_objects = svc.sim.ground_truth().await?.objects;
    let robot = &mut svc.robot;
    let start = robot.observe().await?.state.ee_pose;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let perturbed = sample_pose_within(&start, &cfg.collection.range, &mut rng);
    robot
        .move_to(perturbed, demo.grippers[0], cfg.collection.move_speed)
        .await?;
    let t0 = Instant::now();
    let policy_run = match method {
        Method::Miles(model, r) => Some((model, r)),
        // BC on the demo alone: no collection, so nothing to replay after it.
        Method::BcDemo(model) => Some((model, demo.len() - 1)),
        Method::Replay => None,
    };
    let (mut steps, mut loop_hz, mut stop_error) = (0, 0.0, None);
    let (mut aligned_error, mut probes) = (None, 0);
    match policy_run {
        // Algorithm 8 in its two phases, so that the judge can look in between.
        Some((model, r)) => {
            let mut policy = GrpcPolicy::new(&svc.perception, model);
            let phase = run_policy_until_identity(robot, &mut policy, &cfg.deploy)
                .await
                .map_err(JobError::from)?;
            (steps, loop_hz) = (phase.steps, phase.loop_hz);
            let here = robot.observe().await?.state.ee_pose;
            let against_w_r = |p: &miles::se3::Pose| {
                stop_error_vs_demo(&demo_objects.start, &start_objects, &demo.waypoints[r], p)
            };
            stop_error = against_w_r(&here);
            if phase.aborted.is_none() && r + 1 < demo.len() {
                let done = complete_from_waypoint(robot, demo, r, &cfg.deploy)
                    .await
                    .map_err(JobError::from)?;
                tracing::debug!(
                    alignment = ?done.alignment,
                    searches = ?done.replay.searches,
                    aborted = ?done.replay.aborted,
                    "after the policy"
                );
                if done.alignment.is_some() {
                    aligned_error = against_w_r(&done.start);
                }
                probes = done.replay.searches.iter().map(|s| s.probes).sum();
            }
        }
        None => {
            let here = robot.observe().await?.state.ee_pose;
            // The baseline stays open loop: no contact search.
            let off = ContactSearchConfig::off();
            replay_demo_actions(robot, demo, 0, here, cfg.deploy.replay_speed, &off)
                .await
                .map_err(JobError::from)?;
        }
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let gt = svc.sim.ground_truth().await?;
    Ok(EpisodeResult {
        success: gt.success,
        steps,
        wall_s,
        loop_hz,
        progress: gt.progress,
        object_error: object_error(&demo_objects.end, &gt.objects),
        stop_error,
        aligned_error,
        probes,
    })
}

/// Algorithm 8 on held-out seeds: every method on the same episodes. Writes
/// `<run>/evaluation.{json,md,png}`.
pub async fn evaluate(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
) -> Result<EvaluationReport, JobError> {
    let t0 = Instant::now();
    let demo = load_demo(cfg, run)?;
    let r = match read_json::<CollectionSummary>(&run.collection())? {
        Some(c) => c.outcome.r,
        None if cfg.wants("miles") => {
            return Err(JobError::Precondition(format!(
                "no collection result in {}: MILES needs R from a collect job",
                run.0.display()
            )));
        }
        None => demo.len() - 1,
    };
    let demo_objects: DemoGroundTruth = read_json(&run.demo_ground_truth())?.unwrap_or_default();
    let (miles_name, bc_name) = (cfg.miles_policy(), cfg.bc_policy());
    let mut methods = vec![];
    for m in &cfg.evaluation.methods {
        methods.push(match m.as_str() {
            "miles" => {
                load_model(&svc.perception, &miles_name).await?;
                ("miles", Method::Miles(&miles_name, r))
            }
            "bc-demo" => {
                load_model(&svc.perception, &bc_name).await?;
                ("bc-demo", Method::BcDemo(&bc_name))
            }
            "replay" => ("replay", Method::Replay),
            other => {
                return Err(JobError::Invalid(format!(
                    "unknown method {other:?}: miles, replay or bc-demo (or self-replay alone, for a Self-Replay run)"
                )));
            }
        });
    }
    let seeds = &cfg.evaluation.seeds;
    let total = seeds.len() * methods.len();
    let mut results = Vec::new();
    for (mi, (label, m)) in methods.into_iter().enumerate() {
        let (mut ok, mut steps, mut wall, mut hz, mut progress) = (0, 0, 0.0, 0.0, 0.0);
        let (mut errors, mut stops, mut aligned) = (vec![], vec![], vec![]);
        let mut probes = 0;
        for (si, &seed) in seeds.iter().enumerate() {
            let e = match episode(cfg, svc, &demo, &demo_objects, m, seed).await {
                Ok(e) => e,
                // A lost connection ends the evaluation; anything else fails the episode.
                Err(e @ (JobError::Unavailable(_) | JobError::Cancelled)) => return Err(e),
                Err(e) => {
                    rep.log(format!("{label} seed {seed}: episode failed: {e}"));
                    EpisodeResult {
                        success: false,
                        steps: 0,
                        wall_s: 0.0,
                        loop_hz: 0.0,
                        progress: 0.0,
                        object_error: None,
                        stop_error: None,
                        aligned_error: None,
                        probes: 0,
                    }
                }
            };
            errors.extend(e.object_error);
            stops.extend(e.stop_error);
            aligned.extend(e.aligned_error);
            probes += e.probes;
            ok += e.success as usize;
            steps += e.steps;
            wall += e.wall_s;
            hz += e.loop_hz;
            progress += e.progress;
            rep.emit(
                "episode",
                format!(
                    "{label} seed {seed}: {} (progress {:.2}, {} policy steps{})",
                    if e.success { "success" } else { "failure" },
                    e.progress,
                    e.steps,
                    e.stop_error.map_or(String::new(), |(mm, deg)| format!(
                        ", policy stopped {mm:.1} mm / {deg:.1}° from w_R"
                    )) + &e.aligned_error.map_or(String::new(), |(mm, deg)| format!(
                        ", aligned to {mm:.1} mm / {deg:.1}°"
                    )) + &(if e.probes > 0 {
                        format!(", {} contact probes", e.probes)
                    } else {
                        String::new()
                    }) + &e.object_error.map_or(String::new(), |(mm, deg)| format!(
                        ", object {mm:.1} mm / {deg:.1}° from the demo's"
                    ))
                ),
                (mi * seeds.len() + si + 1, total),
                serde_json::json!({"method": label, "seed": seed, "success": e.success,
                    "progress": e.progress, "policy_steps": e.steps, "wall_s": e.wall_s,
                    "object_error": e.object_error, "stop_error": e.stop_error,
                    "aligned_error": e.aligned_error, "probes": e.probes}),
            );
        }
        let n = seeds.len().max(1);
        results.push(MethodResult {
            method: label.into(),
            episodes: seeds.len(),
            successes: ok,
            rate: ok as f64 / n as f64,
            wilson95: wilson(ok, seeds.len()),
            mean_policy_steps: steps as f64 / n as f64,
            mean_wall_s: wall / n as f64,
            mean_loop_hz: hz / n as f64,
            mean_progress: progress / n as f64,
            mean_object_error_mm: mean(errors.iter().map(|e| e.0)),
            median_object_error_mm: median(errors.iter().map(|e| e.0)),
            mean_object_error_deg: mean(errors.iter().map(|e| e.1)),
            median_stop_error_mm: median(stops.iter().map(|e| e.0)),
            median_stop_error_deg: median(stops.iter().map(|e| e.1)),
            median_aligned_error_mm: median(aligned.iter().map(|e| e.0)),
            mean_probes: probes as f64 / n as f64,
        });
    }
    let report = EvaluationReport {
        task: cfg.task.clone(),
        seeds: seeds.clone(),
        variation: cfg.evaluation.variation,
        r,
        demo_waypoints: demo.len(),
        methods: results,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    write_json(&run.evaluation("json"), &report)?;
    std::fs::write(run.evaluation("md"), evaluation_markdown(&report))?;
    std::fs::write(run.evaluation("png"), report::plot::success_bars(&report))?;
    Ok(report)
}
