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

/// Why the lease actor refused a call: the lease's own rule, or the actor has stopped because
/// the server is shutting down (a client should retry elsewhere or later, so UNAVAILABLE).
#[derive(Debug, thiserror::Error)]
pub enum LeaseCallError {
    #[error(transparent)]
    Lease(#[from] LeaseError),
    #[error("the robot server is shutting down")]
    ShuttingDown,
}

impl LeaseHandle {
    pub fn spawn(cancel: CancellationToken) -> Self {
        let (tx, mut rx) = mpsc::channel::<Msg>(64);
        tokio::spawn(async move {
            let mut table = LeaseTable::default();
            loop {
                let msg = tokio::select! {
                    biased;
                    _ = cancel.cancelled() => return,
                    m = rx.recv() => match m { Some(m) => m, None => return },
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
    ) -> Result<Duration, LeaseCallError> {
        let (reply, rx) = oneshot::channel();
        let msg = Msg::Acquire {
            id,
            holder,
            ttl,
            reply,
        };
        let r = self
            .ask(msg, rx)
            .await
            .ok_or(LeaseCallError::ShuttingDown)?;
        Ok(r?)
    }

    pub async fn release(&self, id: String) -> bool {
        let (reply, rx) = oneshot::channel();
        self.ask(Msg::Release { id, reply }, rx)
            .await
            .unwrap_or(false)
    }

    /// May the caller whose request carries `metadata` move the arm?
    pub async fn check(
        &self,
        metadata: &tonic::metadata::MetadataMap,
    ) -> Result<(), LeaseCallError> {
        let presented = metadata
            .get(LEASE_METADATA)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let (reply, rx) = oneshot::channel();
        let r = self
            .ask(Msg::Check { presented, reply }, rx)
            .await
            .ok_or(LeaseCallError::ShuttingDown)?;
        Ok(r?)
    }

    pub async fn holder(&self) -> Option<(String, Duration)> {
        let (reply, rx) = oneshot::channel();
        self.ask(Msg::Holder { reply }, rx).await.flatten()
    }
}

/// The one mapping of lease errors to gRPC status codes.
pub fn lease_status(e: LeaseCallError) -> tonic::Status {
    match e {
        LeaseCallError::Lease(e @ LeaseError::Held { .. }) => {
            tonic::Status::failed_precondition(e.to_string())
        }
        LeaseCallError::Lease(LeaseError::Invalid(m)) => tonic::Status::invalid_argument(m),
        LeaseCallError::ShuttingDown => tonic::Status::unavailable(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_stopped_lease_actor_answers_unavailable_so_clients_reconnect() {
        let cancel = CancellationToken::new();
        let leases = LeaseHandle::spawn(cancel.clone());
        let none = tonic::metadata::MetadataMap::new();
        assert!(leases.check(&none).await.is_ok());
        cancel.cancel();
        tokio::task::yield_now().await;
        let e = leases.check(&none).await.unwrap_err();
        assert!(matches!(e, LeaseCallError::ShuttingDown), "{e:?}");
        assert_eq!(lease_status(e).code(), tonic::Code::Unavailable);
        let e = leases
            .acquire("id".into(), "me".into(), Duration::from_secs(5))
            .await
            .unwrap_err();
        assert_eq!(lease_status(e).code(), tonic::Code::Unavailable);
    }
}
