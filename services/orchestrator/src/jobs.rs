//! One task per job: takes the robot from its owner when the job needs it, runs the job's
//! stages, sends their events to the registry and reports how it ended. Cancellation drops
//! the running stage (its in-flight RPCs are cancelled, the trainer process killed) and then
//! stops the arm.

use std::path::PathBuf;

use tokio_util::sync::CancellationToken;

use crate::calibrate;
use crate::clients::GrpcPerception;
use crate::error::JobError;
use crate::events::Reporter;
use crate::registry::{JobKind, RegistryHandle, Update};
use crate::robot_owner::RobotHandle;
use crate::self_replay;
use crate::stages::{self, JobConfig, RunDir};

pub struct JobCtx {
    pub id: String,
    pub kind: JobKind,
    pub cfg: JobConfig,
    pub run: RunDir,
    pub data_root: PathBuf,
    pub robot: RobotHandle,
    pub perception: GrpcPerception,
    /// Continue what an earlier attempt of this job left (after a daemon restart).
    pub resume: bool,
    pub stages_done: Vec<String>,
    pub cancel: CancellationToken,
    pub shutdown: CancellationToken,
}

/// Runs the job to its end and reports it to the registry.
pub async fn run(ctx: JobCtx, registry: RegistryHandle) {
    let rep = {
        let (registry, id) = (registry.clone(), ctx.id.clone());
        Reporter::new(move |e| registry.event(&id, e))
    };
    let cancel = ctx.cancel.clone();
    let robot = ctx.robot.clone();
    let result = tokio::select! {
        r = run_stages(&ctx, &registry, &rep) => r,
        _ = cancel.cancelled() => Err(JobError::Cancelled),
    };
    if matches!(result, Err(JobError::Cancelled)) && !ctx.shutdown.is_cancelled() {
        // The stage's future is gone; make sure the arm is not left moving.
        if let Ok(lease) = tokio::time::timeout(
            std::time::Duration::from_secs(5),
            robot.acquire(&format!("{}-stop", ctx.id)),
        )
        .await
        .unwrap_or(Err(JobError::Cancelled))
        {
            let mut s = lease.services.clone();
            if let Err(e) = s.robot.stop().await {
                tracing::warn!(job = ctx.id, "stopping the arm after cancel: {e}");
            }
        }
    }
    registry.update(&ctx.id, Update::Finished(result));
}

async fn run_stages(
    ctx: &JobCtx,
    registry: &RegistryHandle,
    rep: &Reporter,
) -> Result<serde_json::Value, JobError> {
    let (cfg, run) = (&ctx.cfg, &ctx.run);
    std::fs::create_dir_all(&run.0)?;
    let needs_robot = ctx.kind != JobKind::Train;
    let mut lease = None;
    if needs_robot {
        rep.log("waiting for the robot");
        lease = Some(ctx.robot.acquire(&ctx.id).await?);
    }
    registry.update(&ctx.id, Update::Running);
    let done = |s: &str| ctx.stages_done.iter().any(|d| d == s);
    let stage_done = |s: &str| registry.update(&ctx.id, Update::StageDone(s.into()));
    match ctx.kind {
        JobKind::Demo => {
            let mut svc = lease.as_ref().expect("leased").services.clone();
            Ok(serde_json::to_value(
                stages::record_demo(cfg, run, &mut svc, &rep.stage("demo")).await?,
            )?)
        }
        JobKind::Collect => {
            let mut svc = lease.as_ref().expect("leased").services.clone();
            let s = stages::collect(
                cfg,
                run,
                &ctx.data_root,
                &mut svc,
                &rep.stage("collect"),
                ctx.resume,
            )
            .await?;
            Ok(serde_json::json!({
                "collection": s,
                "markdown": stages::collection_markdown(&s),
            }))
        }
        JobKind::Train => Ok(serde_json::to_value(
            stages::train_policies(cfg, run, &rep.stage("train")).await?,
        )?),
        JobKind::Evaluate => {
            let mut svc = lease.as_ref().expect("leased").services.clone();
            // Self-Replay's evaluation (its own methods and conditions) when asked for.
            if cfg.evaluation.methods.iter().any(|m| m == "self-replay") {
                let e = self_replay::evaluate(cfg, run, &mut svc, &rep.stage("evaluate")).await?;
                return Ok(serde_json::json!({
                    "evaluation": e,
                    "markdown": self_replay::markdown(&e),
                }));
            }
            let e = stages::evaluate(cfg, run, &mut svc, &rep.stage("evaluate")).await?;
            Ok(serde_json::json!({
                "evaluation": e,
                "markdown": stages::evaluation_markdown(&e),
                "plot": run.evaluation("png"),
            }))
        }
        JobKind::Calibrate => {
            let mut svc = lease.as_ref().expect("leased").services.clone();
            let r = calibrate::calibrate(cfg, &mut svc, &rep.stage("calibrate")).await?;
            let md = calibrate::markdown(&r);
            miles::store::write_atomic(
                &ctx.data_root.join("calibration.json"),
                &serde_json::to_vec_pretty(&r)?,
            )?;
            std::fs::write(ctx.data_root.join("calibration.md"), &md)?;
            Ok(serde_json::json!({
                "theta": r.mean_rule.threshold,
                "best": r.best,
                "paper_rule": r.paper_rule,
                "mean_rule": r.mean_rule,
                "fraction_rule": r.fraction_rule,
                "positives": r.positives,
                "negatives": r.negatives,
                "markdown": md,
            }))
        }
        JobKind::SelfReplay => {
            let t0 = std::time::Instant::now();
            if !done("demo") {
                let mut svc = lease.as_ref().expect("leased").services.clone();
                stages::record_demo(cfg, run, &mut svc, &rep.stage("demo")).await?;
                stage_done("demo");
            }
            let mut collections = vec![];
            let mut network = None;
            // Self-Replay, then Active Self-Replay's re-training iterations.
            for it in 0..=cfg.self_replay.active_iterations {
                let (collect, train) = (format!("collect-{it}"), format!("train-{it}"));
                if !done(&collect) {
                    let held = match lease.take() {
                        Some(l) => l,
                        None => {
                            rep.log("waiting for the robot");
                            ctx.robot.acquire(&ctx.id).await?
                        }
                    };
                    let mut svc = held.services.clone();
                    collections.push(
                        self_replay::collect(cfg, run, &mut svc, &rep.stage("collect"), it).await?,
                    );
                    stage_done(&collect);
                }
                // Training does not move the arm: let other jobs have it meanwhile.
                drop(lease.take());
                if !done(&train) || it == cfg.self_replay.active_iterations {
                    network = Some(self_replay::train(cfg, run, &rep.stage("train")).await?);
                    stage_done(&train);
                }
            }
            let network = network.expect("the last iteration trains");
            rep.log("waiting for the robot");
            let lease = ctx.robot.acquire(&ctx.id).await?;
            let mut svc = lease.services.clone();
            let e = self_replay::evaluate(cfg, run, &mut svc, &rep.stage("evaluate")).await?;
            Ok(serde_json::json!({
                "collections": collections,
                "network": network,
                "keypoints_png": self_replay::keypoint_figure(&cfg.models_dir, &network),
                "evaluation": e,
                "markdown": self_replay::markdown(&e),
                "wall_s": t0.elapsed().as_secs_f64(),
            }))
        }
        JobKind::Pipeline => {
            let t0 = std::time::Instant::now();
            let mut svc = lease.as_ref().expect("leased").services.clone();
            let demo = if done("demo") {
                serde_json::Value::Null
            } else {
                let d = stages::record_demo(cfg, run, &mut svc, &rep.stage("demo")).await?;
                stage_done("demo");
                serde_json::to_value(d)?
            };
            let collection = stages::collect(
                cfg,
                run,
                &ctx.data_root,
                &mut svc,
                &rep.stage("collect"),
                ctx.resume && done("demo"),
            )
            .await?;
            stage_done("collect");
            // Training does not move the arm: let other jobs have it meanwhile.
            drop(lease.take());
            let training = stages::train_policies(cfg, run, &rep.stage("train")).await?;
            stage_done("train");
            rep.log("waiting for the robot");
            let lease = ctx.robot.acquire(&ctx.id).await?;
            let mut svc = lease.services.clone();
            let evaluation = stages::evaluate(cfg, run, &mut svc, &rep.stage("evaluate")).await?;
            let markdown = format!(
                "{}\n{}, training {:.0} s, total {:.0} s\n\n{}",
                stages::collection_markdown(&collection),
                evaluation_header(cfg),
                training.wall_s,
                t0.elapsed().as_secs_f64(),
                stages::evaluation_markdown(&evaluation)
            );
            Ok(serde_json::json!({
                "demo": demo,
                "collection": collection,
                "training": training,
                "evaluation": evaluation,
                "plot": run.evaluation("png"),
                "markdown": markdown,
                "wall_s": t0.elapsed().as_secs_f64(),
            }))
        }
    }
}

fn evaluation_header(cfg: &JobConfig) -> String {
    format!(
        "policy `{}` (Z = {}, ±{:.0} mm / ±{:.0}°)",
        cfg.miles_policy(),
        cfg.collection.trajectories_per_waypoint,
        cfg.collection.range.translation_m * 1e3,
        cfg.collection.range.rotation_rad.to_degrees()
    )
}
