//! `miles-orchestrator pipeline`: the MILES pipeline against running services.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use miles_orchestrator::clients::{GrpcPerception, GrpcRobot, SimEnv, connect};
use miles_orchestrator::pipeline::{self, PipelineConfig};

#[derive(Parser)]
#[command(
    name = "miles-orchestrator",
    about = "Sequence MILES: demo, collection, training, deployment"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Demo → collection → training → evaluation on held-out seeds, against running services.
    Pipeline {
        #[arg(long, default_value = "127.0.0.1:50051")]
        robot: String,
        #[arg(long, default_value = "127.0.0.1:50052")]
        perception: String,
        /// A JSON file with any PipelineConfig fields; flags override it.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        task: Option<String>,
        #[arg(long)]
        data_dir: Option<PathBuf>,
        #[arg(long)]
        models: Option<PathBuf>,
        #[arg(long)]
        trainer: Option<PathBuf>,
        /// Z, augmentation trajectories per waypoint.
        #[arg(long)]
        trajectories: Option<usize>,
        #[arg(long)]
        max_waypoints: Option<usize>,
        /// Evaluation episodes (seeds 10000, 10001, …).
        #[arg(long)]
        episodes: Option<u64>,
        /// Extra arguments for `miles-trainer train`, e.g. "--epochs 10".
        #[arg(long, allow_hyphen_values = true)]
        train_args: Option<String>,
        #[arg(long)]
        no_baselines: bool,
        /// Write the report as JSON here (the markdown table goes to stdout).
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[tokio::main]
async fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Pipeline {
            robot,
            perception,
            config,
            task,
            data_dir,
            models,
            trainer,
            trajectories,
            max_waypoints,
            episodes,
            train_args,
            no_baselines,
            json,
        } => {
            let mut cfg: PipelineConfig = match config {
                Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
                None => PipelineConfig::default(),
            };
            if let Some(v) = task {
                cfg.task = v;
            }
            if let Some(v) = data_dir {
                cfg.data_dir = v;
            }
            if let Some(v) = models {
                cfg.models_dir = v;
            }
            if let Some(v) = trainer {
                cfg.trainer = v;
            }
            if let Some(v) = trajectories {
                cfg.collection.trajectories_per_waypoint = v;
            }
            if let Some(v) = max_waypoints {
                cfg.collection.max_waypoints = v;
            }
            if let Some(n) = episodes {
                cfg.eval_seeds = (10000..10000 + n).collect();
            }
            if let Some(a) = train_args {
                cfg.train_args = a.split_whitespace().map(String::from).collect();
            }
            if no_baselines {
                cfg.baselines = false;
            }
            let rc = connect(&robot).await?;
            let pc = connect(&perception).await?;
            let report = pipeline::run(
                &cfg,
                GrpcRobot::new(rc.clone(), cfg.image_size),
                GrpcPerception::new(pc),
                SimEnv::new(rc),
            )
            .await?;
            println!("{}", pipeline::markdown(&report));
            if let Some(p) = json {
                std::fs::write(p, serde_json::to_string_pretty(&report)?)?;
            }
            Ok(())
        }
    }
}
