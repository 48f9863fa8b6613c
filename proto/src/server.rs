//! What every miles gRPC server does alike ([`serve`]): its own services, health (SERVING for
//! each), reflection of exactly those services (v1 and v1alpha, so older grpcurl builds work
//! too), connections with Nagle's algorithm off and large HTTP/2 frames, the token and TLS of
//! [`Security`], and a graceful shutdown.

use std::future::Future;

use tokio::net::{TcpListener, TcpStream};
use tokio_stream::wrappers::TcpListenerStream;
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::service::Routes;
use tonic_health::ServingStatus;

use crate::security::{Security, ServerSecurityArgs};

/// Accepted connections with `TCP_NODELAY`: small replies must not wait for a delayed ACK (with
/// Nagle on, a 50 kB Capture round trip on loopback costs ~40 ms more).
pub fn incoming_nodelay(listener: TcpListener) -> impl Stream<Item = std::io::Result<TcpStream>> {
    TcpListenerStream::new(listener).map(|conn| {
        let conn = conn?;
        conn.set_nodelay(true)?;
        Ok(conn)
    })
}

/// The largest HTTP/2 frame payload our servers and clients accept (`SETTINGS_MAX_FRAME_SIZE`;
/// HTTP/2's default is 16 KiB). A 224² RGB8 image (150 kB) then travels in one DATA frame
/// instead of ten: on loopback its transfer went from 0.17–0.30 to 0.12–0.15 ms
/// (`miles-perception bench`). A frame this size holds the connection for ~0.1 ms, so calls
/// sharing it wait at most that long behind one.
pub const MAX_FRAME_SIZE: u32 = 1 << 20;

/// How a binary writes its log lines: text for people, one JSON object per line for a log
/// collector (Loki, Elasticsearch, `jq`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

/// The `--log-format` flag every binary takes.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct LogArgs {
    /// Log lines on stderr as text or as JSON objects.
    #[arg(long, env = "MILES_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text, global = true)]
    pub log_format: LogFormat,
}

/// Logs to stderr in `format`, filtered by `RUST_LOG` (`default` when it is unset or
/// unreadable).
pub fn init_logging(default: &str, format: LogFormat) {
    let fmt = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default.into()),
        )
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => fmt.init(),
        LogFormat::Json => fmt.json().init(),
    }
}

/// Binds `addr`, loads the security its address calls for (refusing a network address
/// without TLS and a token unless `--insecure`), and prints `<name> listening on <address>`
/// on stdout: with port 0, how scripts and the `miles` CLI learn the port.
pub async fn bind(
    name: &str,
    addr: &str,
    security: &ServerSecurityArgs,
) -> Result<(TcpListener, Security), Box<dyn std::error::Error + Send + Sync>> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|e| std::io::Error::new(e.kind(), format!("binding {addr}: {e}")))?;
    let local = listener.local_addr()?;
    let security = security.load(local)?;
    println!("{name} listening on {local}");
    Ok((listener, security))
}

/// Cancels `token` on Ctrl-C (SIGINT) or SIGTERM (what systemd and Kubernetes send), logging
/// `message`: what a server's graceful shutdown waits for.
/// The SIGTERM handler is in place when this returns (call it before announcing the port).
pub fn cancel_on_signal(token: CancellationToken, message: &'static str) {
    #[cfg(unix)]
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    tokio::spawn(async move {
        #[cfg(unix)]
        if let Some(term) = term.as_mut() {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        } else {
            let _ = tokio::signal::ctrl_c().await;
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::info!("{message}");
        token.cancel();
    });
}

/// The health service's own name, advertised beside a server's services.
const HEALTH: &str = "grpc.health.v1.Health";

/// A worker a server depends on (an actor thread, say): the future completes when it has died.
pub type Worker = std::pin::Pin<Box<dyn Future<Output = ()> + Send>>;

/// Serves `services` (whose fully qualified names are `names`, e.g. `miles.v1.RobotControl`)
/// on `listener` until `shutdown` completes, with `security`'s token and TLS, health
/// reporting each of them SERVING — NOT_SERVING once any of `workers` has died — and
/// reflection listing exactly them and health.
pub async fn serve(
    listener: TcpListener,
    services: Routes,
    names: &[&'static str],
    security: &Security,
    workers: Vec<Worker>,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let (reporter, health) = tonic_health::server::health_reporter();
    for name in names {
        reporter
            .set_service_status(*name, ServingStatus::Serving)
            .await;
    }
    let names_owned = names.to_vec();
    let watcher = tokio::spawn(async move {
        let mut workers: tokio::task::JoinSet<()> = workers.into_iter().collect();
        if workers.join_next().await.is_none() {
            return;
        }
        tracing::error!("a worker thread has died: health now reports NOT_SERVING");
        for name in names_owned.iter().copied().chain([""]) {
            reporter
                .set_service_status(name, ServingStatus::NotServing)
                .await;
        }
    });
    let mut builder = tonic::transport::Server::builder().max_frame_size(MAX_FRAME_SIZE);
    if let Some(tls) = security.tls() {
        crate::security::use_ring_for_tls();
        builder = builder.tls_config(tls)?;
    }
    // Outermost first: the metrics see the token's refusals too.
    let result = builder
        .layer(crate::metrics::RpcMetrics)
        .layer(security.layer())
        .add_routes(services)
        .add_service(health)
        .add_service(reflection_v1(names))
        .add_service(reflection_v1alpha(names))
        .serve_with_incoming_shutdown(incoming_nodelay(listener), shutdown)
        .await;
    watcher.abort();
    result
}

fn reflection_builder(names: &[&str]) -> tonic_reflection::server::Builder<'static> {
    let mut b = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .with_service_name(HEALTH);
    for name in names {
        b = b.with_service_name(*name);
    }
    b
}

/// gRPC server reflection listing `names` and health, protocol v1.
pub fn reflection_v1(
    names: &[&str],
) -> tonic_reflection::server::v1::ServerReflectionServer<
    impl tonic_reflection::server::v1::ServerReflection,
> {
    reflection_builder(names)
        .build_v1()
        .expect("the contract's descriptor set is valid")
}

/// The same, protocol v1alpha (what grpcurl 1.8 speaks).
pub fn reflection_v1alpha(
    names: &[&str],
) -> tonic_reflection::server::v1alpha::ServerReflectionServer<
    impl tonic_reflection::server::v1alpha::ServerReflection,
> {
    reflection_builder(names)
        .build_v1alpha()
        .expect("the contract's descriptor set is valid")
}

/// Tells when a worker thread has ended, cleanly or by a panic (see [`spawn_worker`]).
#[derive(Clone)]
pub struct Liveness(tokio::sync::watch::Receiver<()>);

impl Liveness {
    /// A future completing when the thread has ended: what [`serve`] turns into NOT_SERVING.
    pub fn ended(&self) -> Worker {
        let mut rx = self.0.clone();
        Box::pin(async move { while rx.changed().await.is_ok() {} })
    }
}

/// Runs `run` on a thread named `name` (an actor that owns blocking state: a physics world,
/// ONNX Runtime sessions) and returns its [`Liveness`].
pub fn spawn_worker(name: &str, run: impl FnOnce() + Send + 'static) -> Liveness {
    let (alive, rx) = tokio::sync::watch::channel(());
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            let _alive = alive;
            run()
        })
        .unwrap_or_else(|e| panic!("spawning the {name} thread: {e}"));
    Liveness(rx)
}
