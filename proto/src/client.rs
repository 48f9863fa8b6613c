//! How every miles client connects: an endpoint with Nagle off and a deadline on each call,
//! TLS when a CA is given (or the address is `https://`), and the bearer token on every call.

use std::path::PathBuf;
use std::time::Duration;

use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

use crate::security::{SecurityError, load_token};

/// Environment variable naming the CA file clients trust (as `--ca-cert`).
pub const CA_ENV: &str = "MILES_CA";

/// A channel that carries the token (and a lease id): what every generated client here is
/// built over.
pub type Conn = InterceptedService<Channel, CallHeaders>;

/// The request metadata key carrying a caller's arm lease id (`RobotControl.AcquireLease`).
pub const LEASE_METADATA: &str = "x-miles-lease";

/// A client's security flags (flattened into each binary's command line).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ClientSecurityArgs {
    /// PEM CA to verify the servers' certificates with; turns TLS on (else MILES_CA).
    #[arg(long, env = CA_ENV)]
    pub ca_cert: Option<PathBuf>,
    /// Name the server certificates are issued to, when it is not the address's host.
    #[arg(long)]
    pub tls_domain: Option<String>,
    /// PEM client certificate and key, for servers that ask for one (mutual TLS).
    #[arg(long, requires = "client_key")]
    pub client_cert: Option<PathBuf>,
    #[arg(long, requires = "client_cert")]
    pub client_key: Option<PathBuf>,
    /// File holding the bearer token (else the MILES_TOKEN variable).
    #[arg(long)]
    pub client_token_file: Option<PathBuf>,
    /// Deadline of each unary call, in seconds (0 = 120).
    #[arg(long, default_value_t = 120.0)]
    pub call_timeout_s: f64,
}

/// What a client connects with, loaded from [`ClientSecurityArgs`] or built in tests.
#[derive(Clone, Debug)]
pub struct ClientSecurity {
    pub token: Option<String>,
    pub tls: Option<ClientTlsConfig>,
    /// Deadline of each call (streams: until their headers arrive).
    pub call_timeout: Duration,
    /// The arm lease id presented on every call (a robot client that holds the lease).
    pub lease_id: Option<String>,
}

impl Default for ClientSecurity {
    fn default() -> Self {
        Self {
            token: None,
            tls: None,
            call_timeout: Duration::from_secs(120),
            lease_id: None,
        }
    }
}

fn read(p: &PathBuf) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(p).map_err(|source| SecurityError::Read {
        path: p.clone(),
        source,
    })
}

impl ClientSecurityArgs {
    pub fn load(&self) -> Result<ClientSecurity, SecurityError> {
        let tls = match &self.ca_cert {
            Some(ca) => {
                let mut tls =
                    ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca)?));
                if let Some(d) = &self.tls_domain {
                    tls = tls.domain_name(d.clone());
                }
                if let (Some(c), Some(k)) = (&self.client_cert, &self.client_key) {
                    tls = tls.identity(Identity::from_pem(read(c)?, read(k)?));
                }
                Some(tls)
            }
            None => None,
        };
        Ok(ClientSecurity {
            token: load_token(self.client_token_file.as_deref())?,
            tls,
            call_timeout: if self.call_timeout_s > 0.0 {
                Duration::from_secs_f64(self.call_timeout_s)
            } else {
                ClientSecurity::default().call_timeout
            },
            lease_id: None,
        })
    }
}

/// Adds `authorization: Bearer <token>` and `x-miles-lease` to every call (when set).
#[derive(Clone, Default)]
pub struct CallHeaders {
    authorization: Option<tonic::metadata::AsciiMetadataValue>,
    lease: Option<tonic::metadata::AsciiMetadataValue>,
}

impl Interceptor for CallHeaders {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.authorization {
            req.metadata_mut().insert("authorization", v.clone());
        }
        if let Some(v) = &self.lease {
            req.metadata_mut().insert(LEASE_METADATA, v.clone());
        }
        Ok(req)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error("invalid server address {addr:?}: {source}")]
    Address {
        addr: String,
        source: http::uri::InvalidUri,
    },
    #[error("the token or lease id is not a valid header value")]
    Header,
    #[error("TLS set-up for {addr}: {source}")]
    Tls {
        addr: String,
        source: tonic::transport::Error,
    },
    #[error("connecting to {addr}: {source}")]
    Connect {
        addr: String,
        source: tonic::transport::Error,
    },
}

impl ClientSecurity {
    /// `host:port` or a full URI, as an endpoint with Nagle off, large HTTP/2 frames
    /// ([`crate::server::MAX_FRAME_SIZE`]: images in replies such as `Capture`'s), the call
    /// deadline and TLS.
    pub fn endpoint(&self, addr: &str) -> Result<Endpoint, ConnectError> {
        let tls = self.tls.is_some() || addr.starts_with("https://");
        let uri = if addr.contains("://") {
            addr.to_string()
        } else if tls {
            format!("https://{addr}")
        } else {
            format!("http://{addr}")
        };
        let mut e = Channel::from_shared(uri)
            .map_err(|source| ConnectError::Address {
                addr: addr.into(),
                source,
            })?
            .tcp_nodelay(true)
            .max_frame_size(crate::server::MAX_FRAME_SIZE)
            .timeout(self.call_timeout)
            .connect_timeout(Duration::from_secs(5));
        if tls {
            crate::security::use_ring_for_tls();
            e = e
                .tls_config(self.tls.clone().unwrap_or_default())
                .map_err(|source| ConnectError::Tls {
                    addr: addr.into(),
                    source,
                })?;
        }
        Ok(e)
    }

    /// The same, presenting `lease_id` on every call.
    pub fn with_lease(mut self, lease_id: impl Into<String>) -> Self {
        self.lease_id = Some(lease_id.into());
        self
    }

    fn headers(&self) -> Result<CallHeaders, ConnectError> {
        let value = |v: String| v.parse().map_err(|_| ConnectError::Header);
        Ok(CallHeaders {
            authorization: self
                .token
                .as_ref()
                .map(|t| value(format!("Bearer {t}")))
                .transpose()?,
            lease: self.lease_id.clone().map(value).transpose()?,
        })
    }

    /// Connects now (fails if the server is not there).
    pub async fn connect(&self, addr: &str) -> Result<Conn, ConnectError> {
        let channel =
            self.endpoint(addr)?
                .connect()
                .await
                .map_err(|source| ConnectError::Connect {
                    addr: addr.into(),
                    source,
                })?;
        Ok(InterceptedService::new(channel, self.headers()?))
    }

    /// A channel that connects on first use and reconnects after the server comes back: what a
    /// daemon wants for services that may start after it or restart under it.
    pub fn connect_lazy(&self, addr: &str) -> Result<Conn, ConnectError> {
        let channel = self.endpoint(addr)?.connect_lazy();
        Ok(InterceptedService::new(channel, self.headers()?))
    }
}
