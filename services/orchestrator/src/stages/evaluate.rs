//! MILES evaluation: MILES Algorithm 8 on held-out seeds, every method on the same episodes —
//! the MILES policy, open-loop replay of the demonstration, and BC on the demonstration alone —
//! with the judge measuring between the policy's phase and the replay — and, for a
//! multi-stage task, MILES B.6's chain of per-stage policies (`miles-chain`). Writes
//! `<run>/evaluation.{json,md,png}`.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use miles::demonstration::Demonstration;
use miles::interfaces::Robot;
use miles::miles::{
    ChainConfig, ContactSearchConfig, DemoCandidate, DeployConfig, StagePlan, StageStart,
    complete_from_waypoint, deploy, deploy_nearest_demo, reach_nearest_demo_start,
    reach_stage_start, replay_demo_actions, return_to_default_pose, run_policy_until_identity,
    select_nearest_demo,
};
use miles::robot::Gripper;
use miles::se3::{Pose, sample_pose_within};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::collect::CollectionSummary;
use super::demo::load_demo;
use super::fan_out::across_robots;
use crate::clients::{GrpcPolicy, GrpcRobot, Services, load_model};
use crate::config::StartMode;
use crate::config::{JobConfig, Variation};
use crate::error::JobError;
use crate::events::Reporter;
use crate::judge::{DemoGroundTruth, object_error, stop_error_vs_demo};
use crate::report::{
    self, EvaluationReport, MethodResult, evaluation_markdown, mean, median, wilson,
};
use crate::run_dir::{RunDir, has_episodes, read_json, write_json};
use crate::stages::demo::{DemoStart, load_demo_start};
use miles::miles::{ReachError, reach_demo_start};

#[derive(Clone)]
enum Method {
    /// A policy until it predicts identity, then the demonstration from waypoint R with these
    /// deployment settings (MILES Algorithm 8; its add-ons as the settings say).
    Policy(String, usize, DeployConfig),
    /// BC on the demo alone, run to the demo's end: nothing to replay after it.
    BcDemo(String),
    /// Open-loop replay of the demonstration from its start; with settings, aligned at the
    /// first waypoint and replayed with the contact search (the add-ons without a policy).
    Replay(Option<DeployConfig>),
    /// MILES B.6: each stage's policy, demonstration and R in turn (the stage runs
    /// `<task>_s0`, `<task>_s1`, … beside this run), linked by the default pose and B.1; with
    /// `false`, each stage's demonstration replayed open loop instead of its policy (what the
    /// policies add to the same chain).
    Chain(Arc<Vec<TrainedRun>>, bool),
    /// MILES B.5 on an object instance: B.1 among the training instances' runs
    /// (`evaluation.nearest_among`), then what [`NearestMode`] says.
    Nearest(Arc<Vec<TrainedRun>>, NearestMode),
}

/// What B.5 deploys after B.1 among the training instances.
#[derive(Clone)]
enum NearestMode {
    /// `miles-nearest`: the instance whose demonstration's first image is nearest the live one
    /// by DINO — its own policy, then the replay after its R.
    PerInstance,
    /// `replay-nearest`: that instance's demonstration replayed open loop.
    Replay,
    /// `replay-random` (B.5's baseline): a training instance drawn by the episode's seed, B.1
    /// to its demonstration's start, that demonstration replayed open loop.
    Random,
    /// `miles-shared-nearest` (the paper's B.5): one policy trained on every training instance
    /// (`evaluation.policy`) until it predicts the identity, then the tail of the demonstration
    /// whose image at its R is nearest the live one ([`deploy_nearest_demo`]).
    Shared(String),
}

/// A run trained beside this one (a chain's stage, a B.5 training instance): what Algorithm 8
/// and B.1 need at test time.
struct TrainedRun {
    task: String,
    /// The judge's record of the stage demonstration's scene (its objects at the end).
    objects: DemoGroundTruth,
    demo: Demonstration,
    r: usize,
    start: DemoStart,
    policy: String,
}

/// The stage runs of `cfg.task` beside `run` (`<task>_s0`, `<task>_s1`, … in the same runs
/// directory, as `miles run --task <task>_s<n>` leaves them), each with its demonstration, R
/// and B.1 look; at least two.
fn load_chain(cfg: &JobConfig, run: &RunDir) -> Result<Vec<TrainedRun>, JobError> {
    let mut stages = vec![];
    while let Some(stage) = load_trained_run(cfg, run, &format!("{}_s{}", cfg.task, stages.len()))?
    {
        stages.push(stage);
    }
    if stages.len() < 2 {
        return Err(JobError::Precondition(format!(
            "miles-chain runs the stage policies of {task}: runs {task}_s0, {task}_s1, … beside {} (found {}); train each first, e.g. `miles run --task {task}_s0`",
            run.0.display(),
            stages.len(),
            task = cfg.task,
        )));
    }
    Ok(stages)
}

/// The run of `task` beside `run` (in the same runs directory, as `miles run --task <task>`
/// leaves it) with its demonstration, R, B.1 look and policy name; `None` without a
/// demonstration there.
fn load_trained_run(
    cfg: &JobConfig,
    run: &RunDir,
    task: &str,
) -> Result<Option<TrainedRun>, JobError> {
    crate::config::check_task(task)?;
    let dir = run.sibling(task);
    if !has_episodes(&dir.demo()) {
        return Ok(None);
    }
    let mut run_cfg = cfg.clone();
    run_cfg.task = task.into();
    let demo = load_demo(&run_cfg, &dir)?;
    let r = read_json::<CollectionSummary>(&dir.collection())?
        .ok_or_else(|| {
            JobError::Precondition(format!(
                "no collection result in {}: run the pipeline on {task} first",
                dir.0.display()
            ))
        })?
        .outcome
        .r;
    Ok(Some(TrainedRun {
        policy: format!("{task}-miles"),
        objects: read_json(&dir.demo_ground_truth())?.unwrap_or_default(),
        start: load_demo_start(&dir)?,
        task: task.into(),
        demo,
        r,
    }))
}

/// MILES B.5's training instances (`evaluation.nearest_among`), each a trained run beside
/// this one; at least two.
fn load_instances(cfg: &JobConfig, run: &RunDir) -> Result<Vec<TrainedRun>, JobError> {
    let among = &cfg.evaluation.nearest_among;
    if among.len() < 2 {
        return Err(JobError::Invalid(format!(
            "miles-nearest chooses among the runs of two or more training instances: set evaluation.nearest_among (e.g. [\"{t}\", \"{t}_i1\"]; found {})",
            among.len(),
            t = cfg.task.split("_i").next().unwrap_or(&cfg.task)
        )));
    }
    for task in among {
        crate::config::check_task(task)?;
    }
    among
        .iter()
        .map(|task| {
            load_trained_run(cfg, run, task)?.ok_or_else(|| {
                JobError::Precondition(format!(
                    "miles-nearest needs the run of {task} beside {}: train it first, e.g. `miles run --task {task}`",
                    run.0.display()
                ))
            })
        })
        .collect()
}

/// Whether every method is a B.5 one: then nothing of this run's own demonstration is used
/// (a leave-one-out evaluation on a training instance must not report its R).
fn only_nearest(cfg: &JobConfig) -> bool {
    (cfg.evaluation.methods.iter()).all(|m| crate::config::B5_METHODS.contains(&m.as_str()))
}

/// What B.5 chose in an episode: B.1's best-matching instance (with every candidate's match)
/// and DINO's nearest demonstration (with every similarity), whose policy and tail ran.
#[derive(Debug, Clone, Default, serde::Serialize)]
struct NearestChoice {
    b1: Option<String>,
    b1_matched: Vec<f64>,
    /// `replay-random`'s draw (then B.1 runs against its look alone and DINO chooses nothing).
    drawn: Option<String>,
    dino: String,
    similarities: Vec<f64>,
    margin: f64,
}

/// MILES B.5 from home: the scene of this (held-out) instance, the arm at home perturbed, B.1
/// among the training instances' first looks, then B.5's choice by DINO between the live
/// image and each demonstration's first one, and that instance's policy with the replay after
/// its R (Algorithm 8) or its demonstration replayed open loop.
async fn nearest_episode(
    cfg: &JobConfig,
    svc: &mut Services,
    instances: &[TrainedRun],
    mode: &NearestMode,
    seed: u64,
) -> Result<EpisodeResult, JobError> {
    svc.sim
        .reset(&cfg.task, seed, cfg.evaluation.variation.to_pb())
        .await?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let start = &cfg.evaluation.start;
    let gripper = instances[0].start.gripper;
    let from = sample_pose_within(&start.home(), &start.home_range, &mut rng);
    svc.robot
        .move_to(from, gripper, cfg.collection.move_speed)
        .await?;
    let looks: Vec<_> = instances
        .iter()
        .map(|i| (&i.start.look, i.start.start))
        .collect();
    let mut choice = NearestChoice::default();
    // The baseline's draw comes from a stream of its own: the start above is every method's.
    let among = match mode {
        NearestMode::Random => {
            let k = ChaCha8Rng::seed_from_u64(seed ^ 0xd1ce).random_range(0..instances.len());
            choice.drawn = Some(instances[k].task.clone());
            k..k + 1
        }
        _ => 0..instances.len(),
    };
    match reach_nearest_demo_start(&mut svc.robot, &looks[among.clone()], gripper, &start.reach)
        .await
    {
        Ok((i, _, matched)) => {
            choice.b1 = Some(instances[among.start + i].task.clone());
            choice.b1_matched = matched;
        }
        Err(e) => tracing::warn!(seed, "B.1 did not reach a start: {}", e.episode_goes_on()?),
    }
    let t0 = Instant::now();
    let (mut steps, mut aborted, mut converged) = (0, None, None);
    if let NearestMode::Random = mode {
        replay_baseline(cfg, &mut svc.robot, &instances[among.start].demo).await?;
    } else if let NearestMode::Shared(name) = mode {
        // The choice is made where the shared policy stops, against each demonstration's
        // image at its R (whose tail is then replayed).
        let candidates: Vec<DemoCandidate> = instances
            .iter()
            .map(|i| DemoCandidate {
                demo: &i.demo,
                frame: i.r,
            })
            .collect();
        let mut policy = GrpcPolicy::new(&svc.perception, name);
        let mut perception = svc.perception.clone();
        let out = deploy_nearest_demo(
            &mut svc.robot,
            &mut perception,
            &mut policy,
            &candidates,
            &cfg.deploy,
        )
        .await?;
        if let Some(n) = out.choice {
            choice.dino = instances[n.index].task.clone();
            (choice.similarities, choice.margin) = (n.similarities, n.margin);
        }
        let d = out.deploy;
        (steps, aborted, converged) = (d.policy_steps, d.aborted, Some(d.converged));
    } else {
        let live = svc.robot.observe().await?.wrist_rgb;
        let candidates: Vec<DemoCandidate> = instances
            .iter()
            .map(|i| DemoCandidate {
                demo: &i.demo,
                frame: 0,
            })
            .collect();
        let nearest = select_nearest_demo(&mut svc.perception, &candidates, &live).await?;
        let chosen = &instances[nearest.index];
        (choice.dino, choice.similarities, choice.margin) =
            (chosen.task.clone(), nearest.similarities, nearest.margin);
        if let NearestMode::PerInstance = mode {
            let mut policy = GrpcPolicy::new(&svc.perception, &chosen.policy);
            let out = deploy(
                &mut svc.robot,
                &mut policy,
                &chosen.demo,
                chosen.r,
                &cfg.deploy,
            )
            .await?;
            (steps, aborted, converged) = (out.policy_steps, out.aborted, Some(out.converged));
        } else {
            replay_baseline(cfg, &mut svc.robot, &chosen.demo).await?;
        }
    }
    let gt = svc.sim.ground_truth().await?;
    Ok(EpisodeResult {
        success: gt.success,
        steps,
        wall_s: t0.elapsed().as_secs_f64(),
        progress: gt.progress,
        aborted,
        converged,
        nearest: Some(choice),
        ..Default::default()
    })
}

/// MILES B.6 from stage 0's start (where `start_episode`'s B.1 left the arm): stage 0, then
/// per later stage back to the default pose (`evaluation.start`'s home, unperturbed, the
/// gripper kept) and [`reach_stage_start`] (the gripper checked, B.1 to the stage's start).
/// A stage is its policy and the replay after R ([`deploy`], `policies`) or its
/// demonstration's open-loop replay. Returns the policy steps and the stages that ran
/// through; the chain ends at the first that did not.
async fn run_chain(
    cfg: &JobConfig,
    svc: &mut Services,
    stages: &[TrainedRun],
    policies: bool,
) -> Result<(usize, usize), JobError> {
    let (mut steps, mut completed) = (0, 0);
    for (n, stage) in stages.iter().enumerate() {
        let robot = &mut svc.robot;
        if n > 0 {
            let home = cfg.evaluation.start.home();
            return_to_default_pose(robot, &home, &ChainConfig::default()).await?;
            let plan = StagePlan {
                demo: &stage.demo,
                r: stage.r,
                look: &stage.start.look,
                start: stage.start.start,
                gripper: stage.start.gripper,
            };
            match reach_stage_start(robot, &plan, &cfg.evaluation.start.reach).await? {
                StageStart::Reached(_) => {}
                StageStart::EstimateFailed(e) => {
                    tracing::warn!(stage = %stage.task, "B.1 failed: {e}")
                }
                StageStart::GripperMismatch => {
                    tracing::debug!(stage = %stage.task, "the gripper does not match the stage's start");
                    break;
                }
            }
        }
        if !policies {
            replay_baseline(cfg, robot, &stage.demo).await?;
            completed += 1;
            continue;
        }
        let mut policy = GrpcPolicy::new(&svc.perception, &stage.policy);
        let out = deploy(robot, &mut policy, &stage.demo, stage.r, &cfg.deploy).await?;
        steps += out.policy_steps;
        if out.aborted.is_some() {
            break;
        }
        completed += 1;
    }
    Ok((steps, completed))
}

#[derive(Default)]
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
    /// Where B.1 left the hand against the demonstration's start (mm, degrees), if it ran.
    start_error: Option<(f64, f64)>,
    /// A chain's stages that ran through (`miles-chain`).
    stages_completed: Option<usize>,
    /// B.5's choices (`miles-nearest`, `replay-nearest`).
    nearest: Option<NearestChoice>,
    /// Why the policy's phase or the replay stopped early (a safety limit, a refused step),
    /// and whether the policy converged (predicted the identity) before it stopped.
    aborted: Option<String>,
    converged: Option<bool>,
}

/// One evaluation episode: reset (new object placement), start perturbed within the
/// collection range, run, then the judge's ground truth.
async fn episode(
    cfg: &JobConfig,
    svc: &mut Services,
    demo: &Demonstration,
    demo_objects: &DemoGroundTruth,
    method: &Method,
    seed: u64,
    demo_start: Option<&DemoStart>,
) -> Result<EpisodeResult, JobError> {
    if let Method::Nearest(instances, mode) = method {
        return nearest_episode(cfg, svc, instances, mode, seed).await;
    }
    let variation = cfg.evaluation.variation;
    let begin = start_episode(
        cfg,
        svc,
        seed,
        variation,
        cfg.evaluation.start.mode,
        demo_start,
        demo.grippers[0],
    )
    .await?;
    let start_objects = begin.objects;
    // The judge's word on B.1: the reached pose against the demo's start carried with the objects.
    let start_error = begin.reached.and_then(|p| {
        demo_start
            .and_then(|d| stop_error_vs_demo(&demo_objects.start, &start_objects, &d.start, &p))
    });
    let t0 = Instant::now();
    if let Method::Chain(stages, policies) = method {
        let (steps, completed) = run_chain(cfg, svc, stages, *policies).await?;
        let wall_s = t0.elapsed().as_secs_f64();
        let gt = svc.sim.ground_truth().await?;
        return Ok(EpisodeResult {
            success: gt.success,
            steps,
            wall_s,
            progress: gt.progress,
            // Against where the last stage's demonstration left the objects.
            object_error: stages
                .last()
                .and_then(|s| object_error(&s.objects.end, &gt.objects)),
            start_error,
            stages_completed: Some(completed),
            ..Default::default()
        });
    }
    let robot = &mut svc.robot;
    let policy_run = match method {
        Method::Policy(model, r, deploy) => Some((model, *r, deploy)),
        // BC on the demo alone: no collection, so nothing to replay after it.
        Method::BcDemo(model) => Some((model, demo.len() - 1, &cfg.deploy)),
        Method::Replay(_) | Method::Chain(..) | Method::Nearest(..) => None,
    };
    let (mut steps, mut loop_hz, mut stop_error) = (0, 0.0, None);
    let (mut aligned_error, mut probes) = (None, 0);
    let (mut aborted, mut converged) = (None, None);
    match policy_run {
        // Algorithm 8 in its two phases, so that the judge can look in between.
        Some((model, r, deploy)) => {
            let mut policy = GrpcPolicy::new(&svc.perception, model);
            let phase = run_policy_until_identity(robot, &mut policy, deploy)
                .await
                .map_err(JobError::from)?;
            (steps, loop_hz) = (phase.steps, phase.loop_hz);
            (aborted, converged) = (phase.aborted.clone(), Some(phase.converged));
            metrics::histogram!("miles_policy_loop_hz").record(loop_hz);
            let here = robot.observe().await?.state.ee_pose;
            let against_w_r = |p: &miles::se3::Pose| {
                stop_error_vs_demo(&demo_objects.start, &start_objects, &demo.waypoints[r], p)
            };
            stop_error = against_w_r(&here);
            if phase.aborted.is_none() && r + 1 < demo.len() {
                let done = complete_from_waypoint(robot, demo, r, deploy)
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
                aborted = done.replay.aborted.clone().map(|m| format!("replay: {m}"));
                probes = done.replay.searches.iter().map(|s| s.probes).sum();
            }
        }
        None => match method {
            Method::Replay(Some(deploy)) => {
                let done = complete_from_waypoint(robot, demo, 0, deploy)
                    .await
                    .map_err(JobError::from)?;
                probes = done.replay.searches.iter().map(|s| s.probes).sum();
            }
            _ => replay_baseline(cfg, robot, demo).await?,
        },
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
        start_error,
        stages_completed: None,
        nearest: None,
        aborted,
        converged,
    })
}

/// An evaluation episode's start, the same for every method: the scene reset to `seed` with
/// `variation` (the human) and the judge's record of the objects as placed; then, under
/// `anywhere`, the arm at home perturbed in the world frame and MILES B.1 to the
/// demonstration's start (`demo_start`), or under `oracle-start` the demonstration's start
/// carried with the objects' true poses, perturbed within the collection range.
pub(crate) async fn start_episode(
    cfg: &JobConfig,
    svc: &mut Services,
    seed: u64,
    variation: Variation,
    mode: StartMode,
    demo_start: Option<&DemoStart>,
    gripper: Gripper,
) -> Result<EpisodeStart, JobError> {
    svc.sim.reset(&cfg.task, seed, variation.to_pb()).await?;
    let objects = svc.sim.ground_truth().await?.objects;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let start = &cfg.evaluation.start;
    let reached = match (mode, demo_start) {
        (StartMode::Anywhere, Some(demo)) => {
            let from = sample_pose_within(&start.home(), &start.home_range, &mut rng);
            svc.robot
                .move_to(from, gripper, cfg.collection.move_speed)
                .await?;
            let r = reach_demo_start(
                &mut svc.robot,
                &demo.look,
                &demo.start,
                gripper,
                &start.reach,
            )
            .await;
            b1_outcome(seed, r)?
        }
        (StartMode::Anywhere, None) => {
            return Err(JobError::Precondition(
                "evaluation.start.mode = anywhere needs the demonstration's first RGB-D look: record the demonstration again".into(),
            ));
        }
        (StartMode::OracleStart, _) => {
            let here = svc.robot.observe().await?.state.ee_pose;
            let perturbed = sample_pose_within(&here, &cfg.collection.range, &mut rng);
            svc.robot
                .move_to(perturbed, gripper, cfg.collection.move_speed)
                .await?;
            None
        }
    };
    Ok(EpisodeStart {
        objects,
        rng,
        reached,
    })
}

/// What an episode keeps of B.1: the pose it reached, or — when the estimate failed or the
/// robot refused the move it led to (a target outside the workspace, as a real arm refuses
/// one) — nothing, the arm left where it is and the episode run from there, a failure for the
/// judge to record. A robot that is gone fails the job.
fn b1_outcome(
    seed: u64,
    reached: Result<miles::miles::Reached, ReachError>,
) -> Result<Option<Pose>, JobError> {
    match reached {
        Ok(r) => Ok(Some(r.pose)),
        Err(e) => {
            let why = e.episode_goes_on()?;
            tracing::warn!(seed, "B.1 did not reach the start: {why}");
            Ok(None)
        }
    }
}

/// Where an episode began: the judge's record of the objects, the generator the start drew
/// from (for whatever the episode draws next), and the pose B.1 reached (under `anywhere`).
pub(crate) struct EpisodeStart {
    pub objects: Vec<(String, Pose)>,
    pub rng: ChaCha8Rng,
    pub reached: Option<Pose>,
}

/// The open-loop replay baseline: the demonstration's actions from wherever the arm is, with
/// no contact search.
pub(crate) async fn replay_baseline(
    cfg: &JobConfig,
    robot: &mut GrpcRobot,
    demo: &Demonstration,
) -> Result<(), JobError> {
    let here = robot.observe().await?.state.ee_pose;
    let off = ContactSearchConfig::off();
    replay_demo_actions(robot, demo, 0, here, cfg.deploy.replay_speed, &off).await?;
    Ok(())
}

/// MILES Algorithm 8 on held-out seeds: every method on the same episodes, spread across
/// `robots` (each episode resets its robot to its seed, so which robot runs it does not
/// matter). Writes `<run>/evaluation.{json,md,png}`.
pub async fn evaluate(
    cfg: &JobConfig,
    run: &RunDir,
    robots: &[Services],
    rep: &Reporter,
) -> Result<EvaluationReport, JobError> {
    let t0 = Instant::now();
    let wants_any = |methods: &[&str]| methods.iter().any(|m| cfg.wants(m));
    let chain = match wants_any(&crate::config::CHAIN_METHODS) {
        true => Some(Arc::new(load_chain(cfg, run)?)),
        false => None,
    };
    let instances = match wants_any(&crate::config::B5_METHODS) {
        true => Some(Arc::new(load_instances(cfg, run)?)),
        false => None,
    };
    // A chain needs no demonstration of the whole task: its episodes start as stage 0's, whose
    // task builds the same scene from the same seed and starts where the whole task does. A
    // held-out instance has no demonstration of its own either: its report's demonstration
    // fields are the first training instance's (and the report names the runs it ran over).
    let tasks = |runs: &[TrainedRun]| runs.iter().map(|r| r.task.clone()).collect();
    let (base, over_runs) = match (&chain, &instances) {
        (Some(stages), _) if !has_episodes(&run.demo()) => {
            (run.sibling(&stages[0].task), tasks(stages))
        }
        (None, Some(runs)) if !has_episodes(&run.demo()) || only_nearest(cfg) => {
            (run.sibling(&runs[0].task), tasks(runs))
        }
        _ => (run.clone(), vec![]),
    };
    let demo = load_demo(cfg, &base)?;
    let r = collection_stop(cfg, &base, &demo)?;
    let demo_objects: DemoGroundTruth = read_json(&base.demo_ground_truth())?.unwrap_or_default();
    let demo_start = match cfg.evaluation.start.mode {
        StartMode::Anywhere => Some(load_demo_start(&base)?),
        StartMode::OracleStart => None,
    };
    let (miles_name, bc_name) = (cfg.miles_policy(), cfg.bc_policy());
    // The paper's Algorithm 8 alone: no fine alignment, no contact search.
    let mut paper = cfg.deploy.clone();
    paper.fine_align = false;
    paper.contact_search.enabled = false;
    let mut methods = vec![];
    for m in &cfg.evaluation.methods {
        let method = match m.as_str() {
            "miles" => Method::Policy(miles_name.clone(), r, cfg.deploy.clone()),
            "miles-paper" => Method::Policy(miles_name.clone(), r, paper.clone()),
            "bc-demo" => Method::BcDemo(bc_name.clone()),
            // The same deployment as MILES (hand-over at R, the add-ons): what the policy's
            // training data adds, with everything else equal.
            "bc-demo+align+search" => Method::Policy(bc_name.clone(), r, cfg.deploy.clone()),
            "replay" => Method::Replay(None),
            "replay+align+search" => Method::Replay(Some(cfg.deploy.clone())),
            "miles-chain" => Method::Chain(chain.clone().expect("loaded above"), true),
            "replay-chain" => Method::Chain(chain.clone().expect("loaded above"), false),
            "miles-nearest" => Method::Nearest(
                instances.clone().expect("loaded above"),
                NearestMode::PerInstance,
            ),
            "replay-nearest" => Method::Nearest(
                instances.clone().expect("loaded above"),
                NearestMode::Replay,
            ),
            "replay-random" => Method::Nearest(
                instances.clone().expect("loaded above"),
                NearestMode::Random,
            ),
            "miles-shared-nearest" => {
                let name = cfg.evaluation.policy.clone().ok_or_else(|| {
                    JobError::Invalid(
                        "miles-shared-nearest deploys one policy trained on every training instance: name it in evaluation.policy (e.g. trained by `miles-trainer merge` + `miles-trainer train`)".into(),
                    )
                })?;
                Method::Nearest(
                    instances.clone().expect("loaded above"),
                    NearestMode::Shared(name),
                )
            }
            other => {
                return Err(JobError::Invalid(format!(
                    "unknown method {other:?}: miles, miles-paper, miles-chain, replay-chain, miles-nearest, replay-nearest, replay-random, miles-shared-nearest, replay, replay+align+search, bc-demo or bc-demo+align+search (or self-replay alone, for a Self-Replay run)"
                )));
            }
        };
        match &method {
            Method::Policy(model, ..) | Method::BcDemo(model) => {
                load_model(&robots[0].perception, model).await?
            }
            Method::Chain(runs, true) | Method::Nearest(runs, NearestMode::PerInstance) => {
                for r in runs.iter() {
                    load_model(&robots[0].perception, &r.policy).await?
                }
            }
            Method::Nearest(_, NearestMode::Shared(name)) => {
                load_model(&robots[0].perception, name).await?
            }
            Method::Replay(_)
            | Method::Chain(_, false)
            | Method::Nearest(_, NearestMode::Replay | NearestMode::Random) => {}
        }
        methods.push((m.clone(), method));
    }
    let seeds = &cfg.evaluation.seeds;
    let items: Vec<(usize, usize)> = (0..methods.len())
        .flat_map(|mi| (0..seeds.len()).map(move |si| (mi, si)))
        .collect();
    let ctx = Arc::new(Episodes {
        cfg: cfg.clone(),
        demo,
        demo_objects,
        demo_start,
        methods,
        rep: rep.clone(),
        done: AtomicUsize::new(0),
        total: items.len(),
    });
    let pool: Vec<(usize, Services)> = robots.iter().cloned().enumerate().collect();
    let episodes = {
        let ctx = ctx.clone();
        across_robots(pool, items, move |(robot, svc), (mi, si)| {
            ctx.clone().run(robot, svc, mi, si)
        })
        .await?
    };
    let results = ctx
        .methods
        .iter()
        .zip(episodes.chunks(seeds.len().max(1)))
        .map(|((label, _), eps)| method_result(label, eps))
        .collect();
    let demo = &ctx.demo;
    let report = EvaluationReport {
        task: cfg.task.clone(),
        seeds: seeds.clone(),
        variation: cfg.evaluation.variation,
        start: cfg.evaluation.start.mode,
        r,
        demo_waypoints: demo.len(),
        methods: results,
        wall_s: t0.elapsed().as_secs_f64(),
        robots: robots.len(),
        over_runs,
    };
    write_json(&run.evaluation("json"), &report)?;
    std::fs::write(run.evaluation("md"), evaluation_markdown(&report))?;
    // The chart is a convenience: the numbers are written above, a drawing error only warns.
    match report::plot::success_bars(&report) {
        Ok(chart) => {
            std::fs::write(run.evaluation("png"), chart.png)?;
            std::fs::write(run.evaluation("svg"), chart.svg)?;
        }
        Err(e) => tracing::warn!("{e}"),
    }
    Ok(report)
}

/// What every episode of an evaluation shares, owned so that each robot's worker is a task of
/// its own.
struct Episodes {
    cfg: JobConfig,
    demo: Demonstration,
    demo_objects: DemoGroundTruth,
    demo_start: Option<DemoStart>,
    /// (label, method), in the order of `evaluation.methods`.
    methods: Vec<(String, Method)>,
    rep: Reporter,
    /// Episodes ended so far, of `total`.
    done: AtomicUsize,
    total: usize,
}

impl Episodes {
    /// Method `mi` on seed `si` on `robot`, reported as it ends.
    async fn run(
        self: Arc<Self>,
        robot: usize,
        mut svc: Services,
        mi: usize,
        si: usize,
    ) -> Result<EpisodeResult, JobError> {
        let (label, method) = &self.methods[mi];
        let seed = self.cfg.evaluation.seeds[si];
        let (demo, objects) = (&self.demo, &self.demo_objects);
        let start = self.demo_start.as_ref();
        let e = match episode(&self.cfg, &mut svc, demo, objects, method, seed, start).await {
            Ok(e) => e,
            // A lost connection ends the evaluation; anything else fails the episode.
            Err(e @ (JobError::Unavailable(_) | JobError::Cancelled)) => return Err(e),
            Err(e) => {
                self.rep
                    .log(format!("{label} seed {seed}: episode failed: {e}"));
                EpisodeResult::default()
            }
        };
        self.rep.emit(
            "episode",
            episode_message(label, seed, &e),
            (self.done.fetch_add(1, Ordering::Relaxed) + 1, self.total),
            serde_json::json!({"method": label, "seed": seed, "success": e.success,
                "progress": e.progress, "policy_steps": e.steps, "wall_s": e.wall_s,
                "object_error": e.object_error, "stop_error": e.stop_error,
                "aligned_error": e.aligned_error, "probes": e.probes,
                "start_error": e.start_error, "stages_completed": e.stages_completed,
                "nearest": e.nearest,
                "aborted": e.aborted, "converged": e.converged,
                "robot": robot}),
        );
        Ok(e)
    }
}

/// R, where collection stopped (the MILES policy hands over to the replay there); without a
/// collection, the demo's end — only the baselines can run then.
fn collection_stop(cfg: &JobConfig, run: &RunDir, demo: &Demonstration) -> Result<usize, JobError> {
    match read_json::<CollectionSummary>(&run.collection())? {
        Some(c) => Ok(c.outcome.r),
        None if cfg.wants("miles")
            || cfg.wants("miles-paper")
            || cfg.wants("bc-demo+align+search") =>
        {
            Err(JobError::Precondition(format!(
                "no collection result in {}: MILES needs R from a collect job",
                run.0.display()
            )))
        }
        None => Ok(demo.len() - 1),
    }
}

/// One episode's line in the job's events.
fn episode_message(label: &str, seed: u64, e: &EpisodeResult) -> String {
    let stop = e.stop_error.map_or(String::new(), |(mm, deg)| {
        format!(", policy stopped {mm:.1} mm / {deg:.1}° from w_R")
    });
    let aligned = e.aligned_error.map_or(String::new(), |(mm, deg)| {
        format!(", aligned to {mm:.1} mm / {deg:.1}°")
    });
    let probes = if e.probes > 0 {
        format!(", {} contact probes", e.probes)
    } else {
        String::new()
    };
    let object = e.object_error.map_or(String::new(), |(mm, deg)| {
        format!(", object {mm:.1} mm / {deg:.1}° from the demo's")
    });
    let start = e.start_error.map_or(String::new(), |(mm, deg)| {
        format!("B.1 start {mm:.1} mm / {deg:.1}° off, ")
    });
    let chain = e
        .stages_completed
        .map_or(String::new(), |n| format!(", {n} stages ran through"));
    let nearest = e
        .nearest
        .as_ref()
        .map_or(String::new(), |n| match &n.drawn {
            Some(drawn) => format!(", drew {drawn}"),
            None => format!(
                ", B.1 chose {}, DINO chose {} (margin {:.3})",
                n.b1.as_deref().unwrap_or("none"),
                n.dino,
                n.margin
            ),
        });
    let converged = match e.converged {
        Some(true) => ", converged",
        Some(false) if e.aborted.is_none() => ", ran to the step limit",
        _ => "",
    };
    let aborted = e
        .aborted
        .as_ref()
        .map_or(String::new(), |m| format!(", stopped: {m}"));
    format!(
        "{label} seed {seed}: {} ({start}progress {:.2}, {} policy steps{converged}{aborted}{chain}{nearest}{stop}{aligned}{probes}{object})",
        if e.success { "success" } else { "failure" },
        e.progress,
        e.steps,
    )
}

/// One method's row: its episodes' successes, means and medians.
fn method_result(label: &str, episodes: &[EpisodeResult]) -> MethodResult {
    let n = episodes.len().max(1) as f64;
    let sum = |f: fn(&EpisodeResult) -> f64| episodes.iter().map(f).sum::<f64>();
    let ok = episodes.iter().filter(|e| e.success).count();
    let errors: Vec<(f64, f64)> = episodes.iter().filter_map(|e| e.object_error).collect();
    let stops: Vec<(f64, f64)> = episodes.iter().filter_map(|e| e.stop_error).collect();
    let aligned: Vec<(f64, f64)> = episodes.iter().filter_map(|e| e.aligned_error).collect();
    let starts: Vec<(f64, f64)> = episodes.iter().filter_map(|e| e.start_error).collect();
    MethodResult {
        method: label.into(),
        episodes: episodes.len(),
        successes: ok,
        rate: ok as f64 / n,
        wilson95: wilson(ok, episodes.len()),
        mean_policy_steps: episodes.iter().map(|e| e.steps).sum::<usize>() as f64 / n,
        mean_wall_s: sum(|e| e.wall_s) / n,
        mean_loop_hz: sum(|e| e.loop_hz) / n,
        mean_progress: sum(|e| e.progress) / n,
        mean_object_error_mm: mean(errors.iter().map(|e| e.0)),
        median_object_error_mm: median(errors.iter().map(|e| e.0)),
        mean_object_error_deg: mean(errors.iter().map(|e| e.1)),
        median_stop_error_mm: median(stops.iter().map(|e| e.0)),
        median_stop_error_deg: median(stops.iter().map(|e| e.1)),
        median_aligned_error_mm: median(aligned.iter().map(|e| e.0)),
        median_start_error_mm: median(starts.iter().map(|e| e.0)),
        median_start_error_deg: median(starts.iter().map(|e| e.1)),
        mean_probes: episodes.iter().map(|e| e.probes).sum::<usize>() as f64 / n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use miles::interfaces::InterfaceError;

    /// A B.1 move the robot refuses (outside its workspace) is one failed episode's start, not
    /// the evaluation's end; a robot that is gone still ends it.
    #[test]
    fn a_refused_b1_move_leaves_the_episode_running_and_a_lost_robot_fails_the_job() {
        let refused = ReachError::Robot(InterfaceError::Rejected("outside the workspace".into()));
        assert!(matches!(b1_outcome(1, Err(refused)), Ok(None)));
        let gone = ReachError::Robot(InterfaceError::Unavailable("connection refused".into()));
        assert!(b1_outcome(1, Err(gone)).is_err());
    }

    /// `miles-chain` without its stage runs says which runs it needs and how to make them.
    #[test]
    fn a_chain_without_its_stage_runs_names_them() {
        let runs = std::env::temp_dir().join(format!("miles-chain-{}", std::process::id()));
        std::fs::create_dir_all(runs.join("bread_in_toaster")).unwrap();
        let cfg = JobConfig {
            task: "bread_in_toaster".into(),
            ..Default::default()
        };
        let e = load_chain(&cfg, &RunDir(runs.join("bread_in_toaster")))
            .err()
            .expect("no stage runs");
        std::fs::remove_dir_all(&runs).unwrap();
        assert!(matches!(e, JobError::Precondition(_)), "{e:?}");
        let m = e.to_string();
        assert!(
            m.contains("bread_in_toaster_s0") && m.contains("found 0"),
            "{m}"
        );
        assert!(m.contains("miles run --task bread_in_toaster_s0"), "{m}");
    }

    /// `miles-nearest` needs two or more training instances, each a run beside this one, and
    /// names what is missing; a name that is not a task is refused before any path is made.
    #[test]
    fn b5_without_its_instance_runs_says_what_to_train() {
        let runs = std::env::temp_dir().join(format!("miles-nearest-{}", std::process::id()));
        std::fs::create_dir_all(runs.join("marker_in_bin_i4")).unwrap();
        let run = RunDir(runs.join("marker_in_bin_i4"));
        let mut cfg = JobConfig {
            task: "marker_in_bin_i4".into(),
            ..Default::default()
        };
        let one = load_instances(&cfg, &run)
            .err()
            .expect("one is not a choice");
        assert!(matches!(one, JobError::Invalid(_)), "{one:?}");
        assert!(
            one.to_string().contains("evaluation.nearest_among"),
            "{one}"
        );
        cfg.evaluation.nearest_among = vec!["marker_in_bin".into(), "marker_in_bin_i1".into()];
        let missing = load_instances(&cfg, &run).err().expect("no runs");
        assert!(matches!(missing, JobError::Precondition(_)), "{missing:?}");
        assert!(
            missing
                .to_string()
                .contains("miles run --task marker_in_bin"),
            "{missing}"
        );
        cfg.evaluation.nearest_among = vec!["marker_in_bin".into(), "../etc".into()];
        let bad = load_instances(&cfg, &run).err().expect("not a task name");
        std::fs::remove_dir_all(&runs).unwrap();
        assert!(matches!(bad, JobError::Invalid(_)), "{bad:?}");
    }
}
