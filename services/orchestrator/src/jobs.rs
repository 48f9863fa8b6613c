//! One task per job: takes the robot from its owner when the job needs it, runs the job's
//! stages, sends their events to the registry and reports how it ended. Cancellation drops
//! the running stage (its in-flight RPCs are cancelled, the trainer process killed) and then
//! stops the arm.

use std::path::PathBuf;

use tokio_util::sync::CancellationToken;

use serde::{Deserialize, Serialize};

use crate::clients::{GrpcPerception, Services};
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::{Event, Reporter};
use crate::recording::{Recorder, RerunTarget, Sample, Tap};
use crate::robot_owner::{Lease, RobotHandle};
use crate::run_dir::RunDir;
use crate::stages::{calibrate, collect, demo, evaluate, multi_demo, self_replay, train};

/// Where a job task sends what happens to it (the registry, in the daemon).
pub trait JobSink: Clone + Send + Sync + 'static {
    fn event(&self, id: &str, event: Event);
    fn update(&self, id: &str, update: Update);
}

/// Progress reports from job tasks to the registry.
pub enum Update {
    Running,
    StageDone(String),
    Finished(Result<serde_json::Value, JobError>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    Pipeline,
    Demo,
    Collect,
    Train,
    Evaluate,
    Calibrate,
    SelfReplay,
    MultiDemo,
    MultiStage,
}

impl JobKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Pipeline => "pipeline",
            Self::Demo => "demo",
            Self::Collect => "collect",
            Self::Train => "train",
            Self::Evaluate => "evaluate",
            Self::Calibrate => "calibrate",
            Self::SelfReplay => "self_replay",
            Self::MultiDemo => "multi_demo",
            Self::MultiStage => "multi_stage",
        }
    }
}

pub struct JobCtx {
    pub id: String,
    pub kind: JobKind,
    pub cfg: JobConfig,
    pub run: RunDir,
    pub data_root: PathBuf,
    pub robot: RobotHandle,
    pub perception: GrpcPerception,
    /// Record the job with Rerun (when it moves the robot).
    pub rerun: Option<RerunTarget>,
    /// Publish what the job leaves to this object store when it ends.
    pub store: Option<miles_store::remote::Remote>,
    /// Continue what an earlier attempt of this job left (after a daemon restart).
    pub resume: bool,
    pub stages_done: Vec<String>,
    pub cancel: CancellationToken,
    pub shutdown: CancellationToken,
}

/// Runs the job to its end and reports it to the registry.
pub async fn run(ctx: JobCtx, registry: impl JobSink) {
    let recorder = match start_recording(&ctx) {
        Ok(r) => r,
        Err(e) => return registry.update(&ctx.id, Update::Finished(Err(e))),
    };
    let tap = recorder.as_ref().map(Recorder::tap);
    let rep = {
        let (registry, id, tap) = (registry.clone(), ctx.id.clone(), tap.clone());
        Reporter::new(move |e| {
            if let Some(t) = &tap {
                t.send(Sample::Event(e.clone()));
            }
            registry.event(&id, e)
        })
    };
    let cancel = ctx.cancel.clone();
    let robot = ctx.robot.clone();
    let result = tokio::select! {
        r = run_kind(&ctx, &registry, &rep, tap) => r,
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
    if let Some(r) = recorder {
        r.finish().await;
    }
    if let Some(store) = &ctx.store
        && !matches!(result, Err(JobError::Cancelled))
    {
        publish_results(&ctx, store, &rep).await;
    }
    registry.update(&ctx.id, Update::Finished(result));
}

/// Publishes the job's run and new policy versions; a store that fails is reported, not fatal
/// (everything is still in the data directory, and the next job publishes it again).
async fn publish_results(ctx: &JobCtx, store: &miles_store::remote::Remote, rep: &Reporter) {
    let rep = rep.stage("publish");
    let policies = ctx.cfg.models_dir.join("policies");
    match crate::publish::publish(store, &ctx.run, &policies).await {
        Ok(p) => rep.emit(
            "published",
            format!(
                "published {} run files and {} policy versions to {}",
                p.run_files,
                p.policy_versions.len(),
                p.store
            ),
            (0, 0),
            serde_json::to_value(&p).unwrap_or_default(),
        ),
        Err(e) => rep.emit(
            "publish_failed",
            format!("could not publish to {}: {e}", store.url()),
            (0, 0),
            serde_json::Value::Null,
        ),
    }
}

/// The job's Rerun recording, if the daemon records and the job moves the robot.
fn start_recording(ctx: &JobCtx) -> Result<Option<Recorder>, JobError> {
    match &ctx.rerun {
        Some(target) if ctx.kind != JobKind::Train => {
            Recorder::start(target, &ctx.id, ctx.kind.name())
                .map(Some)
                .map_err(|e| JobError::Failed(e.to_string()))
        }
        _ => Ok(None),
    }
}

/// Takes the robot if the kind moves it, then runs the kind's stages.
async fn run_kind(
    ctx: &JobCtx,
    sink: &impl JobSink,
    rep: &Reporter,
    tap: Option<Tap>,
) -> Result<serde_json::Value, JobError> {
    std::fs::create_dir_all(&ctx.run.0)?;
    let lease = if ctx.kind == JobKind::Train {
        None
    } else {
        rep.log("waiting for the robot");
        Some(ctx.robot.acquire(&ctx.id).await?)
    };
    sink.update(&ctx.id, Update::Running);
    let job = Job {
        ctx,
        sink,
        rep,
        tap,
    };
    match ctx.kind {
        JobKind::Demo => job.demo(leased(lease)).await,
        JobKind::Collect => job.collect(leased(lease)).await,
        JobKind::Train => job.train().await,
        JobKind::Evaluate => job.evaluate(leased(lease)).await,
        JobKind::Calibrate => job.calibrate(leased(lease)).await,
        JobKind::SelfReplay => job.self_replay(lease).await,
        JobKind::Pipeline => job.pipeline(leased(lease)).await,
        JobKind::MultiDemo => job.multi_demo(leased(lease)).await,
        JobKind::MultiStage => job.multi_stage(leased(lease)).await,
    }
}

fn leased(lease: Option<Lease>) -> Lease {
    lease.expect("every kind but train leases the robot")
}

/// One running job: its context, where its progress goes, and its reporter.
struct Job<'a, S> {
    ctx: &'a JobCtx,
    sink: &'a S,
    rep: &'a Reporter,
    /// The job's Rerun recording, fed by the services it drives.
    tap: Option<Tap>,
}

impl<S: JobSink> Job<'_, S> {
    /// A stage finished in an earlier attempt of this job (resume skips it).
    fn done(&self, stage: &str) -> bool {
        self.ctx.stages_done.iter().any(|d| d == stage)
    }

    fn stage_done(&self, stage: &str) {
        self.sink
            .update(&self.ctx.id, Update::StageDone(stage.into()));
    }

    /// The leased services, recorded when the job is.
    fn services(&self, lease: &Lease) -> Services {
        let mut svc = lease.services.clone();
        if let Some(t) = &self.tap {
            svc.record_to(t);
        }
        svc
    }

    /// The leased robot and every other robot of the pool idle now, for work that spreads
    /// across robots (evaluation episodes, collection segments).
    async fn with_idle_robots(&self, lease: Lease) -> Vec<Lease> {
        let mut all = vec![lease];
        all.extend(self.ctx.robot.acquire_idle(&self.ctx.id).await);
        if all.len() > 1 {
            let which: Vec<usize> = all.iter().map(|l| l.robot).collect();
            self.rep
                .log(format!("across {} robots: {which:?}", all.len()));
        }
        all
    }

    /// The services of each lease; the recording follows the first robot (the other robots'
    /// episodes are in the recorded events).
    fn pool_services(&self, leases: &[Lease]) -> Vec<Services> {
        let mut pool: Vec<Services> = leases.iter().map(|l| l.services.clone()).collect();
        if let (Some(first), Some(l)) = (pool.first_mut(), leases.first()) {
            *first = self.services(l);
        }
        pool
    }

    async fn reacquire(&self) -> Result<Lease, JobError> {
        self.rep.log("waiting for the robot");
        self.ctx.robot.acquire(&self.ctx.id).await
    }

    async fn demo(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let mut svc = self.services(&lease);
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let d = demo::record_demo(cfg, run, &mut svc, &self.rep.stage("demo")).await?;
        Ok(serde_json::to_value(d)?)
    }

    async fn collect(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let leases = self.with_idle_robots(lease).await;
        let s = self
            .run_collection(self.pool_services(&leases), self.ctx.resume)
            .await?;
        Ok(serde_json::json!({
            "collection": s,
            "markdown": collect::collection_markdown(&s),
        }))
    }

    async fn run_collection(
        &self,
        pool: Vec<Services>,
        resume: bool,
    ) -> Result<collect::CollectionSummary, JobError> {
        let ctx = self.ctx;
        let rep = self.rep.stage("collect");
        collect::collect(&ctx.cfg, &ctx.run, &ctx.data_root, pool, &rep, resume).await
    }

    async fn train(&self) -> Result<serde_json::Value, JobError> {
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let t = train::train_policies(cfg, run, &self.rep.stage("train")).await?;
        Ok(serde_json::to_value(t)?)
    }

    async fn evaluate(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let leases = self.with_idle_robots(lease).await;
        let pool = self.pool_services(&leases);
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let rep = self.rep.stage("evaluate");
        // Self-Replay's evaluation (its own methods and conditions) when asked for.
        if cfg.evaluation.methods.iter().any(|m| m == "self-replay") {
            let e = self_replay::evaluate(cfg, run, &pool, &rep).await?;
            return Ok(serde_json::json!({
                "evaluation": e,
                "markdown": self_replay::markdown(&e),
            }));
        }
        let e = evaluate::evaluate(cfg, run, &pool, &rep).await?;
        Ok(serde_json::json!({
            "evaluation": e,
            "markdown": crate::report::evaluation_markdown(&e),
            "plot": run.evaluation("png"),
        }))
    }

    async fn calibrate(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let mut svc = self.services(&lease);
        let ctx = self.ctx;
        let r = calibrate::calibrate(&ctx.cfg, &mut svc, &self.rep.stage("calibrate")).await?;
        let md = calibrate::markdown(&r);
        miles_store::write_atomic(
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

    /// Self-Replay: the demonstration, then per iteration collection (Self-Replay, then Active
    /// Self-Replay's re-training rounds) and training, then the evaluation.
    async fn self_replay(&self, mut lease: Option<Lease>) -> Result<serde_json::Value, JobError> {
        let t0 = std::time::Instant::now();
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        if !self.done("demo") {
            let mut svc = self.services(lease.as_ref().expect("leased"));
            demo::record_demo(cfg, run, &mut svc, &self.rep.stage("demo")).await?;
            self.stage_done("demo");
        }
        let mut collections = vec![];
        let mut network = None;
        for it in 0..=cfg.self_replay.active_iterations {
            let (collect, train) = (format!("collect-{it}"), format!("train-{it}"));
            if !self.done(&collect) {
                let held = match lease.take() {
                    Some(l) => l,
                    None => self.reacquire().await?,
                };
                let mut svc = self.services(&held);
                let rep = self.rep.stage("collect");
                collections.push(self_replay::collect(cfg, run, &mut svc, &rep, it).await?);
                self.stage_done(&collect);
            }
            // Training does not move the arm: let other jobs have it meanwhile.
            drop(lease.take());
            if !self.done(&train) || it == cfg.self_replay.active_iterations {
                network = Some(self_replay::train(cfg, run, &self.rep.stage("train")).await?);
                self.stage_done(&train);
            }
        }
        let network = network.expect("the last iteration trains");
        let leases = self.with_idle_robots(self.reacquire().await?).await;
        let pool = self.pool_services(&leases);
        let e = self_replay::evaluate(cfg, run, &pool, &self.rep.stage("evaluate")).await?;
        Ok(serde_json::json!({
            "collections": collections,
            "network": network,
            "keypoints_png": self_replay::keypoint_figure(&cfg.models_dir, &network),
            "evaluation": e,
            "markdown": self_replay::markdown(&e),
            "wall_s": t0.elapsed().as_secs_f64(),
        }))
    }

    /// MILES end to end: demonstration, collection, training (the robot given back meanwhile),
    /// evaluation.
    async fn pipeline(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let t0 = std::time::Instant::now();
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let mut svc = self.services(&lease);
        let demo = if self.done("demo") {
            serde_json::Value::Null
        } else {
            let d = demo::record_demo(cfg, run, &mut svc, &self.rep.stage("demo")).await?;
            self.stage_done("demo");
            serde_json::to_value(d)?
        };
        let resume = self.ctx.resume && self.done("demo");
        drop(svc);
        let leases = self.with_idle_robots(lease).await;
        let collection = self
            .run_collection(self.pool_services(&leases), resume)
            .await?;
        self.stage_done("collect");
        // Training does not move the arm: let other jobs have it meanwhile.
        drop(leases);
        let training = train::train_policies(cfg, run, &self.rep.stage("train")).await?;
        self.stage_done("train");
        let leases = self.with_idle_robots(self.reacquire().await?).await;
        let pool = self.pool_services(&leases);
        let rep = self.rep.stage("evaluate");
        let evaluation = evaluate::evaluate(cfg, run, &pool, &rep).await?;
        let markdown = format!(
            "{}\n{}, training {:.0} s, total {:.0} s\n\n{}",
            collect::collection_markdown(&collection),
            evaluation_header(cfg),
            training.wall_s,
            t0.elapsed().as_secs_f64(),
            crate::report::evaluation_markdown(&evaluation)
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

    /// MILES B.5: per training instance its demonstration, collection and policy in its own
    /// run (as a pipeline makes them; one trained earlier is reused), the shared policy on
    /// their fused datasets merged (the robot given back meanwhile), then B.5's methods on
    /// every held-out instance, each written to that instance's run.
    async fn multi_demo(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let t0 = std::time::Instant::now();
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let (instances, lease) = self
            .train_sub_runs(
                &cfg.multi_demo.train_instances,
                &cfg.multi_demo.methods,
                lease,
            )
            .await?;
        drop(lease);
        let rep = self.rep.stage("train");
        let runs = cfg.multi_demo.train_instances.iter();
        let merged =
            multi_demo::merge_datasets(run, runs.map(|t| run.sibling(t)).collect(), &rep).await?;
        let shared = multi_demo::train_shared(cfg, run, &rep).await?;
        self.stage_done("train-shared");
        let leases = self.with_idle_robots(self.reacquire().await?).await;
        let pool = self.pool_services(&leases);
        let mut evaluations = vec![];
        for task in &cfg.multi_demo.eval_instances {
            let (ecfg, erun) = (multi_demo::eval_config(cfg, task), run.sibling(task));
            std::fs::create_dir_all(&erun.0)?;
            let rep = self.rep.stage("evaluate");
            evaluations.push(evaluate::evaluate(&ecfg, &erun, &pool, &rep).await?);
        }
        let markdown = multi_demo::markdown(&instances, merged, &shared, &evaluations);
        let out = serde_json::json!({
            "instances": instances,
            "merged": {"episodes": merged.0, "frames": merged.1},
            "shared": shared,
            "evaluations": evaluations,
            "markdown": markdown,
            "wall_s": t0.elapsed().as_secs_f64(),
        });
        crate::run_dir::write_json(&run.multi_demo().join("summary.json"), &out)?;
        Ok(out)
    }

    /// MILES B.6: per stage `<task>_s<n>` its demonstration, collection and policy in its own
    /// run (as a pipeline makes them; one trained earlier is reused), then the chain of the
    /// stage policies evaluated on the whole task in this job's run.
    async fn multi_stage(&self, lease: Lease) -> Result<serde_json::Value, JobError> {
        let t0 = std::time::Instant::now();
        let (cfg, run) = (&self.ctx.cfg, &self.ctx.run);
        let tasks: Vec<String> = (0..cfg.multi_stage.stages)
            .map(|n| format!("{}_s{n}", cfg.task))
            .collect();
        let (stages, lease) = self
            .train_sub_runs(&tasks, &cfg.multi_stage.methods, lease)
            .await?;
        let held = match lease {
            Some(l) => l,
            None => self.reacquire().await?,
        };
        let leases = self.with_idle_robots(held).await;
        let pool = self.pool_services(&leases);
        let mut ecfg = cfg.clone();
        ecfg.evaluation.methods = cfg.multi_stage.methods.clone();
        let evaluation = evaluate::evaluate(&ecfg, run, &pool, &self.rep.stage("evaluate")).await?;
        let markdown = format!(
            "{}\n{}",
            multi_demo::runs_markdown("stage", &stages),
            crate::report::evaluation_markdown(&evaluation)
        );
        Ok(serde_json::json!({
            "stages": stages,
            "evaluation": evaluation,
            "plot": run.evaluation("png"),
            "markdown": markdown,
            "wall_s": t0.elapsed().as_secs_f64(),
        }))
    }

    /// Each of `tasks` trained in a run of its own beside the job's, as a pipeline trains it
    /// (one trained earlier is reused), wanting `methods`; the lease comes back unless a sub-run
    /// took it (training gives the robot back).
    async fn train_sub_runs(
        &self,
        tasks: &[String],
        methods: &[String],
        lease: Lease,
    ) -> Result<(Vec<multi_demo::InstanceSummary>, Option<Lease>), JobError> {
        let mut lease = Some(lease);
        let mut trained = vec![];
        for task in tasks {
            let sub = self.ctx.run.sibling(task);
            let reused = multi_demo::is_trained(&sub);
            if reused {
                self.rep.log(format!("{task}: trained earlier, reused"));
            } else {
                let held = match lease.take() {
                    Some(l) => l,
                    None => self.reacquire().await?,
                };
                let cfg = multi_demo::sub_config(&self.ctx.cfg, task, methods);
                self.train_sub_run(&cfg, &sub, held).await?;
            }
            trained.push(instance_summary(task, &sub, reused)?);
        }
        Ok((trained, lease))
    }

    /// One sub-run (a training instance, a chain stage) as a pipeline trains it, without its
    /// evaluation: demonstration (unless an earlier attempt of this job recorded it),
    /// collection (resumed after a crash), training with the robot given back.
    async fn train_sub_run(
        &self,
        cfg: &JobConfig,
        run: &RunDir,
        lease: Lease,
    ) -> Result<(), JobError> {
        let demo_stage = format!("demo {}", cfg.task);
        let resume = self.done(&demo_stage);
        if !resume {
            let mut svc = self.services(&lease);
            demo::record_demo(cfg, run, &mut svc, &self.rep.stage("demo")).await?;
            self.stage_done(&demo_stage);
        }
        let leases = self.with_idle_robots(lease).await;
        let pool = self.pool_services(&leases);
        let rep = self.rep.stage("collect");
        collect::collect(cfg, run, &self.ctx.data_root, pool, &rep, resume).await?;
        drop(leases);
        train::train_policies(cfg, run, &self.rep.stage("train")).await?;
        self.stage_done(&format!("instance {}", cfg.task));
        Ok(())
    }
}

/// What the job reports of a training instance, read back from its run.
fn instance_summary(
    task: &str,
    run: &RunDir,
    reused: bool,
) -> Result<multi_demo::InstanceSummary, JobError> {
    let c: Option<collect::CollectionSummary> = crate::run_dir::read_json(&run.collection())?;
    Ok(multi_demo::InstanceSummary {
        task: task.into(),
        reused,
        r: c.as_ref().map(|c| c.outcome.r),
        demo_waypoints: c.as_ref().map(|c| c.waypoints),
        fused_episodes: c.as_ref().map(|c| c.fused_episodes),
    })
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
