//! `miles-trainer`: train a policy from a dataset directory as a batch job (this machine or
//! another one), or measure training throughput.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use miles_trainer::bench::PeerAdamW;
use miles_trainer::keypoints::{self, KeypointTrainConfig};
use miles_trainer::nets::Architecture;
use miles_trainer::store_job::StoreJob;
use miles_trainer::train::{self, Progress, TrainConfig};
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
#[command(
    name = "miles-trainer",
    version,
    propagate_version = true,
    about = "Train MILES / Self-Replay policies and export them to ONNX"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a BC policy on a dataset and register it under <models>/policies/<name>/<version>.
    Train(Box<TrainArgs>),
    /// Train Self-Replay's keypoint network (DSAE + reaching, stage and reached heads) on a
    /// Self-Replay dataset and register it like a policy (manifest kind "self_replay").
    TrainKeypoints(Box<KeypointArgs>),
    /// Training throughput (frames/s) of the BC networks and the Self-Replay keypoint network
    /// on synthetic data.
    Bench {
        #[arg(long, default_value_t = 64)]
        image_size: u32,
        #[arg(long, default_value_t = 6)]
        steps: usize,
        #[arg(long, value_enum)]
        architecture: Option<Architecture>,
        /// Also run the same networks and step in PyTorch (benches/reference/torch_bench.py)
        /// with as many threads, and print both side by side with the ratio.
        #[arg(long)]
        compare: bool,
        /// With --compare: measure burn then PyTorch this many times, alternated, and print
        /// each network's median ratio and its range (one shared machine's speed drifts from
        /// minute to minute by more than the gaps measured).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
        /// The Python that imports torch (`bash scripts/torch-env.sh` installs one).
        #[arg(
            long,
            env = "MILES_TORCH_PYTHON",
            default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.cache/torch-venv/bin/python")
        )]
        python: PathBuf,
        /// With --compare: PyTorch's AdamW as it defaults on the CPU (a loop of tensor ops
        /// per parameter) or `fused=True` (one kernel; the LibTorch backend's step is fused).
        #[arg(long, value_enum, default_value_t = PeerAdamW::ForLoop, requires = "compare")]
        peer_adamw: PeerAdamW,
        /// With --compare: the BC networks' steps in turns of this many, burn's and PyTorch's
        /// alternating between two live processes for --steps steps each (instead of whole
        /// runs one after the other), and the ratio of their median steps.
        #[arg(long, value_parser = clap::value_parser!(u32).range(1..), requires = "compare", conflicts_with = "rounds")]
        turns: Option<u32>,
    },
    /// Append every episode of each `--dataset` to the dataset at `--into` (made if missing):
    /// MILES B.5's shared policy trains on the training instances' fused datasets merged.
    Merge {
        #[arg(long)]
        into: PathBuf,
        #[arg(long, required = true)]
        dataset: Vec<PathBuf>,
    },
    /// Print what a dataset holds (miles' or any LeRobot v3.0 dataset with embedded images)
    /// as JSON: its totals and episodes; with `--frames`, every frame's image digest
    /// (SHA-256 of the RGB bytes) and vectors, for comparing readers.
    Inspect {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        frames: bool,
    },
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Dataset directory (LeRobot layout, see miles::store).
    #[arg(long)]
    dataset: PathBuf,
    /// A JSON file with any TrainConfig fields; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    models: Option<PathBuf>,
    #[arg(long)]
    name: Option<String>,
    #[arg(long, value_enum)]
    architecture: Option<Architecture>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long)]
    seq_len: Option<usize>,
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    #[arg(long)]
    learning_rate: Option<f64>,
    #[arg(long)]
    image_size: Option<u32>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    work_dir: Option<PathBuf>,
    #[arg(long)]
    no_augment: bool,
    /// Progress as JSON lines on stdout instead of a progress bar.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    store: StoreArgs,
}

/// Training on a machine that shares no disk with the daemon (a cluster's pod).
#[derive(clap::Args)]
struct StoreArgs {
    /// An object store (s3://…, gs://…, az://…, file:///…; credentials from AWS_* / GOOGLE_* /
    /// AZURE_*): `--dataset` and `--work-dir` are then keys under it, pulled before training;
    /// checkpoints are pushed after every epoch and the new version to its `policies/`.
    #[arg(long, value_name = "URL")]
    store: Option<String>,
    /// The local working copy with `--store` (emptied first; the same path on every attempt,
    /// so a retried job resumes its checkpoint).
    #[arg(long, default_value = "/tmp/miles-trainer")]
    scratch: PathBuf,
}

#[derive(clap::Args)]
struct KeypointArgs {
    #[arg(long)]
    dataset: PathBuf,
    /// A JSON file with any KeypointTrainConfig fields; flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    models: Option<PathBuf>,
    #[arg(long)]
    name: Option<String>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    #[arg(long)]
    batch_size: Option<usize>,
    #[arg(long)]
    keypoints: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    store: StoreArgs,
}

fn merge_cmd(into: &std::path::Path, datasets: &[PathBuf]) -> Result<()> {
    let mut out = miles_store::DatasetStore::open(into)?;
    for d in datasets {
        let n = out.append_from(&miles_store::DatasetStore::open_read_only(d)?)?;
        eprintln!("{}: {n} episodes", d.display());
    }
    println!(
        "{}: {} episodes, {} frames",
        into.display(),
        out.episodes().len(),
        out.total_frames()
    );
    Ok(())
}

fn inspect_cmd(dataset: &std::path::Path, frames: bool) -> Result<()> {
    use sha2::Digest;
    let store = miles_store::DatasetStore::open_read_only(dataset)?;
    let mut episodes = Vec::new();
    let all = if frames {
        store.read_all()?
    } else {
        Vec::new()
    };
    for (i, e) in store.episodes().iter().enumerate() {
        let mut j = serde_json::json!({
            "episode_index": e.episode_index,
            "tasks": e.tasks,
            "kind": e.kind,
            "waypoint": e.waypoint,
            "length": e.length,
            "dataset_from_index": e.from,
            "dataset_to_index": e.to,
        });
        if let Some(ep) = all.get(i) {
            j["width"] = ep.width.into();
            j["height"] = ep.height.into();
            j["fps"] = ep.fps.into();
            j["frames"] = ep
                .frames
                .iter()
                .map(|f| {
                    serde_json::json!({
                        "rgb_sha256": format!("{:x}", sha2::Sha256::digest(&f.rgb)),
                        "action": f.action,
                        "state": f.ee_pose,
                        "wrench": f.wrench,
                        "stage": f.stage,
                        "reached": f.reached,
                    })
                })
                .collect();
        }
        episodes.push(j);
    }
    let out = serde_json::json!({
        "root": store.root(),
        "image_size": store.image_size(),
        "total_episodes": store.episodes().len(),
        "total_frames": store.total_frames(),
        "episodes": episodes,
    });
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

fn main() -> Result<()> {
    let heap_kept = miles_trainer::heap::keep_freed_memory();
    // The daemon that spawns it passes its own MILES_LOG_FORMAT on (text, or json lines).
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr);
    if std::env::var("MILES_LOG_FORMAT").is_ok_and(|f| f.eq_ignore_ascii_case("json")) {
        fmt.json().init();
    } else {
        fmt.init();
    }
    tracing::debug!(
        heap_kept,
        "glibc's heap kept between steps (MILES_TRAINER_HEAP)"
    );
    match Cli::parse().command {
        Command::Train(a) => train_cmd(*a),
        Command::TrainKeypoints(a) => keypoints_cmd(*a),
        Command::Inspect { dataset, frames } => inspect_cmd(&dataset, frames),
        Command::Merge { into, dataset } => merge_cmd(&into, &dataset),
        Command::Bench {
            image_size,
            steps,
            architecture,
            compare,
            rounds,
            python,
            peer_adamw,
            turns,
        } => match (compare, turns) {
            (true, Some(k)) => bench_in_turns(
                image_size,
                steps,
                architecture,
                (python.as_path(), peer_adamw),
                k as usize,
            ),
            _ => bench_cmd(
                image_size,
                steps,
                architecture,
                compare.then_some((python.as_path(), rounds, peer_adamw)),
            ),
        },
    }
}

/// `miles-trainer bench`: burn's frames/s per network, and PyTorch's beside them with
/// `--compare` (`rounds` times, alternated).
fn bench_cmd(
    image_size: u32,
    steps: usize,
    architecture: Option<Architecture>,
    compare: Option<(&std::path::Path, u32, PeerAdamW)>,
) -> Result<()> {
    let archs = bc_networks(architecture);
    let Some((python, rounds, adamw)) = compare else {
        bench_burn(&archs, image_size, steps)?;
        return Ok(());
    };
    if miles_trainer::heap::enabled() {
        println!(
            "(PyTorch runs with this process's heap: GLIBC_TUNABLES={}; MILES_TRAINER_HEAP=default leaves both to glibc's defaults)",
            miles_trainer::heap::glibc_tunables()
        );
    }
    let mut ratios: Vec<(&'static str, Vec<f64>)> = Vec::new();
    for round in 1..=rounds {
        if rounds > 1 {
            println!("\n== round {round} of {rounds}");
        }
        let burn = bench_burn(&archs, image_size, steps)?;
        for (name, ratio) in compare_with_pytorch(python, burn, image_size, steps, adamw)? {
            match ratios.iter_mut().find(|(n, _)| *n == name) {
                Some((_, r)) => r.push(ratio),
                None => ratios.push((name, vec![ratio])),
            }
        }
    }
    if rounds > 1 {
        println!("\nburn/pytorch over {rounds} rounds (burn first in each):");
        println!("{:<16} {:>7} {:>13}", "network", "median", "range");
        for (name, r) in ratios {
            let median = miles::stats::median(r.iter().copied());
            let (lo, hi) = miles::stats::range(r.iter().copied());
            let range = format!("{lo:.2}–{hi:.2}");
            println!("{name:<16} {median:>7.2} {range:>13}");
        }
    }
    Ok(())
}

/// `bench --compare --turns K`: each BC network's step, burn's and PyTorch's in turns of `K`.
fn bench_in_turns(
    image_size: u32,
    steps: usize,
    architecture: Option<Architecture>,
    (python, adamw): (&std::path::Path, PeerAdamW),
    per_turn: usize,
) -> Result<()> {
    let archs = bc_networks(architecture);
    let threads = burn_threads();
    for a in archs {
        let mut peer =
            miles_trainer::bench::PeerTurns::start(python, a.name(), image_size, threads, adamw)
                .map_err(anyhow::Error::msg)?;
        let (r, turns) = miles_trainer::bench::throughput_beside(
            a,
            image_size,
            steps,
            Some((&mut peer, per_turn)),
        )?;
        let ms = |v: &[f64]| {
            let (lo, hi) = quartiles(v);
            format!(
                "{:.2} ms ({:.2}–{:.2})",
                median(v) * 1e3,
                lo * 1e3,
                hi * 1e3
            )
        };
        println!(
            "{} {}², burn and PyTorch ({adamw:?} AdamW, {threads} threads) in turns of {per_turn}, {} steps each; median step (quartiles):",
            a.name(),
            image_size,
            turns.ours.len()
        );
        println!("  burn     {}", ms(&turns.ours));
        println!("  pytorch  {}", ms(&turns.peer));
        // Each turn's pair: PyTorch's median step over burn's (burn's pace relative to PyTorch's).
        let per_pair: Vec<f64> = turns
            .ours
            .chunks(per_turn)
            .zip(turns.peer.chunks(per_turn))
            .map(|(o, p)| median(p) / median(o))
            .collect();
        let (lo, hi) = quartiles(&per_pair);
        println!(
            "  burn/pytorch {:.2} (the medians); per turn {:.2} (quartiles {lo:.2}–{hi:.2}, {} turns)",
            median(&turns.peer) / median(&turns.ours),
            median(&per_pair),
            per_pair.len()
        );
        if let Some(p) = r.phases {
            let peer = turns.peer_phases.per_step(turns.peer.len());
            println!("  ms per step by part, mean:");
            println!("    burn     {}", phases_line(&p));
            println!("    pytorch  {}", phases_line(&peer));
        }
    }
    Ok(())
}

/// The BC network asked for, or both.
fn bc_networks(architecture: Option<Architecture>) -> Vec<Architecture> {
    match architecture {
        Some(a) => vec![a],
        None => vec![Architecture::Compact, Architecture::MilesResnet18],
    }
}

fn median(v: &[f64]) -> f64 {
    miles::stats::median(v.iter().copied())
}

fn quartiles(v: &[f64]) -> (f64, f64) {
    miles::stats::quartiles(v.iter().copied())
}

/// burn's rayon pool: RAYON_NUM_THREADS, else one thread per core (the peer gets as many).
fn burn_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// One network's burn measurement: name, frames/s and (BC policies) the step's parts.
type BurnFigure = (&'static str, f64, Option<miles_trainer::bench::Phases>);

/// burn's throughput of each BC network and the keypoint network, printed as measured.
fn bench_burn(archs: &[Architecture], image_size: u32, steps: usize) -> Result<Vec<BurnFigure>> {
    let mut burn = Vec::new();
    for a in archs {
        let r = miles_trainer::bench::throughput(*a, image_size, steps)?;
        println!(
            "{:<16} {}²  batch {}×{}  {:>8.1} frames/s  ({:.3} s/step, {} params)",
            a.name(),
            image_size,
            r.batch,
            r.seq,
            r.frames_per_s,
            r.seconds_per_step,
            r.parameters
        );
        if let Some(p) = r.phases {
            println!("{:<16} {}", "", phases_line(&p));
        }
        burn.push((a.name(), r.frames_per_s, r.phases));
    }
    let d = miles_trainer::nets::DsaeConfig {
        keypoints: 16,
        ..Default::default()
    };
    let r = keypoints::throughput(&d, 32, steps)?;
    println!(
        "{:<16} {}²  batch {}      {:>8.1} frames/s  ({:.3} s/step, {} params, {} keypoints)",
        "self-replay-dsae",
        d.image_size,
        r.batch,
        r.frames_per_s,
        r.seconds_per_step,
        r.parameters,
        d.keypoints
    );
    burn.push(("self-replay-dsae", r.frames_per_s, None));
    Ok(burn)
}

/// The same networks and step in PyTorch right after burn's, printed side by side; returns
/// each network's burn/PyTorch ratio.
fn compare_with_pytorch(
    python: &std::path::Path,
    burn: Vec<BurnFigure>,
    image_size: u32,
    steps: usize,
    adamw: PeerAdamW,
) -> Result<Vec<(&'static str, f64)>> {
    let threads = burn_threads();
    let names: Vec<&str> = burn.iter().map(|(n, _, _)| *n).collect();
    let torch =
        miles_trainer::bench::pytorch_reference(python, &names, image_size, steps, threads, adamw)
            .map_err(anyhow::Error::msg)?;
    let framework = torch.first().map_or("pytorch", |r| r.framework.as_str());
    println!("\nthe same step in {framework} ({threads} threads), frames/s:");
    println!(
        "{:<16} {:>10} {:>10} {:>13}",
        "network", "burn", "pytorch", "burn/pytorch"
    );
    let mut ratios = Vec::new();
    let mut both_phases = Vec::new();
    for (name, fps, phases) in burn {
        let Some(t) = torch.iter().find(|t| t.network == name) else {
            anyhow::bail!("the reference printed nothing for {name}");
        };
        let ratio = fps / t.frames_per_s;
        println!(
            "{name:<16} {fps:>10.1} {:>10.1} {ratio:>13.2}",
            t.frames_per_s
        );
        ratios.push((name, ratio));
        if let (Some(b), Some(p)) = (phases, t.phases) {
            both_phases.push((name, b, p));
        }
    }
    for (name, b, p) in both_phases {
        println!("\n{name}, ms per step:");
        println!("  burn     {}", phases_line(&b));
        println!("  pytorch  {}", phases_line(&p));
    }
    Ok(ratios)
}

/// A step's parts in milliseconds.
fn phases_line(p: &miles_trainer::bench::Phases) -> String {
    format!(
        "upload {:.2}  forward+loss {:.2}  backward {:.2}  optimizer {:.2}",
        p.upload * 1e3,
        p.forward * 1e3,
        p.backward * 1e3,
        p.optimizer * 1e3
    )
}

fn train_cmd(a: TrainArgs) -> Result<()> {
    let mut cfg: TrainConfig = config_file(a.config.as_deref())?;
    cfg.dataset = a.dataset;
    if let Some(v) = a.models {
        cfg.models = v;
    }
    if let Some(v) = a.name {
        cfg.name = v;
    }
    if let Some(v) = a.architecture {
        cfg.architecture = v;
    }
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.batch_size {
        cfg.batch_size = v;
    }
    if let Some(v) = a.seq_len {
        cfg.seq_len = v;
    }
    if let Some(v) = a.steps_per_epoch {
        cfg.steps_per_epoch = v;
    }
    if let Some(v) = a.learning_rate {
        cfg.learning_rate = v;
    }
    if let Some(v) = a.image_size {
        cfg.image_size = v;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    let resumable = a.work_dir.is_some();
    if let Some(v) = a.work_dir {
        cfg.work_dir = v;
    }
    if a.no_augment {
        cfg.augment.enabled = false;
    }
    let mut store = open_store(&a.store)?;
    if let Some(s) = &mut store {
        cfg.dataset = s.pull_dataset(&key(&cfg.dataset))?;
        if resumable {
            cfg.work_dir = s.pull_checkpoint(&key(&cfg.work_dir))?;
        }
        cfg.models = s.models();
        cfg.version = s.next_version(&cfg.name)?;
    }
    let cancel = CancellationToken::new();
    {
        let c = cancel.clone();
        // Ctrl-C stops at the next step; the last epoch's checkpoint stays for a resume.
        let _ = ctrlc_thread(move || c.cancel());
    }
    let json = a.json;
    let mut print = printer(json, cfg.architecture.name());
    let report = train::run(&cfg, &cancel, |p| {
        if let (Some(s), Progress::Checkpoint { path, .. }) = (&store, &p) {
            // A checkpoint that did not reach the store costs a resume point, not the job.
            if let Err(e) = s.push_checkpoint(path) {
                tracing::warn!("checkpoint not pushed: {e}");
            }
        }
        print(p)
    })?;
    if let Some(s) = &store {
        s.publish(&report.name, report.version)?;
    }
    if !json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

fn keypoints_cmd(a: KeypointArgs) -> Result<()> {
    let mut cfg: KeypointTrainConfig = config_file(a.config.as_deref())?;
    cfg.dataset = a.dataset;
    if let Some(v) = a.models {
        cfg.models = v;
    }
    if let Some(v) = a.name {
        cfg.name = v;
    }
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.steps_per_epoch {
        cfg.steps_per_epoch = v;
    }
    if let Some(v) = a.batch_size {
        cfg.batch_size = v;
    }
    if let Some(v) = a.keypoints {
        cfg.keypoints = v;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    let store = open_store(&a.store)?;
    if let Some(s) = &store {
        cfg.dataset = s.pull_dataset(&key(&cfg.dataset))?;
        cfg.models = s.models();
        cfg.version = s.next_version(&cfg.name)?;
    }
    let cancel = CancellationToken::new();
    {
        let c = cancel.clone();
        let _ = ctrlc_thread(move || c.cancel());
    }
    let report = keypoints::run(&cfg, &cancel, printer(a.json, "dsae"))?;
    if let Some(s) = &store {
        s.publish(&report.name, report.version)?;
    }
    if !a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

fn open_store(a: &StoreArgs) -> Result<Option<StoreJob>> {
    a.store
        .as_deref()
        .map(|url| StoreJob::open(url, &a.scratch).with_context(|| format!("store {url}")))
        .transpose()
}

/// A `--dataset` / `--work-dir` given with `--store`: a key under it.
fn key(p: &std::path::Path) -> String {
    p.to_string_lossy().trim_matches('/').to_string()
}

/// Progress as JSON lines on stdout (`json`), or an indicatif progress bar (on a terminal) and
/// epoch lines on stderr.
fn printer(json: bool, network: &str) -> impl FnMut(Progress) + '_ {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("[{bar:30}] {msg} ETA {eta}")
            .expect("template")
            .progress_chars("#>-"),
    );
    let mut steps_per_epoch = 1;
    let mut epochs = 1;
    // A hidden bar (stderr is not a terminal) drops its println: print those lines directly.
    let line = |bar: &ProgressBar, text: String| {
        if bar.is_hidden() {
            eprintln!("{text}");
        } else {
            bar.println(text);
        }
    };
    move |p| {
        if json {
            println!(
                "{}",
                serde_json::to_string(&p).expect("progress serialises")
            );
            return;
        }
        match &p {
            Progress::Started {
                episodes,
                frames,
                validation_episodes,
                steps_per_epoch: s,
                epochs: e,
                resumed_from_epoch,
                parameters,
            } => {
                steps_per_epoch = *s;
                epochs = *e;
                bar.set_length((*e * *s) as u64);
                bar.set_position((*resumed_from_epoch * *s) as u64);
                bar.reset_eta();
                line(
                    &bar,
                    format!(
                        "training {network} on {episodes} episodes ({frames} frames, {validation_episodes} held out), {parameters} parameters, {e} epochs × {s} steps{}",
                        if *resumed_from_epoch > 0 {
                            format!(", resuming after epoch {resumed_from_epoch}")
                        } else {
                            String::new()
                        }
                    ),
                );
            }
            Progress::Step { epoch, step, loss } => {
                bar.set_position(((epoch - 1) * steps_per_epoch + step + 1) as u64);
                bar.set_message(format!(
                    "epoch {epoch}/{epochs} step {}/{steps_per_epoch} loss {loss:.4}",
                    step + 1
                ));
            }
            Progress::Epoch {
                epoch,
                train_loss,
                validation_loss,
                frames_per_s,
                ..
            } => line(
                &bar,
                format!(
                    "epoch {epoch}/{epochs}: train {train_loss:.5}{}  {frames_per_s:.0} frames/s",
                    validation_loss.map_or(String::new(), |v| format!("  validation {v:.5}")),
                ),
            ),
            Progress::Checkpoint { .. } => {}
            Progress::Finished { version, dir } => {
                bar.finish_and_clear();
                eprintln!("registered version {version} in {}", dir.display());
            }
        }
    }
}

/// A job config from a JSON file (any subset of its fields), or the defaults without one.
fn config_file<T: serde::de::DeserializeOwned + Default>(
    path: Option<&std::path::Path>,
) -> Result<T> {
    let Some(p) = path else {
        return Ok(T::default());
    };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// Runs `f` on SIGINT/SIGTERM (a tiny signal thread; the trainer has no async runtime).
fn ctrlc_thread(f: impl FnOnce() + Send + 'static) -> std::io::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::spawn(move || {
        rt.block_on(async {
            let _ = tokio::signal::ctrl_c().await;
        });
        f();
    });
    Ok(())
}
