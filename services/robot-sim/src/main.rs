//! `miles-sim`: the simulated robot server, plus tools to look at and measure it.
//!
//! ```text
//! miles-sim --listen 127.0.0.1:50051            # serve RobotControl + SimControl
//! miles-sim render --task usb_insertion --seed 3 --out scene.png
//! miles-sim demo --task key_insert_twist --seed 1
//! miles-sim bench
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use miles::robot::ImageEncoding;
use miles_robot_sim::camera;
use miles_robot_sim::demo::run_demonstration;
use miles_robot_sim::episode::{Episode, Variation};
use miles_robot_sim::tasks::Task;
use miles_robot_sim::world::RobotConfig;
use miles_robot_sim::{ServerConfig, serve};
use tokio_util::sync::CancellationToken;

mod bench;

#[derive(Parser)]
#[command(
    name = "miles-sim",
    version,
    about = "Simulated robot arm over gRPC (RobotControl + SimControl)"
)]
struct Cli {
    #[command(flatten)]
    log: miles_proto::server::LogArgs,
    #[command(flatten)]
    metrics: miles_proto::metrics::MetricsArgs,
    /// Address to serve on (port 0 picks a free port and prints it).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: String,
    /// Task loaded at start-up (SimControl.Reset changes it).
    #[arg(long, default_value = "usb_insertion")]
    task: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Pace motions to wall-clock time, like a real arm (default: as fast as the CPU allows).
    #[arg(long)]
    realtime: bool,
    /// JSON file overriding the robot's gains, limits and workspace (fields of `RobotConfig`;
    /// `miles-sim print-config` shows the defaults).
    #[arg(long)]
    robot_config: Option<PathBuf>,
    #[command(flatten)]
    security: miles_proto::security::ServerSecurityArgs,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Write the overview and the wrist image of a task (`OUT` and `OUT` with `_wrist`).
    Render {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "scene.png")]
        out: PathBuf,
        /// Wrist image size: 64, 128 or 224.
        #[arg(long, default_value_t = 128)]
        size: u32,
        /// Render after running the demonstrator (shows the solved task).
        #[arg(long)]
        after_demo: bool,
        /// Lighting jitter 0..1, distractor count, shadows.
        #[arg(long, default_value_t = 0.0)]
        lighting: f64,
        #[arg(long, default_value_t = 0)]
        distractors: u32,
        #[arg(long)]
        shadows: bool,
    },
    /// Run a task's demonstrator and print what happened as JSON.
    Demo {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Append the recorded demonstrations (10 Hz) to this dataset directory (miles::store).
        #[arg(long)]
        dataset: Option<std::path::PathBuf>,
        /// How many demonstrations, on seeds seed, seed+1, …
        #[arg(long, default_value_t = 1)]
        episodes: u64,
        /// Wrist image size recorded.
        #[arg(long, default_value_t = 128)]
        size: u32,
    },
    /// Print the default robot configuration (gains, limits, workspace) as JSON.
    PrintConfig,
    /// Measure physics steps/s per task, render times and Capture round trips over loopback.
    Bench {
        /// Fewer repetitions (a smoke run).
        #[arg(long)]
        quick: bool,
        /// Also write the numbers as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn task(name: &str) -> Result<Task> {
    Task::from_name(name)
        .with_context(|| format!("unknown task {name:?}; known: {}", Task::names().join(", ")))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    miles_proto::server::init_logging("info", cli.log.log_format);
    match cli.command {
        None => {
            let robot = robot_config(cli.robot_config.as_deref())?;
            let cfg = ServerConfig {
                robot,
                task: task(&cli.task)?,
                seed: cli.seed,
                realtime: cli.realtime,
            };
            tokio::runtime::Runtime::new()?.block_on(async {
                miles_proto::metrics::init_metrics(cli.metrics)?;
                listen(&cli.listen, cfg, &cli.security).await
            })
        }
        Some(Command::Render {
            task: t,
            seed,
            out,
            size,
            after_demo,
            lighting,
            distractors,
            shadows,
        }) => {
            let variation = Variation {
                lighting,
                distractors,
                shadows,
                ..Default::default()
            };
            render(task(&t)?, seed, variation, &out, size, after_demo)
        }
        Some(Command::Demo {
            task: t,
            seed,
            dataset,
            episodes,
            size,
        }) => demo(&t, seed, episodes, size, dataset.as_deref()),
        Some(Command::PrintConfig) => {
            println!("{}", serde_json::to_string_pretty(&RobotConfig::default())?);
            Ok(())
        }
        Some(Command::Bench { quick, json }) => bench::run(quick, json),
    }
}

/// The robot's configuration: the defaults, or a JSON file of them (validated).
fn robot_config(path: Option<&std::path::Path>) -> Result<RobotConfig> {
    let Some(path) = path else {
        return Ok(RobotConfig::default());
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let c: RobotConfig = serde_json::from_str(&text)
        .with_context(|| format!("parsing {} as a RobotConfig", path.display()))?;
    c.validate().map_err(anyhow::Error::msg)?;
    Ok(c)
}

/// Serves on `addr` until Ctrl-C.
async fn listen(
    addr: &str,
    cfg: ServerConfig,
    security: &miles_proto::security::ServerSecurityArgs,
) -> Result<()> {
    let cancel = CancellationToken::new();
    miles_proto::server::cancel_on_signal(cancel.clone(), "shutting down");
    let (listener, security) = miles_proto::server::bind("miles-sim", addr, security)
        .await
        .map_err(|e| anyhow::anyhow!(e))?;
    serve(listener, cfg, security, cancel).await?;
    Ok(())
}

/// `miles-sim render`: the overview to `out` and the wrist view beside it.
fn render(
    task: Task,
    seed: u64,
    variation: Variation,
    out: &std::path::Path,
    size: u32,
    after_demo: bool,
) -> Result<()> {
    if !camera::WRIST_SIZES.contains(&size) {
        bail!("--size must be one of {:?}", camera::WRIST_SIZES);
    }
    let mut ep = Episode::reset(task, seed, variation, RobotConfig::default());
    if after_demo {
        run_demonstration(&mut ep, 10.0, 64).map_err(anyhow::Error::msg)?;
    }
    let overview = ep.render_overview(640, 480, ImageEncoding::Png);
    std::fs::write(out, &overview.data).with_context(|| format!("writing {}", out.display()))?;
    let wrist = ep.capture(size, ImageEncoding::Png);
    let stem = out.file_stem().unwrap_or_default().to_string_lossy();
    let wrist_path = out.with_file_name(format!("{stem}_wrist.png"));
    std::fs::write(&wrist_path, &wrist.wrist_rgb.data)?;
    println!("wrote {} and {}", out.display(), wrist_path.display());
    Ok(())
}

/// `miles-sim demo`: the scripted demonstrator on `episodes` seeds from `first_seed`, a JSON
/// summary of each, appended to `dataset` when given.
fn demo(
    t: &str,
    first_seed: u64,
    episodes: u64,
    size: u32,
    dataset: Option<&std::path::Path>,
) -> Result<()> {
    let mut store = match dataset {
        Some(d) => Some(miles_store::DatasetStore::open(d)?),
        None => None,
    };
    for seed in first_seed..first_seed + episodes.max(1) {
        let mut ep = Episode::reset(task(t)?, seed, Variation::default(), RobotConfig::default());
        let started = std::time::Instant::now();
        let frames = run_demonstration(&mut ep, 10.0, size).map_err(anyhow::Error::msg)?;
        let gt = ep.ground_truth();
        let stage_starts: Vec<usize> = frames
            .iter()
            .enumerate()
            .filter(|(_, f)| f.stage_start)
            .map(|(i, _)| i)
            .collect();
        let summary = serde_json::json!({
            "task": t,
            "seed": seed,
            "frames": frames.len(),
            "stage_starts": stage_starts,
            "robot_time_s": ep.world.time_s,
            "wall_time_s": started.elapsed().as_secs_f64(),
            "success": gt.evaluation.success,
            "progress": gt.evaluation.progress,
            "disturbed": gt.disturbed,
            "disturbance": gt.disturbance,
            "peak_force_n": frames.iter().map(|f| f.observation.state.wrench.force_norm()).fold(0.0, f64::max),
        });
        println!("{}", serde_json::to_string_pretty(&summary)?);
        if let Some(store) = store.as_mut() {
            let stages: Vec<u32> = frames.iter().map(|f| f.stage).collect();
            let obs: Vec<_> = frames.into_iter().map(|f| f.observation).collect();
            let e = miles::dataset::episode_from_observations(
                &obs,
                miles::dataset::EpisodeKind::Demo,
                t,
                None,
                10.0,
                &stages,
            )
            .map_err(anyhow::Error::msg)?;
            store.append(&e)?;
        }
    }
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
