//! MILES Algorithm 7: the MILES policy trained on the fused dataset and, when the evaluation
//! wants it, the BC baseline on the demonstration alone — both by the trainer (its executor).

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Reporter;
use crate::run_dir::{RunDir, has_episodes, write_json};
use crate::training::{RegisteredPolicy, Training, run_trainer};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub policies: Vec<RegisteredPolicy>,
    pub wall_s: f64,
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
            run,
            Training {
                subcommand: "train",
                args: &cfg.train_args,
                dataset: &run.dataset(),
                work_dir: Some(&run.checkpoints().join(&miles)),
                name: &miles,
            },
            rep,
        )
        .await?,
    );
    if cfg.wants("bc-demo") || cfg.wants("bc-demo+align+search") {
        let bc = cfg.bc_policy();
        policies.push(
            run_trainer(
                cfg,
                run,
                Training {
                    subcommand: "train",
                    args: &cfg.baseline_train_args,
                    dataset: &run.demo(),
                    work_dir: Some(&run.checkpoints().join(&bc)),
                    name: &bc,
                },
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
