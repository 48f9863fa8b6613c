//! `miles-perception`: DINO disturbance checks on ONNX Runtime, over gRPC.
//!
//! ```text
//! bash scripts/fetch-models.sh                      # once: ONNX Runtime + the DINO model
//! miles-perception --listen 127.0.0.1:50052
//! ```

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use miles_perception::server::{PerceptionConfig, default_models_dir, load, serve};
use tokio_util::sync::CancellationToken;

#[derive(Parser)]
#[command(
    name = "miles-perception",
    version,
    about = "DINO disturbance checks on ONNX Runtime over gRPC"
)]
struct Cli {
    #[command(flatten)]
    log: miles_proto::server::LogArgs,
    #[command(flatten)]
    metrics: miles_proto::metrics::MetricsArgs,
    /// Address to serve on (port 0 picks a free port and prints it).
    #[arg(long, default_value = "127.0.0.1:50052")]
    listen: String,
    /// Models directory (onnxruntime/ and dino/); default $MILES_MODELS or the workspace's .cache/models.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Feature model directory under the models directory: dino-int8-112-b8 (int8 at 112², 8 of
    /// 12 blocks, the default), dino-int8-168 (int8 at 168²), dino-int8 (int8 at 224²) or dino
    /// (fp32 at 224²).
    #[arg(long, default_value = miles_perception::server::DEFAULT_FEATURE_MODEL)]
    feature_model: String,
    /// An object store holding the policy registry (s3://bucket/prefix, gs://…, az://…,
    /// file:///…): versions published there are fetched into <models>/policies when models
    /// are listed or loaded. Credentials from AWS_* / GOOGLE_* / AZURE_* variables.
    #[arg(long, env = "MILES_REGISTRY")]
    registry: Option<String>,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Profile the feature model with ONNX Runtime's profiler: every operator's time is written
    /// to PREFIX_<timestamp>.json when the service stops (with `bench --compare`, Python's
    /// session writes PREFIX-python_<timestamp>.json); compare them with
    /// benches/reference/ort_profile.py.
    #[arg(long, value_name = "PREFIX")]
    ort_profile: Option<PathBuf>,
    #[command(flatten)]
    security: miles_proto::security::ServerSecurityArgs,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Disturbance-check and Act latency/throughput over loopback gRPC.
    Bench {
        #[arg(long)]
        quick: bool,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also run the same ONNX file through ONNX Runtime's Python API
        /// (benches/reference/ort_bench.py, same threads) and print both side by side.
        #[arg(long)]
        compare: bool,
        /// With `--compare`: measure the service and the Python peer this many times, alternated,
        /// and print the median ratio (one run moves with the shared host's load).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
        /// With `--compare`: keep the peer alive and alternate K checks of the service's with K
        /// of the runtime's (4 × 60 each, 4 × 10 with `--quick`), printing the per-turn ratios'
        /// median and quartiles — the fair measure on a host whose speed drifts.
        #[arg(long, value_name = "K", requires = "compare", conflicts_with = "rounds", value_parser = clap::value_parser!(u32).range(1..))]
        turns: Option<u32>,
        /// The Python that imports onnxruntime (`bash scripts/torch-env.sh` installs one).
        #[arg(
            long,
            env = "MILES_TORCH_PYTHON",
            default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.cache/torch-venv/bin/python")
        )]
        python: PathBuf,
    },
}

mod bench;

fn main() -> Result<()> {
    let cli = Cli::parse();
    miles_proto::server::init_logging("info", cli.log.log_format);
    let config = PerceptionConfig {
        models: cli.models.unwrap_or_else(default_models_dir),
        threads: cli.threads,
        feature_model: cli.feature_model,
        registry: cli
            .registry
            .as_deref()
            .map(miles_store::remote::Remote::open)
            .transpose()?,
        ort_profile: cli.ort_profile,
        ..Default::default()
    };
    if let Some(Command::Bench {
        quick,
        json,
        compare,
        rounds,
        turns,
        python,
    }) = cli.command
    {
        return bench::run(
            config,
            quick,
            json,
            compare.then_some(bench::Compare {
                python,
                rounds: rounds as usize,
                turns: turns.map(|k| k as usize),
            }),
        );
    }
    let cancel = CancellationToken::new();
    let loaded = load(&config, cancel.clone()).map_err(anyhow::Error::msg)?;
    // The feature actor's thread drops the model (and ends an ONNX Runtime profile) after the
    // server stops: wait for it before the process exits.
    let features_ended = loaded.features.liveness().ended();
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        miles_proto::server::cancel_on_signal(cancel.clone(), "shutting down");
        miles_proto::metrics::init_metrics(cli.metrics)?;
        let (listener, security) =
            miles_proto::server::bind("miles-perception", &cli.listen, &cli.security)
                .await
                .map_err(|e| anyhow::anyhow!(e))?;
        serve(listener, loaded, security, cancel).await?;
        let _ = tokio::time::timeout(std::time::Duration::from_secs(10), features_ended).await;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_command_line_is_well_formed() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
