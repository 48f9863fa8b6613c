//! The Self-Replay job's stages (the library's `miles::self_replay` against the services): cut
//! the run's demonstration into stages, collect each stage's reaching data by Self-Replay in
//! the demonstration's scene, train the keypoint network with the trainer, and evaluate
//! Algorithm 3 on held-out seeds — with and without distractor objects — against open-loop
//! replay of the demonstration.
//!
//! Run layout (beside MILES' files): `self-replay/stages.json`, `self-replay/dataset/`
//! (LeRobot layout, `stage` and `reached` columns), `self-replay/collection-<iteration>.json`,
//! `self-replay/training.json`, `self-replay/evaluation.{json,md}`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use miles::dataset::{Episode, observations_from_episode};
use miles::demonstration::Demonstration;
use miles::se3::{Pose, pose_error};
use miles::self_replay::{
    Collector, Resume, SelfReplayError, SelfReplayEvent, SelfReplaySink, Stage, StageCollection,
    segment_demonstration, solve_task,
};
use miles::vision::ServoImage;
use miles_store::DatasetStore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tokio::task::JoinHandle;

use super::demo::{DemoStart, load_demo, load_demo_start};
use super::evaluate::{replay_baseline, start_episode};
use super::fan_out::across_robots;
use crate::clients::{GrpcStageNetworks, SimEnv};
use crate::clients::{Services, load_model};
use crate::config::StartMode;
use crate::config::{JobConfig, Variation};
use crate::error::JobError;
use crate::events::Reporter;
use crate::judge::{DemoGroundTruth, bottleneck_error, bottleneck_offset, start_error_by_object};
use crate::report::{num, wilson};
use crate::run_dir::{RunDir, has_episodes, read_json, write_json};
use crate::training::{RegisteredPolicy, Training, run_trainer};

/// The run's demonstration as Self-Replay reads it: every recorded frame, in order.
fn demo_frames(run: &RunDir) -> Result<Vec<miles::Observation>, JobError> {
    if !has_episodes(&run.demo()) {
        return Err(JobError::Precondition(format!(
            "no demonstration in {}: run a demo job for this run first",
            run.demo().display()
        )));
    }
    let store = DatasetStore::open_read_only(run.demo())?;
    let e = store
        .read_all()?
        .into_iter()
        .next()
        .ok_or_else(|| JobError::Precondition("the demo dataset is empty".into()))?;
    Ok(observations_from_episode(&e))
}

pub fn stages_of(cfg: &JobConfig, run: &RunDir) -> Result<Vec<Stage>, JobError> {
    let frames = demo_frames(run)?;
    let marks = &cfg.self_replay.stage_marks;
    segment_demonstration(
        &frames,
        (!marks.is_empty()).then_some(marks.as_slice()),
        &cfg.self_replay.algorithm,
    )
    .map_err(|e| JobError::Invalid(format!("segmentation: {e}")))
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfReplayCollection {
    pub stages: usize,
    pub per_stage: Vec<StageCollection>,
    pub episodes: usize,
    pub frames: usize,
    pub wall_s: f64,
    /// Evaluation-side only (SimControl ground truth, never seen by the algorithm): did the
    /// round's interaction replays leave the task solved, as the demonstration did? False
    /// after a round that pushed an object before its interaction. None when the round
    /// stopped on a disturbance, or against a robot without the simulator's API.
    #[serde(default)]
    pub ground_truth_solved: Option<bool>,
    /// Every disturbance that stopped collection, each followed by a reset of the scene to the
    /// demonstration's (the operator's job; SimControl's in simulation).
    #[serde(default)]
    pub disturbances: Vec<DisturbanceStop>,
}

/// Where the disturbance check stopped collection, and what had really moved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisturbanceStop {
    pub stage: usize,
    pub sample: usize,
    pub similarity: f64,
    /// Evaluation-side only (never shown to the algorithm): the objects that had moved more
    /// than 2 mm since the stage started collecting (name, mm); empty for a false alarm.
    pub ground_truth_moved_mm: Vec<(String, f64)>,
}

/// Algorithm 2 (plain, or Active with `networks`), and after a disturbance the scene put back
/// as the demonstration found it, collection going on from the stopped stage's next sample
/// (`resumes_per_stage` times, then from the next stage; the stages before are passed
/// through by replaying their interactions).
async fn collect_with_resets(
    cfg: &JobConfig,
    svc: &mut Services,
    stages: &[Stage],
    mut networks: Option<GrpcStageNetworks>,
    rng: &mut ChaCha8Rng,
    sink: &mut Sink<'_>,
    rep: &Reporter,
) -> Result<(Vec<StageCollection>, Vec<DisturbanceStop>), JobError> {
    let a = &cfg.self_replay.algorithm;
    let mut per_stage: Vec<StageCollection> = vec![];
    let mut stops = vec![];
    let mut from = Resume::default();
    let mut resumes = vec![0u32; stages.len()];
    let result = loop {
        let mut c = Collector {
            robot: &mut svc.robot,
            perception: &mut svc.perception,
            task: &cfg.task,
            cfg: a,
            rng: &mut *rng,
            sink: &mut *sink,
        };
        let r = match networks.as_mut() {
            None => c.collect_stages(stages, from).await,
            Some(n) => c.collect_stages_active(n, stages, from).await,
        };
        let r = match r {
            Ok(r) => r,
            Err(e) => break Err(JobError::from(e)),
        };
        // Where this part stopped: a disturbance in the stage's own scene (not in one of its
        // relocated scenes) can be resumed from the next sample.
        let resumable = r
            .last()
            .filter(|c| c.relocated_scenes == 0)
            .and_then(|c| c.disturbed)
            .map(|(sample, _)| sample + 1);
        let mut r = r.into_iter();
        if from.stage < per_stage.len()
            && let Some(rest) = r.next()
        {
            per_stage[from.stage].resumed_with(rest);
        }
        per_stage.extend(r);
        let Some(last) = per_stage.last().filter(|s| s.stopped()) else {
            break Ok(());
        };
        let stage = per_stage.len() - 1;
        stops.extend(judge_stop(svc, sink, rep, last, stage).await);
        from = match resumable.filter(|_| resumes[stage] < cfg.self_replay.resumes_per_stage) {
            Some(sample) => {
                resumes[stage] += 1;
                rep.log(format!(
                    "stage {stage} resumes from sample {sample} after the reset ({} of at most {})",
                    resumes[stage], cfg.self_replay.resumes_per_stage
                ));
                Resume { stage, sample }
            }
            None if stage + 1 < stages.len() => Resume::at_stage(stage + 1),
            None => break Ok(()),
        };
        // The operator puts the objects back (in simulation: the demonstration's scene).
        if let Err(e) = svc
            .sim
            .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
            .await
        {
            break Err(e.into());
        }
    };
    if let Some(n) = networks {
        n.close().await;
    }
    result.map(|()| (per_stage, stops))
}

/// A stopped stage in the job's log, and for a disturbance the stop with what the simulator
/// (the judge, never the learner) says moved since the stage started.
async fn judge_stop(
    svc: &mut Services,
    sink: &mut Sink<'_>,
    rep: &Reporter,
    last: &StageCollection,
    stage: usize,
) -> Option<DisturbanceStop> {
    let stage_start = sink.stage_start_objects().await;
    let Some((sample, similarity)) = last.disturbed else {
        let why = match (&last.bottleneck_missed, &last.relocation_failed) {
            (Some(m), _) => format!("the arm did not get to its bottleneck ({m})"),
            (None, r) => format!("a relocation failed ({})", r.as_deref().unwrap_or("?")),
        };
        rep.log(format!("stage {stage} stopped: {why}; the scene is reset"));
        return None;
    };
    let moved = match (stage_start, svc.sim.ground_truth().await) {
        (Some(b), Ok(now)) => moved_objects(&b, &now.objects),
        _ => vec![],
    };
    let moved_text = if moved.is_empty() {
        "nothing (a false alarm)".to_string()
    } else {
        moved
            .iter()
            .map(|(n, mm)| format!("{n} {mm:.1} mm"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    rep.log(format!(
        "stage {stage} stopped on a disturbance; the simulator (judge only) says moved: {moved_text}"
    ));
    Some(DisturbanceStop {
        stage,
        sample,
        similarity,
        ground_truth_moved_mm: moved,
    })
}

/// Objects (by name) that moved more than 2 mm between two ground-truth snapshots.
fn moved_objects(
    before: &[(String, miles::se3::Pose)],
    now: &[(String, miles::se3::Pose)],
) -> Vec<(String, f64)> {
    before
        .iter()
        .filter_map(|(name, then)| {
            let (_, p) = now.iter().find(|(n, _)| n == name)?;
            let mm = (p.translation.vector - then.translation.vector).norm() * 1e3;
            (mm > 2.0).then(|| (name.clone(), mm))
        })
        .collect()
}

struct Sink<'a> {
    store: DatasetStore,
    rep: &'a Reporter,
    stages: usize,
    /// Judge only (never shown to the algorithm): the simulator, asked for the object poses
    /// each time a stage starts collecting, so a disturbance record says what moved since
    /// then — not what the stages before it moved on purpose (a stacked block).
    judge: SimEnv,
    stage_start: Option<JoinHandle<Option<Objects>>>,
}

/// The simulator's object poses, by name.
type Objects = Vec<(String, Pose)>;

impl Sink<'_> {
    /// The objects' poses when the current stage started, if the simulator answered.
    async fn stage_start_objects(&mut self) -> Option<Objects> {
        self.stage_start.take()?.await.ok().flatten()
    }
}

impl SelfReplaySink for Sink<'_> {
    fn event(&mut self, event: SelfReplayEvent) {
        if let SelfReplayEvent::StageStarted { .. } = event {
            let mut sim = self.judge.clone();
            self.stage_start = Some(tokio::spawn(async move {
                sim.ground_truth().await.ok().map(|g| g.objects)
            }));
        }
        let (kind, message, progress) = match &event {
            SelfReplayEvent::StageStarted { stage, of } => (
                "stage",
                format!("stage {}/{of}", stage + 1),
                (*stage as usize, *of as usize),
            ),
            SelfReplayEvent::Trajectory {
                stage,
                sample,
                frames,
                reached,
            } => (
                "trajectory",
                format!(
                    "stage {stage} sample {sample}: {frames} frames{}",
                    if *reached {
                        ""
                    } else {
                        ", bottleneck not reached"
                    }
                ),
                (*stage as usize, self.stages),
            ),
            SelfReplayEvent::NetworkStopped {
                stage,
                sample,
                steps,
                said_reached,
                error_mm,
                error_deg,
            } => (
                "network",
                format!(
                    "stage {stage} sample {sample}: the network {} after {steps} steps, {error_mm:.1} mm / {error_deg:.1}° from the bottleneck",
                    if *said_reached {
                        "said reached"
                    } else {
                        "did not arrive"
                    }
                ),
                (*stage as usize, self.stages),
            ),
            SelfReplayEvent::SampleRefused {
                stage,
                sample,
                outcome,
            } => (
                "refused",
                format!("stage {stage} sample {sample}: {outcome:?}"),
                (*stage as usize, self.stages),
            ),
            SelfReplayEvent::InteractionReplayed { stage, actions } => (
                "interaction",
                format!("stage {stage}: interaction replayed ({actions} actions)"),
                (*stage as usize + 1, self.stages),
            ),
            SelfReplayEvent::Disturbed {
                stage,
                sample,
                similarity,
            } => (
                "disturbed",
                format!(
                    "stage {stage} sample {sample}: scene disturbed at the bottleneck \
                     (similarity {similarity:.3}): flight dropped, this round stops"
                ),
                (*stage as usize, self.stages),
            ),
            SelfReplayEvent::Relocated {
                stage,
                scene,
                offset_mm,
                yaw_deg,
            } => (
                "relocated",
                format!(
                    "stage {stage}: object put down {offset_mm:.1} mm / {yaw_deg:+.1}° from the \
                     demonstration's place; collecting scene {scene} again"
                ),
                (*stage as usize, self.stages),
            ),
            SelfReplayEvent::RelocationFailed { stage, scene, why } => (
                "relocation-failed",
                format!(
                    "stage {stage}: putting the object down for scene {scene} failed ({why}); this round stops"
                ),
                (*stage as usize, self.stages),
            ),
        };
        self.rep.emit(
            kind,
            message,
            progress,
            serde_json::to_value(&event).unwrap_or_default(),
        );
    }
    fn keep(&mut self, episode: Episode) -> Result<(), SelfReplayError> {
        self.store
            .append(&episode)
            .map(|_| ())
            .map_err(|e| SelfReplayError::Sink(e.to_string()))
    }
}

/// Algorithm 2 in the demonstration's scene (one reset, as a human would do once): every
/// stage's Self-Replay data into `<run>/self-replay/dataset`. With `iteration` > 0 (Active
/// Self-Replay), the current network drives and the new data is appended.
pub async fn collect(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
    iteration: u32,
) -> Result<SelfReplayCollection, JobError> {
    let t0 = Instant::now();
    let stages = if iteration == 0 {
        let stages = stages_of(cfg, run)?;
        std::fs::create_dir_all(run.self_replay())?;
        write_json(&run.self_replay().join("stages.json"), &stages)?;
        rep.log(format!(
            "{} stages; bottlenecks at demo frames {:?}",
            stages.len(),
            stages
                .iter()
                .map(|s| s.bottleneck_frame)
                .collect::<Vec<_>>()
        ));
        stages
    } else {
        saved_stages(cfg, run)?
    };
    svc.sim
        .reset(&cfg.task, cfg.demo_seed, cfg.demo_variation())
        .await?;
    let dir = run.self_replay_dataset();
    if iteration == 0 {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let mut sink = Sink {
        store: DatasetStore::open(&dir)?,
        rep,
        stages: stages.len(),
        judge: svc.sim.clone(),
        stage_start: None,
    };
    let a = &cfg.self_replay.algorithm;
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed.wrapping_add(u64::from(iteration) << 32));
    let networks = if iteration == 0 {
        None
    } else {
        let name = network_name(cfg);
        load_model(&svc.perception, &name).await?;
        Some(GrpcStageNetworks::new(&svc.perception, &name).await?)
    };
    let r = collect_with_resets(cfg, svc, &stages, networks, &mut rng, &mut sink, rep).await;
    let (per_stage, disturbances) = r?;
    // Evaluation-side: did the round end with the task solved, as the demonstration did?
    let last_stopped = per_stage.last().is_some_and(StageCollection::stopped);
    let ground_truth_solved = match svc.sim.ground_truth().await {
        Ok(g) if !last_stopped => Some(g.success),
        _ => None,
    };
    if ground_truth_solved == Some(false) {
        rep.log(format!(
            "collection round {iteration}: the simulator says the task is not solved after \
             the interaction replays (an object moved during collection, unseen by the check)"
        ));
    }
    let s = SelfReplayCollection {
        stages: stages.len(),
        episodes: per_stage.iter().map(|s| s.trajectories).sum(),
        frames: per_stage.iter().map(|s| s.frames).sum(),
        per_stage,
        wall_s: t0.elapsed().as_secs_f64(),
        ground_truth_solved,
        disturbances,
    };
    write_json(
        &run.self_replay()
            .join(format!("collection-{iteration}.json")),
        &s,
    )?;
    Ok(s)
}

/// The demonstration's wrist image at every stage's bottleneck: the references of the
/// test-time fine alignment (`fine_align`).
fn bottleneck_images(stages: &[Stage], run: &RunDir) -> Result<Vec<ServoImage>, JobError> {
    let frames = demo_frames(run)?;
    stages
        .iter()
        .map(|s| {
            let o = frames.get(s.bottleneck_frame).ok_or_else(|| {
                JobError::Invalid(format!(
                    "stage {}: bottleneck frame {} past the demonstration's {} frames",
                    s.index,
                    s.bottleneck_frame,
                    frames.len()
                ))
            })?;
            ServoImage::from_image(&o.wrist_rgb)
                .map_err(|e| JobError::Invalid(format!("stage {} bottleneck image: {e}", s.index)))
        })
        .collect()
}

/// The stages the run's collection used (or, before any, the demonstration's).
fn saved_stages(cfg: &JobConfig, run: &RunDir) -> Result<Vec<Stage>, JobError> {
    match read_json(&run.self_replay().join("stages.json"))? {
        Some(s) => Ok(s),
        None => stages_of(cfg, run),
    }
}

pub fn network_name(cfg: &JobConfig) -> String {
    format!("{}-self-replay", cfg.task)
}

/// The keypoint network on the Self-Replay dataset (`miles-trainer train-keypoints`).
pub async fn train(
    cfg: &JobConfig,
    run: &RunDir,
    rep: &Reporter,
) -> Result<RegisteredPolicy, JobError> {
    let dataset = run.self_replay_dataset();
    if !has_episodes(&dataset) {
        return Err(JobError::Precondition(format!(
            "no Self-Replay dataset in {}: run the collection first",
            dataset.display()
        )));
    }
    let name = network_name(cfg);
    let r = run_trainer(
        cfg,
        run,
        Training {
            subcommand: "train-keypoints",
            args: &cfg.self_replay.train_args,
            dataset: &dataset,
            work_dir: None,
            name: &name,
        },
        rep,
    )
    .await?;
    write_json(&run.self_replay().join("training.json"), &r)?;
    Ok(r)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionResult {
    pub method: String,
    pub distractors: u32,
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub wilson95: (f64, f64),
    pub mean_progress: f64,
    /// Self-Replay only: episodes whose every stage interaction was replayed.
    pub completed: usize,
    pub mean_steps: f64,
    pub mean_loop_hz: f64,
    /// Evaluation only (the judge): per stage, the median distance (mm) between where its
    /// interaction was started and its bottleneck, both relative to the object they match best.
    pub median_bottleneck_error_mm: Vec<f64>,
    /// Why episodes ended without completing (abort reasons, "step budget").
    pub failures: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfReplayEvaluation {
    pub task: String,
    pub seeds: Vec<u64>,
    #[serde(default = "oracle_start")]
    pub start: StartMode,
    pub stages: usize,
    pub results: Vec<ConditionResult>,
    pub wall_s: f64,
    /// Robots the episodes ran across (at once).
    #[serde(default = "one")]
    pub robots: usize,
}

fn one() -> usize {
    1
}

/// Reports written before the start was recorded used the oracle start.
fn oracle_start() -> StartMode {
    StartMode::OracleStart
}

/// The evaluation's conditions: its variation without distractors and, unless
/// `self_replay.distractors` is 0, with that many (placed as the variation says).
fn distractor_conditions(cfg: &JobConfig) -> Vec<Variation> {
    let base = cfg.evaluation.variation;
    let mut conditions = vec![Variation {
        distractors: 0,
        ..base
    }];
    if cfg.self_replay.distractors > 0 {
        conditions.push(Variation {
            distractors: cfg.self_replay.distractors,
            ..base
        });
    }
    conditions
}

/// Self-Replay Algorithm 3 on held-out seeds, without and with distractors, against
/// open-loop replay; each episode starts as `evaluation.start` says (under `anywhere`: from
/// home, MILES B.1 to the demonstration's start, then Self-Replay).
pub async fn evaluate(
    cfg: &JobConfig,
    run: &RunDir,
    robots: &[Services],
    rep: &Reporter,
) -> Result<SelfReplayEvaluation, JobError> {
    let t0 = Instant::now();
    let stages = saved_stages(cfg, run)?;
    let demo = load_demo(cfg, run)?;
    let solver = Solver {
        cfg: cfg.clone(),
        name: network_name(cfg),
        references: bottleneck_images(&stages, run)?,
        demo_objects: read_json::<DemoGroundTruth>(&run.demo_ground_truth())?
            .unwrap_or_default()
            .start,
        stages,
    };
    load_model(&robots[0].perception, &solver.name).await?;
    let mode = cfg.evaluation.start.mode;
    let demo_start = match mode {
        StartMode::Anywhere => Some(load_demo_start(run)?),
        StartMode::OracleStart => None,
    };
    let conditions = distractor_conditions(cfg);
    let seeds = &cfg.evaluation.seeds;
    let items: Vec<(usize, usize, usize)> = (0..conditions.len())
        .flat_map(|ci| (0..METHODS.len()).map(move |mi| (ci, mi)))
        .flat_map(|(ci, mi)| (0..seeds.len()).map(move |si| (ci, mi, si)))
        .collect();
    let ctx = Arc::new(Episodes {
        solver,
        demo,
        demo_start,
        conditions,
        rep: rep.clone(),
        done: AtomicUsize::new(0),
        total: items.len(),
    });
    let pool: Vec<(usize, Services)> = robots.iter().cloned().enumerate().collect();
    let outcomes = {
        let ctx = ctx.clone();
        let episodes = items.clone();
        across_robots(pool, episodes, move |(robot, svc), item| {
            ctx.clone().run(robot, svc, item)
        })
        .await?
    };
    let (solver, conditions) = (&ctx.solver, &ctx.conditions);
    let mut results = vec![];
    for (ci, variation) in conditions.iter().enumerate() {
        for (mi, method) in METHODS.iter().enumerate() {
            let mut r = ConditionResult::new(method, variation.distractors);
            let mut errors: Vec<Vec<f64>> = vec![vec![]; solver.stages.len()];
            let of_this = items
                .iter()
                .zip(&outcomes)
                .filter(|((c, m, _), _)| (*c, *m) == (ci, mi));
            for (_, (solved, success, progress)) in of_this {
                if *method == "self-replay" {
                    for &(n, mm) in &solved.attempts {
                        errors[n as usize].push(mm);
                    }
                    r.add_solved(solved);
                }
                r.episodes += 1;
                r.successes += usize::from(*success);
                r.mean_progress += progress;
            }
            r.finish(errors);
            results.push(r);
        }
    }
    let e = SelfReplayEvaluation {
        task: cfg.task.clone(),
        seeds: seeds.clone(),
        start: mode,
        stages: solver.stages.len(),
        results,
        wall_s: t0.elapsed().as_secs_f64(),
        robots: robots.len(),
    };
    write_json(&run.self_replay().join("evaluation.json"), &e)?;
    std::fs::write(run.self_replay().join("evaluation.md"), markdown(&e))?;
    Ok(e)
}

/// Self-Replay's evaluation methods, each on every condition and seed.
const METHODS: [&str; 2] = ["self-replay", "replay"];

/// What every episode of a Self-Replay evaluation shares, owned so that each robot's worker is
/// a task of its own.
struct Episodes {
    solver: Solver,
    demo: Demonstration,
    demo_start: Option<DemoStart>,
    conditions: Vec<Variation>,
    rep: Reporter,
    /// Episodes ended so far, of `total`.
    done: AtomicUsize,
    total: usize,
}

impl Episodes {
    /// Method `mi` under condition `ci` on seed `si`, on `robot`, reported as it ends: what
    /// the solver measured, the judge's success and progress.
    async fn run(
        self: Arc<Self>,
        robot: usize,
        mut svc: Services,
        (ci, mi, si): (usize, usize, usize),
    ) -> Result<(SolvedEpisode, bool, f64), JobError> {
        let cfg = &self.solver.cfg;
        let (variation, method) = (self.conditions[ci], METHODS[mi]);
        let seed = cfg.evaluation.seeds[si];
        let (mode, gripper) = (cfg.evaluation.start.mode, self.demo.grippers[0]);
        let start = self.demo_start.as_ref();
        let begin = start_episode(cfg, &mut svc, seed, variation, mode, start, gripper).await?;
        let (objects, mut rng) = (begin.objects, begin.rng);
        // The judge's word on B.1, per object: which one it followed.
        let b1 = begin.reached.zip(start).map_or(vec![], |(here, d)| {
            start_error_by_object(&self.solver.demo_objects, &objects, &d.start, &here)
        });
        let solved = if method == "self-replay" {
            self.solver.episode(&mut svc, &objects, &mut rng).await?
        } else {
            replay_baseline(cfg, &mut svc.robot, &self.demo).await?;
            SolvedEpisode::default()
        };
        let gt = svc.sim.ground_truth().await?;
        self.rep.emit(
            "episode",
            format!(
                "{method} (distractors {}) seed {seed}: {}{}{}{}",
                variation.distractors,
                if gt.success { "success" } else { "failure" },
                b1.iter()
                    .map(|(n, mm, deg)| format!(", B.1 {mm:.1} mm / {deg:.1}° off {n}"))
                    .collect::<String>(),
                solved
                    .attempts
                    .iter()
                    .map(|(n, e)| format!(", stage {n} from {e:.1} mm"))
                    .collect::<String>(),
                solved
                    .ended
                    .as_ref()
                    .map_or(String::new(), |w| format!(" ({w})"))
            ),
            (self.done.fetch_add(1, Ordering::Relaxed) + 1, self.total),
            serde_json::json!({"method": method, "seed": seed, "success": gt.success,
                "distractors": variation.distractors, "progress": gt.progress,
                "interactions": solved.attempts, "interactions_world_mm": solved.world_mm,
                "retries": solved.retries, "aligned": solved.aligned, "ended": solved.ended,
                "robot": robot, "b1_error": b1}),
        );
        Ok((solved, gt.success, gt.progress))
    }
}

impl ConditionResult {
    fn new(method: &str, distractors: u32) -> Self {
        Self {
            method: method.into(),
            distractors,
            episodes: 0,
            successes: 0,
            rate: 0.0,
            wilson95: (0.0, 1.0),
            mean_progress: 0.0,
            completed: 0,
            mean_steps: 0.0,
            mean_loop_hz: 0.0,
            median_bottleneck_error_mm: vec![],
            failures: vec![],
        }
    }

    fn add_solved(&mut self, e: &SolvedEpisode) {
        self.failures.extend(e.ended.clone());
        self.completed += usize::from(e.completed);
        self.mean_steps += e.steps as f64;
        self.mean_loop_hz += e.loop_hz;
    }

    /// Sums become means; `errors` (per stage, mm) become the medians.
    fn finish(&mut self, errors: Vec<Vec<f64>>) {
        let n = self.episodes.max(1) as f64;
        self.rate = self.successes as f64 / n;
        self.wilson95 = wilson(self.successes, self.episodes);
        self.mean_progress /= n;
        self.mean_steps /= n;
        self.mean_loop_hz /= n;
        self.median_bottleneck_error_mm = errors.into_iter().map(upper_median).collect();
    }
}

/// What the test-time loop needs for every episode, and the judge's record of the demo scene.
struct Solver {
    cfg: JobConfig,
    name: String,
    stages: Vec<Stage>,
    references: Vec<ServoImage>,
    demo_objects: Vec<(String, Pose)>,
}

/// One Self-Replay episode as the judge saw it.
#[derive(Default)]
struct SolvedEpisode {
    /// (stage, mm) where each replayed interaction started against the stage's bottleneck in
    /// this scene.
    attempts: Vec<(u32, f64)>,
    /// The same starts measured against the demo's bottleneck where it was in the world: a
    /// policy that reads the room rather than the object stops near it.
    world_mm: Vec<f64>,
    /// Why it ended without completing, and where it was then.
    ended: Option<String>,
    retries: usize,
    /// How far each fine alignment moved the hand (mm), and why any stopped early.
    aligned: Vec<(f64, Option<String>)>,
    completed: bool,
    steps: usize,
    loop_hz: f64,
}

impl Solver {
    /// Self-Replay Algorithm 3 from where the episode's start left the arm, then the judge's
    /// measures against the scene's `objects` as placed.
    async fn episode(
        &self,
        svc: &mut Services,
        objects: &[(String, Pose)],
        rng: &mut ChaCha8Rng,
    ) -> Result<SolvedEpisode, JobError> {
        let stages = &self.stages;
        let mut nets = GrpcStageNetworks::new(&svc.perception, &self.name).await?;
        let out = solve_task(
            &mut svc.robot,
            &mut nets,
            stages,
            &self.references,
            &self.cfg.self_replay.algorithm,
            rng,
        )
        .await?;
        nets.close().await;
        let mut e = SolvedEpisode {
            retries: out.retries,
            aligned: out
                .alignments
                .iter()
                .map(|a| ((a.moved_m * 1e4).round() / 10.0, a.stopped.clone()))
                .collect(),
            completed: out.completed,
            steps: out.steps,
            loop_hz: out.loop_hz,
            ..SolvedEpisode::default()
        };
        for (n, here) in out.replayed.iter().zip(&out.interaction_starts) {
            let bottleneck = &stages[*n as usize].bottleneck;
            if let Some(mm) = bottleneck_error(&self.demo_objects, objects, bottleneck, here) {
                e.attempts.push((*n, mm));
                e.world_mm
                    .push(pose_error(here, bottleneck).translation_m * 1e3);
            }
        }
        if !out.completed {
            let mut why = out
                .aborted
                .clone()
                .unwrap_or_else(|| format!("step budget ({} steps)", out.steps));
            if let (Some(n), Some(at)) = (out.last_stage, out.final_pose) {
                let now = svc.sim.ground_truth().await?.objects;
                let bottleneck = &stages[n as usize].bottleneck;
                if let Some((mm, dz)) = bottleneck_offset(&self.demo_objects, &now, bottleneck, &at)
                {
                    why.push_str(&format!(
                        "; ended in stage {n}, {mm:.0} mm from its bottleneck ({dz:+.0} mm above)"
                    ));
                }
            }
            e.ended = Some(why);
        }
        Ok(e)
    }
}

/// The upper of the two middle values for an even count (the reported Self-Replay tables were
/// made so; `report::median` averages them for MILES').
fn upper_median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

pub fn markdown(e: &SelfReplayEvaluation) -> String {
    let mut s = format!(
        "task `{}` ({} stages), {} held-out seeds ({}–{}), {}, {:.0} s on {} robot{}\n\n| method | distractors | success | 95% CI | progress | all stages replayed | bottleneck error mm (median per stage) | mean steps | loop Hz |\n|---|---|---|---|---|---|---|---|---|\n",
        e.task,
        e.stages,
        e.seeds.len(),
        e.seeds.first().unwrap_or(&0),
        e.seeds.last().unwrap_or(&0),
        crate::report::start_words(e.start),
        e.wall_s,
        e.robots,
        if e.robots == 1 { "" } else { "s" }
    );
    for r in &e.results {
        let replay = r.method == "replay";
        // Open-loop replay has no reaching loop: no steps, rate or bottleneck error to show.
        let loop_figure = |v: f64| if replay { num(f64::NAN, 1) } else { num(v, 1) };
        s += &format!(
            "| {} | {} | {}/{} ({:.0}%) | {:.0}–{:.0}% | {:.2} | {} | {} | {} | {} |\n",
            r.method,
            r.distractors,
            r.successes,
            r.episodes,
            r.rate * 100.0,
            r.wilson95.0 * 100.0,
            r.wilson95.1 * 100.0,
            r.mean_progress,
            if replay {
                num(f64::NAN, 0)
            } else {
                r.completed.to_string()
            },
            r.median_bottleneck_error_mm
                .iter()
                .map(|v| num(*v, 1))
                .collect::<Vec<_>>()
                .join(" / "),
            loop_figure(r.mean_steps),
            loop_figure(r.mean_loop_hz)
        );
    }
    s
}

/// The keypoint figure of the registered network (written by the trainer).
pub fn keypoint_figure(models: &Path, r: &RegisteredPolicy) -> PathBuf {
    models
        .join("policies")
        .join(&r.name)
        .join(r.version.to_string())
        .join("keypoints.png")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SelfReplayJobConfig;

    #[test]
    fn the_table_shows_a_dash_where_a_figure_does_not_apply() {
        let mut replay = ConditionResult::new("replay", 3);
        replay.finish(vec![vec![], vec![]]);
        let e = SelfReplayEvaluation {
            task: "pick_and_place".into(),
            seeds: vec![11000],
            start: StartMode::Anywhere,
            stages: 2,
            results: vec![replay],
            wall_s: 1.0,
            robots: 1,
        };
        let md = markdown(&e);
        assert!(!md.contains("NaN"), "{md}");
        assert!(
            md.contains("| replay | 3 |") && md.contains("— / —"),
            "{md}"
        );
        assert!(md.contains("starts from home"), "{md}");
    }

    #[test]
    fn the_evaluation_runs_without_and_with_distractors_under_the_protocols_variation() {
        let cfg = JobConfig::default();
        let c = distractor_conditions(&cfg);
        assert_eq!(c.iter().map(|v| v.distractors).collect::<Vec<_>>(), [0, 3]);
        assert!(
            c.iter()
                .all(|v| v.distractors_in_view && v.placement_position_m == 0.08)
        );
        let none = JobConfig {
            self_replay: SelfReplayJobConfig {
                distractors: 0,
                ..SelfReplayJobConfig::default()
            },
            ..JobConfig::default()
        };
        assert_eq!(distractor_conditions(&none).len(), 1);
    }
}
