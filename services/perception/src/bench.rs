//! `miles-perception bench`: disturbance-check latency with a cached reference at 224², policy
//! `Act` latency for the compact CNN-LSTM test policy at 64², and throughput with concurrent
//! clients — all over loopback gRPC against this process's own server.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use miles_proto::v1::{self, perception_client::PerceptionClient};
use tokio_util::sync::CancellationToken;

use miles_perception::features::FeatureManifest;
use miles_perception::server::{PerceptionConfig, load, serve};

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// A deterministic textured test image (content does not change a ViT's cost).
fn image(size: u32, seed: u32) -> v1::Image {
    let mut x = seed.wrapping_mul(2654435761).wrapping_add(1);
    let data = (0..size * size * 3)
        .map(|i| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            ((i / 3 % size) as u8).wrapping_add((x % 64) as u8)
        })
        .collect();
    v1::Image {
        width: size,
        height: size,
        encoding: v1::ImageEncoding::Rgb8 as i32,
        data,
    }
}

fn observation(size: u32) -> v1::Observation {
    v1::Observation {
        state: Some(v1::RobotState {
            wrench: Some(v1::Wrench {
                force: Some(v1::Vec3 {
                    x: 0.5,
                    y: -1.0,
                    z: 3.0,
                }),
                torque: Some(v1::Vec3 {
                    x: 0.01,
                    y: 0.0,
                    z: -0.02,
                }),
            }),
            ..Default::default()
        }),
        wrist_rgb: Some(image(size, 7)),
        wrist_depth: None,
    }
}

/// The peer's figures for the same ONNX file (benches/reference/ort_bench.py).
#[derive(serde::Deserialize)]
struct Reference {
    framework: String,
    model_p50_ms: f64,
    check_p50_ms: f64,
    /// The mean patch similarity of the bench's two images, preprocessed by torch.
    similarity: f64,
}

/// How the Python peer is measured beside the service (`bench --compare`).
pub struct Compare {
    /// The Python that imports onnxruntime.
    pub python: PathBuf,
    /// Whole runs of each, alternated (`--rounds`).
    pub rounds: usize,
    /// Or both alive, alternating this many checks each (`--turns K`).
    pub turns: Option<usize>,
}

/// benches/reference/ort_bench.py on the feature model's manifest, `runs` checks, with the
/// service's threads (and its ONNX Runtime profile prefix, `-python` appended).
fn reference_command(
    python: &std::path::Path,
    config: &PerceptionConfig,
    runs: usize,
) -> std::process::Command {
    let manifest = config
        .models
        .join(&config.feature_model)
        .join("manifest.json");
    let mut cmd = std::process::Command::new(python);
    cmd.arg(reference_script())
        .arg("--manifest")
        .arg(&manifest)
        .args([
            "--threads",
            &config.threads.to_string(),
            "--runs",
            &runs.to_string(),
        ])
        .args(config.ort_profile.iter().flat_map(|p| {
            let mut prefix = p.clone().into_os_string();
            prefix.push("-python");
            [std::ffi::OsString::from("--profile"), prefix]
        }));
    cmd
}

fn reference_script() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../benches/reference/ort_bench.py")
}

fn cannot_run(python: &std::path::Path) -> String {
    format!(
        "running {} (bash scripts/torch-env.sh installs it)",
        python.display()
    )
}

/// Runs benches/reference/ort_bench.py on the feature model's manifest with `python`.
fn runtime_reference(
    python: &std::path::Path,
    config: &PerceptionConfig,
    runs: usize,
) -> Result<Reference> {
    let out = reference_command(python, config, runs)
        .output()
        .with_context(|| cannot_run(python))?;
    anyhow::ensure!(
        out.status.success(),
        "{} failed ({}): {}",
        reference_script().display(),
        out.status,
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .rfind(|l| l.starts_with('{'))
        .context("the reference printed no JSON")?;
    Ok(serde_json::from_str(line)?)
}

/// The Python peer kept alive, taking turns with the service (ort_bench.py --turns): both are
/// timed in the same seconds of a host whose speed drifts.
struct PeerTurns {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    stdout: std::io::BufReader<std::process::ChildStdout>,
}

/// One turn of the peer's: each `session.run`'s and each whole check's ms.
#[derive(serde::Deserialize)]
struct PeerTurn {
    model_ms: Vec<f64>,
    check_ms: Vec<f64>,
}

impl PeerTurns {
    /// Starts the peer and waits for its warm-up.
    fn start(python: &std::path::Path, config: &PerceptionConfig) -> Result<Self> {
        use std::process::Stdio;
        let mut child = reference_command(python, config, 0)
            .arg("--turns")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| cannot_run(python))?;
        let stdin = child.stdin.take();
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped"));
        let mut peer = Self {
            child,
            stdin,
            stdout,
        };
        let ready: serde_json::Value = peer.read_line("before its turns")?;
        anyhow::ensure!(
            ready.get("ready") == Some(&serde_json::Value::Bool(true)),
            "the reference did not start its turns: {ready}"
        );
        Ok(peer)
    }

    /// `n` of the peer's checks.
    fn checks(&mut self, n: usize) -> Result<PeerTurn> {
        use std::io::Write;
        let stdin = self.stdin.as_mut().expect("open until drop");
        writeln!(stdin, "{n}")
            .and_then(|_| stdin.flush())
            .context("the reference's turns")?;
        self.read_line("during its turns")
    }

    /// One JSON line from the peer; `when` says where in the protocol, for the error.
    fn read_line<T: serde::de::DeserializeOwned>(&mut self, when: &str) -> Result<T> {
        use std::io::BufRead;
        let mut line = String::new();
        if self
            .stdout
            .read_line(&mut line)
            .context("the reference's turns")?
            == 0
        {
            let status = self.child.wait().map(|s| s.to_string());
            anyhow::bail!(
                "the reference ({}) exited {when} ({}; its stderr is above)",
                reference_script().display(),
                status.unwrap_or_else(|e| e.to_string())
            );
        }
        serde_json::from_str(&line).with_context(|| format!("bad reference line {line:?}"))
    }
}

impl Drop for PeerTurns {
    /// Closing its stdin ends the peer's loop; then it is reaped.
    fn drop(&mut self) {
        drop(self.stdin.take());
        let _ = self.child.wait();
    }
}

/// Each turn's medians: the service's whole check and model time, the peer's `session.run`
/// and whole check in numpy (ms).
struct TurnMedians {
    check: f64,
    model: f64,
    peer_model: f64,
    peer_check: f64,
}

/// `total` checks of each side, alternating `per_turn` of the service's with as many of the
/// peer's.
async fn in_turns(
    c: &mut PerceptionClient<tonic::transport::Channel>,
    req: &impl Fn() -> v1::CheckDisturbanceRequest,
    peer: &mut PeerTurns,
    per_turn: usize,
    total: usize,
) -> Result<Vec<TurnMedians>> {
    // The service's p50 is `pct(…, 0.5)`: the peer's turn is read with the same estimator.
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        pct(&v, 0.5)
    };
    let mut turns = Vec::new();
    let mut done = 0;
    while done < total {
        let k = per_turn.min(total - done);
        let service = check_latency(c, req, k).await?;
        // The server is idle while the peer runs: this thread may block on its pipe.
        let p = tokio::task::block_in_place(|| peer.checks(k))?;
        turns.push(TurnMedians {
            check: service.p50,
            model: service.model_p50,
            peer_model: median(&p.model_ms),
            peer_check: median(&p.check_ms),
        });
        done += k;
    }
    Ok(turns)
}

/// Prints the turns' medians and per-turn ratios (median and quartiles).
fn report_turns(turns: &[TurnMedians], per_turn: usize, total: usize) -> serde_json::Value {
    let stat = |f: &dyn Fn(&TurnMedians) -> f64| {
        let v = || turns.iter().map(f);
        let (lo, hi) = miles::stats::quartiles(v());
        (miles::stats::median(v()), lo, hi)
    };
    let show = |(m, lo, hi): (f64, f64, f64)| format!("{m:.2} ({lo:.2}–{hi:.2})");
    println!(
        "  in turns of {per_turn}, {total} checks each, per turn median (quartiles): service check {} ms, model {} ms; the runtime's session.run {} ms, whole check in numpy {} ms",
        show(stat(&|t| t.check)),
        show(stat(&|t| t.model)),
        show(stat(&|t| t.peer_model)),
        show(stat(&|t| t.peer_check))
    );
    let model = stat(&|t| t.model / t.peer_model);
    let check = stat(&|t| t.check / t.peer_model);
    let numpy = stat(&|t| t.check / t.peer_check);
    println!(
        "  service/runtime per turn ({} turns): model {}, whole check {} (of session.run), whole check against numpy's {}",
        turns.len(),
        show(model),
        show(check),
        show(numpy)
    );
    serde_json::json!({"per_turn": per_turn, "turns": turns.len(), "model_ratio_median": model.0, "check_ratio_median": check.0, "check_vs_numpy_ratio_median": numpy.0})
}

/// One run of the disturbance-check loop: the client's wall time per call and the service's
/// model time, in ms.
#[derive(Clone)]
struct Latency {
    p50: f64,
    p99: f64,
    model_p50: f64,
    similarity: f64,
}

/// The feature model's preprocessing of `image` (resize, crop, normalise), `n` times: p50 ms.
fn preprocess_p50(config: &PerceptionConfig, image: &v1::Image, n: usize) -> Result<f64> {
    let manifest = config
        .models
        .join(&config.feature_model)
        .join("manifest.json");
    let p = FeatureManifest::read(&manifest)
        .map_err(anyhow::Error::msg)?
        .preprocess();
    let mut ms = Vec::with_capacity(n);
    for _ in 0..n {
        let t = Instant::now();
        let x = miles::vision::preprocess_rgb8(image.width, image.height, &image.data, &p)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(x);
    }
    ms.sort_by(f64::total_cmp);
    Ok(pct(&ms, 0.5))
}

/// `n` checks in a row, each request built before its timer starts.
async fn check_latency(
    c: &mut PerceptionClient<tonic::transport::Channel>,
    req: &impl Fn() -> v1::CheckDisturbanceRequest,
    n: usize,
) -> Result<Latency> {
    let (mut wall, mut model, mut similarity) = (Vec::new(), Vec::new(), 0.0);
    for _ in 0..n {
        let request = req();
        let t = Instant::now();
        let r = c.check_disturbance(request).await?.into_inner();
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        model.push(r.elapsed_ms);
        similarity = r.mean_similarity;
    }
    wall.sort_by(f64::total_cmp);
    model.sort_by(f64::total_cmp);
    Ok(Latency {
        p50: pct(&wall, 0.5),
        p99: pct(&wall, 0.99),
        model_p50: pct(&model, 0.5),
        similarity,
    })
}

/// The parts of a check's wall time outside the model: a call through gRPC and the actor that
/// runs nothing (`GetPerceptionInfo`), and the check's 224² image sent and rejected by the
/// server's validation before it reaches the actor (an out-of-range threshold). p50s, ms.
async fn round_trips(
    c: &mut PerceptionClient<tonic::transport::Channel>,
    live: &v1::Image,
    n: usize,
) -> Result<(f64, f64)> {
    let mut info = Vec::new();
    let mut rejected = Vec::new();
    for _ in 0..n {
        let t = Instant::now();
        c.get_perception_info(v1::GetPerceptionInfoRequest {})
            .await?;
        info.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let r = c
            .check_disturbance(v1::CheckDisturbanceRequest {
                reference: Some(v1::check_disturbance_request::Reference::ReferenceId(
                    "ref".into(),
                )),
                image: Some(live.clone()),
                threshold: 2.0,
            })
            .await;
        rejected.push(t.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(
            r.as_ref()
                .is_err_and(|s| s.code() == tonic::Code::InvalidArgument),
            "a threshold of 2 was not rejected: {r:?}"
        );
    }
    info.sort_by(f64::total_cmp);
    rejected.sort_by(f64::total_cmp);
    Ok((pct(&info, 0.5), pct(&rejected, 0.5)))
}

pub fn run(
    config: PerceptionConfig,
    quick: bool,
    json: Option<PathBuf>,
    compare: Option<Compare>,
) -> Result<()> {
    let loaded = load(&config, CancellationToken::new()).map_err(anyhow::Error::msg)?;
    let features_ended = loaded.features.liveness().ended();
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let cancel = CancellationToken::new();
        let server = tokio::spawn(serve(listener, loaded, Default::default(), cancel.clone()));
        // The endpoint every miles client uses (Nagle off, large frames), not tonic's defaults.
        let channel = miles_proto::client::ClientSecurity::default()
            .endpoint(&addr.to_string())?
            .connect()
            .await?;
        let mut c = PerceptionClient::new(channel);
        let mut report = serde_json::Map::new();
        println!("miles-perception bench ({} intra-op threads)", config.threads);

        c.set_reference(v1::SetReferenceRequest { id: "ref".into(), image: Some(image(224, 1)) }).await?;
        // Built once: the timed calls clone it (~20 µs) instead of regenerating the texture.
        let live = image(224, 2);
        let req = || v1::CheckDisturbanceRequest {
            reference: Some(v1::check_disturbance_request::Reference::ReferenceId("ref".into())),
            image: Some(live.clone()),
            threshold: 0.0,
        };
        for _ in 0..3 {
            c.check_disturbance(req()).await?;
        }
        let n = if quick { 10 } else { 60 };
        let first = check_latency(&mut c, &req, n).await?;
        println!(
            "\nCheckDisturbance, cached reference, 224² RGB8: p50 {:.1} ms, p99 {:.1} ms (model p50 {:.1} ms)",
            first.p50, first.p99, first.model_p50
        );
        let preprocess = preprocess_p50(&config, &live, 10 * n)?;
        println!("  the check's preprocessing alone (224² RGB8 → the model's input, in this process): p50 {preprocess:.3} ms");
        let (info, rejected) = round_trips(&mut c, &live, n).await?;
        println!("  round trips: GetPerceptionInfo (gRPC and the actor, no model) p50 {info:.2} ms; the 224² image sent and rejected before the actor p50 {rejected:.2} ms");
        // "224": the image sent; the model's own input size is in its manifest.
        report.insert("check_224_ms".into(), serde_json::json!({"p50": first.p50, "p99": first.p99, "model_p50": first.model_p50, "preprocess_p50": preprocess, "info_round_trip_p50": info, "image_rejected_p50": rejected}));
        if let Some(Compare { python, turns: Some(per_turn), .. }) = &compare {
            let mut peer = PeerTurns::start(python, &config)?;
            let total = 4 * n;
            let turns = in_turns(&mut c, &req, &mut peer, *per_turn, total).await?;
            drop(peer);
            report.insert("turns".into(), report_turns(&turns, *per_turn, total));
        } else if let Some(Compare { python, rounds, .. }) = &compare {
            let mut measured = Vec::new();
            for round in 1..=*rounds {
                let service = if round == 1 { first.clone() } else { check_latency(&mut c, &req, n).await? };
                let r = runtime_reference(python, &config, n)?;
                println!(
                    "  {}the same file in {} ({} threads): session.run p50 {:.1} ms, whole check in numpy p50 {:.1} ms; service/runtime: model {:.2}, whole check {:.2}",
                    if *rounds > 1 { format!("round {round}: service check p50 {:.1} ms, model p50 {:.1} ms; ", service.p50, service.model_p50) } else { String::new() },
                    r.framework,
                    config.threads,
                    r.model_p50_ms,
                    r.check_p50_ms,
                    service.model_p50 / r.model_p50_ms,
                    service.p50 / r.model_p50_ms
                );
                if round == 1 {
                    println!(
                        "  mean similarity of the two images: service {:.5}, torch-preprocessed {:.5} (difference {:.1e})",
                        service.similarity,
                        r.similarity,
                        (service.similarity - r.similarity).abs()
                    );
                    report.insert("reference".into(), serde_json::json!({"framework": r.framework, "model_p50": r.model_p50_ms, "check_p50": r.check_p50_ms, "similarity": r.similarity, "service_similarity": service.similarity}));
                }
                measured.push((service, r));
            }
            if *rounds > 1 {
                let ratios = |f: &dyn Fn(&Latency, &Reference) -> f64| {
                    let v: Vec<f64> = measured.iter().map(|(s, r)| f(s, r)).collect();
                    let (lo, hi) = miles::stats::range(v.iter().copied());
                    (miles::stats::median(v.iter().copied()), lo, hi)
                };
                let model = ratios(&|s, r| s.model_p50 / r.model_p50_ms);
                let check = ratios(&|s, r| s.p50 / r.model_p50_ms);
                println!(
                    "  service/runtime over {rounds} alternated rounds, median (range): model {:.2} ({:.2}–{:.2}), whole check {:.2} ({:.2}–{:.2})",
                    model.0, model.1, model.2, check.0, check.1, check.2
                );
                report.insert("rounds".into(), serde_json::json!({"rounds": rounds, "model_ratio_median": model.0, "check_ratio_median": check.0}));
            }
        }

        let clients = 4;
        let t = Instant::now();
        let mut tasks = Vec::new();
        for _ in 0..clients {
            let mut cc = c.clone();
            let reqs: Vec<_> = (0..n / 2).map(|_| req()).collect();
            tasks.push(tokio::spawn(async move {
                for r in reqs {
                    cc.check_disturbance(r).await?;
                }
                Ok::<_, tonic::Status>(())
            }));
        }
        for task in tasks {
            task.await??;
        }
        let rate = (clients * (n / 2)) as f64 / t.elapsed().as_secs_f64();
        println!("  throughput with {clients} concurrent clients: {rate:.1} checks/s");
        report.insert("check_224_throughput_per_s".into(), rate.into());

        let models = c.list_models(v1::ListModelsRequest {}).await?.into_inner().models;
        if let Some(policy) = ["bench-compact", "test-compact"].into_iter().find(|n| models.iter().any(|m| m.name == *n)) {
            c.load_model(v1::LoadModelRequest { name: policy.into(), version: 0 }).await?;
            let s = c.create_session(v1::CreateSessionRequest { model: policy.into() }).await?.into_inner();
            let obs = std::sync::Arc::new(observation(64));
            let act = move |id: u64| v1::ActRequest { session_id: id, observation: Some((*obs).clone()) };
            for _ in 0..10 {
                c.act(act(s.session_id)).await?;
            }
            let n = if quick { 100 } else { 1000 };
            let (mut wall, mut model) = (Vec::new(), Vec::new());
            for _ in 0..n {
                let t = Instant::now();
                let r = c.act(act(s.session_id)).await?.into_inner();
                wall.push(t.elapsed().as_secs_f64() * 1e3);
                model.push(r.elapsed_ms);
            }
            wall.sort_by(f64::total_cmp);
            model.sort_by(f64::total_cmp);
            println!(
                "\nAct, compact CNN-LSTM ({policy}), 64² RGB8: p50 {:.2} ms, p99 {:.2} ms (model p50 {:.2} ms)",
                pct(&wall, 0.5),
                pct(&wall, 0.99),
                pct(&model, 0.5)
            );
            report.insert("act_64_ms".into(), serde_json::json!({"p50": pct(&wall, 0.5), "p99": pct(&wall, 0.99), "model_p50": pct(&model, 0.5)}));
            let t = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let mut cc = c.clone();
                let id = cc.create_session(v1::CreateSessionRequest { model: policy.into() }).await?.into_inner().session_id;
                let act = act.clone();
                tasks.push(tokio::spawn(async move {
                    for _ in 0..n / 4 {
                        cc.act(act(id)).await?;
                    }
                    Ok::<_, tonic::Status>(())
                }));
            }
            for task in tasks {
                task.await??;
            }
            let rate = (clients * (n / 4)) as f64 / t.elapsed().as_secs_f64();
            println!("  throughput with {clients} concurrent sessions: {rate:.0} actions/s");
            report.insert("act_64_throughput_per_s".into(), rate.into());
        } else {
            println!("\n(no bench-compact policy in the registry: run scripts/make_test_policy.py for the Act numbers)");
        }
        cancel.cancel();
        let _ = server.await;
        // The model is dropped (its ONNX Runtime profile written) on the actor's thread.
        let _ = tokio::time::timeout(Duration::from_secs(10), features_ended).await;
        if let Some(path) = json {
            std::fs::write(&path, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    })
}
