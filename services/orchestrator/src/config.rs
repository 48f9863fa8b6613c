//! The whole configuration tree of a job: every parameter, with the papers' defaults. A job's
//! `config_json` overrides any subset (merged over the daemon's defaults).

use std::path::PathBuf;

use miles::miles::{CollectionConfig, DeployConfig, ReachConfig};
use miles::se3::{Pose, SamplingRange};
use miles::self_replay::SelfReplayConfig;
use miles_proto::v1;
use serde::{Deserialize, Serialize};

use crate::error::JobError;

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
    /// With several simulators in the pool, collection splits the demonstration into segments
    /// of this many waypoints, each collected on whichever robot is free (smaller segments
    /// share the work more evenly; each costs a scene reset and a replay to its start); 0
    /// collects in order on one robot of the pool, as the paper does.
    pub collection_segment_waypoints: usize,
    /// Use θ from `<data>/calibration.json` (written by a calibrate job) instead of
    /// `collection.theta`.
    pub use_calibrated_theta: bool,
    pub deploy: DeployConfig,
    /// The trainer binary and its arguments beyond dataset/models/name: for the MILES policy,
    /// and for the demo-only baseline (a single demonstration needs far fewer steps to fit).
    pub trainer: PathBuf,
    pub train_args: Vec<String>,
    pub baseline_train_args: Vec<String>,
    /// Where training runs: the trainer as a child process of the daemon (`local`), or as a
    /// `batch/v1` Job on a Kubernetes cluster (`kubernetes`, with its pod's image and GPUs).
    pub train_executor: TrainExecutor,
    pub evaluation: EvalConfig,
    pub calibration: CalibrationConfig,
    pub reconnect: ReconnectConfig,
    /// Self-Replay jobs: the algorithm's parameters, training and evaluation.
    pub self_replay: SelfReplayJobConfig,
    /// Multi-demonstration jobs (MILES B.5): the instances trained and those evaluated.
    pub multi_demo: MultiDemoConfig,
    /// Multi-stage jobs (MILES B.6): the stages trained and the chain's methods.
    pub multi_stage: MultiStageConfig,
}

impl Default for JobConfig {
    fn default() -> Self {
        Self {
            task: "usb_insertion".into(),
            demo_seed: 0,
            models_dir: PathBuf::from(".cache/models"),
            image_size: 128,
            collection: CollectionConfig::default(),
            collection_segment_waypoints: 6,
            use_calibrated_theta: false,
            deploy: DeployConfig::default(),
            trainer: PathBuf::from("miles-trainer"),
            // A step budget, not epochs: 1500 AdamW steps of 16 × 8 frames (~6 min on 2 CPU
            // cores). The epoch count the trainer derives from the data size (≈ 15 steps per
            // epoch on a usb_insertion collection) left the policy stopping ~30 mm from w_R at
            // 450 steps; 2250 steps brought that to ~3 mm.
            train_args: args(&["--epochs", "30", "--steps-per-epoch", "50"]),
            baseline_train_args: args(&["--epochs", "20", "--steps-per-epoch", "20"]),
            train_executor: TrainExecutor::Local,
            evaluation: EvalConfig::default(),
            calibration: CalibrationConfig::default(),
            reconnect: ReconnectConfig::default(),
            self_replay: SelfReplayJobConfig::default(),
            multi_demo: MultiDemoConfig::default(),
            multi_stage: MultiStageConfig::default(),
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
    /// The demonstration's scene variation, as every reset of the demo scene (demonstration,
    /// collection, Self-Replay) sends it.
    pub fn demo_variation(&self) -> Option<v1::Variation> {
        self.evaluation.variation.for_demonstration().to_pb()
    }
    pub fn wants(&self, method: &str) -> bool {
        self.evaluation.methods.iter().any(|m| m == method)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EvalConfig {
    /// Held-out evaluation seeds (default the first validation seeds; a reported table uses a
    /// fresh test block: `miles::seeds`; collection uses the demo's).
    pub seeds: Vec<u64>,
    /// Any of `miles`, `miles-paper` (the paper's Algorithm 8: no fine alignment, no contact
    /// search), `replay` (open-loop demo replay), `replay+align+search` (the same with the
    /// deployment add-ons), `bc-demo` (BC on the demo alone), `bc-demo+align+search` (that
    /// network deployed as MILES is: hand-over at R, the add-ons), `miles-chain` (MILES B.6
    /// on a multi-stage task: the stage runs `<task>_s0`, `<task>_s1`, … beside this run, each
    /// stage's policy in turn, linked by the default pose and B.1), `replay-chain` (the same
    /// chain replaying each stage's demonstration instead), `miles-nearest` (MILES B.5 on an
    /// object instance: B.1 among `nearest_among`'s runs, then the instance whose
    /// demonstration's first image is nearest by DINO, its policy and tail), `replay-nearest`
    /// (that instance's demonstration replayed instead), `replay-random` (B.5's baseline: a
    /// training instance drawn by the seed, B.1 to its start, its demonstration replayed),
    /// `miles-shared-nearest` (the paper's
    /// B.5: `policy`, trained on every training instance, then the tail of the demonstration
    /// nearest by DINO where it stopped); or
    /// `self-replay`, which evaluates the run's Self-Replay network (against replay, with and
    /// without distractors) instead.
    pub methods: Vec<String>,
    /// The MILES policy to deploy (default `<task>-miles`).
    pub policy: Option<String>,
    /// Scene variation of every evaluation episode (lighting, noise, distractors, …).
    pub variation: Variation,
    /// Where each episode's arm starts (the same for every method).
    pub start: StartConfig,
    /// MILES B.5: the training instances' runs (task names, each trained beside this run)
    /// that `miles-nearest`, `replay-nearest`, `replay-random` and `miles-shared-nearest`
    /// choose among.
    pub nearest_among: Vec<String>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            seeds: miles::seeds::validation(10),
            methods: vec!["miles".into(), "replay".into(), "bc-demo".into()],
            policy: None,
            variation: Variation::protocol_v2(),
            start: StartConfig::default(),
            nearest_among: vec![],
        }
    }
}

/// How an evaluation episode starts (evaluation protocol version 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StartMode {
    /// From home perturbed in the world frame; MILES B.1 (coarse pose estimation from the
    /// wrist RGB-D camera) then brings the arm to the demonstration's start. Nothing reads the
    /// objects' poses.
    Anywhere,
    /// Protocol version 1, an oracle: the demonstration's start carried over with the objects'
    /// true poses, perturbed within the collection range.
    OracleStart,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StartConfig {
    pub mode: StartMode,
    /// Home: the tool centre point's position (base frame), the hand pointing down.
    pub home_m: [f64; 3],
    /// How far each episode's start is from home (world frame).
    pub home_range: SamplingRange,
    /// MILES B.1's settings.
    pub reach: ReachConfig,
}

impl Default for StartConfig {
    fn default() -> Self {
        Self {
            mode: StartMode::Anywhere,
            home_m: [0.5, 0.0, 0.30],
            home_range: SamplingRange {
                translation_m: 0.10,
                rotation_rad: 20f64.to_radians(),
            },
            reach: ReachConfig::default(),
        }
    }
}

impl StartConfig {
    pub fn home(&self) -> Pose {
        miles::se3::pose_from_xyz_rotvec(self.home_m, [std::f64::consts::PI, 0.0, 0.0])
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
    /// Object placement half-ranges (metres per axis, radians of yaw); 0 = the task's own
    /// (±3 cm, ±15°).
    pub placement_position_m: f64,
    pub placement_yaw_rad: f64,
    /// For tasks that start holding a tool: half-ranges of the in-hand pose's offset along the
    /// fingers' pads (metres) and rotation about the tool's axis (radians); 0 = fixed grasp.
    /// The demonstration's scene draws from the same range (its own draw).
    pub grasp_offset_m: f64,
    pub grasp_yaw_rad: f64,
    /// Distractors near the task's objects, in the wrist camera's view (else 16–24 cm away).
    pub distractors_in_view: bool,
}

impl Variation {
    /// Evaluation protocol version 2: objects within ±8 cm, ±30° of the task's nominal poses,
    /// the starting grasp within ±1.5 mm, ±3°, three distractors in view.
    pub fn protocol_v2() -> Self {
        Self {
            placement_position_m: 0.08,
            placement_yaw_rad: 30f64.to_radians(),
            grasp_offset_m: 0.0015,
            grasp_yaw_rad: 3f64.to_radians(),
            distractors: 3,
            distractors_in_view: true,
            ..Self::default()
        }
    }

    /// The demonstration's scene: the task's own placement, no distractors, the starting
    /// grasp drawn from this variation's range.
    pub fn for_demonstration(self) -> Self {
        Self {
            grasp_offset_m: self.grasp_offset_m,
            grasp_yaw_rad: self.grasp_yaw_rad,
            ..Self::default()
        }
    }
}

impl Variation {
    pub(crate) fn to_pb(self) -> Option<v1::Variation> {
        (self != Self::default()).then_some(v1::Variation {
            lighting: self.lighting,
            camera_noise: self.camera_noise,
            distractors: self.distractors,
            shadows: self.shadows,
            wrench_noise: self.wrench_noise,
            placement_position_m: self.placement_position_m,
            placement_yaw_rad: self.placement_yaw_rad,
            grasp_offset_m: self.grasp_offset_m,
            grasp_yaw_rad: self.grasp_yaw_rad,
            distractors_in_view: self.distractors_in_view,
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CalibrationConfig {
    pub tasks: Vec<String>,
    /// Scenes per task (seeds from 20000: never a demo or evaluation seed).
    pub seeds_per_task: u64,
    /// Checked waypoints in the re-placed scene.
    pub checks: usize,
    /// Cuts of the fraction rule: "disturbed when more than f of the patches are below c".
    pub patch_cuts: Vec<f64>,
    /// Waypoints the demonstrations are subsampled to.
    pub max_waypoints: usize,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            tasks: vec![
                "usb_insertion".into(),
                "open_lid".into(),
                "plug_in_socket".into(),
                "pick_and_place".into(),
            ],
            seeds_per_task: 1,
            checks: 6,
            patch_cuts: vec![0.5, 0.6, 0.7, 0.8],
            max_waypoints: 40,
        }
    }
}

/// Where the trainer runs (daemon configuration: `miles-orchestrator --config FILE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum TrainExecutor {
    /// `trainer` as a child process on the daemon's machine, on its files.
    Local,
    /// A `batch/v1` Job per policy on the cluster the daemon's kubeconfig (or its pod's
    /// service account) names; the dataset and checkpoints go through the object store.
    Kubernetes(Box<KubernetesExecutor>),
}

/// The trainer's Job on a cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct KubernetesExecutor {
    /// The namespace of the Jobs ("" = the client's default: the pod's own, or the
    /// kubeconfig context's).
    pub namespace: String,
    /// The image holding `miles-trainer` (deploy/compose/Dockerfile builds it; a GPU image needs the
    /// trainer built with `--features cuda` or `wgpu`).
    pub image: String,
    /// `nvidia.com/gpu` the pod asks for (0 = a CPU pod).
    pub gpus: u32,
    /// CPU and memory the pod requests ("" = none).
    pub cpu: String,
    pub memory: String,
    /// The object store the pod reads the dataset from and writes checkpoints and the policy
    /// to ("" = the daemon's `--store`).
    pub store: String,
    /// A Secret whose keys become the pod's environment (the store's credentials); optional.
    pub secret: String,
    pub service_account: String,
    pub node_selector: std::collections::BTreeMap<String, String>,
    /// Pods Kubernetes starts again after one fails or is lost; each resumes from the last
    /// epoch's checkpoint in the store.
    pub backoff_limit: i32,
    /// A finished Job (and its pods' logs) is kept this long.
    pub ttl_seconds_after_finished: i32,
    /// How often the Job and its pods are looked at while no log is streaming.
    pub poll_ms: u64,
}

impl Default for KubernetesExecutor {
    fn default() -> Self {
        Self {
            namespace: String::new(),
            image: "miles:latest".into(),
            gpus: 1,
            cpu: String::new(),
            memory: String::new(),
            store: String::new(),
            secret: "miles-store".into(),
            service_account: String::new(),
            node_selector: Default::default(),
            backoff_limit: 3,
            ttl_seconds_after_finished: 3600,
            poll_ms: 2000,
        }
    }
}

/// The Self-Replay part of a job's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SelfReplayJobConfig {
    pub algorithm: SelfReplayConfig,
    /// Extra arguments of `miles-trainer train-keypoints`.
    pub train_args: Vec<String>,
    /// Active Self-Replay: re-training iterations after the first network, each collecting
    /// where the current networks go (and fail) in the demonstration's scene, then retraining
    /// on everything.
    pub active_iterations: u32,
    /// Distractor objects in the second evaluation condition (0 = no second condition).
    pub distractors: u32,
    /// Demo frame indices where each stage's interaction starts, for users who know better
    /// than the gripper events (empty = cut at gripper events).
    pub stage_marks: Vec<usize>,
    /// After a disturbance stops a stage's collection the scene is reset, and the same stage
    /// goes on from its next sample — at most this many times per stage and collection round;
    /// after that, collection goes on from the next stage. A stage whose flights keep
    /// disturbing the scene would otherwise be starved of data (stack_blocks' second pick
    /// stopped after 7 and 12 of 150 flights).
    #[serde(default = "default_resumes")]
    pub resumes_per_stage: u32,
}

/// MILES B.5's evaluation methods: each chooses among the training instances' runs
/// (`evaluation.nearest_among`) and needs no demonstration of the evaluated instance.
pub const B5_METHODS: [&str; 4] = [
    "miles-shared-nearest",
    "miles-nearest",
    "replay-nearest",
    "replay-random",
];

/// A multi-demonstration job (MILES B.5): one demonstration, collection and policy per
/// training instance (each a run of its own, `runs/<instance>`), one shared policy on their
/// fused datasets merged, and B.5's methods on each held-out instance (its evaluation in
/// `runs/<instance>/evaluation.*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MultiDemoConfig {
    /// The training instances' task names (two or more), e.g. `marker_in_bin`,
    /// `marker_in_bin_i1`, …; an instance whose run already holds a trained policy is reused.
    pub train_instances: Vec<String>,
    /// The held-out instances evaluated (none of them a training instance).
    pub eval_instances: Vec<String>,
    /// The methods run on every held-out instance: B.5's (`miles-shared-nearest`,
    /// `miles-nearest`, `replay-nearest`, `replay-random`).
    pub methods: Vec<String>,
    /// Trainer arguments of the shared policy (empty: `train_args`, the instances' budget).
    pub shared_train_args: Vec<String>,
    /// B.1's colour gate across instances (`evaluation.start.reach.estimate.colour_tolerance`
    /// for the held-out instances): bins of other colours than every training bin's need a
    /// wider gate than one scene's default (45), chosen by leave-one-out on the training bins.
    pub colour_tolerance: f64,
}

impl Default for MultiDemoConfig {
    fn default() -> Self {
        Self {
            train_instances: vec![],
            eval_instances: vec![],
            methods: args(&B5_METHODS),
            shared_train_args: vec![],
            colour_tolerance: 120.0,
        }
    }
}

impl MultiDemoConfig {
    /// What a multi-demonstration job refuses before it starts: fewer than two training
    /// instances, no held-out one, an instance on both sides, a method that is not B.5's.
    pub fn check(&self) -> Result<(), JobError> {
        let example = "e.g. --set 'multi_demo.train_instances=[\"marker_in_bin\",\"marker_in_bin_i1\"]' --set 'multi_demo.eval_instances=[\"marker_in_bin_i5\"]'";
        if self.train_instances.len() < 2 || self.eval_instances.is_empty() {
            return Err(JobError::Invalid(format!(
                "a multi-demo job trains two or more instances and evaluates one or more others: set multi_demo.train_instances ({} now) and multi_demo.eval_instances ({} now), {example}",
                self.train_instances.len(),
                self.eval_instances.len()
            )));
        }
        for task in self.train_instances.iter().chain(&self.eval_instances) {
            check_task(task)?;
        }
        if let Some(both) = self
            .eval_instances
            .iter()
            .find(|e| self.train_instances.contains(e))
        {
            return Err(JobError::Invalid(format!(
                "{both} is both a training and a held-out instance: B.5 evaluates instances it did not train on"
            )));
        }
        check_methods(
            "multi_demo.methods",
            &self.methods,
            &B5_METHODS,
            "a B.5 method",
        )
    }
}

/// A multi-stage job (MILES B.6): a demonstration, collection and policy per stage of the task
/// (`<task>_s0`, `<task>_s1`, …, each a run of its own beside the job's), then the chain of
/// their policies evaluated on the whole task (in the job's run).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MultiStageConfig {
    /// How many stages the task is cut into (the simulator's `<task>_s<n>` tasks; two for
    /// bread_in_toaster and pick_and_place).
    pub stages: usize,
    /// The chain's methods: `miles-chain`, `replay-chain`.
    pub methods: Vec<String>,
}

impl Default for MultiStageConfig {
    fn default() -> Self {
        Self {
            stages: 2,
            methods: args(&CHAIN_METHODS),
        }
    }
}

/// MILES B.6's evaluation methods: each runs the stage runs `<task>_s<n>` in turn.
pub const CHAIN_METHODS: [&str; 2] = ["miles-chain", "replay-chain"];

impl MultiStageConfig {
    /// What a multi-stage job refuses before it starts: fewer than two stages, no method or one
    /// that is not a chain's.
    pub fn check(&self) -> Result<(), JobError> {
        if self.stages < 2 {
            return Err(JobError::Invalid(format!(
                "multi_stage.stages = {}: a chain has two or more stages",
                self.stages
            )));
        }
        check_methods(
            "multi_stage.methods",
            &self.methods,
            &CHAIN_METHODS,
            "a chain method",
        )
    }
}

/// A job's methods (`field`): one or more, each of `allowed`.
fn check_methods(
    field: &str,
    methods: &[String],
    allowed: &[&str],
    what: &str,
) -> Result<(), JobError> {
    if methods.is_empty() {
        return Err(JobError::Invalid(format!("{field} is empty")));
    }
    match methods.iter().find(|m| !allowed.contains(&m.as_str())) {
        Some(m) => Err(JobError::Invalid(format!(
            "{field}: {m:?} is not {what} ({})",
            allowed.join(", ")
        ))),
        None => Ok(()),
    }
}

fn default_resumes() -> u32 {
    3
}

impl Default for SelfReplayJobConfig {
    fn default() -> Self {
        Self {
            algorithm: SelfReplayConfig::default(),
            // 1800 AdamW steps of 32 frames (~3.5 min on 2 CPU cores).
            train_args: ["--epochs", "30", "--steps-per-epoch", "60"]
                .map(String::from)
                .to_vec(),
            active_iterations: 1,
            distractors: 3,
            stage_marks: vec![],
            resumes_per_stage: default_resumes(),
        }
    }
}

/// Fields a job's `config_json` may not set: what the daemon runs and where it writes models
/// are the daemon's own configuration (`miles-orchestrator --trainer`, `--models`, `--config`).
const DAEMON_ONLY: [&str; 3] = ["trainer", "models_dir", "train_executor"];

/// Trainer flags a job may pass (`train_args`, `baseline_train_args`, `self_replay.train_args`,
/// `multi_demo.shared_train_args`):
/// the training budget and hyper-parameters, each with a number — never a path, a name or a
/// config file, which would let a caller choose what the trainer reads and writes.
const TRAIN_FLAGS: [&str; 8] = [
    "--epochs",
    "--steps-per-epoch",
    "--batch-size",
    "--seq-len",
    "--learning-rate",
    "--image-size",
    "--seed",
    "--keypoints",
];

/// Checks a job's `config_json` against the daemon's defaults (as JSON) before it is merged:
/// every key must be a field of the configuration (an unknown one is named with its path), the
/// daemon-only fields are refused, and trainer arguments are limited to [`TRAIN_FLAGS`] with
/// numbers, `--architecture miles-resnet18|compact` and `--no-augment`.
pub fn check_overrides(
    overrides: &serde_json::Value,
    defaults: &serde_json::Value,
) -> Result<(), JobError> {
    if let Some(o) = overrides.as_object() {
        for field in DAEMON_ONLY {
            if o.contains_key(field) {
                return Err(JobError::Invalid(format!(
                    "config_json: {field} is daemon configuration (miles-orchestrator flags), not a job's"
                )));
            }
        }
    }
    known_fields(overrides, defaults, "")?;
    for path in [
        &["train_args"][..],
        &["baseline_train_args"],
        &["self_replay", "train_args"],
        &["multi_demo", "shared_train_args"],
    ] {
        let v = path.iter().try_fold(overrides, |v, k| v.get(*k));
        if let Some(args) = v {
            check_train_args(&path.join("."), args)?;
        }
    }
    Ok(())
}

fn known_fields(
    overrides: &serde_json::Value,
    defaults: &serde_json::Value,
    at: &str,
) -> Result<(), JobError> {
    let (Some(o), Some(d)) = (overrides.as_object(), defaults.as_object()) else {
        return Ok(());
    };
    for (k, v) in o {
        let path = if at.is_empty() {
            k.clone()
        } else {
            format!("{at}.{k}")
        };
        match d.get(k) {
            Some(dv) => known_fields(v, dv, &path)?,
            None => {
                let mut known: Vec<&str> = d.keys().map(String::as_str).collect();
                known.sort_unstable();
                return Err(JobError::Invalid(format!(
                    "config_json: unknown field {path} (known here: {})",
                    known.join(", ")
                )));
            }
        }
    }
    Ok(())
}

fn check_train_args(field: &str, args: &serde_json::Value) -> Result<(), JobError> {
    let bad = |why: String| Err(JobError::Invalid(format!("config_json: {field}: {why}")));
    let Some(list) = args.as_array() else {
        return bad("a list of trainer flags".into());
    };
    let mut words = list.iter();
    while let Some(w) = words.next() {
        let Some(flag) = w.as_str() else {
            return bad(format!("{w} is not a flag"));
        };
        if flag == "--no-augment" {
            continue;
        }
        let value = words.next().and_then(|v| v.as_str());
        let ok = match (flag, value) {
            ("--architecture", Some(a)) => matches!(a, "miles-resnet18" | "compact"),
            (f, Some(v)) if TRAIN_FLAGS.contains(&f) => v.parse::<f64>().is_ok_and(f64::is_finite),
            _ => false,
        };
        if !ok {
            return bad(format!(
                "{flag} {} is not allowed (allowed: {}, --architecture miles-resnet18|compact, --no-augment, each flag with a number)",
                value.unwrap_or(""),
                TRAIN_FLAGS.join(", ")
            ));
        }
    }
    Ok(())
}

/// A task name as the simulator spells them: lower-case letters, digits and `_`, at most 64.
pub fn check_task(task: &str) -> Result<(), JobError> {
    let ok = !task.is_empty()
        && task.len() <= 64
        && task
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(JobError::Invalid(format!(
            "task {task:?}: lower-case letters, digits and _ only (e.g. usb_insertion)"
        )))
    }
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn config_json_may_not_name_a_program_a_path_or_an_unknown_field() {
        let defaults = serde_json::to_value(super::JobConfig::default()).unwrap();
        let check = |v: serde_json::Value| super::check_overrides(&v, &defaults);
        let e = check(serde_json::json!({"trainer": "/bin/sh"})).unwrap_err();
        assert!(
            e.to_string().contains("trainer is daemon configuration"),
            "{e}"
        );
        assert!(check(serde_json::json!({"models_dir": "/etc"})).is_err());
        let e = check(serde_json::json!({"collection": {"thetaa": 0.9}})).unwrap_err();
        assert!(
            e.to_string().contains("unknown field collection.thetaa"),
            "{e}"
        );
        assert!(e.to_string().contains("theta"), "{e}");
        let e = check(serde_json::json!({"train_args": ["--models", "/tmp/x"]})).unwrap_err();
        assert!(
            e.to_string()
                .contains("train_args: --models /tmp/x is not allowed"),
            "{e}"
        );
        assert!(
            check(serde_json::json!({"self_replay": {"train_args": ["--work-dir", "/"]}})).is_err()
        );
        assert!(check(serde_json::json!({"train_args": ["--epochs", "ten"]})).is_err());
        // What the CLI and a user legitimately set.
        check(serde_json::json!({
            "collection": {"theta": 0.9, "range": {"translation_m": 0.02}},
            "train_args": ["--epochs", "3", "--steps-per-epoch", "50", "--architecture", "compact", "--no-augment"],
            "self_replay": {"algorithm": {"samples_per_stage": 4, "servo": {"turn": true}}},
            "evaluation": {"policy": "p", "seeds": [10000]}
        }))
        .unwrap();
        assert!(super::check_task("usb_insertion").is_ok());
        assert!(super::check_task("../etc").is_err());
    }

    #[test]
    fn a_multi_demo_job_needs_two_training_instances_and_a_held_out_one_apart() {
        let cfg = |train: &[&str], eval: &[&str], methods: Option<&[&str]>| {
            let mut c = super::MultiDemoConfig {
                train_instances: train.iter().map(|s| s.to_string()).collect(),
                eval_instances: eval.iter().map(|s| s.to_string()).collect(),
                ..Default::default()
            };
            if let Some(m) = methods {
                c.methods = m.iter().map(|s| s.to_string()).collect();
            }
            c.check().map_err(|e| e.to_string())
        };
        let (a, b, c) = ("marker_in_bin", "marker_in_bin_i1", "marker_in_bin_i5");
        assert!(cfg(&[a, b], &[c], None).is_ok());
        assert!(cfg(&[a], &[c], None).unwrap_err().contains("two or more"));
        assert!(
            cfg(&[a, b], &[], None)
                .unwrap_err()
                .contains("eval_instances")
        );
        assert!(cfg(&[a, b], &[b], None).unwrap_err().contains("both"));
        assert!(cfg(&[a, "../x"], &[c], None).is_err());
        let m = cfg(&[a, b], &[c], Some(&["miles"])).unwrap_err();
        assert!(m.contains("not a B.5 method"), "{m}");
        assert!(cfg(&[a, b], &[c], Some(&[])).unwrap_err().contains("empty"));
        // Its trainer arguments are checked as every other job's.
        let defaults = serde_json::to_value(super::JobConfig::default()).unwrap();
        let bad = serde_json::json!({"multi_demo": {"shared_train_args": ["--work-dir", "/"]}});
        assert!(super::check_overrides(&bad, &defaults).is_err());
    }

    #[test]
    fn a_multi_stage_job_needs_two_stages_and_chain_methods() {
        let cfg = |stages: usize, methods: &[&str]| {
            super::MultiStageConfig {
                stages,
                methods: methods.iter().map(|s| s.to_string()).collect(),
            }
            .check()
            .map_err(|e| e.to_string())
        };
        assert!(super::MultiStageConfig::default().check().is_ok());
        assert!(
            cfg(1, &["miles-chain"])
                .unwrap_err()
                .contains("two or more")
        );
        assert!(cfg(2, &[]).unwrap_err().contains("empty"));
        assert!(
            cfg(2, &["miles"])
                .unwrap_err()
                .contains("not a chain method")
        );
    }
}
