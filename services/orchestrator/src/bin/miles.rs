//! `miles`: the user's command line. Talks to the orchestrator daemon (`start`, `watch`,
//! `cancel`, `list`, `get`, and the shortcuts `train`, `eval`, `calibrate`), and `miles run`,
//! which starts the simulator, the perception service and the daemon on loopback and runs the
//! whole MILES pipeline on one task, printing the result table. `--json` prints results as
//! JSON instead; the exit status says how a command ended ([`exit`]).

#[path = "miles/exit.rs"]
mod exit;

use std::io::{BufRead, IsTerminal, Write};
use std::path::PathBuf;
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use miles_proto::client::{ClientSecurity, ClientSecurityArgs, Conn};
use miles_proto::v1::{self, orchestrator_client::OrchestratorClient};
use tokio_stream::StreamExt;

#[derive(Parser)]
#[command(
    name = "miles",
    version,
    about = "Teach a robot a task from one demonstration (MILES)"
)]
struct Cli {
    #[command(flatten)]
    log: miles_proto::server::LogArgs,
    /// The orchestrator daemon.
    #[arg(
        long,
        env = "MILES_ADDR",
        default_value = "127.0.0.1:50053",
        global = true
    )]
    addr: String,
    #[command(flatten)]
    security: miles_proto::client::ClientSecurityArgs,
    /// Print each result as JSON on stdout (a job as `miles get --json` shows it, `list` as an
    /// array); progress stays on stderr.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(clap::Args, Clone, Default)]
struct JobArgs {
    #[arg(long)]
    task: Option<String>,
    /// The run directory name under <data>/runs (default: the task).
    #[arg(long)]
    run: Option<String>,
    /// Job config overrides as a JSON object, e.g. '{"collection":{"trajectories_per_waypoint":5}}'.
    #[arg(long)]
    config: Option<String>,
    /// One override, dotted path = JSON value (repeatable), e.g. --set collection.theta=0.9.
    #[arg(long = "set", value_name = "PATH=VALUE")]
    set: Vec<String>,
}

/// `miles eval`'s flags: what to evaluate, on which seeds, under which variation.
#[derive(clap::Args)]
struct EvalArgs {
    /// The MILES policy to deploy (default <task>-miles).
    #[arg(long)]
    policy: Option<String>,
    #[arg(long)]
    episodes: Option<u64>,
    /// Seeds A..B (B exclusive); default the validation seeds 11000 + episodes.
    #[arg(long, conflicts_with = "test_block")]
    seeds: Option<String>,
    /// Test block K (seeds 40000 + 1000 K, …, `--episodes` of them, default 50): for a
    /// reported table, once, after every choice is frozen (docs/evaluation.md#seeds).
    #[arg(long)]
    test_block: Option<u64>,
    /// Comma-separated methods: miles, replay, bc-demo; or self-replay (a Self-Replay run).
    #[arg(long)]
    methods: Option<String>,
    /// Scene variation, e.g. lighting=0.5,camera_noise=0.02,distractors=2,shadows=true.
    #[arg(long)]
    variation: Option<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Start the simulator, perception and orchestrator on loopback and run the MILES
    /// pipeline (demo → collection → training → evaluation) on one task.
    Run {
        #[command(flatten)]
        job: JobArgs,
        /// Evaluation episodes per method (validation seeds 11000, 11001, …).
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        /// Evaluate on test block K instead (seeds 40000 + 1000 K, …): for a reported table,
        /// once, after every choice is frozen (docs/evaluation.md#seeds).
        #[arg(long)]
        test_block: Option<u64>,
        /// Z, augmentation trajectories per waypoint.
        #[arg(long)]
        trajectories: Option<usize>,
        /// Training budget of the MILES policy in epochs of 50 steps (default: the daemon's, 30).
        #[arg(long)]
        epochs: Option<u32>,
        /// Where the daemon keeps runs and jobs.
        #[arg(long, default_value = "out/miles-run")]
        data: PathBuf,
        /// Models directory (ONNX Runtime, DINO; policies get registered here).
        #[arg(long, env = "MILES_MODELS", default_value = ".cache/models")]
        models: PathBuf,
        /// Directory of the service binaries (default: this binary's).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
        /// The robot server to start on loopback: `sim` (miles-sim) or `robosuite` (the
        /// robosuite bridge, services/robosuite-bridge: its venv from scripts/robosuite-env.sh).
        #[arg(long, value_enum, default_value_t = RobotServer::Sim, conflicts_with = "robot")]
        robot_server: RobotServer,
        /// A robot server already running (any miles.v1 RobotControl + SimControl) instead;
        /// repeat it for a pool of robots.
        #[arg(long, value_name = "ADDR")]
        robot: Vec<String>,
        /// How many robot servers to start on loopback: a pool that the evaluation's episodes
        /// and the collection's demonstration segments spread across (on this machine's cores).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=64), conflicts_with = "robot")]
        robots: u16,
        /// A task plug-in file the robosuite bridge loads (its README's "Adding a task"), e.g.
        /// services/robosuite-bridge/plugins/nut_assembly_square_narrow.py; repeatable.
        #[arg(long, value_name = "FILE", conflicts_with = "robot")]
        task_module: Vec<PathBuf>,
        /// Record the jobs with Rerun: a directory (one `<job>.rrd` each) or a viewer's
        /// address (`rerun+http://127.0.0.1:9876/proxy`); needs a daemon built with the
        /// `rerun` feature.
        #[arg(long, value_name = "DIR|URL")]
        rerun: Option<String>,
    },
    /// Start a job: pipeline, demo, collect, train, evaluate, calibrate, self-replay, multi-demo or multi-stage.
    Start {
        kind: String,
        #[command(flatten)]
        job: JobArgs,
        /// Follow its progress until it ends.
        #[arg(long)]
        watch: bool,
    },
    /// Follow a job's progress until it ends.
    Watch { id: String },
    /// Cancel a job (the arm is stopped; the trainer's last checkpoint stays).
    Cancel { id: String },
    /// Jobs, newest first.
    List,
    /// One job, with its configuration and result.
    Get { id: String },
    /// Train the run's MILES policy (and the demo-only baseline) and watch.
    Train {
        #[command(flatten)]
        job: JobArgs,
        /// Epochs of 50 steps for the MILES policy (default: the daemon's, 30).
        #[arg(long)]
        epochs: Option<u32>,
    },
    /// Evaluate on held-out seeds against the baselines and watch; prints the table, writes a
    /// PNG plot.
    Eval {
        #[command(flatten)]
        job: JobArgs,
        #[command(flatten)]
        eval: EvalArgs,
    },
    /// Calibrate the disturbance threshold θ against the simulator's ground truth.
    Calibrate {
        #[command(flatten)]
        job: JobArgs,
        /// Comma-separated tasks (default: usb_insertion, open_lid, plug_in_socket, pick_and_place).
        #[arg(long)]
        tasks: Option<String>,
        #[arg(long)]
        seeds_per_task: Option<u64>,
        #[arg(long)]
        checks: Option<usize>,
    },
}

fn kind(name: &str) -> Result<v1::JobKind> {
    Ok(match name {
        "pipeline" => v1::JobKind::Pipeline,
        "demo" => v1::JobKind::Demo,
        "collect" => v1::JobKind::Collect,
        "train" => v1::JobKind::Train,
        "evaluate" | "eval" => v1::JobKind::Evaluate,
        "calibrate" => v1::JobKind::Calibrate,
        "self-replay" | "self_replay" => v1::JobKind::SelfReplay,
        "multi-demo" | "multi_demo" => v1::JobKind::MultiDemo,
        "multi-stage" | "multi_stage" => v1::JobKind::MultiStage,
        _ => {
            return Err(exit::usage(format!(
                "unknown job kind {name:?}: pipeline, demo, collect, train, evaluate, calibrate, self-replay, multi-demo, multi-stage"
            )));
        }
    })
}

/// `--config` and `--set` as one JSON object.
fn overrides(job: &JobArgs, mut extra: serde_json::Value) -> Result<serde_json::Value> {
    let mut o = match &job.config {
        Some(c) => serde_json::from_str(c)
            .map_err(|e| exit::usage(format!("--config is not a JSON object: {e}")))?,
        None => serde_json::json!({}),
    };
    miles_orchestrator::registry::merge(&mut o, &std::mem::take(&mut extra));
    for s in &job.set {
        let (path, value) = s
            .split_once('=')
            .ok_or_else(|| exit::usage(format!("--set {s}: expected PATH=VALUE")))?;
        let value: serde_json::Value =
            serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.into()));
        let mut patch = value;
        for key in path.rsplit('.') {
            patch = serde_json::json!({ key: patch });
        }
        miles_orchestrator::registry::merge(&mut o, &patch);
    }
    Ok(o)
}

async fn client(addr: &str, security: &ClientSecurity) -> Result<OrchestratorClient<Conn>> {
    let ch = security.connect(addr).await.with_context(|| {
        format!("no orchestrator at {addr} (start miles-orchestrator, or use `miles run`)")
    })?;
    Ok(OrchestratorClient::new(ch).max_decoding_message_size(64 << 20))
}

async fn start(
    c: &mut OrchestratorClient<Conn>,
    kind: v1::JobKind,
    job: &JobArgs,
    extra: serde_json::Value,
) -> Result<v1::Job> {
    let j = c
        .start_job(v1::StartJobRequest {
            kind: kind as i32,
            task: job.task.clone().unwrap_or_default(),
            run: job.run.clone().unwrap_or_default(),
            config_json: overrides(job, extra)?.to_string(),
        })
        .await
        .map_err(exit::rpc)?
        .into_inner();
    eprintln!(
        "started {} ({} on {}, run {})",
        j.id,
        kind.as_str_name(),
        j.task,
        j.run
    );
    Ok(j)
}

fn state_name(s: i32) -> &'static str {
    match v1::JobState::try_from(s) {
        Ok(v1::JobState::Queued) => "queued",
        Ok(v1::JobState::Running) => "running",
        Ok(v1::JobState::Succeeded) => "succeeded",
        Ok(v1::JobState::Failed) => "failed",
        Ok(v1::JobState::Cancelled) => "cancelled",
        _ => "?",
    }
}

/// Streams a job's events: on a terminal, an indicatif progress bar for counted steps
/// (epochs, episodes, checks) and a spinner for trajectories kept, other events printed above
/// it; lines otherwise. Returns the finished job.
async fn watch(c: &mut OrchestratorClient<Conn>, id: &str) -> Result<v1::Job> {
    let tty = std::io::stderr().is_terminal();
    let counted_style = ProgressStyle::with_template("[{prefix:9}] {bar:24} {pos}/{len} {msg}")?
        .progress_chars("█▌░");
    let kept_style = ProgressStyle::with_template("[{prefix:9}] {spinner} {msg}")?;
    let mut bar: Option<ProgressBar> = None;
    let mut stream = c
        .watch_job(v1::WatchJobRequest {
            id: id.into(),
            from_seq: 0,
        })
        .await
        .map_err(exit::rpc)?
        .into_inner();
    while let Some(e) = stream.next().await {
        let e = e.map_err(|s| exit::rpc(s).context("watching the job"))?;
        let counted = e.total > 0 && matches!(e.kind.as_str(), "epoch" | "episode" | "check");
        if tty && (counted || e.kind == "kept") {
            let b = bar.get_or_insert_with(ProgressBar::no_length);
            b.set_prefix(e.stage.clone());
            if counted {
                b.set_style(counted_style.clone());
                b.set_length(e.total.into());
                b.set_position(e.current.into());
            } else {
                b.set_style(kept_style.clone());
                b.tick();
            }
            b.set_message(e.message);
            continue;
        }
        if e.kind == "kept" {
            continue;
        }
        let line = format!("[{:9}] {}", e.stage, e.message);
        match &bar {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(c.get_job(v1::GetJobRequest { id: id.into() })
        .await
        .map_err(exit::rpc)?
        .into_inner())
}

/// A job as `--json` prints it: its record, with the configuration and result parsed.
fn job_json(j: &v1::Job) -> serde_json::Value {
    let parsed = |s: &str| serde_json::from_str::<serde_json::Value>(s).unwrap_or_default();
    serde_json::json!({
        "id": j.id,
        "kind": v1::JobKind::try_from(j.kind).map(|k| k.as_str_name()).unwrap_or("?"),
        "state": state_name(j.state), "task": j.task, "run": j.run,
        "stage": j.stage, "progress": {"current": j.progress_current, "total": j.progress_total},
        "message": j.message, "error": j.error, "resumes": j.resumes,
        "created_unix_s": j.created_unix_s, "started_unix_s": j.started_unix_s,
        "finished_unix_s": j.finished_unix_s,
        "config": parsed(&j.config_json),
        "result": parsed(&j.result_json),
    })
}

fn print_json(v: &serde_json::Value) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

/// Prints the finished job (its result's markdown, or with `json` the whole job); fails with
/// the job's own exit status unless it succeeded.
fn finish(j: &v1::Job, json: bool) -> Result<serde_json::Value> {
    let result: serde_json::Value = serde_json::from_str(&j.result_json).unwrap_or_default();
    if json {
        print_json(&job_json(j))?;
    } else {
        if let Some(md) = result["markdown"].as_str() {
            println!("{md}");
        }
        if let Some(p) = result["plot"].as_str() {
            println!("plot: {p}");
        }
    }
    match exit::job_ended(j) {
        None => Ok(result),
        Some(e) => Err(e),
    }
}

/// A child service on a free loopback port; killed on drop.
struct Service {
    child: Child,
    addr: String,
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Which robot server `miles run` starts.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RobotServer {
    Sim,
    Robosuite,
}

fn spawn_service(bin: &std::path::Path, args: &[&str], log: &std::path::Path) -> Result<Service> {
    let mut command = Command::new(bin);
    command.args(args);
    spawn_command(&bin.display().to_string(), command, log)
}

/// The robosuite bridge serving `task`, from the venv scripts/robosuite-env.sh makes (or
/// `MILES_ROBOSUITE_PYTHON`), run from the source tree (`MILES_ROBOSUITE_BRIDGE`, default
/// ./services/robosuite-bridge).
fn spawn_robosuite_bridge(
    task: &str,
    task_modules: &[PathBuf],
    log: &std::path::Path,
) -> Result<Service> {
    let python = std::env::var_os("MILES_ROBOSUITE_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(".cache/robosuite-venv/bin/python"));
    let dir = std::env::var_os("MILES_ROBOSUITE_BRIDGE")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("services/robosuite-bridge"));
    anyhow::ensure!(
        python.is_file() && dir.join("miles_bridge").is_dir(),
        "the robosuite bridge needs {} and {}: run `bash scripts/robosuite-env.sh` from the \
         repository root (or set MILES_ROBOSUITE_PYTHON / MILES_ROBOSUITE_BRIDGE)",
        python.display(),
        dir.display()
    );
    let mut command = Command::new(std::path::absolute(&python)?);
    command
        .args(["-m", "miles_bridge", "--task", task])
        .current_dir(dir);
    for module in task_modules {
        // Absolute: the bridge runs from its own directory.
        command
            .arg("--task-module")
            .arg(std::path::absolute(module)?);
    }
    spawn_command("miles-robosuite-bridge", command, log)
}

fn spawn_command(name: &str, mut command: Command, log: &std::path::Path) -> Result<Service> {
    let mut child = command
        .args(["--listen", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(log)?)
        .spawn()
        .with_context(|| format!("starting {name}"))?;
    let stdout = child.stdout.take().expect("piped");
    let mut lines = std::io::BufReader::new(stdout).lines();
    let t0 = Instant::now();
    loop {
        match lines.next() {
            Some(Ok(l)) => {
                if let Some((_, addr)) = l.split_once(" listening on ") {
                    let addr = addr.trim().to_string();
                    // Keep draining its stdout so it never blocks on a full pipe.
                    std::thread::spawn(move || for _ in lines {});
                    return Ok(Service { child, addr });
                }
            }
            _ => {
                let _ = child.kill();
                bail!("{name} exited before listening; see {}", log.display());
            }
        }
        if t0.elapsed() > Duration::from_secs(120) {
            bail!("{name} did not start in 2 min");
        }
    }
}

/// What `miles run` was asked for, besides the job's own flags.
struct RunOptions {
    seeds: Vec<u64>,
    trajectories: Option<usize>,
    epochs: Option<u32>,
    data: PathBuf,
    models: PathBuf,
    bin_dir: Option<PathBuf>,
    robot: RobotPool,
    rerun: Option<String>,
    json: bool,
}

/// The robots of a `miles run`: servers already running (`addrs`), or `start` of `server`'s
/// kind started on loopback.
struct RobotPool {
    server: RobotServer,
    addrs: Vec<String>,
    start: usize,
    /// Task plug-ins for the robosuite bridges started.
    task_modules: Vec<PathBuf>,
}

async fn run(job: JobArgs, opts: RunOptions) -> Result<()> {
    let RunOptions {
        seeds,
        data,
        models,
        ..
    } = &opts;
    let t0 = Instant::now();
    let bin_dir = match opts.bin_dir.clone() {
        Some(d) => d,
        None => std::env::current_exe()?
            .parent()
            .context("binary directory")?
            .to_path_buf(),
    };
    let bin = |n: &str| -> Result<PathBuf> {
        let p = bin_dir.join(n);
        anyhow::ensure!(
            p.is_file(),
            "{} missing: build the workspace (cargo build) first",
            p.display()
        );
        Ok(p)
    };
    anyhow::ensure!(
        // miles-perception's DEFAULT_FEATURE_MODEL (this crate does not link perception).
        models.join("dino-int8-112-b8").is_dir() && models.join("onnxruntime").is_dir(),
        "{} lacks the ONNX Runtime library or the DINO model: run scripts/fetch-models.sh",
        models.display()
    );
    std::fs::create_dir_all(data)?;
    let models_s = models.to_string_lossy().to_string();
    let data_s = data.to_string_lossy().to_string();
    let mut job = job;
    let server = opts.robot.server;
    let mut robot_servers = vec![];
    if opts.robot.addrs.is_empty() {
        for k in 0..opts.robot.start {
            // One log per robot server: miles-sim.log, or miles-sim-0.log, miles-sim-1.log, …
            let log = |name: &str| match opts.robot.start {
                1 => data.join(format!("{name}.log")),
                _ => data.join(format!("{name}-{k}.log")),
            };
            robot_servers.push(match server {
                RobotServer::Sim => spawn_service(&bin("miles-sim")?, &[], &log("miles-sim"))?,
                RobotServer::Robosuite => {
                    let task = job.task.get_or_insert_with(|| "lift".into()).clone();
                    spawn_robosuite_bridge(
                        &task,
                        &opts.robot.task_modules,
                        &log("miles-robosuite-bridge"),
                    )?
                }
            });
        }
    }
    let robot_addrs: Vec<String> = match opts.robot.addrs.is_empty() {
        true => robot_servers.iter().map(|s| s.addr.clone()).collect(),
        false => opts.robot.addrs.clone(),
    };
    let perception = spawn_service(
        &bin("miles-perception")?,
        &["--models", &models_s],
        &data.join("miles-perception.log"),
    )?;
    let trainer = bin("miles-trainer")?.to_string_lossy().to_string();
    let mut daemon_args: Vec<&str> = robot_addrs
        .iter()
        .flat_map(|a| ["--robot", a.as_str()])
        .collect();
    daemon_args.extend([
        "--perception",
        &perception.addr,
        "--data",
        &data_s,
        "--models",
        &models_s,
        "--trainer",
        &trainer,
        "--no-resume",
    ]);
    if let Some(r) = &opts.rerun {
        daemon_args.extend(["--rerun", r]);
    }
    let daemon = spawn_service(
        &bin("miles-orchestrator")?,
        &daemon_args,
        &data.join("miles-orchestrator.log"),
    )?;
    eprintln!(
        "services up in {:.1} s: robot {}, perception {}, orchestrator {} (logs in {})",
        t0.elapsed().as_secs_f64(),
        robot_addrs.join(", "),
        perception.addr,
        daemon.addr,
        data.display()
    );
    let mut c = client(&daemon.addr, &ClientSecurityArgs::default().load()?).await?;
    let mut extra = serde_json::json!({
        "evaluation": {"seeds": seeds},
    });
    if server == RobotServer::Robosuite {
        // robosuite places its objects with its own samplers and has no distractors: the
        // evaluation's scene variation is robosuite's default (docs/evaluation.md).
        extra["evaluation"]["variation"] =
            serde_json::to_value(miles_orchestrator::config::Variation::default())?;
    }
    if let Some(e) = opts.epochs {
        extra["train_args"] =
            serde_json::json!(["--epochs", e.to_string(), "--steps-per-epoch", "50"]);
    }
    if let Some(z) = opts.trajectories {
        extra["collection"] = serde_json::json!({ "trajectories_per_waypoint": z });
    }
    let j = start(&mut c, v1::JobKind::Pipeline, &job, extra).await?;
    // Ctrl-C or SIGTERM cancels the job (the arm is stopped) and takes the services down with
    // `miles run`: nothing it started outlives it.
    let mut watcher = c.clone();
    let j = tokio::select! {
        j = watch(&mut watcher, &j.id) => j?,
        sig = interrupted() => {
            eprintln!("{sig}: cancelling {} and stopping the services", j.id);
            let _ = c.cancel_job(v1::CancelJobRequest { id: j.id.clone() }).await;
            let _ = tokio::time::timeout(Duration::from_secs(30), watch(&mut c, &j.id)).await;
            drop((daemon, perception, robot_servers));
            return Err(exit::Failed { status: exit::INTERRUPTED, message: format!("{sig}: job {} cancelled", j.id) }.into());
        }
    };
    let result = finish(&j, opts.json)?;
    let out = data.join("runs").join(&j.run).join("pipeline.json");
    std::fs::write(&out, serde_json::to_vec_pretty(&result)?)?;
    eprintln!(
        "\n`miles run` took {:.0} s end to end; report in {}",
        t0.elapsed().as_secs_f64(),
        out.display()
    );
    drop((daemon, perception, robot_servers));
    Ok(())
}

/// Resolves on the first Ctrl-C or SIGTERM, naming it.
async fn interrupted() -> &'static str {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("a SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => "interrupted",
        _ = term.recv() => "terminated",
    }
}

fn parse_variation(s: &str) -> Result<serde_json::Value> {
    let mut v = serde_json::json!({});
    for kv in s.split(',').filter(|s| !s.is_empty()) {
        let (k, val) = kv
            .split_once('=')
            .ok_or_else(|| exit::usage(format!("--variation {kv}: expected key=value")))?;
        const KEYS: [&str; 10] = [
            "lighting",
            "camera_noise",
            "distractors",
            "distractors_in_view",
            "shadows",
            "wrench_noise",
            "placement_position_m",
            "placement_yaw_rad",
            "grasp_offset_m",
            "grasp_yaw_rad",
        ];
        if !KEYS.contains(&k) {
            return Err(exit::usage(format!(
                "--variation: unknown key {k} ({})",
                KEYS.join(", ")
            )));
        }
        v[k] =
            serde_json::from_str(val).map_err(|e| exit::usage(format!("--variation {kv}: {e}")))?;
    }
    Ok(v)
}

/// `episodes` validation seeds, or of test block `test_block`.
fn evaluation_seeds(episodes: u64, test_block: Option<u64>) -> Result<Vec<u64>> {
    match test_block {
        None => Ok(miles::seeds::validation(episodes)),
        Some(k) => miles::seeds::test_block(k, episodes).ok_or_else(|| {
            exit::usage(format!(
                "--test-block {k} --episodes {episodes}: a test block holds {} seeds",
                miles::seeds::TEST_BLOCK_LEN
            ))
        }),
    }
}

fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let bad = || exit::usage(format!("--seeds {s}: expected A..B with A < B"));
    let (a, b) = s.split_once("..").ok_or_else(bad)?;
    let (a, b): (u64, u64) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
    if a >= b {
        return Err(bad());
    }
    Ok((a..b).collect())
}

#[tokio::main]
async fn main() -> ExitCode {
    // clap's own: --help and --version print and exit 0, a usage error exits 2.
    let cli = Cli::parse();
    miles_proto::server::init_logging("warn", cli.log.log_format);
    match command(cli).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit::status_of(&e))
        }
    }
}

async fn command(cli: Cli) -> Result<()> {
    let json = cli.json;
    if let Cmd::Run {
        job,
        episodes,
        test_block,
        trajectories,
        epochs,
        data,
        models,
        bin_dir,
        robot_server,
        robot,
        robots,
        task_module,
        rerun,
    } = cli.command
    {
        anyhow::ensure!(
            task_module.is_empty() || robot_server == RobotServer::Robosuite,
            "--task-module is a robosuite bridge plug-in: it needs --robot-server robosuite"
        );
        if let Some(m) = task_module.iter().find(|m| !m.is_file()) {
            anyhow::bail!("--task-module {}: no such file", m.display());
        }
        let seeds = evaluation_seeds(episodes, test_block)?;
        let robot = RobotPool {
            server: robot_server,
            addrs: robot,
            start: robots.into(),
            task_modules: task_module,
        };
        let opts = RunOptions {
            seeds,
            trajectories,
            epochs,
            data,
            models,
            bin_dir,
            robot,
            rerun,
            json,
        };
        return run(job, opts).await;
    }
    let mut c = client(&cli.addr, &cli.security.load()?).await?;
    match cli.command {
        Cmd::Run { .. } => unreachable!("handled above"),
        Cmd::Start {
            kind: k,
            job,
            watch: w,
        } => start_job(&mut c, &k, &job, w, json).await,
        Cmd::Watch { id } => finish(&watch(&mut c, &id).await?, json).map(|_| ()),
        Cmd::Cancel { id } => cancel(&mut c, id, json).await,
        Cmd::List => list(&mut c, json).await,
        Cmd::Get { id } => get(&mut c, id, json).await,
        Cmd::Train { job, epochs } => train(&mut c, &job, epochs, json).await,
        Cmd::Eval { job, eval } => {
            let e = evaluation_overrides(eval)?;
            let j = start(&mut c, v1::JobKind::Evaluate, &job, e).await?;
            finish(&watch(&mut c, &j.id).await?, json).map(|_| ())
        }
        Cmd::Calibrate {
            job,
            tasks,
            seeds_per_task,
            checks,
        } => calibrate(&mut c, &job, (tasks, seeds_per_task, checks), json).await,
    }
}

type Client = OrchestratorClient<Conn>;

/// `miles start KIND`: the job's id (with `--json`, the job), or with `--watch` its events to
/// the end.
async fn start_job(c: &mut Client, k: &str, job: &JobArgs, w: bool, json: bool) -> Result<()> {
    let j = start(c, kind(k)?, job, serde_json::json!({})).await?;
    if w {
        finish(&watch(c, &j.id).await?, json)?;
    } else if json {
        print_json(&job_json(&j))?;
    } else {
        println!("{}", j.id);
    }
    Ok(())
}

async fn cancel(c: &mut Client, id: String, json: bool) -> Result<()> {
    let j = c
        .cancel_job(v1::CancelJobRequest { id })
        .await
        .map_err(exit::rpc)?
        .into_inner();
    if json {
        return print_json(&job_json(&j));
    }
    println!("{}: {} (cancel requested)", j.id, state_name(j.state));
    Ok(())
}

/// `miles list`: every job, newest first, with its stage and progress.
async fn list(c: &mut Client, json: bool) -> Result<()> {
    let jobs = c
        .list_jobs(v1::ListJobsRequest { states: vec![] })
        .await
        .map_err(exit::rpc)?
        .into_inner()
        .jobs;
    if json {
        return print_json(&jobs.iter().map(job_json).collect());
    }
    println!(
        "{:16} {:10} {:16} {:10} {:>9}  message",
        "id", "state", "task", "stage", "progress"
    );
    for j in jobs {
        println!(
            "{:16} {:10} {:16} {:10} {:>4}/{:<4}  {}",
            j.id,
            state_name(j.state),
            j.task,
            j.stage,
            j.progress_current,
            j.progress_total,
            j.message
        );
    }
    Ok(())
}

/// `miles get ID`: one job, as a line (and its result) or as JSON. A job that failed is not
/// an error of `get`: it exits 0 with the record.
async fn get(c: &mut Client, id: String, json: bool) -> Result<()> {
    let j = c
        .get_job(v1::GetJobRequest { id })
        .await
        .map_err(exit::rpc)?
        .into_inner();
    if json {
        return print_json(&job_json(&j));
    }
    println!(
        "{} {} on {} (run {}), stage {} {}/{}: {}{}",
        j.id,
        state_name(j.state),
        j.task,
        j.run,
        j.stage,
        j.progress_current,
        j.progress_total,
        j.message,
        if j.error.is_empty() {
            String::new()
        } else {
            format!("\nerror: {}", j.error)
        }
    );
    let _ = finish(&j, false);
    Ok(())
}

/// `miles train`: a train job, watched; prints the registered versions.
async fn train(c: &mut Client, job: &JobArgs, epochs: Option<u32>, json: bool) -> Result<()> {
    let extra = match epochs {
        Some(e) => {
            serde_json::json!({"train_args": ["--epochs", e.to_string(), "--steps-per-epoch", "50"]})
        }
        None => serde_json::json!({}),
    };
    let j = start(c, v1::JobKind::Train, job, extra).await?;
    let r = finish(&watch(c, &j.id).await?, json)?;
    if json {
        return Ok(());
    }
    for p in r["policies"].as_array().into_iter().flatten() {
        println!(
            "registered {} v{} ({:.0} s)",
            p["name"].as_str().unwrap_or(""),
            p["version"],
            p["wall_s"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}

/// `miles eval`'s flags as the job's `evaluation` overrides.
fn evaluation_overrides(a: EvalArgs) -> Result<serde_json::Value> {
    let EvalArgs {
        policy,
        episodes,
        seeds,
        test_block,
        methods,
        variation,
    } = a;
    let mut e = serde_json::json!({});
    if let Some(p) = policy {
        e["policy"] = p.into();
    }
    match (seeds, episodes, test_block) {
        (Some(s), n, _) => {
            let mut s = parse_seeds(&s)?;
            if let Some(n) = n {
                s.truncate(n as usize);
            }
            e["seeds"] = serde_json::json!(s);
        }
        (None, n, Some(k)) => e["seeds"] = evaluation_seeds(n.unwrap_or(50), Some(k))?.into(),
        (None, Some(n), None) => e["seeds"] = evaluation_seeds(n, None)?.into(),
        (None, None, None) => {}
    }
    if let Some(m) = methods {
        e["methods"] = serde_json::json!(m.split(',').collect::<Vec<_>>());
    }
    if let Some(v) = variation {
        e["variation"] = parse_variation(&v)?;
    }
    Ok(serde_json::json!({"evaluation": e}))
}

/// `miles calibrate`: a calibrate job, watched; prints the calibrated θ.
async fn calibrate(
    c: &mut Client,
    job: &JobArgs,
    (tasks, seeds_per_task, checks): (Option<String>, Option<u64>, Option<usize>),
    json: bool,
) -> Result<()> {
    let mut e = serde_json::json!({});
    if let Some(t) = tasks {
        e["tasks"] = serde_json::json!(t.split(',').collect::<Vec<_>>());
    }
    if let Some(s) = seeds_per_task {
        e["seeds_per_task"] = s.into();
    }
    if let Some(n) = checks {
        e["checks"] = n.into();
    }
    let overrides = serde_json::json!({"calibration": e});
    let j = start(c, v1::JobKind::Calibrate, job, overrides).await?;
    let r = finish(&watch(c, &j.id).await?, json)?;
    if !json {
        println!(
            "calibrated θ = {:.3} (jobs use it with --set use_calibrated_theta=true)",
            r["theta"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let _ = std::io::stdout().flush();
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_command_line_is_well_formed() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
