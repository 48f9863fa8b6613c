//! The actor that owns the robot connection: jobs that move the arm ask it for a [`Lease`] and
//! wait in line, so only one job drives the robot at a time. Dropping the lease (the job ended,
//! failed or was cancelled) hands the robot to the next job in line.
//!
//! While a job holds the robot, the daemon also holds the arm's lease on the robot server
//! (`RobotControl.AcquireLease`, renewed at a third of its ttl), so no script or second daemon
//! can move the arm under the job; it is released when the job lets go.

use std::collections::VecDeque;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use miles::interfaces::InterfaceError;
use miles_proto::metrics::Mailbox;

use crate::clients::{GrpcRobot, Services};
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
    /// Stops renewing the arm's lease (and releases it) when the job lets go.
    _arm: Option<tokio_util::sync::DropGuard>,
}

/// The arm lease the daemon presents: its id (a secret, the same on every call of its robot
/// connection), who it says it is, and the ttl it asks for.
#[derive(Clone, Debug)]
pub struct ArmLease {
    pub id: String,
    pub holder: String,
    pub ttl: Duration,
}

impl ArmLease {
    /// The lease of the daemon on `data_root`: its id is kept in `<data>/arm-lease.id`, so a
    /// daemon restarted on the same data directory (one at a time, by the directory's lock)
    /// is the same driver and takes its lease back at once, instead of waiting for the dead
    /// one's to expire.
    pub fn for_data_dir(data_root: &std::path::Path) -> std::io::Result<Self> {
        let path = data_root.join("arm-lease.id");
        let id = match std::fs::read_to_string(&path) {
            Ok(id) if id.trim().len() >= 16 => id.trim().to_string(),
            _ => {
                let id = format!("{:032x}", rand::random::<u128>());
                std::fs::create_dir_all(data_root)?;
                crate::run_dir::write_secret(&path, id.as_bytes())?;
                id
            }
        };
        let host = std::env::var("HOSTNAME")
            .ok()
            .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        Ok(Self {
            id,
            holder: format!("miles-orchestrator@{host} ({})", data_root.display()),
            ttl: Duration::from_secs(15),
        })
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        if self
            .tx
            .send(Msg::Release {
                job: std::mem::take(&mut self.job),
            })
            .is_ok()
        {
            MAILBOX.sent();
        }
    }
}

/// The robot owner's mailbox in the metrics.
const MAILBOX: Mailbox = Mailbox("miles-orchestrator-robot");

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
            MAILBOX.taken();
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
                _arm: None,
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
    arm: ArmLease,
}

impl RobotHandle {
    pub fn spawn(services: Services, arm: ArmLease, cancel: CancellationToken) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        let owner = RobotOwner {
            rx,
            tx: tx.clone(),
            services,
            holder: None,
            waiting: VecDeque::new(),
        };
        tokio::spawn(owner.run(cancel));
        Self { tx, arm }
    }

    /// Waits until the robot is free, takes the arm's lease, and returns the robot to `job`.
    /// An arm leased to someone else is a precondition failure naming the holder; a robot
    /// server not up yet is not (the lease is taken when it answers, as the job waits for it).
    pub async fn acquire(&self, job: &str) -> Result<Lease, JobError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Msg::Acquire {
                job: job.into(),
                reply,
            })
            .map_err(|_| JobError::Failed("the robot owner has stopped".into()))?;
        MAILBOX.sent();
        let mut lease = rx
            .await
            .map_err(|_| JobError::Failed("the robot owner has stopped".into()))?;
        let mut robot = lease.services.robot.clone();
        match robot
            .acquire_lease(&self.arm.id, &self.arm.holder, self.arm.ttl)
            .await
        {
            Ok(_) => {}
            Err(InterfaceError::Rejected(m)) => return Err(JobError::Precondition(m)),
            Err(e) => tracing::warn!(job, "arm lease not taken yet: {e}"),
        }
        let stop = CancellationToken::new();
        tokio::spawn(keep_arm_lease(robot, self.arm.clone(), stop.clone()));
        lease._arm = Some(stop.drop_guard());
        Ok(lease)
    }

    /// The job holding the robot now.
    pub async fn holder(&self) -> Option<String> {
        let (reply, rx) = oneshot::channel();
        self.tx.send(Msg::Holder { reply }).ok()?;
        MAILBOX.sent();
        rx.await.ok().flatten()
    }
}

/// Renews the arm's lease at a third of its ttl until `stop`, then releases it. A robot
/// server that restarted forgot the lease: the next renewal takes it afresh.
async fn keep_arm_lease(mut robot: GrpcRobot, arm: ArmLease, stop: CancellationToken) {
    loop {
        tokio::select! {
            _ = tokio::time::sleep(arm.ttl / 3) => {}
            _ = stop.cancelled() => break,
        }
        if let Err(e) = robot.acquire_lease(&arm.id, &arm.holder, arm.ttl).await {
            tracing::warn!("renewing the arm lease: {e}");
        }
    }
    if let Err(e) = robot.release_lease(&arm.id).await {
        tracing::debug!("releasing the arm lease: {e}");
    }
}
