//! Object storage against a real S3-compatible server: moto in server mode (PyPI's
//! `moto[server]`, installed by `scripts/python-env.sh`), started by the test on a free port.
//! - Policies and a dataset go up and come back whole, and a push cut off before its commit
//!   object (a dataset's catalog, a version's `policy.json`) leaves readers with what was
//!   committed before it, never half an episode or half a version.
//! - `miles-perception` with the registry in S3 loads a version published there, and a newer
//!   one once it is published (`LoadModel(name, 0)`), from an empty local registry.
//! - Training as a Kubernetes Job: the executor against a fake cluster (kube's mock API service)
//!   whose kubelet runs the real `miles-trainer` with the Job's arguments and Secret, on S3;
//!   its first pod is lost after a checkpoint and the replacement resumes from the store.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use miles::testing::test_episode;
use miles_perception::server::{PerceptionConfig, default_models_dir, load, serve};
use miles_proto::v1::{self, perception_client::PerceptionClient};
use miles_store::DatasetStore;
use miles_store::remote::Remote;
use tokio_util::sync::CancellationToken;

/// The moto server: `$MILES_MOTO_SERVER`, else the project venv's `moto_server`.
fn moto_server() -> PathBuf {
    std::env::var_os("MILES_MOTO_SERVER")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../.cache/venv/bin/moto_server")
        })
}

/// A moto server on a free port; killed on drop.
struct Moto {
    child: Child,
    port: u16,
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One raw HTTP request (moto takes unsigned ones, as a bucket's creation here); the status.
fn http(port: u16, method: &str, path: &str) -> u16 {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    let _ = s.read_to_string(&mut reply);
    reply
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0)
}

/// A moto server with the bucket `bucket`.
fn start_moto(bucket: &str) -> Moto {
    let bin = moto_server();
    assert!(
        bin.is_file(),
        "{} not found: `bash scripts/python-env.sh` installs moto[server] (or set MILES_MOTO_SERVER)",
        bin.display()
    );
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new(&bin)
        .args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let moto = Moto { child, port };
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(60), "moto did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(http(port, "PUT", &format!("/{bucket}")), 200, "bucket");
    moto
}

/// The environment a deployment gives a service for the moto server.
fn s3_env(moto: &Moto) -> Vec<(String, String)> {
    [
        (
            "AWS_ENDPOINT_URL",
            format!("http://127.0.0.1:{}", moto.port),
        ),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "testing".into()),
        ("AWS_SECRET_ACCESS_KEY", "testing".into()),
        ("AWS_REGION", "us-east-1".into()),
    ]
    .map(|(k, v)| (k.to_string(), v))
    .to_vec()
}

/// The store at `url` on the moto server, configured as a deployment's environment would be.
fn s3(moto: &Moto, url: &str) -> Remote {
    Remote::open_with(url, s3_env(moto)).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("miles-s3-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[tokio::test]
async fn policies_and_datasets_travel_through_s3_committed_objects_last() {
    let moto = start_moto("miles");
    let remote = s3(&moto, "s3://miles/lab-a");
    let dir = tmp("roundtrip");

    // A policy version: its weights alone are not a version; with its manifest it is.
    let reg = dir.join("policies");
    std::fs::create_dir_all(reg.join("usb-miles/1")).unwrap();
    std::fs::write(reg.join("usb-miles/1/policy.onnx"), vec![7u8; 100_000]).unwrap();
    remote
        .put_file(
            &reg.join("usb-miles/1/policy.onnx"),
            "policies/usb-miles/1/policy.onnx",
        )
        .await
        .unwrap();
    assert!(
        remote
            .policy_versions("usb-miles")
            .await
            .unwrap()
            .is_empty()
    );
    std::fs::write(reg.join("usb-miles/1/policy.json"), b"{\"version\": 1}").unwrap();
    remote.push_policy(&reg, "usb-miles", 1).await.unwrap();
    assert_eq!(remote.policy_versions("usb-miles").await.unwrap(), [1]);
    let elsewhere = dir.join("elsewhere");
    assert_eq!(
        remote.pull_policy(&elsewhere, "usb-miles").await.unwrap(),
        [1]
    );
    assert_eq!(
        std::fs::read(elsewhere.join("usb-miles/1/policy.onnx")).unwrap(),
        vec![7u8; 100_000]
    );

    // A dataset: two episodes up, and back whole.
    let local = dir.join("dataset");
    let mut store = DatasetStore::open(&local).unwrap();
    for i in 0..2 {
        store.append(&test_episode(i, 5 + i as usize, 8)).unwrap();
    }
    let pushed = remote.push_dir(&local, "runs/r/dataset").await.unwrap();
    assert!(pushed >= 4, "{pushed} files");
    let copy = dir.join("copy");
    remote.pull_dir("runs/r/dataset", &copy).await.unwrap();
    let back = DatasetStore::open_read_only(&copy).unwrap();
    assert_eq!(back.episodes().len(), 2);
    assert_eq!(back.read_all().unwrap(), store.read_all().unwrap());

    // A third episode whose push is cut off after the data file, before the catalog: a reader
    // sees the two committed episodes, whole, and the third once the catalog follows.
    store.append(&test_episode(2, 9, 8)).unwrap();
    let data = std::fs::read_dir(local.join("data/chunk-000"))
        .unwrap()
        .flatten()
        .find(|e| e.path().extension().is_some_and(|x| x == "parquet"))
        .unwrap()
        .path();
    let rel = format!(
        "runs/r/dataset/data/chunk-000/{}",
        data.file_name().unwrap().to_string_lossy()
    );
    remote.put_file(&data, &rel).await.unwrap();
    let copy2 = dir.join("copy2");
    remote.pull_dir("runs/r/dataset", &copy2).await.unwrap();
    let partial = DatasetStore::open_read_only(&copy2).unwrap();
    assert_eq!(partial.episodes().len(), 2);
    assert_eq!(partial.read_all().unwrap(), back.read_all().unwrap());
    remote.push_dir(&local, "runs/r/dataset").await.unwrap();
    let copy3 = dir.join("copy3");
    remote.pull_dir("runs/r/dataset", &copy3).await.unwrap();
    assert_eq!(
        DatasetStore::open_read_only(&copy3)
            .unwrap()
            .read_all()
            .unwrap(),
        store.read_all().unwrap()
    );
    // Another prefix of the same bucket is another store.
    let other = s3(&moto, "s3://miles/lab-b");
    assert!(other.policy_names().await.unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A models directory with the runtime and the feature model of the workspace's and an empty
/// policy registry.
fn models_without_policies(dir: &Path) -> PathBuf {
    let models = dir.join("models");
    std::fs::create_dir_all(models.join("policies")).unwrap();
    let src = default_models_dir();
    for d in [
        "onnxruntime",
        miles_perception::server::DEFAULT_FEATURE_MODEL,
    ] {
        std::os::unix::fs::symlink(src.join(d), models.join(d)).unwrap();
    }
    models
}

/// `LoadModel(name, 0)`: the newest version the registry (and its store) holds.
async fn load_latest(
    c: &mut PerceptionClient<tonic::transport::Channel>,
    name: &str,
) -> v1::ModelEntry {
    c.load_model(v1::LoadModelRequest {
        name: name.into(),
        version: 0,
    })
    .await
    .unwrap()
    .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn perception_loads_policies_from_the_registry_in_s3_and_swaps_to_a_new_version() {
    let moto = start_moto("registry");
    let remote = s3(&moto, "s3://registry/miles");
    let dir = tmp("perception");
    let published = default_models_dir().join("policies");
    remote
        .push_policy(&published, "test-compact", 1)
        .await
        .unwrap();
    let config = PerceptionConfig {
        models: models_without_policies(&dir),
        registry: Some(remote.clone()),
        ..Default::default()
    };
    let cancel = CancellationToken::new();
    let loaded = load(&config, cancel.clone()).unwrap_or_else(|e| panic!("{e}"));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(serve(listener, loaded, Default::default(), cancel.clone()));
    let mut c = PerceptionClient::connect(format!("http://{addr}"))
        .await
        .unwrap();

    let listed = c
        .list_models(v1::ListModelsRequest {})
        .await
        .unwrap()
        .into_inner();
    let entry = listed
        .models
        .iter()
        .find(|m| m.name == "test-compact")
        .expect("the store's policy is listed");
    assert_eq!(entry.versions, [1]);
    let e = load_latest(&mut c, "test-compact").await;
    assert_eq!(e.active_version, 1);
    let s = c
        .create_session(v1::CreateSessionRequest {
            model: "test-compact".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.version, 1);

    // A newer version published elsewhere: the next load takes it.
    remote
        .push_policy(&published, "test-compact", 2)
        .await
        .unwrap();
    let e = load_latest(&mut c, "test-compact").await;
    assert_eq!(e.versions, [1, 2]);
    assert_eq!(e.active_version, 2);
    // A name the store does not have is NOT_FOUND, as with a local registry.
    let missing = c
        .load_model(v1::LoadModelRequest {
            name: "nobody".into(),
            version: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(missing.code(), tonic::Code::NotFound, "{missing:?}");
    cancel.cancel();
    let _ = std::fs::remove_dir_all(&dir);
}

/// A daemon with `--store` on moto: a DEMO job against a real simulator ends with its run and
/// the registry's policy versions in the bucket, readable from there by anyone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_publishes_each_ended_jobs_run_and_new_policy_versions() {
    use miles_orchestrator::config::JobConfig;
    use miles_orchestrator::{DaemonConfig, serve as serve_daemon};
    use miles_proto::client::ClientSecurity;
    use miles_proto::v1::orchestrator_client::OrchestratorClient;
    use tokio_stream::StreamExt;

    let moto = start_moto("lab");
    let remote = s3(&moto, "s3://lab/miles");
    let dir = tmp("daemon");
    let cancel = CancellationToken::new();
    let sim = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let sim_addr = sim.local_addr().unwrap();
    tokio::spawn(miles_robot_sim::serve(
        sim,
        Default::default(),
        Default::default(),
        cancel.clone(),
    ));
    // The registry the daemon's trainer writes, holding one version already.
    let models = dir.join("models");
    let version = models.join("policies/test-compact/1");
    std::fs::create_dir_all(&version).unwrap();
    for f in ["policy.onnx", "policy.json"] {
        std::fs::copy(
            default_models_dir().join("policies/test-compact/1").join(f),
            version.join(f),
        )
        .unwrap();
    }
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap();
    tokio::spawn(serve_daemon(
        l,
        DaemonConfig {
            data_root: dir.join("data"),
            robot_addrs: vec![sim_addr.to_string()],
            // A demonstration does not need perception: nothing listens there.
            perception_addr: "127.0.0.1:9".into(),
            defaults: JobConfig {
                models_dir: models.clone(),
                ..Default::default()
            },
            resume: false,
            security: Default::default(),
            client: Default::default(),
            rerun: None,
            store: Some(remote.clone()),
        },
        cancel.clone(),
    ));
    let mut c = OrchestratorClient::new(
        ClientSecurity::default()
            .connect(&addr.to_string())
            .await
            .unwrap(),
    );
    let job = c
        .start_job(v1::StartJobRequest {
            kind: v1::JobKind::Demo as i32,
            task: "usb_insertion".into(),
            run: "lab-run".into(),
            config_json: "{}".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let mut events = c
        .watch_job(v1::WatchJobRequest {
            id: job.id.clone(),
            from_seq: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut seen = vec![];
    while let Some(e) = tokio::time::timeout(Duration::from_secs(300), events.next())
        .await
        .expect("an event within 5 minutes")
    {
        seen.push(e.unwrap());
    }
    let last = seen.last().unwrap();
    assert_eq!(last.state, v1::JobState::Succeeded as i32, "{seen:?}");
    let published = seen
        .iter()
        .find(|e| e.kind == "published")
        .unwrap_or_else(|| panic!("no published event: {seen:?}"));
    assert_eq!(published.stage, "publish");
    // The run's demonstration dataset, pulled from the bucket, is the one on the daemon's disk.
    let copy = dir.join("pulled");
    remote.pull_dir("runs/lab-run/demo", &copy).await.unwrap();
    let there = DatasetStore::open_read_only(&copy).unwrap();
    let here = DatasetStore::open_read_only(dir.join("data/runs/lab-run/demo")).unwrap();
    assert_eq!(there.episodes().len(), 1);
    assert_eq!(there.read_all().unwrap(), here.read_all().unwrap());
    assert_eq!(remote.policy_versions("test-compact").await.unwrap(), [1]);
    cancel.cancel();
    let _ = std::fs::remove_dir_all(&dir);
}

/// A fake cluster: kube's mock API service answering the executor, and a "kubelet" that runs
/// each pod of a created Job as a real process — the Job's command and arguments, its env and
/// its Secret's keys as env — and lists the pod, with what it printed as its log, once it ended.
/// Its first pod is lost (killed) after its first checkpoint, as a preempted GPU node would be.
mod fake_cluster {
    use std::collections::BTreeMap;
    use std::io::{BufRead, BufReader, Read};
    use std::process::{Command, Stdio};
    use std::sync::{Arc, Mutex};

    use http::{Method, Request, Response, StatusCode};
    use kube::client::Body;
    use serde_json::{Value, json};

    pub const NS: &str = "lab";

    #[derive(Default)]
    pub struct Cluster {
        pub secrets: BTreeMap<String, Vec<(String, String)>>,
        job: Option<Value>,
        pods: Vec<Value>,
        logs: BTreeMap<String, String>,
        outcome: Option<&'static str>,
        pub pods_started: usize,
    }

    /// Runs one pod to its end (or its loss after the first checkpoint); its log and phase.
    fn run_pod(container: &Value, env: &[(String, String)], lose_it: bool) -> (String, bool) {
        let line: Vec<String> = container["command"]
            .as_array()
            .into_iter()
            .chain(container["args"].as_array())
            .flatten()
            .map(|a| a.as_str().unwrap().to_string())
            .collect();
        let mut c = Command::new(miles_e2e::bin(&line[0]));
        c.args(&line[1..])
            .envs(env.iter().map(|(k, v)| (k, v)))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = c.spawn().unwrap();
        let mut log = String::new();
        for l in BufReader::new(child.stdout.take().unwrap()).lines() {
            let l = l.unwrap();
            log.push_str(&l);
            log.push('\n');
            if lose_it && l.contains(r#""event":"checkpoint""#) {
                child.kill().unwrap();
                break;
            }
        }
        let mut err = String::new();
        let _ = child.stderr.take().unwrap().read_to_string(&mut err);
        // The container's stderr is in its log too (JSON log lines: not progress).
        log.push_str(&err);
        let ok = child.wait().unwrap().success();
        (log, ok)
    }

    /// The kubelet's work for a created Job: pods until one succeeds or the backoff limit.
    fn kubelet(cluster: Arc<Mutex<Cluster>>, job: Value) {
        let spec = &job["spec"]["template"]["spec"];
        let container = spec["containers"][0].clone();
        let mut env: Vec<(String, String)> = container["env"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|e| {
                (
                    e["name"].as_str().unwrap().into(),
                    e["value"].as_str().unwrap().into(),
                )
            })
            .collect();
        for from in container["envFrom"].as_array().into_iter().flatten() {
            let name = from["secretRef"]["name"].as_str().unwrap();
            env.extend(
                cluster
                    .lock()
                    .unwrap()
                    .secrets
                    .get(name)
                    .cloned()
                    .unwrap_or_default(),
            );
        }
        let tries = job["spec"]["backoffLimit"].as_u64().unwrap() + 1;
        for attempt in 0..tries {
            let (log, ok) = run_pod(&container, &env, attempt == 0);
            let name = format!("{}-{attempt}", job["metadata"]["name"].as_str().unwrap());
            let mut c = cluster.lock().unwrap();
            c.pods_started += 1;
            c.pods.push(json!({
                "metadata": {
                    "name": name, "uid": format!("uid-{name}"),
                    "creationTimestamp": format!("2026-12-21T10:00:0{attempt}Z"),
                    "ownerReferences": [{"apiVersion": "batch/v1", "kind": "Job",
                        "name": job["metadata"]["name"], "uid": job["metadata"]["uid"]}],
                },
                "spec": {"containers": [{"name": "trainer"}], "nodeName": "gpu-node"},
                "status": {"phase": if ok { "Succeeded" } else { "Failed" }},
            }));
            c.logs.insert(name, log);
            if ok {
                c.outcome = Some("Complete");
                return;
            }
        }
        cluster.lock().unwrap().outcome = Some("Failed");
    }

    fn answer(
        cluster: &Arc<Mutex<Cluster>>,
        method: &Method,
        path: &str,
        body: Value,
    ) -> (StatusCode, String) {
        let route = path.split('?').next().unwrap();
        let jobs = format!("/apis/batch/v1/namespaces/{NS}/jobs");
        let pods = format!("/api/v1/namespaces/{NS}/pods");
        let mut c = cluster.lock().unwrap();
        match (method.clone(), route) {
            (Method::POST, r) if r == jobs => {
                let mut job = body;
                job["metadata"]["uid"] = "job-1".into();
                c.job = Some(job.clone());
                let cl = cluster.clone();
                let j = job.clone();
                std::thread::spawn(move || kubelet(cl, j));
                (StatusCode::CREATED, job.to_string())
            }
            (Method::GET, r) if r.starts_with(&jobs) => {
                let mut job = c.job.clone().unwrap();
                job["status"] = match c.outcome {
                    Some(kind) => json!({"conditions": [{"type": kind, "status": "True"}]}),
                    None => json!({"active": 1}),
                };
                (StatusCode::OK, job.to_string())
            }
            (Method::GET, r) if r == pods => (
                StatusCode::OK,
                json!({"apiVersion": "v1", "kind": "PodList", "metadata": {}, "items": c.pods})
                    .to_string(),
            ),
            (Method::GET, r) if r.ends_with("/log") => {
                let name = r.trim_end_matches("/log").rsplit('/').next().unwrap();
                (StatusCode::OK, c.logs[name].clone())
            }
            _ => (StatusCode::NOT_FOUND, "{}".into()),
        }
    }

    /// A kube client whose API server is the fake cluster.
    pub fn client(cluster: Arc<Mutex<Cluster>>) -> kube::Client {
        let (service, handle) = tower_test::mock::pair::<Request<Body>, Response<Body>>();
        tokio::spawn(async move {
            let mut handle = std::pin::pin!(handle);
            while let Some((req, send)) = handle.next_request().await {
                let (parts, body) = req.into_parts();
                let bytes = body.collect_bytes().await.unwrap();
                let body = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
                let path = parts.uri.path_and_query().unwrap().to_string();
                let (code, text) = answer(&cluster, &parts.method, &path, body);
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
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_training_job_on_a_cluster_runs_the_real_trainer_through_s3_and_resumes_a_lost_pod() {
    use miles_orchestrator::config::KubernetesExecutor;
    use miles_orchestrator::events::Reporter;
    use miles_orchestrator::run_dir::RunDir;
    use miles_orchestrator::training::Training;
    use miles_orchestrator::training::kubernetes::KubeTrainer;
    use std::sync::{Arc, Mutex};

    let moto = start_moto("cluster");
    let url = "s3://cluster/lab";
    let dir = tmp("cluster");
    let run = RunDir(dir.join("data/runs/r1"));
    let mut store = DatasetStore::open(run.dataset()).unwrap();
    for i in 0..4 {
        store.append(&test_episode(i, 14, 16)).unwrap();
    }
    let env = s3_env(&moto);
    let cluster = Arc::new(Mutex::new(fake_cluster::Cluster::default()));
    cluster
        .lock()
        .unwrap()
        .secrets
        .insert("miles-store".into(), env);
    let exec = KubernetesExecutor {
        namespace: fake_cluster::NS.into(),
        store: url.into(),
        poll_ms: 50,
        ..KubernetesExecutor::default()
    };
    let models = dir.join("models");
    let trainer = KubeTrainer::with_store(
        fake_cluster::client(cluster.clone()),
        &exec,
        &models,
        s3(&moto, url),
    );
    let events = Arc::new(Mutex::new(Vec::new()));
    let sink = events.clone();
    let rep = Reporter::new(move |e| sink.lock().unwrap().push(e));
    let args: Vec<String> = [
        "--epochs",
        "3",
        "--steps-per-epoch",
        "2",
        "--batch-size",
        "2",
        "--seq-len",
        "4",
    ]
    .map(String::from)
    .to_vec();
    let checkpoints = run.checkpoints().join("t-miles");
    let t = Training {
        subcommand: "train",
        args: &args,
        dataset: &run.dataset(),
        work_dir: Some(&checkpoints),
        name: "t-miles",
    };
    let version = tokio::time::timeout(Duration::from_secs(300), trainer.train(&run, t, &rep))
        .await
        .expect("training on the fake cluster took over 5 min")
        .unwrap();

    assert_eq!(version, 1);
    assert_eq!(
        cluster.lock().unwrap().pods_started,
        2,
        "one pod lost, one replacement"
    );
    for f in ["policy.onnx", "policy.json"] {
        assert!(
            models.join("policies/t-miles/1").join(f).is_file(),
            "{f} not fetched"
        );
    }
    let ev = events.lock().unwrap().clone();
    let epochs: Vec<u32> = ev
        .iter()
        .filter(|e| e.kind == "epoch")
        .map(|e| e.current)
        .collect();
    assert_eq!(epochs, [1, 2, 3], "the replacement resumed after epoch 1");
    let kinds: Vec<&str> = ev
        .iter()
        .map(|e| e.kind.as_str())
        .filter(|k| *k != "epoch")
        .collect();
    assert_eq!(
        kinds,
        ["uploaded", "submitted", "pod", "pod_failed", "resumed"]
    );
    // The store: the dataset the daemon uploaded, the version the pod published, no resume
    // point left behind.
    let remote = s3(&moto, url);
    assert_eq!(remote.policy_versions("t-miles").await.unwrap(), [1]);
    let copy = dir.join("copy");
    remote
        .pull_dir("runs/r1/checkpoints/t-miles", &copy)
        .await
        .unwrap();
    assert!(copy.join("model.bpk").is_file());
    assert!(
        !copy.join("state.json").exists(),
        "a finished job is no resume point"
    );
    let _ = std::fs::remove_dir_all(dir);
}
