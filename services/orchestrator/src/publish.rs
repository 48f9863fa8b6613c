//! The daemon's object store (`--store URL`). After every job that ends (succeeded or failed,
//! not cancelled), what it left is published there: every policy version of the local registry
//! the store lacks (a version's `policy.json` last: its commit), then the run's directory under
//! `runs/<run>/` (its datasets with each catalog last, so an episode is visible there only once
//! whole; its reports, plots and summaries). The local data directory stays the working copy;
//! a perception service elsewhere loads policies from the store (`miles-perception
//! --registry`), and anything else reads the runs with any S3/GCS/Azure client.

use std::path::Path;

use miles_store::StoreError;
use miles_store::remote::{Remote, local_policy_versions};
use serde::Serialize;

use crate::run_dir::RunDir;

/// What one publication put in the store.
#[derive(Debug, Clone, Serialize)]
pub struct Published {
    pub store: String,
    pub run_files: usize,
    pub policy_versions: Vec<(String, u32)>,
}

/// Publishes the policy versions the store lacks, then the run's directory.
pub async fn publish(
    store: &Remote,
    run: &RunDir,
    policies: &Path,
) -> Result<Published, StoreError> {
    let mut pushed = Vec::new();
    for (name, versions) in local_policy_versions(policies) {
        let there = store.policy_versions(&name).await?;
        for v in versions.into_iter().filter(|v| !there.contains(v)) {
            store.push_policy(policies, &name, v).await?;
            pushed.push((name.clone(), v));
        }
    }
    let name = run
        .0
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let run_files = if run.0.is_dir() {
        store.push_dir(&run.0, &format!("runs/{name}")).await?
    } else {
        0
    };
    Ok(Published {
        store: store.url().to_string(),
        run_files,
        policy_versions: pushed,
    })
}
