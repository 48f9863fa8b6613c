//! Who may call a miles server, and over what: a bearer token checked in constant time on every
//! call, TLS (rustls) with optional client certificates, and the rule that a server reachable
//! from the network has both unless its operator says `--insecure`.
//!
//! Health and reflection stay open: a Kubernetes gRPC probe cannot send a token, and the
//! schema is public anyway. Everything else answers UNAUTHENTICATED without the token.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use subtle::ConstantTimeEq;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

/// Makes ring rustls' process-wide crypto provider (what tonic's `tls-ring` uses) before any TLS
/// handshake: with both of rustls' providers compiled in (rerun brings aws-lc-rs), rustls
/// would otherwise panic choosing between them. Idempotent. (rustls 0.23.48 deprecates ring's
/// provider for lacking post-quantum key exchange; moving tonic to `tls-aws-lc` is the way
/// forward, ring stays until then.)
#[allow(deprecated)]
pub fn use_ring_for_tls() {
    let _ = rustls::crypto::ring::default_provider().install_default();
}

/// Environment variable holding the bearer token (servers and clients alike).
pub const TOKEN_ENV: &str = "MILES_TOKEN";

/// Paths that answer without a token.
const OPEN_PREFIXES: [&str; 3] = [
    "/grpc.health.v1.Health/",
    "/grpc.reflection.v1.ServerReflection/",
    "/grpc.reflection.v1alpha.ServerReflection/",
];

#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error(
        "refusing to serve {addr} without {missing}: it is reachable from the network. \
         Give --tls-cert/--tls-key and a token (--token-file or {TOKEN_ENV}), \
         or pass --insecure on a network you trust"
    )]
    Exposed { addr: SocketAddr, missing: String },
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the token in {0} is empty")]
    EmptyToken(String),
}

/// A server's security flags (flattened into each binary's command line).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ServerSecurityArgs {
    /// File holding the bearer token every call must carry (else the MILES_TOKEN variable).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM certificate chain to serve TLS with.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA that client certificates must chain to (mutual TLS).
    #[arg(long, requires = "tls_cert")]
    pub client_ca: Option<PathBuf>,
    /// Serve a non-loopback address without TLS or without a token.
    #[arg(long)]
    pub insecure: bool,
}

/// What a server enforces: an optional token and an optional TLS config.
#[derive(Clone, Default)]
pub struct Security {
    token: Option<Arc<[u8]>>,
    tls: Option<ServerTlsConfig>,
}

impl std::fmt::Debug for Security {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Security")
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .field("tls", &self.tls.is_some())
            .finish()
    }
}

fn read(path: &Path) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|source| SecurityError::Read {
        path: path.to_owned(),
        source,
    })
}

/// The token from `file` (trimmed), else from `MILES_TOKEN`; `None` when neither is set.
pub fn load_token(file: Option<&Path>) -> Result<Option<String>, SecurityError> {
    let (token, from) = match file {
        Some(p) => (
            String::from_utf8_lossy(&read(p)?).trim().to_string(),
            p.display().to_string(),
        ),
        None => match std::env::var(TOKEN_ENV) {
            Ok(t) => (t.trim().to_string(), TOKEN_ENV.to_string()),
            Err(_) => return Ok(None),
        },
    };
    if token.is_empty() {
        return Err(SecurityError::EmptyToken(from));
    }
    Ok(Some(token))
}

impl ServerSecurityArgs {
    /// The security to serve `addr` with. A non-loopback address without both TLS and a token
    /// is refused unless `--insecure`: safe by default, zero-config on loopback.
    pub fn load(&self, addr: SocketAddr) -> Result<Security, SecurityError> {
        let token = load_token(self.token_file.as_deref())?;
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let mut tls =
                    ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?));
                if let Some(ca) = &self.client_ca {
                    tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
                }
                Some(tls)
            }
            _ => None,
        };
        let missing: Vec<&str> = [
            tls.is_none().then_some("TLS"),
            token.is_none().then_some("a token"),
        ]
        .into_iter()
        .flatten()
        .collect();
        if !addr.ip().is_loopback() && !missing.is_empty() && !self.insecure {
            return Err(SecurityError::Exposed {
                addr,
                missing: missing.join(" and "),
            });
        }
        if !missing.is_empty() && !addr.ip().is_loopback() {
            tracing::warn!(%addr, "serving without {} (--insecure)", missing.join(" and "));
        }
        Ok(Security::new(token, tls))
    }
}

impl Security {
    pub fn new(token: Option<String>, tls: Option<ServerTlsConfig>) -> Self {
        Self {
            token: token.map(|t| Arc::from(t.into_bytes())),
            tls,
        }
    }

    pub fn tls(&self) -> Option<ServerTlsConfig> {
        self.tls.clone()
    }

    /// The tower layer checking the token on every call but health and reflection.
    pub fn layer(&self) -> RequireToken {
        RequireToken {
            token: self.token.clone(),
        }
    }
}

/// Answers UNAUTHENTICATED unless `authorization: Bearer <token>` matches (constant time).
#[derive(Clone)]
pub struct RequireToken {
    token: Option<Arc<[u8]>>,
}

impl RequireToken {
    fn check<B>(&self, req: &http::Request<B>) -> Result<(), tonic::Status> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        let path = req.uri().path();
        if OPEN_PREFIXES.iter().any(|p| path.starts_with(p)) {
            return Ok(());
        }
        let presented = req
            .headers()
            .get(http::header::AUTHORIZATION)
            .and_then(|v| v.as_bytes().strip_prefix(b"Bearer "))
            .ok_or_else(|| {
                tonic::Status::unauthenticated(
                    "this server needs a bearer token: send `authorization: Bearer <token>` \
                     (the miles clients read MILES_TOKEN)",
                )
            })?;
        if bool::from(presented.ct_eq(token)) {
            Ok(())
        } else {
            Err(tonic::Status::unauthenticated("wrong bearer token"))
        }
    }
}

impl<S> tower_layer::Layer<S> for RequireToken {
    type Service = TokenChecked<S>;
    fn layer(&self, inner: S) -> TokenChecked<S> {
        TokenChecked {
            inner,
            auth: self.clone(),
        }
    }
}

/// A service behind [`RequireToken`].
#[derive(Clone)]
pub struct TokenChecked<S> {
    inner: S,
    auth: RequireToken,
}

type BoxFuture<T> = Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, B> tower_service::Service<http::Request<B>> for TokenChecked<S>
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
        match self.auth.check(&req) {
            Ok(()) => Box::pin(self.inner.call(req)),
            Err(status) => Box::pin(async move { Ok(status.into_http()) }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(path: &str, auth: Option<&str>) -> http::Request<()> {
        let mut b = http::Request::builder().uri(path);
        if let Some(a) = auth {
            b = b.header("authorization", a);
        }
        b.body(()).unwrap()
    }

    #[test]
    fn the_token_is_checked_except_on_health_and_reflection() {
        let auth = Security::new(Some("s3cret".into()), None).layer();
        let call = "/miles.v1.RobotControl/MoveTo";
        assert!(auth.check(&request(call, Some("Bearer s3cret"))).is_ok());
        for bad in [
            None,
            Some("Bearer s3cre"),
            Some("s3cret"),
            Some("Bearer s3cret2"),
        ] {
            let e = auth.check(&request(call, bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert!(
            auth.check(&request("/grpc.health.v1.Health/Check", None))
                .is_ok()
        );
        let open = Security::default().layer();
        assert!(open.check(&request(call, None)).is_ok());
    }

    #[test]
    fn a_network_address_needs_tls_and_a_token_unless_insecure() {
        let args = ServerSecurityArgs::default();
        assert!(args.load("127.0.0.1:1".parse().unwrap()).is_ok());
        assert!(args.load("[::1]:1".parse().unwrap()).is_ok());
        let e = args.load("0.0.0.0:1".parse().unwrap()).unwrap_err();
        assert!(e.to_string().contains("TLS"), "{e}");
        let insecure = ServerSecurityArgs {
            insecure: true,
            ..Default::default()
        };
        assert!(insecure.load("0.0.0.0:1".parse().unwrap()).is_ok());
    }
}
