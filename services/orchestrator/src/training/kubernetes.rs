//! The Kubernetes executor: each training run is a `batch/v1` Job on a cluster, its pod running
//! `miles-trainer <subcommand> --store URL` on the GPUs it asks for. The pod shares no disk
//! with the daemon, so everything goes through the object store:
//!
//! 1. **upload the dataset**: the run's dataset to `runs/<run>/<dataset>` (catalog last);
//! 2. **submit the Job**: dataset and checkpoint keys, the store's credentials from a Secret;
//!    a Job of the same name that is still running is adopted (the daemon restarted while it
//!    trained), a finished one replaced;
//! 3. **follow it**: each pod's log streamed and its JSON progress turned into job events; a
//!    pod that is lost is replaced by Kubernetes (`backoff_limit`) and the new one resumes from
//!    the last epoch's checkpoint in the store; the Job's `Complete` / `Failed` condition ends
//!    the run;
//! 4. **fetch the policy**: the version the trainer published, into the local models directory
//!    (a perception service with `--registry` reads it from the store itself).
//!
//! Dropping the future (`CancelJob`) deletes the Job and its pods.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::{AsyncBufReadExt, TryStreamExt};
use k8s_openapi::api::batch::v1::Job;
use k8s_openapi::api::core::v1::Pod;
use kube::Client;
use kube::api::{Api, DeleteParams, ListParams, LogParams, PostParams};
use miles_store::remote::Remote;

use super::{Training, progress_line};
use crate::config::KubernetesExecutor;
use crate::error::JobError;
use crate::events::Reporter;
use crate::run_dir::RunDir;

/// The trainer's container in the pod (the one whose log is followed).
const CONTAINER: &str = "trainer";

/// Trains on a cluster through its API server.
pub struct KubeTrainer {
    jobs: Api<Job>,
    pods: Api<Pod>,
    exec: KubernetesExecutor,
    store: Remote,
    models: PathBuf,
}

/// Where a training run's inputs and checkpoints live in the store.
#[derive(Debug, Clone, PartialEq)]
struct StoreKeys {
    run: String,
    dataset: String,
    work_dir: Option<String>,
}

impl StoreKeys {
    /// `runs/<run>/<path inside the run>`, the layout `--store` publishes runs in.
    fn of(run: &RunDir, t: &Training<'_>) -> Result<Self, JobError> {
        let name = run
            .0
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let key = |p: &Path| -> Result<String, JobError> {
            let rel = p.strip_prefix(&run.0).map_err(|_| {
                JobError::Failed(format!(
                    "{} is not inside the run {}",
                    p.display(),
                    run.0.display()
                ))
            })?;
            Ok(format!("runs/{name}/{}", rel.to_string_lossy()))
        };
        Ok(Self {
            dataset: key(t.dataset)?,
            work_dir: t.work_dir.map(key).transpose()?,
            run: name,
        })
    }
}

impl KubeTrainer {
    /// The cluster of the daemon's kubeconfig, or of its pod's service account.
    pub async fn connect(exec: &KubernetesExecutor, models: &Path) -> Result<Self, JobError> {
        let client = Client::try_default().await.map_err(|e| {
            JobError::Precondition(format!(
                "train_executor is kubernetes but no cluster is configured (kubeconfig or in-cluster service account): {e}"
            ))
        })?;
        Self::new(client, exec, models)
    }

    /// Trains through `client`; the new versions land in `models`.
    pub fn new(client: Client, exec: &KubernetesExecutor, models: &Path) -> Result<Self, JobError> {
        if exec.store.is_empty() {
            return Err(JobError::Precondition(
                "train_executor kubernetes needs an object store the pod can reach: miles-orchestrator --store URL (or train_executor.store)".into(),
            ));
        }
        let store = Remote::open(&exec.store)?;
        Ok(Self::with_store(client, exec, models, store))
    }

    /// As [`KubeTrainer::new`], with the store already open (its options given, not read from
    /// the environment).
    pub fn with_store(
        client: Client,
        exec: &KubernetesExecutor,
        models: &Path,
        store: Remote,
    ) -> Self {
        let (jobs, pods) = if exec.namespace.is_empty() {
            (
                Api::default_namespaced(client.clone()),
                Api::default_namespaced(client),
            )
        } else {
            (
                Api::namespaced(client.clone(), &exec.namespace),
                Api::namespaced(client, &exec.namespace),
            )
        };
        Self {
            jobs,
            pods,
            exec: exec.clone(),
            store,
            models: models.into(),
        }
    }

    /// One training run as a Job; the version the trainer registered.
    pub async fn train(
        &self,
        run: &RunDir,
        t: Training<'_>,
        rep: &Reporter,
    ) -> Result<u32, JobError> {
        let keys = StoreKeys::of(run, &t)?;
        self.upload_dataset(t.dataset, &keys.dataset, rep).await?;
        let manifest = job_manifest(&self.exec, self.store.url(), &t, &keys)?;
        let uid = self.submit(manifest.clone(), rep).await?;
        let name = manifest.metadata.name.unwrap_or_default();
        let mut on_cancel = DeleteOnDrop {
            jobs: Some(self.jobs.clone()),
            name: name.clone(),
        };
        let followed = self.follow(&name, &uid, t.name, rep).await;
        on_cancel.disarm();
        let version = followed?;
        self.fetch_policy(t.name, version).await?;
        Ok(version)
    }

    /// Step 1: the dataset where the pod can read it.
    async fn upload_dataset(
        &self,
        dataset: &Path,
        key: &str,
        rep: &Reporter,
    ) -> Result<(), JobError> {
        let files = self.store.push_dir(dataset, key).await?;
        rep.emit(
            "uploaded",
            format!(
                "dataset uploaded to {}/{key} ({files} files)",
                self.store.url()
            ),
            (0, 0),
            serde_json::json!({"store": self.store.url(), "key": key, "files": files}),
        );
        Ok(())
    }

    /// Step 2: the Job created (or a running one of the same name adopted); its uid.
    async fn submit(&self, job: Job, rep: &Reporter) -> Result<String, JobError> {
        let name = job.metadata.name.clone().unwrap_or_default();
        let created = match self.jobs.create(&PostParams::default(), &job).await {
            Err(kube::Error::Api(s)) if s.is_already_exists() || s.code == 409 => {
                let old = self.jobs.get(&name).await?;
                if job_outcome(&old).is_none() {
                    rep.emit(
                        "adopted",
                        format!("Job {name} is still running (the daemon restarted while it trained): following it"),
                        (0, 0),
                        serde_json::json!({"job": name}),
                    );
                    return Ok(old.metadata.uid.unwrap_or_default());
                }
                // A finished Job of an earlier attempt holds the name: replaced.
                self.jobs.delete(&name, &DeleteParams::background()).await?;
                self.wait_deleted(&name).await?;
                self.jobs.create(&PostParams::default(), &job).await?
            }
            other => other?,
        };
        rep.emit(
            "submitted",
            format!(
                "submitted Job {name} ({} × nvidia.com/gpu, image {})",
                self.exec.gpus, self.exec.image
            ),
            (0, 0),
            serde_json::json!({"job": name, "image": self.exec.image, "gpus": self.exec.gpus}),
        );
        Ok(created.metadata.uid.unwrap_or_default())
    }

    async fn wait_deleted(&self, name: &str) -> Result<(), JobError> {
        for _ in 0..600 {
            if self.jobs.get_opt(name).await?.is_none() {
                return Ok(());
            }
            tokio::time::sleep(self.poll()).await;
        }
        Err(JobError::Failed(format!(
            "the finished Job {name} was not deleted in time; delete it and retry"
        )))
    }

    fn poll(&self) -> Duration {
        Duration::from_millis(self.exec.poll_ms.max(1))
    }

    /// Step 3: every pod's log until the Job has an outcome; the version the trainer reported.
    async fn follow(
        &self,
        name: &str,
        uid: &str,
        policy: &str,
        rep: &Reporter,
    ) -> Result<u32, JobError> {
        let mut logs = PodLogs::default();
        loop {
            self.read_pods(name, uid, policy, &mut logs, rep).await?;
            let job = self.jobs.get(name).await?;
            match job_outcome(&job) {
                Some(Ok(())) => {
                    // The last lines of a pod that ended since it was last read.
                    self.read_pods(name, uid, policy, &mut logs, rep).await?;
                    return logs.version.ok_or_else(|| {
                        JobError::Failed(format!(
                            "Job {name} completed but its trainer reported no version"
                        ))
                    });
                }
                Some(Err(why)) => {
                    return Err(JobError::Failed(format!(
                        "training Job {name} failed: {why}"
                    )));
                }
                None => tokio::time::sleep(self.poll()).await,
            }
        }
    }

    /// Streams what each of the Job's started pods logged since it was last read, oldest pod
    /// first; a pod after the first is a replacement, resuming from the checkpoint.
    async fn read_pods(
        &self,
        name: &str,
        uid: &str,
        policy: &str,
        logs: &mut PodLogs,
        rep: &Reporter,
    ) -> Result<(), JobError> {
        for pod in self.job_pods(name, uid).await? {
            let pod_name = pod.metadata.name.clone().unwrap_or_default();
            let pod_uid = pod.metadata.uid.clone().unwrap_or_default();
            let phase = pod
                .status
                .as_ref()
                .and_then(|s| s.phase.clone())
                .unwrap_or_default();
            let ended = phase == "Succeeded" || phase == "Failed";
            if logs.done.contains(&pod_uid) || !(ended || phase == "Running") {
                continue;
            }
            if !logs.read.contains_key(&pod_uid) {
                announce_pod(&pod, logs.read.is_empty(), rep);
                logs.read.insert(pod_uid.clone(), 0);
            }
            let skip = logs.read[&pod_uid];
            let n = self
                .stream_log(&pod_name, skip, policy, &mut logs.version, rep)
                .await;
            logs.read.insert(pod_uid.clone(), n);
            if ended {
                if phase == "Failed" {
                    let why = termination(&pod);
                    rep.emit(
                        "pod_failed",
                        format!("trainer pod {pod_name} failed: {why}"),
                        (0, 0),
                        serde_json::json!({"pod": pod_name, "reason": why}),
                    );
                }
                logs.done.insert(pod_uid);
            }
        }
        Ok(())
    }

    /// The Job's pods (its `job-name` label, owned by this Job's uid: not a predecessor's of
    /// the same name), oldest first.
    async fn job_pods(&self, name: &str, uid: &str) -> Result<Vec<Pod>, JobError> {
        let lp = ListParams::default().labels(&format!("job-name={name}"));
        let mut pods: Vec<Pod> = self
            .pods
            .list(&lp)
            .await?
            .items
            .into_iter()
            .filter(|p| {
                p.metadata
                    .owner_references
                    .iter()
                    .flatten()
                    .any(|o| o.uid == uid)
            })
            .collect();
        pods.sort_by(|a, b| {
            (&a.metadata.creation_timestamp, &a.metadata.name)
                .cmp(&(&b.metadata.creation_timestamp, &b.metadata.name))
        });
        Ok(pods)
    }

    /// Follows one pod's log to its end, the first `skip` lines already seen; the number of
    /// lines it has now. A broken stream is not the job's end: the next look reads on.
    async fn stream_log(
        &self,
        pod: &str,
        skip: usize,
        policy: &str,
        version: &mut Option<u32>,
        rep: &Reporter,
    ) -> usize {
        let lp = LogParams {
            container: Some(CONTAINER.into()),
            follow: true,
            ..LogParams::default()
        };
        let mut n = 0;
        let mut lines = match self.pods.log_stream(pod, &lp).await {
            Ok(r) => r.lines(),
            Err(e) => {
                tracing::warn!("log of {pod}: {e}");
                return skip;
            }
        };
        loop {
            match lines.try_next().await {
                Ok(Some(line)) => {
                    n += 1;
                    if n > skip
                        && let Some(v) = progress_line(policy, &line, rep)
                    {
                        *version = Some(v);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("log of {pod} broke off: {e}");
                    break;
                }
            }
        }
        n.max(skip)
    }

    /// Step 4: the reported version from the store into the local registry.
    async fn fetch_policy(&self, policy: &str, version: u32) -> Result<(), JobError> {
        let policies = self.models.join("policies");
        self.store.pull_policy(&policies, policy).await?;
        if !policies
            .join(policy)
            .join(version.to_string())
            .join(miles_store::remote::POLICY_COMMIT)
            .is_file()
        {
            return Err(JobError::Failed(format!(
                "the trainer reported {policy} v{version}, but {} holds no such version",
                self.store.url()
            )));
        }
        Ok(())
    }
}

/// What has been read of a Job's pods' logs.
#[derive(Default)]
struct PodLogs {
    /// Lines read per pod uid.
    read: HashMap<String, usize>,
    /// Pods that ended and were read to their end.
    done: HashSet<String>,
    version: Option<u32>,
}

fn announce_pod(pod: &Pod, first: bool, rep: &Reporter) {
    let name = pod.metadata.name.clone().unwrap_or_default();
    let node = pod
        .spec
        .as_ref()
        .and_then(|s| s.node_name.clone())
        .unwrap_or_default();
    let detail = serde_json::json!({"pod": name, "node": node});
    if first {
        rep.emit(
            "pod",
            format!("trainer pod {name} started on {node}"),
            (0, 0),
            detail,
        );
    } else {
        rep.emit(
            "resumed",
            format!("trainer pod {name} replaces a lost one; it resumes from the last checkpoint"),
            (0, 0),
            detail,
        );
    }
}

/// Why a pod's trainer container ended (`OOMKilled`, `Error: exit code 1`, …).
fn termination(pod: &Pod) -> String {
    pod.status
        .as_ref()
        .and_then(|s| s.container_statuses.as_ref())
        .and_then(|cs| cs.iter().find(|c| c.name == CONTAINER))
        .and_then(|c| c.state.as_ref()?.terminated.as_ref())
        .map(|t| {
            format!(
                "{} (exit code {})",
                t.reason.clone().unwrap_or_default(),
                t.exit_code
            )
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The Job's outcome, once it has one: its `Complete` or `Failed` condition.
fn job_outcome(job: &Job) -> Option<Result<(), String>> {
    let status = job.status.as_ref()?;
    for c in status.conditions.iter().flatten() {
        if c.status != "True" {
            continue;
        }
        match c.type_.as_str() {
            "Complete" => return Some(Ok(())),
            "Failed" => {
                return Some(Err(format!(
                    "{}: {}",
                    c.reason.clone().unwrap_or_default(),
                    c.message.clone().unwrap_or_default()
                )));
            }
            _ => {}
        }
    }
    None
}

/// A Job name from the run and the policy: DNS-1123 (lowercase alphanumerics and '-', at most
/// 63 characters), the same on every attempt so that a restarted daemon finds its Job.
fn job_name(run: &str, policy: &str) -> String {
    let raw = format!("miles-train-{run}-{policy}").to_lowercase();
    let mut name: String = raw
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    name.truncate(63);
    name.trim_matches('-').to_string()
}

/// The Job a training run on `run` submits (`miles-orchestrator train-job` prints it).
pub fn job_for(
    exec: &KubernetesExecutor,
    store: &str,
    run: &RunDir,
    t: Training<'_>,
) -> Result<Job, JobError> {
    job_manifest(exec, store, &t, &StoreKeys::of(run, &t)?)
}

/// The Job: one pod (restarted up to `backoff_limit` times), the trainer's arguments with
/// the store's keys, the GPUs, the store's credentials from a Secret.
fn job_manifest(
    exec: &KubernetesExecutor,
    store: &str,
    t: &Training<'_>,
    keys: &StoreKeys,
) -> Result<Job, JobError> {
    let name = job_name(&keys.run, t.name);
    let mut args: Vec<String> = vec![
        t.subcommand.into(),
        "--store".into(),
        store.into(),
        "--dataset".into(),
        keys.dataset.clone(),
        "--name".into(),
        t.name.into(),
    ];
    if let Some(w) = &keys.work_dir {
        args.extend(["--work-dir".into(), w.clone()]);
    }
    args.push("--json".into());
    args.extend(t.args.iter().cloned());
    let mut limits = serde_json::Map::new();
    let mut requests = serde_json::Map::new();
    if exec.gpus > 0 {
        limits.insert("nvidia.com/gpu".into(), exec.gpus.to_string().into());
    }
    if !exec.cpu.is_empty() {
        requests.insert("cpu".into(), exec.cpu.clone().into());
    }
    if !exec.memory.is_empty() {
        requests.insert("memory".into(), exec.memory.clone().into());
        limits.insert("memory".into(), exec.memory.clone().into());
    }
    let mut container = serde_json::json!({
        "name": CONTAINER,
        "image": exec.image,
        "command": ["miles-trainer"],
        "args": args,
        "env": [{"name": "MILES_LOG_FORMAT", "value": "json"}],
        "resources": {"limits": limits, "requests": requests},
    });
    if !exec.secret.is_empty() {
        container["envFrom"] =
            serde_json::json!([{"secretRef": {"name": exec.secret, "optional": true}}]);
    }
    let mut pod_spec = serde_json::json!({
        "restartPolicy": "Never",
        "containers": [container],
    });
    if !exec.service_account.is_empty() {
        pod_spec["serviceAccountName"] = exec.service_account.clone().into();
    }
    if !exec.node_selector.is_empty() {
        pod_spec["nodeSelector"] = serde_json::to_value(&exec.node_selector)?;
    }
    let labels = serde_json::json!({
        "app.kubernetes.io/name": "miles-trainer",
        "app.kubernetes.io/managed-by": "miles-orchestrator",
    });
    let job = serde_json::json!({
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": {
            "name": name,
            "labels": labels,
            "annotations": {"miles.dev/run": keys.run, "miles.dev/policy": t.name},
        },
        "spec": {
            "backoffLimit": exec.backoff_limit,
            "ttlSecondsAfterFinished": exec.ttl_seconds_after_finished,
            "template": {"metadata": {"labels": labels}, "spec": pod_spec},
        },
    });
    Ok(serde_json::from_value(job)?)
}

/// Deletes the Job (and, in the background, its pods) when the run is dropped before the Job
/// ended: the job was cancelled.
struct DeleteOnDrop {
    jobs: Option<Api<Job>>,
    name: String,
}

impl DeleteOnDrop {
    fn disarm(&mut self) {
        self.jobs = None;
    }
}

impl Drop for DeleteOnDrop {
    fn drop(&mut self) {
        let (Some(jobs), Ok(rt)) = (self.jobs.take(), tokio::runtime::Handle::try_current()) else {
            return;
        };
        let name = std::mem::take(&mut self.name);
        rt.spawn(async move {
            match jobs.delete(&name, &DeleteParams::background()).await {
                Ok(_) => tracing::info!("cancelled: deleted training Job {name}"),
                Err(e) => tracing::warn!("cancelled, but training Job {name} not deleted: {e}"),
            }
        });
    }
}

#[cfg(test)]
mod tests;
