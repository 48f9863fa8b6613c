//! The arm's lease as an actor: a task owning the [`LeaseTable`], asked over a channel, so
//! every RobotControl and SimControl handler sees one lease.

use std::time::{Duration, Instant};

use miles::lease::{LeaseError, LeaseTable};
use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

pub use miles_proto::client::LEASE_METADATA;

enum Msg {
    Acquire {
        id: String,
        holder: String,
        ttl: Duration,
        reply: oneshot::Sender<Result<Duration, LeaseError>>,
    },
    Release {
        id: String,
        reply: oneshot::Sender<bool>,
    },
    Check {
        presented: Option<String>,
        reply: oneshot::Sender<Result<(), LeaseError>>,
    },
    Holder {
        reply: oneshot::Sender<Option<(String, Duration)>>,
    },
}

/// A cloneable handle to the lease actor.
#[derive(Clone)]
pub struct LeaseHandle {
    tx: mpsc::Sender<Msg>,
}

/// The actor has stopped (the server is shutting down).
fn gone() -> LeaseError {
    LeaseError::Invalid("the robot server is shutting down".into())
}

impl LeaseHandle {
    pub fn spawn(cancel: CancellationToken) -> Self {
        let (tx, mut rx) = mpsc::channel::<Msg>(64);
        tokio::spawn(async move {
            let mut table = LeaseTable::default();
            loop {
                let msg = tokio::select! {
                    m = rx.recv() => match m { Some(m) => m, None => return },
                    _ = cancel.cancelled() => return,
                };
                let now = Instant::now();
                match msg {
                    Msg::Acquire {
                        id,
                        holder,
                        ttl,
                        reply,
                    } => {
                        let _ = reply.send(table.acquire(now, &id, &holder, ttl));
                    }
                    Msg::Release { id, reply } => {
                        let _ = reply.send(table.release(now, &id));
                    }
                    Msg::Check { presented, reply } => {
                        let _ = reply.send(table.check(now, presented.as_deref()));
                    }
                    Msg::Holder { reply } => {
                        let _ = reply.send(table.holder(now));
                    }
                }
            }
        });
        Self { tx }
    }

    async fn ask<T>(&self, msg: Msg, rx: oneshot::Receiver<T>) -> Option<T> {
        self.tx.send(msg).await.ok()?;
        rx.await.ok()
    }

    pub async fn acquire(
        &self,
        id: String,
        holder: String,
        ttl: Duration,
    ) -> Result<Duration, LeaseError> {
        let (reply, rx) = oneshot::channel();
        let msg = Msg::Acquire {
            id,
            holder,
            ttl,
            reply,
        };
        self.ask(msg, rx).await.unwrap_or_else(|| Err(gone()))
    }

    pub async fn release(&self, id: String) -> bool {
        let (reply, rx) = oneshot::channel();
        self.ask(Msg::Release { id, reply }, rx)
            .await
            .unwrap_or(false)
    }

    /// May the caller whose request carries `metadata` move the arm?
    pub async fn check(&self, metadata: &tonic::metadata::MetadataMap) -> Result<(), LeaseError> {
        let presented = metadata
            .get(LEASE_METADATA)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let (reply, rx) = oneshot::channel();
        self.ask(Msg::Check { presented, reply }, rx)
            .await
            .unwrap_or_else(|| Err(gone()))
    }

    pub async fn holder(&self) -> Option<(String, Duration)> {
        let (reply, rx) = oneshot::channel();
        self.ask(Msg::Holder { reply }, rx).await.flatten()
    }
}

/// The one mapping of lease errors to gRPC status codes.
pub fn lease_status(e: LeaseError) -> tonic::Status {
    match e {
        LeaseError::Held { .. } => tonic::Status::failed_precondition(e.to_string()),
        LeaseError::Invalid(m) => tonic::Status::invalid_argument(m),
    }
}
