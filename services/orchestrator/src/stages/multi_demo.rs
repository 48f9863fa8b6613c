//! MILES B.5 over object instances: each training instance is a run of its own (its
//! demonstration, collection and policy, exactly as a pipeline makes them), the shared policy
//! trains on their fused datasets merged, and every held-out instance is evaluated by B.5's
//! methods choosing among the training instances. The job sequencing these is
//! `Job::multi_demo` (jobs.rs); this module holds its steps, and the sub-run helpers that
//! `Job::multi_stage` (MILES B.6: a run per stage) shares.

use serde::Serialize;

use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::report::{EvaluationReport, evaluation_markdown};
use crate::run_dir::RunDir;
use crate::training::{RegisteredPolicy, Training, run_trainer};

/// A training instance's (or a chain stage's) own configuration: the job's, on its task,
/// wanting the job's methods only (none of them trains a demo-only baseline).
pub fn sub_config(cfg: &JobConfig, task: &str, methods: &[String]) -> JobConfig {
    let mut c = cfg.clone();
    c.task = task.into();
    c.evaluation.methods = methods.to_vec();
    c
}

/// An instance trained earlier (by this job or by its own pipeline): its policy is reused.
pub fn is_trained(run: &RunDir) -> bool {
    run.training().is_file()
}

/// The shared policy's name: one per family (the job's task).
pub fn shared_policy(cfg: &JobConfig) -> String {
    format!("{}-shared-miles", cfg.task)
}

/// The training instances' fused datasets, appended in order into `<run>/multi-demo/dataset`
/// (made afresh: a merge cut off by a crash is redone whole). Returns (episodes, frames).
pub async fn merge_datasets(
    run: &RunDir,
    instances: Vec<RunDir>,
    rep: &Reporter,
) -> Result<(usize, u64), JobError> {
    let into = run.multi_demo_dataset();
    rep.log(format!(
        "merging {} fused datasets into {}",
        instances.len(),
        into.display()
    ));
    let rep = rep.clone();
    tokio::task::spawn_blocking(move || {
        if into.exists() {
            std::fs::remove_dir_all(&into)?;
        }
        let mut out = miles_store::DatasetStore::open(&into)?;
        for (i, r) in instances.iter().enumerate() {
            let n = out.append_from(&miles_store::DatasetStore::open_read_only(r.dataset())?)?;
            rep.emit(
                "merged",
                format!("{}: {n} episodes", r.0.display()),
                (i + 1, instances.len()),
                serde_json::Value::Null,
            );
        }
        Ok((out.episodes().len(), out.total_frames()))
    })
    .await
    .map_err(JobError::failed)?
}

/// MILES Algorithm 7 on the merged dataset: the one policy B.5's `miles-shared-nearest` runs
/// on every held-out instance.
pub async fn train_shared(
    cfg: &JobConfig,
    run: &RunDir,
    rep: &Reporter,
) -> Result<RegisteredPolicy, JobError> {
    let name = shared_policy(cfg);
    let args = match cfg.multi_demo.shared_train_args.is_empty() {
        true => &cfg.train_args,
        false => &cfg.multi_demo.shared_train_args,
    };
    run_trainer(
        cfg,
        run,
        Training {
            subcommand: "train",
            args,
            dataset: &run.multi_demo_dataset(),
            work_dir: Some(&run.multi_demo().join("checkpoints").join(&name)),
            name: &name,
        },
        rep,
    )
    .await
}

/// A held-out instance's evaluation: B.5's methods choosing among the training instances, the
/// shared policy, B.1's colour gate across instances.
pub fn eval_config(cfg: &JobConfig, task: &str) -> JobConfig {
    let mut c = sub_config(cfg, task, &cfg.multi_demo.methods);
    c.evaluation.nearest_among = cfg.multi_demo.train_instances.clone();
    c.evaluation.policy = Some(shared_policy(cfg));
    c.evaluation.start.reach.estimate.colour_tolerance = cfg.multi_demo.colour_tolerance;
    c
}

/// One training instance (or chain stage) as the job leaves it.
#[derive(Debug, Clone, Serialize)]
pub struct InstanceSummary {
    pub task: String,
    /// Trained by an earlier job and reused as it was.
    pub reused: bool,
    pub r: Option<usize>,
    pub demo_waypoints: Option<usize>,
    pub fused_episodes: Option<usize>,
}

/// The sub-runs a job trained (or reused), one row each: what `what` is, its waypoints and R.
pub fn runs_markdown(what: &str, runs: &[InstanceSummary]) -> String {
    let mut s =
        format!("| {what} | demo waypoints | R | fused episodes | |\n|---|---|---|---|---|\n");
    let or_dash = |v: Option<usize>| v.map_or("—".into(), |v| v.to_string());
    for i in runs {
        s += &format!(
            "| {} | {} | {} | {} | {} |\n",
            i.task,
            or_dash(i.demo_waypoints),
            or_dash(i.r),
            or_dash(i.fused_episodes),
            if i.reused { "reused" } else { "trained" }
        );
    }
    s
}

/// The job's report: the instances, the merged dataset, then each held-out instance's table.
pub fn markdown(
    instances: &[InstanceSummary],
    merged: (usize, u64),
    shared: &RegisteredPolicy,
    evaluations: &[EvaluationReport],
) -> String {
    let mut s = runs_markdown("training instance", instances);
    s += &format!(
        "\nshared policy `{}` v{} on {} episodes / {} frames ({:.0} s)\n",
        shared.name, shared.version, merged.0, merged.1, shared.wall_s
    );
    for e in evaluations {
        s += &format!("\n{}", evaluation_markdown(e));
    }
    s
}
