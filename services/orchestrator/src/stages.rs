//! The stages a job is made of, each one function over the services and a run directory:
//! [`record_demo`], [`collect`] (MILES Algorithms 1–6, resumable), [`train_policies`]
//! (Algorithm 7, the `miles-trainer` batch job), [`evaluate`] (Algorithm 8 on held-out seeds,
//! against open-loop replay and BC on the demonstration alone). θ calibration is in
//! `calibrate.rs`. The run directory's layout is documented in ARCHITECTURE.md.

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::collection::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionOutcome,
    CollectionSink, Demonstration, collect_augmentations, fuse_augmentations_with_demo,
};
use miles::contact::ContactSearchConfig;
use miles::dataset::{EpisodeKind, episode_from_observations, observations_from_episode};
use miles::deployment::{
    DeployConfig, complete_from_waypoint, replay_demo_actions, run_policy_until_identity,
};
use miles::interfaces::{InterfaceError, Robot};
use miles::se3::sample_pose_within;
use miles::store::{DatasetStore, write_atomic};
use miles_proto::v1;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tokio::io::AsyncBufReadExt;

use crate::calibrate::CalibrationConfig;
use crate::clients::{GrpcPerception, GrpcPolicy, GrpcRobot, SimEnv};
use crate::error::JobError;
use crate::events::Reporter;
use crate::self_replay::SelfReplayJobConfig;

/// The connections a stage drives. The robot part is handed out by the robot owner, one job
/// at a time.
#[derive(Clone)]
pub struct Services {
    pub robot: GrpcRobot,
    /// Simulator-only: scene resets, the demonstrator as the human, the judge's ground truth.
    pub sim: SimEnv,
    pub perception: GrpcPerception,
}

/// Every parameter of a job, with the papers' defaults; a job's `config_json` overrides any
/// subset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct JobConfig {
    pub task: String,
    /// The scene the demonstration (and collection) happen in.
    pub demo_seed: u64,
    /// The perception service's models directory (policies are registered there).
    pub models_dir: PathBuf,
    /// Recorded wrist images; the DINO check sees them at this size (64² upscaled to 224
    /// raised false alarms near contact), the policy's manifest resizes to its own.
    pub image_size: u32,
    pub collection: CollectionConfig,
    /// Use θ from `<data>/calibration.json` (written by a calibrate job) instead of
    /// `collection.theta`.
    pub use_calibrated_theta: bool,
    pub deploy: DeployConfig,
    /// The trainer binary and its arguments beyond dataset/models/name: for the MILES policy,
    /// and for the demo-only baseline (a single demonstration needs far fewer steps to fit).
    pub trainer: PathBuf,
    pub train_args: Vec<String>,
    pub baseline_train_args: Vec<String>,
    pub evaluation: EvalConfig,
    pub calibration: CalibrationConfig,
    pub reconnect: ReconnectConfig,
    /// Self-Replay jobs: the algorithm's parameters, training and evaluation.
    pub self_replay: SelfReplayJobConfig,
}

impl Default for JobConfig {
    fn default() -> Self {
        Self {
            task: "usb_insertion".into(),
            demo_seed: 0,
            models_dir: PathBuf::from(".cache/models"),
            image_size: 128,
            collection: CollectionConfig::default(),
            use_calibrated_theta: false,
            deploy: DeployConfig::default(),
            trainer: PathBuf::from("miles-trainer"),
            // A step budget, not epochs: 1500 AdamW steps of 16 × 8 frames (~6 min on 2 CPU
            // cores). The epoch count the trainer derives from the data size (≈ 15 steps per
            // epoch on a usb_insertion collection) left the policy stopping ~30 mm from w_R at
            // 450 steps; 2250 steps brought that to ~3 mm.
            train_args: args(&["--epochs", "30", "--steps-per-epoch", "50"]),
            baseline_train_args: args(&["--epochs", "20", "--steps-per-epoch", "20"]),
            evaluation: EvalConfig::default(),
            calibration: CalibrationConfig::default(),
            reconnect: ReconnectConfig::default(),
            self_replay: SelfReplayJobConfig::default(),
        }
    }
}

fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

impl JobConfig {
    pub fn miles_policy(&self) -> String {
        self.evaluation
            .policy
            .clone()
            .unwrap_or_else(|| format!("{}-miles", self.task))
    }
    pub fn bc_policy(&self) -> String {
        format!("{}-bc-demo", self.task)
    }
    fn wants(&self, method: &str) -> bool {
        self.evaluation.methods.iter().any(|m| m == method)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EvalConfig {
    /// Held-out evaluation seeds (≥ 10000 by the evaluation protocol; collection uses the demo's).
    pub seeds: Vec<u64>,
    /// Any of `miles`, `replay` (open-loop demo replay), `bc-demo` (BC on the demo alone); or
    /// `self-replay`, which evaluates the run's Self-Replay network (against replay, with and
    /// without distractors) instead.
    pub methods: Vec<String>,
    /// The MILES policy to deploy (default `<task>-miles`).
    pub policy: Option<String>,
    /// Scene variation of every evaluation episode (lighting, noise, distractors, …).
    pub variation: Variation,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            seeds: (10000..10010).collect(),
            methods: vec!["miles".into(), "replay".into(), "bc-demo".into()],
            policy: None,
            variation: Variation::default(),
        }
    }
}

/// `SimControl`'s scene variation, as configuration.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Variation {
    pub lighting: f64,
    pub camera_noise: f64,
    pub distractors: u32,
    pub shadows: bool,
    pub wrench_noise: f64,
}

impl Variation {
    pub(crate) fn to_pb(self) -> Option<v1::Variation> {
        (self != Self::default()).then_some(v1::Variation {
            lighting: self.lighting,
            camera_noise: self.camera_noise,
            distractors: self.distractors,
            shadows: self.shadows,
            wrench_noise: self.wrench_noise,
        })
    }
}

/// How long a job waits for a service that went away before it gives up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReconnectConfig {
    pub attempts: u32,
    pub initial_backoff_s: f64,
    pub max_backoff_s: f64,
}

impl Default for ReconnectConfig {
    fn default() -> Self {
        Self {
            attempts: 10,
            initial_backoff_s: 0.5,
            max_backoff_s: 15.0,
        }
    }
}

/// A run's directory: what its jobs read and write.
#[derive(Debug, Clone)]
pub struct RunDir(pub PathBuf);

impl RunDir {
    pub fn demo(&self) -> PathBuf {
        self.0.join("demo")
    }
    pub fn augmentations(&self) -> PathBuf {
        self.0.join("augmentations")
    }
    pub fn dataset(&self) -> PathBuf {
        self.0.join("dataset")
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.0.join("checkpoints")
    }
    /// Simulator-only: object poses at the end of the demonstration, for the judge.
    pub fn demo_ground_truth(&self) -> PathBuf {
        self.0.join("demo-ground-truth.json")
    }
    pub fn collection_progress(&self) -> PathBuf {
        self.0.join("collection-progress.json")
    }
    pub fn collection(&self) -> PathBuf {
        self.0.join("collection.json")
    }
    pub fn training(&self) -> PathBuf {
        self.0.join("training.json")
    }
    pub fn evaluation(&self, ext: &str) -> PathBuf {
        self.0.join(format!("evaluation.{ext}"))
    }
}

pub fn has_episodes(dir: &Path) -> bool {
    dir.join("meta/info.json").is_file()
        && DatasetStore::open(dir).is_ok_and(|s| !s.episodes().is_empty())
}

fn fresh_store(dir: &Path) -> Result<DatasetStore, JobError> {
    let _ = std::fs::remove_dir_all(dir);
    Ok(DatasetStore::open(dir)?)
}

pub(crate) fn write_json(path: &Path, v: &impl Serialize) -> Result<(), JobError> {
    write_atomic(path, &serde_json::to_vec_pretty(v)?)?;
    Ok(())
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
) -> Result<Option<T>, JobError> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(serde_json::from_slice(&b)?)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e.into()),
    }
}

/// Simulator-only object poses (name, pose) of the demonstration's scene, for the judge.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DemoGroundTruth {
    /// After the reset, before the demonstration.
    pub start: Vec<(String, miles::se3::Pose)>,
    /// When the demonstration ended.
    pub end: Vec<(String, miles::se3::Pose)>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSummary {
    pub frames: usize,
    pub waypoints: usize,
    pub duration_s: f64,
}

/// Records the demonstration into `<run>/demo` (the simulator's scripted demonstrator plays
/// the human teacher).
pub async fn record_demo(
    cfg: &JobConfig,
    run: &RunDir,
    svc: &mut Services,
    rep: &Reporter,
) -> Result<DemoSummary, JobError> {
    rep.log(format!(
        "recording the demonstration of {} (scene {})",
        cfg.task, cfg.demo_seed
    ));
    svc.sim.reset(&cfg.task, cfg.demo_seed, None).await?;
    let start = svc.sim.ground_truth().await?.objects;
    let frames = svc
        .sim
        .demonstrate(cfg.collection.record_hz, cfg.image_size)
        .await?;
    // The judge's record of the scene before and after (never read by the learner):
    // evaluation compares where the policy stopped and where the task object ended with it.
    let end = svc.sim.ground_truth().await?.objects;
    write_json(&run.demo_ground_truth(), &DemoGroundTruth { start, end })?;
    let fps = cfg.collection.record_hz as f32;
    let episode = episode_from_observations(&frames, EpisodeKind::Demo, &cfg.task, None, fps, &[])
        .map_err(JobError::Failed)?;
    fresh_store(&run.demo())?.append(&episode)?;
    let demo = load_demo(cfg, run)?;
    let s = DemoSummary {
        frames: frames.len(),
        waypoints: demo.len(),
        duration_s: frames.len() as f64 / cfg.collection.record_hz,
    };
    rep.emit(
        "recorded",
        format!(
            "demonstration: {} frames, {} waypoints",
            s.frames, s.waypoints
        ),
        (s.waypoints, s.waypoints),
        serde_json::to_value(&s)?,
    );
    Ok(s)
}

/// The run's demonstration as collection and deployment use it, from the store (so a resumed
/// job sees exactly what the first attempt saw).
pub fn load_demo(cfg: &JobConfig, run: &RunDir) -> Result<Demonstration, JobError> {
    if !has_episodes(&run.demo()) {
        return Err(JobError::Precondition(format!(
            "no demonstration in {}: run a demo job for this run first",
            run.demo().display()
        )));
    }
    let store = DatasetStore::open(run.demo())?;
    let e = store.read(store.episodes()[0].episode_index)?;
    Ok(Demonstration::from_observations(
        &cfg.task,
        observations_from_episode(&e),
        cfg.collection.max_waypoints,
    ))
}

/// Where an interrupted collection picks up: every waypoint before `next_waypoint` is done.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CollectionProgress {
    pub next_waypoint: usize,
    pub unreachable: usize,
    pub resumes: u32,
    pub robot_s: f64,
    pub wall_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectionSummary {
    pub outcome: CollectionOutcome,
    pub waypoints: usize,
    pub theta: f64,
    pub wall_s: f64,
    pub robot_s: f64,
    pub resumes: u32,
    /// Evaluation-side only (SimControl ground truth, never seen by the algorithm): was the
    /// scene really disturbed when collection ended? Tells a true stop from a false alarm.
    /// None against a robot without the simulator's API.
    pub ground_truth_disturbed: Option<bool>,
    pub ground_truth_disturbance: String,
    pub fused_episodes: usize,
    pub fused_frames: u64,
}

/// Appends each kept trajectory to the store as it is made and records progress after every
/// waypoint, so a crash loses at most the waypoint in flight.
struct ProgressSink<'a> {
    store: &'a mut DatasetStore,
    progress: &'a mut CollectionProgress,
    path: PathBuf,
    task: String,
    fps: f32,
    rep: &'a Reporter,
}

impl CollectionSink for ProgressSink<'_> {
    fn event(&mut self, e: CollectionEvent) {
        let detail = serde_json::to_value(&e).unwrap_or_default();
        let (kind, msg, k) = match &e {
            CollectionEvent::Waypoint { k, n } => {
                self.progress.next_waypoint = *k;
                if let Err(err) = write_json(&self.path, &*self.progress) {
                    tracing::warn!("cannot record collection progress: {err}");
                }
                ("waypoint", format!("waypoint {k}/{n}"), *k)
            }
            CollectionEvent::Kept {
                k, j, similarity, ..
            } => (
                "kept",
                format!("waypoint {k}: trajectory {j} kept (similarity {similarity:.3})"),
                *k,
            ),
            CollectionEvent::Unreachable {
                k,
                j,
                error_mm,
                error_deg,
                ..
            } => {
                self.progress.unreachable += 1;
                (
                    "unreachable",
                    format!(
                        "waypoint {k}: trajectory {j} unreachable ({error_mm:.2} mm, {error_deg:.2}°) — returning by replay"
                    ),
                    *k,
                )
            }
            CollectionEvent::Returned { k } => {
                ("returned", format!("back on the demo at waypoint {k}"), *k)
            }
            CollectionEvent::Disturbed {
                k,
                similarity,
                peak_force_n,
            } => (
                "disturbed",
                match (similarity, peak_force_n) {
                    (Some(s), _) => {
                        format!("waypoint {k}: scene disturbed (similarity {s:.3}): R = {k}")
                    }
                    (_, Some(f)) => format!("waypoint {k}: force limit ({f:.1} N): R = {k}"),
                    _ => format!("waypoint {k}: disturbed: R = {k}"),
                },
                *k,
            ),
            CollectionEvent::Finished { r, .. } => {
                ("finished", format!("collection finished, R = {r}"), *r)
            }
        };
        self.rep.emit(kind, msg, (k, 0), detail);
    }

    fn keep(&mut self, t: AugmentationTrajectory) -> Result<(), CollectError> {
        let e = episode_from_observations(
            &t.observations,
            EpisodeKind::Augmentation,
            &self.task,
            Some(t.waypoint as u32),
            self.fps,
            &[],
        )
        .map_err(CollectError::Invalid)?;
        self.store
            .append(&e)
            .map_err(|e| CollectError::Invalid(e.to_string()))?;
        Ok(())
    }
}

/// θ for this job: the calibrated one when asked for and present.
pub fn effective_theta(cfg: &JobConfig, data_root: &Path) -> Result<f64, JobError> {
    if !cfg.use_calibrated_theta {
        return Ok(cfg.collection.theta);
    }
    let c: crate::calibrate::CalibrationReport = read_json(&data_root.join("calibration.json"))?
        .ok_or_else(|| {
            JobError::Precondition(
                "use_calibrated_theta is set but no calibration.json: run a calibrate job first"
                    .into(),
            )
        })?;
    Ok(c.mean_rule.threshold)
}

fn unavailable(e: &CollectError) -> bool {
    matches!(
        e,
        CollectError::Robot(InterfaceError::Unavailable(_))
            | CollectError::Perception(InterfaceError::Unavailable(_))
    )
}

/// Waits, with exponential backoff, until the robot answers again.
pub async fn wait_for_robot(
    svc: &mut Services,
    cfg: &ReconnectConfig,
    rep: &Reporter,
) -> Result<(), JobError> {
    let mut wait = cfg.initial_backoff_s;
    for attempt in 1..=cfg.attempts {
        rep.emit(
            "reconnecting",
            format!(
                "robot unavailable: retry {attempt}/{} in {wait:.1} s",
                cfg.attempts
            ),
            (attempt as usize, cfg.attempts as usize),
            serde_json::Value::Null,
        );
        tokio::time::sleep(std::time::Duration::from_secs_f64(wait)).await;
        if svc.robot.observe().await.is_ok() {
            return Ok(());
        }
        wait = (wait * 2.0).min(cfg.max_backoff_s);
    }
    Err(JobError::Unavailable(format!(
        "the robot did not come back after {} attempts",
        cfg.attempts
    )))
}

/// MILES collection around the run's demonstration (Algorithms 1–5), then fusion
/// (Algorithm 6) into `<run>/dataset`. With `resume`, continues an interrupted collection
/// from the last completed waypoint; a lost robot connection is retried with backoff and
/// resumed the same way (the arm first returns to the demo by replay).
pub async fn collect(
    cfg: &JobConfig,
    run: &RunDir,
    data_root: &Path,
    svc: &mut Services,
    rep: &Reporter,
    resume: bool,
) -> Result<CollectionSummary, JobError> {
    let demo = load_demo(cfg, run)?;
    let mut ccfg = cfg.collection.clone();
    ccfg.theta = effective_theta(cfg, data_root)?;
    let mut progress: CollectionProgress = if resume {
        read_json(&run.collection_progress())?.unwrap_or_default()
    } else {
        CollectionProgress::default()
    };
    if !resume || progress == CollectionProgress::default() {
        let _ = std::fs::remove_dir_all(run.augmentations());
        let _ = std::fs::remove_file(run.collection_progress());
        let _ = std::fs::remove_file(run.collection());
        progress = CollectionProgress::default();
        // The human resets the scene after demonstrating.
        svc.sim.reset(&cfg.task, cfg.demo_seed, None).await?;
    } else {
        rep.emit(
            "resumed",
            format!("resuming collection at waypoint {}", progress.next_waypoint),
            (progress.next_waypoint, demo.len()),
            serde_json::to_value(&progress)?,
        );
    }
    let mut store = DatasetStore::open(run.augmentations())?;
    let fps = ccfg.record_hz as f32;
    let outcome = loop {
        let t0 = Instant::now();
        let robot_t0 = svc.robot.observe().await.ok().map(|o| o.state.time_s);
        let mut rng = ChaCha8Rng::seed_from_u64(
            ccfg.seed
                ^ (progress.next_waypoint as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                ^ u64::from(progress.resumes),
        );
        let start = progress.next_waypoint;
        let mut sink = ProgressSink {
            store: &mut store,
            progress: &mut progress,
            path: run.collection_progress(),
            task: cfg.task.clone(),
            fps,
            rep,
        };
        let result = collect_augmentations(
            &mut svc.robot,
            &mut svc.perception,
            &demo,
            &ccfg,
            start,
            &mut rng,
            &mut sink,
        )
        .await;
        progress.wall_s += t0.elapsed().as_secs_f64();
        if let (Some(a), Ok(o)) = (robot_t0, svc.robot.observe().await) {
            progress.robot_s += o.state.time_s - a;
        }
        match result {
            Ok(o) => break o,
            Err(e) if unavailable(&e) => {
                rep.log(format!(
                    "lost a service at waypoint {}: {e}",
                    progress.next_waypoint
                ));
                wait_for_robot(svc, &cfg.reconnect, rep).await?;
                progress.resumes += 1;
                write_json(&run.collection_progress(), &progress)?;
                rep.emit(
                    "resumed",
                    format!(
                        "reconnected: returning to the demo and resuming at waypoint {}",
                        progress.next_waypoint
                    ),
                    (progress.next_waypoint, demo.len()),
                    serde_json::Value::Null,
                );
            }
            Err(e) => return Err(e.into()),
        }
    };
    // The store is the truth about what was kept (across every attempt).
    let outcome = CollectionOutcome {
        kept: store.episodes().len(),
        unreachable: progress.unreachable,
        ..outcome
    };
    let gt = svc.sim.ground_truth().await.ok();
    let trajectories: Vec<(usize, Vec<miles::robot::Observation>)> = store
        .read_all()?
        .iter()
        .map(|e| {
            (
                e.waypoint.unwrap_or(0) as usize,
                observations_from_episode(e),
            )
        })
        .collect();
    let fused = fuse_augmentations_with_demo(
        trajectories.iter().map(|(k, o)| (*k, o.as_slice())),
        outcome.r,
        &demo,
        fps,
    )?;
    let mut dataset = fresh_store(&run.dataset())?;
    for e in &fused {
        dataset.append(e)?;
    }
    let summary = CollectionSummary {
        outcome,
        waypoints: demo.len(),
        theta: ccfg.theta,
        wall_s: progress.wall_s,
        robot_s: progress.robot_s,
        resumes: progress.resumes,
        ground_truth_disturbed: gt.as_ref().map(|g| g.disturbed),
        ground_truth_disturbance: gt.map(|g| g.disturbance).unwrap_or_default(),
        fused_episodes: fused.len(),
        fused_frames: dataset.total_frames(),
    };
    write_json(&run.collection(), &summary)?;
    rep.emit(
        "collected",
        format!(
            "kept {}, unreachable {}, R = {}{}; fused {} episodes / {} frames",
            summary.outcome.kept,
            summary.outcome.unreachable,
            summary.outcome.r,
            if summary.outcome.disturbed {
                " (disturbance)"
            } else {
                ""
            },
            summary.fused_episodes,
            summary.fused_frames
        ),
        (demo.len(), demo.len()),
        serde_json::to_value(&summary)?,
    );
    Ok(summary)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisteredPolicy {
    pub name: String,
    pub version: u32,
    pub dataset: PathBuf,
    pub wall_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub policies: Vec<RegisteredPolicy>,
    pub wall_s: f64,
}

/// Runs `miles-trainer <subcommand> --json` as a batch job (progress events parsed from its
/// stdout) and returns the registered version. Dropping the future kills the trainer; a
/// policy's last epoch checkpoint (in `work_dir`) stays and the next run with the same config
/// resumes from it.
pub(crate) async fn run_trainer(
    cfg: &JobConfig,
    subcommand: &str,
    args: &[String],
    dataset: &Path,
    work_dir: Option<&Path>,
    name: &str,
    rep: &Reporter,
) -> Result<RegisteredPolicy, JobError> {
    let t0 = Instant::now();
    let mut cmd = tokio::process::Command::new(&cfg.trainer);
    cmd.arg(subcommand)
        .arg("--dataset")
        .arg(dataset)
        .arg("--models")
        .arg(&cfg.models_dir)
        .arg("--name")
        .arg(name);
    if let Some(w) = work_dir {
        cmd.arg("--work-dir").arg(w);
    }
    cmd.arg("--json")
        .args(args)
        .kill_on_drop(true)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| {
        JobError::Precondition(format!("cannot start {}: {e}", cfg.trainer.display()))
    })?;
    let stderr = child.stderr.take().expect("piped");
    let errors = tokio::spawn(async move {
        let mut lines = tokio::io::BufReader::new(stderr).lines();
        let mut last = std::collections::VecDeque::new();
        while let Ok(Some(l)) = lines.next_line().await {
            if last.len() == 8 {
                last.pop_front();
            }
            last.push_back(l);
        }
        last.into_iter().collect::<Vec<_>>().join("\n")
    });
    let mut lines = tokio::io::BufReader::new(child.stdout.take().expect("piped")).lines();
    let mut version = None;
    while let Some(line) = lines.next_line().await? {
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
        match v["event"].as_str() {
            Some("epoch") => rep.emit(
                "epoch",
                format!(
                    "{name}: epoch {}/{} loss {:.4} validation {} ({:.0} frames/s)",
                    v["epoch"],
                    v["epochs"],
                    v["train_loss"].as_f64().unwrap_or(f64::NAN),
                    v["validation_loss"]
                        .as_f64()
                        .map_or("-".into(), |l| format!("{l:.4}")),
                    v["frames_per_s"].as_f64().unwrap_or(0.0)
                ),
                (
                    v["epoch"].as_u64().unwrap_or(0) as usize,
                    v["epochs"].as_u64().unwrap_or(0) as usize,
                ),
                v.clone(),
            ),
            Some("finished") => version = v["version"].as_u64().map(|v| v as u32),
            _ => {}
        }
    }
    let status = child.wait().await?;
    let stderr = errors.await.unwrap_or_default();
    if !status.success() {
        return Err(JobError::Failed(format!(
            "the trainer failed ({status}): {stderr}"
        )));
    }
    let version =
        version.ok_or_else(|| JobError::Failed("the trainer did not report a version".into()))?;
    rep.emit(
        "registered",
        format!("registered policy {name} v{version}"),
        (1, 1),
        serde_json::json!({"name": name, "version": version}),
    );
    Ok(RegisteredPolicy {
        name: name.into(),
        version,
        dataset: dataset.into(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Algorithm 7: the MILES policy on `<run>/dataset` and, when evaluation wants it, the
/// demo-only BC baseline on `<run>/demo`.
pub async fn train_policies(
    cfg: &JobConfig,
    run: &RunDir,
    rep: &Reporter,
) -> Result<TrainingSummary, JobError> {
    if !has_episodes(&run.dataset()) {
        return Err(JobError::Precondition(format!(
            "no fused dataset in {}: run a collect job for this run first",
            run.dataset().display()
        )));
    }
    let t0 = Instant::now();
    let mut policies = vec![];
    let miles = format!("{}-miles", cfg.task);
    policies.push(
        run_trainer(
            cfg,
            "train",
            &cfg.train_args,
            &run.dataset(),
            Some(&run.checkpoints().join(&miles)),
            &miles,
            rep,
        )
        .await?,
    );
    if cfg.wants("bc-demo") {
        let bc = cfg.bc_policy();
        policies.push(
            run_trainer(
                cfg,
                "train",
                &cfg.baseline_train_args,
                &run.demo(),
                Some(&run.checkpoints().join(&bc)),
                &bc,
                rep,
            )
            .await?,
        );
    }
    let s = TrainingSummary {
        policies,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    write_json(&run.training(), &s)?;
    Ok(s)
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResult {
    pub method: String,
    pub episodes: usize,
    pub successes: usize,
    pub rate: f64,
    pub wilson95: (f64, f64),
    pub mean_policy_steps: f64,
    pub mean_wall_s: f64,
    pub mean_loop_hz: f64,
    /// The task's ground-truth progress in [0, 1] at the end (evaluation only), averaged.
    pub mean_progress: f64,
    /// Evaluation only: how far the task object ended from where the demonstration left it,
    /// relative to the fixture (first two scene objects), mm and degrees; mean and median.
    pub mean_object_error_mm: f64,
    pub median_object_error_mm: f64,
    pub mean_object_error_deg: f64,
    /// Evaluation only: where the policy stopped against w_R, relative to the fixture
    /// (medians; NaN for replay).
    pub median_stop_error_mm: f64,
    pub median_stop_error_deg: f64,
    /// Evaluation only: where the fine alignment left the hand against w_R (median, mm; NaN
    /// when it did not run).
    #[serde(default = "nan")]
    pub median_aligned_error_mm: f64,
    /// Contact-search probes per episode (mean).
    #[serde(default)]
    pub mean_probes: f64,
}

fn nan() -> f64 {
    f64::NAN
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationReport {
    pub task: String,
    pub seeds: Vec<u64>,
    pub variation: Variation,
    pub r: usize,
    pub demo_waypoints: usize,
    pub methods: Vec<MethodResult>,
    pub wall_s: f64,
}

/// 95% Wilson score interval.
pub fn wilson(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.96f64;
    let (s, n) = (successes as f64, n as f64);
    let p = s / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

pub(crate) async fn load_model(p: &GrpcPerception, name: &str) -> Result<(), JobError> {
    p.client()
        .load_model(v1::LoadModelRequest {
            name: name.into(),
            version: 0,
        })
        .await
        .map_err(|s| match s.code() {
            tonic::Code::NotFound => JobError::Precondition(format!(
                "the perception service has no policy {name}: train it first ({})",
                s.message()
            )),
            tonic::Code::Unavailable => JobError::Unavailable(s.message().into()),
            _ => JobError::Failed(format!("loading {name}: {}", s.message())),
        })?;
    Ok(())
}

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

/// Where the policy stopped relative to objects[0] as the episode's reset placed it, against
/// w_R relative to objects[0] as the demonstration's reset placed it, mm and degrees: how
/// precisely the policy reached the demonstration.
fn stop_error_vs_demo(
    demo_objects: &[(String, miles::se3::Pose)],
    objects: &[(String, miles::se3::Pose)],
    w_r: &miles::se3::Pose,
    here: &miles::se3::Pose,
) -> Option<(f64, f64)> {
    let now = objects.first()?.1.inverse() * here;
    let then = demo_objects.first()?.1.inverse() * w_r;
    let e = miles::se3::pose_error(&now, &then);
    Some((e.translation_m * 1e3, e.rotation_rad.to_degrees()))
}

/// objects[1] relative to objects[0] now vs at the end of the demonstration.
fn object_error(
    demo: &[(String, miles::se3::Pose)],
    now: &[(String, miles::se3::Pose)],
) -> Option<(f64, f64)> {
    let rel = |o: &[(String, miles::se3::Pose)]| Some(o.first()?.1.inverse() * o.get(1)?.1);
    let e = miles::se3::pose_error(&rel(now)?, &rel(demo)?);
    Some((e.translation_m * 1e3, e.rotation_rad.to_degrees()))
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
    std::fs::write(run.evaluation("png"), crate::plot::success_bars(&report))?;
    Ok(report)
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn median(v: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = v.collect();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// The evaluation table as markdown.
pub fn evaluation_markdown(r: &EvaluationReport) -> String {
    let mut s = format!(
        "task `{}`, {} held-out seeds ({}–{}), R = {} of {} waypoints{}\n\n| method | success | 95% CI | progress | policy stop vs w_R mm (median) | aligned vs w_R mm (median) | contact probes (mean) | object error mm (median) | mean policy steps | mean wall s | loop Hz |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        r.task,
        r.seeds.len(),
        r.seeds.first().copied().unwrap_or(0),
        r.seeds.last().copied().unwrap_or(0),
        r.r,
        r.demo_waypoints,
        if r.variation == Variation::default() {
            String::new()
        } else {
            format!(", variation {:?}", r.variation)
        }
    );
    for m in &r.methods {
        s.push_str(&format!(
            "| {} | {}/{} ({:.0}%) | {:.0}–{:.0}% | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} |\n",
            m.method,
            m.successes,
            m.episodes,
            m.rate * 100.0,
            m.wilson95.0 * 100.0,
            m.wilson95.1 * 100.0,
            m.mean_progress,
            m.median_stop_error_mm,
            m.median_aligned_error_mm,
            m.mean_probes,
            m.median_object_error_mm,
            m.mean_policy_steps,
            m.mean_wall_s,
            m.mean_loop_hz
        ));
    }
    s
}

/// One line about collection, for the pipeline's summary.
pub fn collection_markdown(c: &CollectionSummary) -> String {
    format!(
        "collection: kept {} / unreachable {}, R = {}{}{} ({:.0} s wall, {:.0} s robot time, θ = {:.3}), fused {} episodes / {} frames",
        c.outcome.kept,
        c.outcome.unreachable,
        c.outcome.r,
        if c.outcome.disturbed {
            " (disturbance)"
        } else {
            ""
        },
        match (c.outcome.disturbed, c.ground_truth_disturbed) {
            (true, Some(false)) => {
                " — the simulator's bottle flag says intact (it does not cover the task's own objects)"
            }
            (false, Some(true)) => " — missed: the simulator says the bottle was disturbed",
            _ => "",
        },
        c.wall_s,
        c.robot_s,
        c.theta,
        c.fused_episodes,
        c.fused_frames
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn wilson_interval_matches_the_textbook() {
        let (lo, hi) = super::wilson(8, 10);
        assert!(
            (lo - 0.490).abs() < 0.002 && (hi - 0.943).abs() < 0.002,
            "{lo} {hi}"
        );
        assert_eq!(super::wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn job_config_overrides_merge_over_the_defaults() {
        let c: super::JobConfig = serde_json::from_value(serde_json::json!({
            "collection": {"trajectories_per_waypoint": 3},
            "evaluation": {"methods": ["miles"]}
        }))
        .unwrap();
        assert_eq!(c.collection.trajectories_per_waypoint, 3);
        assert_eq!(c.collection.theta, 0.94);
        assert_eq!(c.evaluation.seeds.len(), 10);
        assert_eq!(c.task, "usb_insertion");
    }
}
