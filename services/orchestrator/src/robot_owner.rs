//! The actor that owns the robot connection: jobs that move the arm ask it for a [`Lease`] and
//! wait in line, so only one job drives the robot at a time. Dropping the lease (the job ended,
//! failed or was cancelled) hands the robot to the next job in line.

use std::collections::VecDeque;

use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use crate::clients::Services;
use crate::error::JobError;

enum Msg {
    Acquire {
        job: String,
        reply: oneshot::Sender<Lease>,
    },
    Release {
        job: String,
    },
    Holder {
        reply: oneshot::Sender<Option<String>>,
    },
}

/// The robot (and the services next to it) for one job. Returned to the owner on drop.
pub struct Lease {
    pub services: Services,
    job: String,
    tx: mpsc::UnboundedSender<Msg>,
}

impl Drop for Lease {
    fn drop(&mut self) {
        let _ = self.tx.send(Msg::Release {
            job: std::mem::take(&mut self.job),
        });
    }
}

struct RobotOwner {
    rx: mpsc::UnboundedReceiver<Msg>,
    tx: mpsc::UnboundedSender<Msg>,
    services: Services,
    holder: Option<String>,
    waiting: VecDeque<(String, oneshot::Sender<Lease>)>,
}

impl RobotOwner {
    async fn run(mut self, cancel: CancellationToken) {
        loop {
            let msg = tokio::select! {
                m = self.rx.recv() => match m { Some(m) => m, None => return },
                _ = cancel.cancelled() => return,
            };
            match msg {
                Msg::Acquire { job, reply } => {
                    self.waiting.push_back((job, reply));
                }
                Msg::Release { job } => {
                    if self.holder.as_deref() == Some(job.as_str()) {
                        tracing::debug!(job, "robot released");
                        self.holder = None;
                    }
                }
                Msg::Holder { reply } => {
                    let _ = reply.send(self.holder.clone());
                }
            }
            self.hand_out();
        }
    }

    /// Gives the robot to the first waiter still waiting (a cancelled job's request is gone).
    fn hand_out(&mut self) {
        while self.holder.is_none() {
            let Some((job, reply)) = self.waiting.pop_front() else {
                return;
            };
            let lease = Lease {
                services: self.services.clone(),
                job: job.clone(),
                tx: self.tx.clone(),
            };
            match reply.send(lease) {
                Ok(()) => {
                    tracing::debug!(job, "robot leased");
                    self.holder = Some(job);
                }
                Err(mut lease) => {
                    // Nobody is waiting for it any more: do not let its drop release anything.
                    lease.job.clear();
                }
            }
        }
    }
}

/// Cloneable handle to the robot owner.
#[derive(Clone)]
pub struct RobotHandle {
    tx: mpsc::UnboundedSender<Msg>,
}

impl RobotHandle {
    pub fn spawn(services: Services, cancel: CancellationToken) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        let owner = RobotOwner {
            rx,
            tx: tx.clone(),
            services,
            holder: None,
            waiting: VecDeque::new(),
        };
        tokio::spawn(owner.run(cancel));
        Self { tx }
    }

    /// Waits until the robot is free and returns it to `job`.
    pub async fn acquire(&self, job: &str) -> Result<Lease, JobError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Msg::Acquire {
                job: job.into(),
                reply,
            })
            .map_err(|_| JobError::Failed("the robot owner has stopped".into()))?;
        rx.await
            .map_err(|_| JobError::Failed("the robot owner has stopped".into()))
    }

    /// The job holding the robot now.
    pub async fn holder(&self) -> Option<String> {
        let (reply, rx) = oneshot::channel();
        self.tx.send(Msg::Holder { reply }).ok()?;
        rx.await.ok().flatten()
    }
}
