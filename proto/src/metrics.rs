//! Prometheus metrics for every miles server: `--metrics-listen ADDR` serves the text format
//! on `http://ADDR/metrics` (any path answers), through the `metrics` facade and its
//! Prometheus exporter. [`RpcMetrics`] records every call with the grpc-ecosystem's names
//! (`grpc_server_started_total`, `grpc_server_handled_total`, `grpc_server_handling_seconds`,
//! labelled `grpc_service`, `grpc_method`, `grpc_code`), so the usual gRPC dashboards work;
//! each service adds its own `miles_*` series. Without the flag nothing is recorded.

use std::net::SocketAddr;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body as HttpBody, Frame, SizeHint};
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder};

/// The `--metrics-listen` flag every server takes.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct MetricsArgs {
    /// Serve Prometheus metrics over HTTP on this address (off unless given; the endpoint has
    /// no token or TLS, so keep it on loopback or a private network).
    #[arg(long, env = "MILES_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
}

/// Call-duration buckets: a Capture on loopback takes ~1–5 ms, a MoveTo seconds, a stream
/// minutes.
const SECONDS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
    60.0, 300.0,
];
/// Control-loop rates (`*_hz`): the policy runs at 10 Hz on a real arm.
const HERTZ: &[f64] = &[
    1.0, 2.0, 5.0, 8.0, 10.0, 12.0, 15.0, 20.0, 30.0, 50.0, 100.0,
];

/// Installs the recorder and its HTTP listener (on the running tokio runtime) when the flag
/// is given.
pub fn init_metrics(args: MetricsArgs) -> Result<(), BuildError> {
    let Some(addr) = args.metrics_listen else {
        return Ok(());
    };
    if !addr.ip().is_loopback() {
        tracing::warn!(%addr, "metrics are served without a token or TLS");
    }
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS)?
        .set_buckets_for_metric(Matcher::Suffix("_hz".into()), HERTZ)?
        .install()?;
    tracing::info!(%addr, "metrics on http://{addr}/metrics");
    Ok(())
}

/// An actor's mailbox in the metrics: `miles_actor_queue_depth{actor}` (requests sent and not
/// yet taken: the wait a new request joins), `miles_actor_requests_total{actor}` (requests
/// taken) and `miles_actor_rejected_total{actor}` (requests refused because the mailbox was
/// full). Each call looks the series up, so a mailbox made before the recorder is installed
/// still reports; without `--metrics-listen` they cost a no-op.
#[derive(Debug, Clone, Copy)]
pub struct Mailbox(pub &'static str);

impl Mailbox {
    /// A request entered the mailbox.
    pub fn sent(self) {
        metrics::gauge!("miles_actor_queue_depth", "actor" => self.0).increment(1.0);
    }

    /// The actor took a request out.
    pub fn taken(self) {
        metrics::gauge!("miles_actor_queue_depth", "actor" => self.0).decrement(1.0);
        metrics::counter!("miles_actor_requests_total", "actor" => self.0).increment(1);
    }

    /// A request was refused: the mailbox was full.
    pub fn rejected(self) {
        metrics::counter!("miles_actor_rejected_total", "actor" => self.0).increment(1);
    }
}

/// The tower layer recording every call (see the module's doc).
#[derive(Debug, Clone, Copy, Default)]
pub struct RpcMetrics;

impl<S> tower_layer::Layer<S> for RpcMetrics {
    type Service = RpcMetered<S>;
    fn layer(&self, inner: S) -> RpcMetered<S> {
        RpcMetered { inner }
    }
}

/// A service behind [`RpcMetrics`].
#[derive(Debug, Clone)]
pub struct RpcMetered<S> {
    inner: S,
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B> tower_service::Service<http::Request<B>> for RpcMetered<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<Result<S::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let call = Call::start(req.uri().path());
        let response = self.inner.call(req);
        Box::pin(async move {
            let response = response.await?;
            // A trailers-only answer (every error tonic returns) carries its code in the
            // headers; otherwise the code comes in the body's trailers.
            if let Some(code) = grpc_code(response.headers()) {
                call.end(code);
                return Ok(response);
            }
            Ok(response.map(|body| {
                tonic::body::Body::new(MeteredBody {
                    inner: body,
                    call: Some(call),
                })
            }))
        })
    }
}

/// One call under way: its labels and when it started.
struct Call {
    service: String,
    method: String,
    started: Instant,
}

impl Call {
    fn start(path: &str) -> Self {
        let (service, method) = split_path(path);
        metrics::counter!("grpc_server_started_total",
            "grpc_service" => service.clone(), "grpc_method" => method.clone())
        .increment(1);
        Self {
            service,
            method,
            started: Instant::now(),
        }
    }

    fn end(self, code: tonic::Code) {
        let code = code_name(code);
        metrics::counter!("grpc_server_handled_total",
            "grpc_service" => self.service.clone(), "grpc_method" => self.method.clone(),
            "grpc_code" => code)
        .increment(1);
        metrics::histogram!("grpc_server_handling_seconds",
            "grpc_service" => self.service, "grpc_method" => self.method)
        .record(self.started.elapsed().as_secs_f64());
    }
}

/// `/miles.v1.RobotControl/Capture` → (`miles.v1.RobotControl`, `Capture`); anything else
/// (a path no service has) counts under `unknown`, so a scan cannot grow the label set.
fn split_path(path: &str) -> (String, String) {
    match path.trim_start_matches('/').split_once('/') {
        Some((service, method))
            if !service.is_empty()
                && !method.is_empty()
                && !method.contains('/')
                && service.len() + method.len() <= 96
                && service
                    .chars()
                    .chain(method.chars())
                    .all(|c| c.is_ascii_alphanumeric() || c == '.' || c == '_') =>
        {
            (service.into(), method.into())
        }
        _ => ("unknown".into(), "unknown".into()),
    }
}

fn grpc_code(headers: &http::HeaderMap) -> Option<tonic::Code> {
    headers
        .get("grpc-status")
        .map(|v| tonic::Code::from_bytes(v.as_bytes()))
}

/// The code as grpc-go's dashboards spell it (`OK`, `InvalidArgument`, …).
fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "Canceled",
        Unknown => "Unknown",
        InvalidArgument => "InvalidArgument",
        DeadlineExceeded => "DeadlineExceeded",
        NotFound => "NotFound",
        AlreadyExists => "AlreadyExists",
        PermissionDenied => "PermissionDenied",
        ResourceExhausted => "ResourceExhausted",
        FailedPrecondition => "FailedPrecondition",
        Aborted => "Aborted",
        OutOfRange => "OutOfRange",
        Unimplemented => "Unimplemented",
        Internal => "Internal",
        Unavailable => "Unavailable",
        DataLoss => "DataLoss",
        Unauthenticated => "Unauthenticated",
    }
}

/// A response body that ends its call when the trailers pass (their `grpc-status`), or as
/// cancelled when the client drops the stream first.
struct MeteredBody {
    inner: tonic::body::Body,
    call: Option<Call>,
}

impl HttpBody for MeteredBody {
    type Data = <tonic::body::Body as HttpBody>::Data;
    type Error = <tonic::body::Body as HttpBody>::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let frame = Pin::new(&mut self.inner).poll_frame(cx);
        match &frame {
            Poll::Ready(Some(Ok(f))) => {
                if let Some(code) = f.trailers_ref().and_then(grpc_code)
                    && let Some(call) = self.call.take()
                {
                    call.end(code);
                }
            }
            Poll::Ready(Some(Err(_))) => {
                if let Some(call) = self.call.take() {
                    call.end(tonic::Code::Internal);
                }
            }
            Poll::Ready(None) => {
                if let Some(call) = self.call.take() {
                    call.end(tonic::Code::Ok);
                }
            }
            Poll::Pending => {}
        }
        frame
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

impl Drop for MeteredBody {
    fn drop(&mut self) {
        if let Some(call) = self.call.take() {
            call.end(tonic::Code::Cancelled);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_split_into_service_and_method_and_odd_ones_are_unknown() {
        assert_eq!(
            split_path("/miles.v1.RobotControl/Capture"),
            ("miles.v1.RobotControl".into(), "Capture".into())
        );
        for odd in [
            "/",
            "/x",
            "/a/b/c",
            "/a/b c",
            "//m",
            &format!("/{}/m", "s".repeat(200)),
        ] {
            assert_eq!(
                split_path(odd),
                ("unknown".into(), "unknown".into()),
                "{odd}"
            );
        }
    }

    #[test]
    fn codes_come_from_the_grpc_status_header() {
        let mut h = http::HeaderMap::new();
        assert_eq!(grpc_code(&h), None);
        h.insert("grpc-status", http::HeaderValue::from_static("3"));
        assert_eq!(grpc_code(&h), Some(tonic::Code::InvalidArgument));
        assert_eq!(code_name(tonic::Code::InvalidArgument), "InvalidArgument");
    }
}
