//! The executor against kube's mock service: a fake API server answering, in-process, the
//! requests the executor makes (each recorded), and a real object store on the file system.

use std::sync::{Arc, Mutex};

use http::{Method, Request, Response, StatusCode};
use kube::client::Body;
use miles::progress::TrainingProgress;
use serde_json::{Value, json};
use tower_test::mock;

use super::*;
use crate::config::KubernetesExecutor;
use crate::events::{Event, Reporter};

const NS: &str = "robots";
const POLICY: &str = "usb_insertion-miles";

/// A pod as the fake cluster lists it, with the log its trainer wrote.
#[derive(Clone)]
struct FakePod {
    name: &'static str,
    owner: &'static str,
    phase: &'static str,
    log: String,
}

/// The cluster's state and every request it got (method, path and query, body).
#[derive(Default)]
struct Cluster {
    /// Set: the first create answers 409 and the Job that holds the name is this one.
    existing: Option<Value>,
    job: Option<Value>,
    pods: Vec<FakePod>,
    /// Job reads before it reports this condition (`Complete` / `Failed`); never if `None`.
    outcome_after: Option<(usize, &'static str)>,
    job_reads: usize,
    requests: Vec<(Method, String, Value)>,
}

fn progress(p: TrainingProgress) -> String {
    serde_json::to_string(&p).unwrap()
}

fn epoch(e: usize) -> String {
    progress(TrainingProgress::Epoch {
        epoch: e,
        epochs: 2,
        train_loss: 0.5 / e as f64,
        validation_loss: Some(0.6),
        frames_per_s: 900.0,
        eta_s: 1.0,
    })
}

fn pod_json(p: &FakePod) -> Value {
    let mut status = json!({"phase": p.phase});
    if p.phase == "Failed" {
        status["containerStatuses"] = json!([{
            "name": "trainer", "image": "miles:latest", "imageID": "", "ready": false,
            "restartCount": 0,
            "state": {"terminated": {"exitCode": 137, "reason": "OOMKilled"}},
        }]);
    }
    json!({
        "apiVersion": "v1", "kind": "Pod",
        "metadata": {
            "name": p.name, "namespace": NS, "uid": format!("uid-{}", p.name),
            "creationTimestamp": format!("2026-12-21T10:00:0{}Z", p.name.len() % 10),
            "labels": {"job-name": "x"},
            "ownerReferences": [{"apiVersion": "batch/v1", "kind": "Job", "name": "x", "uid": p.owner}],
        },
        "spec": {"containers": [{"name": "trainer"}], "nodeName": "gpu-node-1"},
        "status": status,
    })
}

fn status(code: u16, reason: &str) -> String {
    json!({"apiVersion": "v1", "kind": "Status", "status": "Failure", "code": code, "reason": reason, "message": reason}).to_string()
}

impl Cluster {
    fn answer(&mut self, method: &Method, path: &str, body: &Value) -> (StatusCode, String) {
        let jobs = format!("/apis/batch/v1/namespaces/{NS}/jobs");
        let pods = format!("/api/v1/namespaces/{NS}/pods");
        let (route, _query) = path.split_once('?').unwrap_or((path, ""));
        match (method.clone(), route) {
            (Method::POST, r) if r == jobs => {
                if let Some(old) = self.existing.take() {
                    self.job = Some(old);
                    return (StatusCode::CONFLICT, status(409, "AlreadyExists"));
                }
                let mut job = body.clone();
                job["metadata"]["uid"] = "job-uid-1".into();
                job["metadata"]["namespace"] = NS.into();
                self.job = Some(job.clone());
                (StatusCode::CREATED, job.to_string())
            }
            (Method::GET, r) if r.starts_with(&jobs) => {
                let Some(mut job) = self.job.clone() else {
                    return (StatusCode::NOT_FOUND, status(404, "NotFound"));
                };
                self.job_reads += 1;
                job["status"] = json!({"active": 1});
                if let Some((after, kind)) = self.outcome_after
                    && self.job_reads > after
                {
                    job["status"] = json!({"conditions": [{
                        "type": kind, "status": "True",
                        "reason": if kind == "Failed" { "BackoffLimitExceeded" } else { "" },
                        "message": if kind == "Failed" { "Job has reached the specified backoff limit" } else { "" },
                    }]});
                }
                (StatusCode::OK, job.to_string())
            }
            (Method::DELETE, r) if r.starts_with(&jobs) => (
                StatusCode::OK,
                json!({"apiVersion": "v1", "kind": "Status", "status": "Success"}).to_string(),
            ),
            (Method::GET, r) if r == pods => {
                let items: Vec<Value> = self.pods.iter().map(pod_json).collect();
                (
                    StatusCode::OK,
                    json!({"apiVersion": "v1", "kind": "PodList", "metadata": {}, "items": items})
                        .to_string(),
                )
            }
            (Method::GET, r) if r.starts_with(&pods) && r.ends_with("/log") => {
                let name = r.trim_end_matches("/log").rsplit('/').next().unwrap();
                let pod = self.pods.iter().find(|p| p.name == name).unwrap();
                (StatusCode::OK, pod.log.clone())
            }
            _ => (StatusCode::NOT_FOUND, status(404, "NotFound")),
        }
    }
}

/// Answers every request the client makes from `cluster`, recording it.
fn serve(cluster: Arc<Mutex<Cluster>>) -> kube::Client {
    let (service, handle) = mock::pair::<Request<Body>, Response<Body>>();
    tokio::spawn(async move {
        let mut handle = std::pin::pin!(handle);
        while let Some((req, send)) = handle.next_request().await {
            let (parts, body) = req.into_parts();
            let bytes = body.collect_bytes().await.unwrap();
            let body: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
            let path = parts.uri.path_and_query().unwrap().to_string();
            let (code, text) = {
                let mut c = cluster.lock().unwrap();
                c.requests
                    .push((parts.method.clone(), path.clone(), body.clone()));
                c.answer(&parts.method, &path, &body)
            };
            send.send_response(
                Response::builder()
                    .status(code)
                    .body(Body::from(text.into_bytes()))
                    .unwrap(),
            );
        }
    });
    kube::Client::new(service, NS)
}

/// A run with a (small, opaque) dataset, a file store, and the executor's settings.
struct Fixture {
    _dir: tempdir::Scratch,
    run: RunDir,
    dataset: PathBuf,
    checkpoints: PathBuf,
    args: Vec<String>,
    store_url: String,
    models: PathBuf,
}

mod tempdir {
    /// A directory removed when the test ends.
    pub struct Scratch(pub std::path::PathBuf);
    impl Scratch {
        pub fn new(tag: &str) -> Self {
            let p = std::env::temp_dir().join(format!(
                "miles-kube-{tag}-{}-{:?}",
                std::process::id(),
                std::thread::current().id()
            ));
            let _ = std::fs::remove_dir_all(&p);
            std::fs::create_dir_all(&p).unwrap();
            Self(p)
        }
    }
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

impl Fixture {
    fn new(tag: &str) -> Self {
        let dir = tempdir::Scratch::new(tag);
        let run = RunDir(dir.0.join("data/runs/run-7"));
        for (rel, text) in [
            ("dataset/meta/info.json", "{}"),
            ("dataset/data/chunk-000/file-000.parquet", "rows"),
            (
                "dataset/meta/episodes/chunk-000/file-000.parquet",
                "catalog",
            ),
        ] {
            let p = run.0.join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
        }
        let store = dir.0.join("store");
        std::fs::create_dir_all(&store).unwrap();
        let models = dir.0.join("models");
        Self {
            store_url: format!("file://{}", store.display()),
            dataset: run.dataset(),
            checkpoints: run.checkpoints().join(POLICY),
            args: ["--epochs", "2"].map(String::from).to_vec(),
            run,
            models,
            _dir: dir,
        }
    }

    /// A training run of `POLICY` on the run's dataset (with its checkpoints if `resumable`).
    fn training<'a>(&'a self, subcommand: &'a str, resumable: bool) -> Training<'a> {
        Training {
            subcommand,
            args: &self.args,
            dataset: &self.dataset,
            work_dir: resumable.then_some(self.checkpoints.as_path()),
            name: POLICY,
        }
    }

    fn exec(&self) -> KubernetesExecutor {
        KubernetesExecutor {
            namespace: NS.into(),
            store: self.store_url.clone(),
            poll_ms: 5,
            ..KubernetesExecutor::default()
        }
    }

    /// What the trainer's pod publishes when it finishes: version `v` in the store's registry.
    fn trainer_published(&self, v: u32) {
        let root = self.store_url.trim_start_matches("file://");
        let dir = Path::new(root).join(format!("policies/{POLICY}/{v}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("policy.onnx"), b"onnx").unwrap();
        std::fs::write(dir.join("policy.json"), b"{}").unwrap();
    }
}

fn recorder() -> (Reporter, Arc<Mutex<Vec<Event>>>) {
    let events = Arc::new(Mutex::new(Vec::new()));
    let sink = events.clone();
    (Reporter::new(move |e| sink.lock().unwrap().push(e)), events)
}

/// The trainer's last progress line: version `v` registered.
fn finished(v: u32) -> String {
    progress(TrainingProgress::Finished {
        version: v,
        dir: format!("/tmp/miles-trainer/models/policies/{POLICY}/{v}").into(),
    })
}

#[tokio::test]
async fn a_run_submits_a_gpu_job_follows_a_replacement_pod_and_fetches_the_version() {
    let f = Fixture::new("replaced");
    f.trainer_published(3);
    let finished = finished(3);
    let cluster = Arc::new(Mutex::new(Cluster {
        pods: vec![
            FakePod {
                name: "pod-a",
                owner: "job-uid-1",
                phase: "Failed",
                log: format!("{}\nnot json\n", epoch(1)),
            },
            // A pod of an earlier Job of the same name: not this Job's.
            FakePod {
                name: "stale",
                owner: "job-uid-0",
                phase: "Succeeded",
                log: epoch(9),
            },
            FakePod {
                name: "pod-bb",
                owner: "job-uid-1",
                phase: "Succeeded",
                log: format!("{}\n{finished}\n", epoch(2)),
            },
        ],
        outcome_after: Some((1, "Complete")),
        ..Cluster::default()
    }));
    let client = serve(cluster.clone());
    let trainer = KubeTrainer::new(client, &f.exec(), &f.models).unwrap();
    let (rep, events) = recorder();
    let t = f.training("train", true);
    let version = trainer.train(&f.run, t, &rep).await.unwrap();
    assert_eq!(version, 3);
    assert!(
        f.models
            .join(format!("policies/{POLICY}/3/policy.json"))
            .is_file(),
        "the version is in the local registry"
    );

    // The Job it submitted.
    let c = cluster.lock().unwrap();
    let (_, path, job) = c
        .requests
        .iter()
        .find(|(m, _, _)| m == Method::POST)
        .expect("a Job was created");
    assert_eq!(path, &format!("/apis/batch/v1/namespaces/{NS}/jobs?"));
    assert_eq!(
        job["metadata"]["name"],
        "miles-train-run-7-usb-insertion-miles"
    );
    assert_eq!(job["spec"]["backoffLimit"], 3);
    let pod = &job["spec"]["template"]["spec"];
    assert_eq!(pod["restartPolicy"], "Never");
    let container = &pod["containers"][0];
    assert_eq!(container["image"], "miles:latest");
    assert_eq!(container["resources"]["limits"]["nvidia.com/gpu"], "1");
    assert_eq!(container["envFrom"][0]["secretRef"]["name"], "miles-store");
    let args: Vec<&str> = container["args"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert_eq!(
        args,
        [
            "train",
            "--store",
            f.store_url.as_str(),
            "--dataset",
            "runs/run-7/dataset",
            "--name",
            POLICY,
            "--work-dir",
            "runs/run-7/checkpoints/usb_insertion-miles",
            "--json",
            "--epochs",
            "2"
        ]
    );
    // Pods by the Job's label, logs followed from the trainer container.
    assert!(c.requests.iter().any(|(m, p, _)| m == Method::GET
        && p.contains("/pods?")
        && p.contains("labelSelector=job-name%3Dmiles-train-run-7-usb-insertion-miles")));
    assert!(
        c.requests
            .iter()
            .any(|(_, p, _)| p.contains("/pods/pod-bb/log?")
                && p.contains("container=trainer")
                && p.contains("follow=true"))
    );
    assert!(
        !c.requests
            .iter()
            .any(|(_, p, _)| p.contains("/pods/stale/"))
    );
    assert!(!c.requests.iter().any(|(m, _, _)| m == Method::DELETE));

    // The dataset went to the store, catalog and all.
    let store = f.store_url.trim_start_matches("file://");
    assert!(
        Path::new(store)
            .join("runs/run-7/dataset/meta/episodes/chunk-000/file-000.parquet")
            .is_file()
    );

    // The events, in order: upload, submission, the first pod, its epoch, its failure, the
    // replacement, its epoch (each epoch once, though logs are read more than once).
    let kinds: Vec<(String, u32)> = events
        .lock()
        .unwrap()
        .iter()
        .map(|e| (e.kind.clone(), e.current))
        .collect();
    let expected: Vec<(String, u32)> = [
        ("uploaded", 0),
        ("submitted", 0),
        ("pod", 0),
        ("epoch", 1),
        ("pod_failed", 0),
        ("resumed", 0),
        ("epoch", 2),
    ]
    .map(|(k, n)| (k.to_string(), n))
    .to_vec();
    assert_eq!(kinds, expected);
    let failed = events.lock().unwrap()[4].message.clone();
    assert!(failed.contains("OOMKilled (exit code 137)"), "{failed}");
}

#[tokio::test]
async fn a_cancelled_run_deletes_its_job_and_pods() {
    let f = Fixture::new("cancel");
    let cluster = Arc::new(Mutex::new(Cluster::default()));
    let client = serve(cluster.clone());
    let trainer = KubeTrainer::new(client, &f.exec(), &f.models).unwrap();
    let t = f.training("train", false);
    let rep = Reporter::log_only();
    let run = trainer.train(&f.run, t, &rep);
    // The Job never ends: the run is still following it when the job is cancelled.
    let r = tokio::time::timeout(Duration::from_millis(300), run).await;
    assert!(r.is_err(), "the run was still going");
    let mut deleted = None;
    for _ in 0..200 {
        deleted = cluster
            .lock()
            .unwrap()
            .requests
            .iter()
            .find(|(m, _, _)| m == Method::DELETE)
            .cloned();
        if deleted.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let (_, path, body) = deleted.expect("the Job was deleted");
    assert!(path.starts_with(&format!(
        "/apis/batch/v1/namespaces/{NS}/jobs/miles-train-run-7-usb-insertion-miles"
    )));
    assert_eq!(body["propagationPolicy"], "Background");
}

#[tokio::test]
async fn a_failed_job_fails_the_run_with_kubernetes_reason() {
    let f = Fixture::new("failed");
    let cluster = Arc::new(Mutex::new(Cluster {
        outcome_after: Some((2, "Failed")),
        ..Cluster::default()
    }));
    let trainer = KubeTrainer::new(serve(cluster.clone()), &f.exec(), &f.models).unwrap();
    let t = f.training("train-keypoints", false);
    let e = trainer
        .train(&f.run, t, &Reporter::log_only())
        .await
        .unwrap_err();
    assert!(matches!(e, JobError::Failed(_)));
    assert!(e.to_string().contains("BackoffLimitExceeded"), "{e}");
    // A failed Job stays for its logs (its TTL removes it).
    assert!(
        !cluster
            .lock()
            .unwrap()
            .requests
            .iter()
            .any(|(m, _, _)| m == Method::DELETE)
    );
}

#[tokio::test]
async fn a_running_job_of_the_same_name_is_adopted_after_a_daemon_restart() {
    let f = Fixture::new("adopt");
    f.trainer_published(1);
    let finished = finished(1);
    let cluster = Arc::new(Mutex::new(Cluster {
        existing: Some(json!({
            "apiVersion": "batch/v1", "kind": "Job",
            "metadata": {"name": "miles-train-run-7-usb-insertion-miles", "namespace": NS, "uid": "job-uid-0"},
        })),
        pods: vec![FakePod {
            name: "pod-a",
            owner: "job-uid-0",
            phase: "Succeeded",
            log: format!("{}\n{finished}\n", epoch(2)),
        }],
        outcome_after: Some((1, "Complete")),
        ..Cluster::default()
    }));
    let trainer = KubeTrainer::new(serve(cluster.clone()), &f.exec(), &f.models).unwrap();
    let (rep, events) = recorder();
    let t = f.training("train", false);
    assert_eq!(trainer.train(&f.run, t, &rep).await.unwrap(), 1);
    let kinds: Vec<String> = events
        .lock()
        .unwrap()
        .iter()
        .map(|e| e.kind.clone())
        .collect();
    assert_eq!(kinds, ["uploaded", "adopted", "pod", "epoch"]);
    let posts = cluster
        .lock()
        .unwrap()
        .requests
        .iter()
        .filter(|(m, _, _)| m == Method::POST)
        .count();
    assert_eq!(posts, 1, "no second Job");
}

#[test]
fn job_names_are_dns_labels() {
    assert_eq!(
        job_name("Run_2026-12-21T10:00", "usb_insertion-miles"),
        "miles-train-run-2026-12-21t10-00-usb-insertion-miles"
    );
    let long = job_name(&"r".repeat(80), "p");
    assert_eq!(long.len(), 63);
    assert!(!job_name("x", &"-".repeat(80)).ends_with('-'));
}

#[test]
fn a_cpu_job_asks_for_no_gpu() {
    let exec = KubernetesExecutor {
        gpus: 0,
        memory: "8Gi".into(),
        secret: String::new(),
        ..KubernetesExecutor::default()
    };
    let keys = StoreKeys {
        run: "r".into(),
        dataset: "runs/r/dataset".into(),
        work_dir: None,
    };
    let t = Training {
        subcommand: "train",
        args: &[],
        dataset: Path::new("/d"),
        work_dir: None,
        name: "p",
    };
    let job = serde_json::to_value(job_manifest(&exec, "s3://b/p", &t, &keys).unwrap()).unwrap();
    let c = &job["spec"]["template"]["spec"]["containers"][0];
    assert!(c["resources"]["limits"].get("nvidia.com/gpu").is_none());
    assert_eq!(c["resources"]["limits"]["memory"], "8Gi");
    assert!(c.get("envFrom").is_none());
}
