//! The MILES pipeline end to end: record the demonstration, collect augmentations (Algorithms
//! 1–5), fuse (6), train (7, the `miles-trainer` batch job), deploy (8) and evaluate against
//! open-loop replay and BC on the demonstration alone, on held-out seeds.

use std::path::{Path, PathBuf};
use std::time::Instant;

use miles::collection::{
    AugmentationTrajectory, CollectError, CollectionConfig, CollectionEvent, CollectionOutcome,
    CollectionSink, Demonstration, collect_augmentations, fuse_augmentations_with_demo,
};
use miles::dataset::{EpisodeKind, episode_from_observations};
use miles::deployment::{DeployConfig, deploy, replay_demo_actions};
use miles::interfaces::Robot;
use miles::se3::sample_pose_within;
use miles::store::DatasetStore;
use miles_proto::v1;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tokio::io::AsyncBufReadExt;

use crate::clients::{GrpcPerception, GrpcPolicy, GrpcRobot, SimEnv};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default)]
pub struct PipelineConfig {
    pub task: String,
    /// The scene the demonstration (and collection) happen in.
    pub demo_seed: u64,
    /// Everything this run writes: demo/, augmentations/, dataset/, demo_dataset/, checkpoints/.
    pub data_dir: PathBuf,
    /// The perception service's models directory (policies are registered there).
    pub models_dir: PathBuf,
    pub image_size: u32,
    pub collection: CollectionConfig,
    pub deploy: DeployConfig,
    /// The trainer binary and its arguments beyond dataset/models/name.
    pub trainer: PathBuf,
    pub train_args: Vec<String>,
    /// Held-out evaluation seeds (≥ 10000 by the evaluation protocol).
    pub eval_seeds: Vec<u64>,
    pub baselines: bool,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            task: "usb_insertion".into(),
            demo_seed: 0,
            data_dir: PathBuf::from("data/run"),
            models_dir: PathBuf::from(".cache/models"),
            // Recorded wrist images; the DINO check sees them at this size (64² upscaled to 224
            // raised false alarms near contact), the policy's manifest resizes to its own.
            image_size: 128,
            collection: CollectionConfig::default(),
            deploy: DeployConfig::default(),
            trainer: PathBuf::from("miles-trainer"),
            train_args: vec![],
            eval_seeds: (10000..10010).collect(),
            baselines: true,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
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
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PipelineReport {
    pub task: String,
    pub demo_waypoints: usize,
    pub collection: CollectionOutcome,
    pub collection_wall_s: f64,
    pub collection_robot_s: f64,
    /// Evaluation-side only (SimControl ground truth, never seen by the algorithm): was the
    /// scene really disturbed when collection ended? Tells a true stop from a false alarm.
    pub ground_truth_disturbed_after_collection: bool,
    pub fused_episodes: usize,
    pub fused_frames: u64,
    pub train_wall_s: f64,
    pub methods: Vec<MethodResult>,
    pub total_wall_s: f64,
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

struct StoreSink<'a> {
    store: &'a mut DatasetStore,
    kept: Vec<AugmentationTrajectory>,
    task: String,
    fps: f32,
    log: &'a mut dyn FnMut(&CollectionEvent),
}

impl CollectionSink for StoreSink<'_> {
    fn event(&mut self, e: CollectionEvent) {
        (self.log)(&e);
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
        self.kept.push(t);
        Ok(())
    }
}

fn fresh_store(dir: &Path) -> anyhow::Result<DatasetStore> {
    let _ = std::fs::remove_dir_all(dir);
    Ok(DatasetStore::open(dir)?)
}

/// Runs `miles-trainer train --json` as a batch job and returns the registered version.
async fn train(cfg: &PipelineConfig, dataset: &Path, name: &str) -> anyhow::Result<u32> {
    let mut cmd = tokio::process::Command::new(&cfg.trainer);
    cmd.arg("train")
        .arg("--dataset")
        .arg(dataset)
        .arg("--models")
        .arg(&cfg.models_dir)
        .arg("--name")
        .arg(name)
        .arg("--work-dir")
        .arg(cfg.data_dir.join("checkpoints").join(name))
        .arg("--json")
        .args(&cfg.train_args)
        .stdout(std::process::Stdio::piped());
    let mut child = cmd
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start {}: {e}", cfg.trainer.display()))?;
    let mut lines = tokio::io::BufReader::new(child.stdout.take().expect("piped")).lines();
    let mut version = None;
    while let Some(line) = lines.next_line().await? {
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
        match v["event"].as_str() {
            Some("epoch") => tracing::info!(
                "train {name}: epoch {}/{} loss {:.4} val {} {:.0} frames/s",
                v["epoch"],
                v["epochs"],
                v["train_loss"].as_f64().unwrap_or(f64::NAN),
                v["validation_loss"],
                v["frames_per_s"].as_f64().unwrap_or(0.0)
            ),
            Some("finished") => version = v["version"].as_u64().map(|v| v as u32),
            _ => {}
        }
    }
    let status = child.wait().await?;
    anyhow::ensure!(status.success(), "the trainer failed ({status})");
    version.ok_or_else(|| anyhow::anyhow!("the trainer did not report a version"))
}

async fn load_model(p: &GrpcPerception, name: &str) -> anyhow::Result<()> {
    p.client()
        .load_model(v1::LoadModelRequest {
            name: name.into(),
            version: 0,
        })
        .await?;
    Ok(())
}

#[derive(Clone, Copy)]
enum Method<'a> {
    Miles(&'a str, usize),
    BcDemo(&'a str),
    Replay,
}

/// One evaluation episode: reset (new object placement), perturbed start, run, ground truth.
async fn episode(
    cfg: &PipelineConfig,
    robot: &mut GrpcRobot,
    sim: &mut SimEnv,
    perception: &GrpcPerception,
    demo: &Demonstration,
    method: Method<'_>,
    seed: u64,
) -> anyhow::Result<(bool, usize, f64, f64, f64)> {
    sim.reset(&cfg.task, seed).await?;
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
    let (steps, hz) = match policy_run {
        Some((model, r)) => {
            let mut policy = GrpcPolicy::new(perception, model);
            let out = deploy(robot, &mut policy, demo, r, &cfg.deploy).await?;
            (out.policy_steps, out.loop_hz)
        }
        None => {
            let here = robot.observe().await?.state.ee_pose;
            replay_demo_actions(robot, demo, 0, here, cfg.deploy.replay_speed).await?;
            (0, 0.0)
        }
    };
    let wall = t0.elapsed().as_secs_f64();
    let gt = sim.ground_truth().await?;
    Ok((gt.success, steps, wall, hz, gt.progress))
}

/// Whether an error means a service went away (worth stopping for) rather than one episode
/// going wrong.
fn connection_lost(e: &anyhow::Error) -> bool {
    use miles::interfaces::InterfaceError::Unavailable;
    matches!(
        e.downcast_ref::<CollectError>(),
        Some(CollectError::Robot(Unavailable(_)) | CollectError::Perception(Unavailable(_)))
    ) || matches!(
        e.downcast_ref::<miles::interfaces::InterfaceError>(),
        Some(Unavailable(_))
    )
}

pub async fn run(
    cfg: &PipelineConfig,
    mut robot: GrpcRobot,
    perception: GrpcPerception,
    mut sim: SimEnv,
) -> anyhow::Result<PipelineReport> {
    let t_all = Instant::now();
    std::fs::create_dir_all(&cfg.data_dir)?;
    // 1. The demonstration (the scripted demonstrator plays the human).
    sim.reset(&cfg.task, cfg.demo_seed).await?;
    let frames = sim
        .demonstrate(cfg.collection.record_hz, cfg.image_size)
        .await?;
    let mut demo_store = fresh_store(&cfg.data_dir.join("demo"))?;
    let fps = cfg.collection.record_hz as f32;
    demo_store.append(
        &episode_from_observations(&frames, EpisodeKind::Demo, &cfg.task, None, fps, &[])
            .map_err(anyhow::Error::msg)?,
    )?;
    let demo = Demonstration::from_observations(&cfg.task, frames, cfg.collection.max_waypoints);
    tracing::info!("demonstration: {} waypoints", demo.len());

    // 2. Collection, in the same scene (the human resets it after demonstrating).
    sim.reset(&cfg.task, cfg.demo_seed).await?;
    let robot_t0 = robot.observe().await?.state.time_s;
    let t_collect = Instant::now();
    let mut aug_store = fresh_store(&cfg.data_dir.join("augmentations"))?;
    let mut log = |e: &CollectionEvent| match e {
        CollectionEvent::Waypoint { k, n } => tracing::info!("waypoint {k}/{n}"),
        CollectionEvent::Kept { .. } => {
            tracing::debug!("{}", serde_json::to_string(e).unwrap_or_default())
        }
        _ => tracing::info!("{}", serde_json::to_string(e).unwrap_or_default()),
    };
    let mut sink = StoreSink {
        store: &mut aug_store,
        kept: Vec::new(),
        task: cfg.task.clone(),
        fps,
        log: &mut log,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.collection.seed);
    let mut perception_c = perception.clone();
    let outcome = collect_augmentations(
        &mut robot,
        &mut perception_c,
        &demo,
        &cfg.collection,
        0,
        &mut rng,
        &mut sink,
    )
    .await?;
    let kept = std::mem::take(&mut sink.kept);
    let collection_wall_s = t_collect.elapsed().as_secs_f64();
    let collection_robot_s = robot.observe().await?.state.time_s - robot_t0;
    let gt = sim.ground_truth().await?;
    let gt_disturbed = gt.disturbed;
    tracing::info!(
        ?outcome,
        collection_wall_s,
        gt_disturbed,
        gt.disturbance,
        "collection done"
    );

    // 3. Fusion, and the demo-only dataset for the baseline.
    let fused = fuse_augmentations_with_demo(&kept, outcome.r, &demo, fps)?;
    let mut dataset = fresh_store(&cfg.data_dir.join("dataset"))?;
    for e in &fused {
        dataset.append(e)?;
    }
    let fused_frames = dataset.total_frames();

    // 4. Training (batch jobs of the trainer binary).
    let t_train = Instant::now();
    let miles_name = format!("{}-miles", cfg.task);
    train(cfg, &cfg.data_dir.join("dataset"), &miles_name).await?;
    let bc_name = format!("{}-bc-demo", cfg.task);
    if cfg.baselines {
        train(cfg, &cfg.data_dir.join("demo"), &bc_name).await?;
    }
    let train_wall_s = t_train.elapsed().as_secs_f64();
    load_model(&perception, &miles_name).await?;
    if cfg.baselines {
        load_model(&perception, &bc_name).await?;
    }

    // 5. Evaluation on held-out seeds, every method on the same episodes.
    let mut methods = vec![("miles", Method::Miles(&miles_name, outcome.r))];
    if cfg.baselines {
        methods.push(("replay", Method::Replay));
        methods.push(("bc-demo", Method::BcDemo(&bc_name)));
    }
    let mut results = Vec::new();
    for (label, m) in methods {
        let (mut ok, mut steps, mut wall, mut hz, mut progress) = (0, 0, 0.0, 0.0, 0.0);
        for &seed in &cfg.eval_seeds {
            let (s, st, w, h, p) =
                match episode(cfg, &mut robot, &mut sim, &perception, &demo, m, seed).await {
                    Ok(r) => r,
                    // A lost connection ends the evaluation; anything else fails the episode.
                    Err(e) if !connection_lost(&e) => {
                        tracing::warn!("{label} seed {seed}: episode failed: {e}");
                        (false, 0, 0.0, 0.0, 0.0)
                    }
                    Err(e) => return Err(e),
                };
            ok += s as usize;
            steps += st;
            wall += w;
            hz += h;
            progress += p;
            tracing::info!(
                "{label} seed {seed}: {}",
                if s { "success" } else { "failure" }
            );
        }
        let n = cfg.eval_seeds.len();
        results.push(MethodResult {
            method: label.into(),
            episodes: n,
            successes: ok,
            rate: ok as f64 / n.max(1) as f64,
            wilson95: wilson(ok, n),
            mean_policy_steps: steps as f64 / n.max(1) as f64,
            mean_wall_s: wall / n.max(1) as f64,
            mean_loop_hz: hz / n.max(1) as f64,
            mean_progress: progress / n.max(1) as f64,
        });
    }
    Ok(PipelineReport {
        task: cfg.task.clone(),
        demo_waypoints: demo.len(),
        collection: outcome,
        collection_wall_s,
        collection_robot_s,
        ground_truth_disturbed_after_collection: gt_disturbed,
        fused_episodes: fused.len(),
        fused_frames,
        train_wall_s,
        methods: results,
        total_wall_s: t_all.elapsed().as_secs_f64(),
    })
}

/// The result table as markdown.
pub fn markdown(r: &PipelineReport) -> String {
    let mut s = format!(
        "task `{}`: {} waypoints, collection kept {} / unreachable {}, R = {}{}{} ({:.0} s wall, {:.0} s robot time), fused {} episodes / {} frames, training {:.0} s\n\n| method | success | 95% CI | progress | mean steps | mean wall s | loop Hz |\n|---|---|---|---|---|---|---|\n",
        r.task,
        r.demo_waypoints,
        r.collection.kept,
        r.collection.unreachable,
        r.collection.r,
        if r.collection.disturbed {
            " (disturbance)"
        } else {
            ""
        },
        match (
            r.collection.disturbed,
            r.ground_truth_disturbed_after_collection,
        ) {
            (true, false) => " — a false alarm: the simulator says the scene was intact",
            (false, true) => " — missed: the simulator says the scene was disturbed",
            _ => "",
        },
        r.collection_wall_s,
        r.collection_robot_s,
        r.fused_episodes,
        r.fused_frames,
        r.train_wall_s
    );
    for m in &r.methods {
        s.push_str(&format!(
            "| {} | {}/{} ({:.0}%) | {:.0}–{:.0}% | {:.2} | {:.1} | {:.2} | {:.1} |\n",
            m.method,
            m.successes,
            m.episodes,
            m.rate * 100.0,
            m.wilson95.0 * 100.0,
            m.wilson95.1 * 100.0,
            m.mean_progress,
            m.mean_policy_steps,
            m.mean_wall_s,
            m.mean_loop_hz
        ));
    }
    s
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
}
