//! `miles-orchestrator`: the job daemon (`miles.v1.Orchestrator`), and `config`, which prints
//! the job configuration with its defaults (what `config_json` overrides).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use miles_orchestrator::config::{JobConfig, TrainExecutor};
use miles_orchestrator::recording::{RecordingError, RerunTarget};
use miles_orchestrator::run_dir::RunDir;
use miles_orchestrator::training::Training;
use miles_orchestrator::training::kubernetes::job_for;
use miles_orchestrator::{DaemonConfig, serve};
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
#[command(
    name = "miles-orchestrator",
    version,
    about = "The miles job daemon: demonstration, MILES collection, training, deployment and evaluation as jobs"
)]
struct Cli {
    #[command(flatten)]
    log: miles_proto::server::LogArgs,
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    metrics: miles_proto::metrics::MetricsArgs,
    #[arg(long, default_value = "127.0.0.1:50053")]
    listen: String,
    /// The RobotControl (+ SimControl for the simulator) server; repeat it for a pool of
    /// robots of one kind (jobs take a free one; evaluation episodes spread over all free).
    #[arg(long = "robot", value_name = "ADDR", default_value = "127.0.0.1:50051")]
    robots: Vec<String>,
    #[arg(long, default_value = "127.0.0.1:50052")]
    perception: String,
    /// Runs, job records and calibration.
    #[arg(long, default_value = "data")]
    data: PathBuf,
    /// The perception service's models directory (trained policies are registered there).
    #[arg(long)]
    models: Option<PathBuf>,
    /// The trainer binary (default: miles-trainer next to this binary, else on PATH).
    #[arg(long)]
    trainer: Option<PathBuf>,
    /// A JSON file with job-config defaults (any subset of `miles-orchestrator config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Do not restart the jobs a previous daemon left queued or running (mark them failed).
    #[arg(long)]
    no_resume: bool,
    /// Record every job that moves the robot with Rerun: a directory (one `<job>.rrd` each) or
    /// a viewer's address (`rerun+http://127.0.0.1:9876/proxy`). Needs the `rerun` feature.
    #[arg(long, value_name = "DIR|URL")]
    rerun: Option<String>,
    /// An object store (s3://bucket/prefix, gs://…, az://…, file:///…) that every job's run and
    /// new policy versions are published to when it ends; credentials from AWS_* / GOOGLE_* /
    /// AZURE_* variables. `miles-perception --registry` with the same URL loads the policies.
    #[arg(long, env = "MILES_STORE", value_name = "URL")]
    store: Option<String>,
    #[command(flatten)]
    security: miles_proto::security::ServerSecurityArgs,
    /// How the daemon reaches the robot and perception services.
    #[command(flatten)]
    client: miles_proto::client::ClientSecurityArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Serve (the default).
    Serve,
    /// Print the job configuration with every default, as JSON.
    Config,
    /// Print the Kubernetes Job that training a policy submits (`train_executor` kubernetes in
    /// `--config`), as JSON: to read, or to try with `kubectl apply --dry-run=server -f -`.
    TrainJob {
        #[arg(long, default_value = "run-1")]
        run: String,
        #[arg(long, default_value = "usb_insertion-miles")]
        policy: String,
    },
}

fn defaults(args: &ServeArgs) -> Result<JobConfig> {
    let mut base = serde_json::to_value(JobConfig::default())?;
    if let Some(p) = &args.config {
        let o: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?;
        miles_orchestrator::registry::merge(&mut base, &o);
    }
    let mut cfg: JobConfig = serde_json::from_value(base)?;
    if let Some(m) = &args.models {
        cfg.models_dir = m.clone();
    }
    // The cluster's trainer pods reach the daemon's store unless the executor names its own.
    if let TrainExecutor::Kubernetes(k) = &mut cfg.train_executor
        && k.store.is_empty()
    {
        k.store = args.store.clone().context(
            "train_executor kubernetes: the trainer pods need an object store (--store URL, MILES_STORE, or train_executor.store)",
        )?;
    }
    cfg.trainer = match &args.trainer {
        Some(t) => t.clone(),
        None => std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(|d| d.join("miles-trainer")))
            .filter(|p| p.is_file())
            .unwrap_or(cfg.trainer),
    };
    Ok(cfg)
}

#[tokio::main]
async fn main() -> Result<()> {
    let cli = Cli::parse();
    miles_proto::server::init_logging("info", cli.log.log_format);
    let args = cli.serve;
    match cli.command.unwrap_or(Command::Serve) {
        Command::Config => {
            // A closed pipe (`| head`) is not an error worth a panic.
            use std::io::Write;
            let text = serde_json::to_string_pretty(&defaults(&args)?)?;
            let _ = writeln!(std::io::stdout(), "{text}");
            Ok(())
        }
        Command::TrainJob { run, policy } => {
            let cfg = defaults(&args)?;
            let TrainExecutor::Kubernetes(k) = &cfg.train_executor else {
                anyhow::bail!(
                    "train_executor is local: set {{\"train_executor\": {{\"kind\": \"kubernetes\", …}}}} in --config"
                );
            };
            let run = RunDir(args.data.join("runs").join(run));
            let t = Training {
                subcommand: "train",
                args: &cfg.train_args,
                dataset: &run.dataset(),
                work_dir: Some(&run.checkpoints().join(&policy)),
                name: &policy,
            };
            let job = job_for(k, &k.store, &run, t)?;
            println!("{}", serde_json::to_string_pretty(&job)?);
            Ok(())
        }
        Command::Serve => {
            let rerun = args.rerun.as_deref().map(RerunTarget::parse);
            if rerun.is_some() && !miles_orchestrator::recording::AVAILABLE {
                return Err(RecordingError::NotBuilt.into());
            }
            let _lock = miles_orchestrator::run_dir::lock_data_dir(&args.data)?;
            let shutdown = CancellationToken::new();
            let why = "shutting down; running jobs resume on the next start";
            miles_proto::server::cancel_on_signal(shutdown.clone(), why);
            miles_proto::metrics::init_metrics(args.metrics)?;
            let (listener, security) =
                miles_proto::server::bind("miles-orchestrator", &args.listen, &args.security)
                    .await
                    .map_err(|e| anyhow::anyhow!(e))?;
            let cfg = DaemonConfig {
                data_root: args.data.clone(),
                robot_addrs: args.robots.clone(),
                perception_addr: args.perception.clone(),
                defaults: defaults(&args)?,
                resume: !args.no_resume,
                security,
                client: args.client.load()?,
                rerun,
                store: args
                    .store
                    .as_deref()
                    .map(miles_store::remote::Remote::open)
                    .transpose()?,
            };
            serve(listener, cfg, shutdown)
                .await
                .map_err(|e| anyhow::anyhow!(e))?;
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_command_line_is_well_formed() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
