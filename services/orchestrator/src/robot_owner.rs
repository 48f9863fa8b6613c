//! The actor that owns the robot connections — one robot, or a pool of identical ones (a bank
//! of simulators, several arms of one kind): jobs that move an arm ask it for a [`Lease`] on a
//! free robot and wait in line, so only one job drives a robot at a time. Dropping the lease
//! (the job ended, failed or was cancelled) hands that robot to the next job in line. A job
//! whose work splits into independent parts (evaluation episodes) may also take every robot
//! that is idle while nobody waits ([`RobotHandle::acquire_idle`]).
//!
//! While a job holds a robot, the daemon also holds that arm's lease on its robot server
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
    /// Every robot free now, if no job is waiting for one.
    AcquireIdle {
        job: String,
        reply: oneshot::Sender<Vec<Lease>>,
    },
    Release {
        job: String,
        robot: usize,
    },
    Holders {
        reply: oneshot::Sender<Vec<Option<String>>>,
    },
}

/// A robot (and the services next to it) for one job. Returned to the owner on drop.
pub struct Lease {
    pub services: Services,
    /// Which robot of the pool (its place in `--robot`).
    pub robot: usize,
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
                robot: self.robot,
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
    /// The pool: each robot's services and the job holding it.
    robots: Vec<(Services, Option<String>)>,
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
                Msg::AcquireIdle { job, reply } => {
                    let leases = self.idle_leases(&job);
                    let taken: Vec<usize> = leases.iter().map(|l| l.robot).collect();
                    match reply.send(leases) {
                        Ok(()) => taken.into_iter().for_each(|i| {
                            self.robots[i].1 = Some(job.clone());
                        }),
                        Err(leases) => leases.into_iter().for_each(Lease::forget),
                    }
                }
                Msg::Release { job, robot } => {
                    if let Some((_, holder)) = self.robots.get_mut(robot)
                        && holder.as_deref() == Some(job.as_str())
                    {
                        tracing::debug!(job, robot, "robot released");
                        *holder = None;
                    }
                }
                Msg::Holders { reply } => {
                    let _ = reply.send(self.robots.iter().map(|(_, h)| h.clone()).collect());
                }
            }
            self.hand_out();
        }
    }

    fn lease(&self, robot: usize, job: &str) -> Lease {
        Lease {
            services: self.robots[robot].0.clone(),
            robot,
            job: job.into(),
            tx: self.tx.clone(),
            _arm: None,
        }
    }

    /// Leases on every free robot for `job` — none while another job waits for a robot, so
    /// that a job fanning out never overtakes one in line.
    fn idle_leases(&self, job: &str) -> Vec<Lease> {
        if !self.waiting.is_empty() {
            return vec![];
        }
        (0..self.robots.len())
            .filter(|&i| self.robots[i].1.is_none())
            .map(|i| self.lease(i, job))
            .collect()
    }

    /// Gives free robots to the first waiters still waiting (a cancelled job's request is gone).
    fn hand_out(&mut self) {
        while let Some(free) = self.robots.iter().position(|(_, h)| h.is_none()) {
            let Some((job, reply)) = self.waiting.pop_front() else {
                return;
            };
            match reply.send(self.lease(free, &job)) {
                Ok(()) => {
                    tracing::debug!(job, robot = free, "robot leased");
                    self.robots[free].1 = Some(job);
                }
                Err(lease) => lease.forget(),
            }
        }
    }
}

impl Lease {
    /// A lease nobody received: dropping it must not release anything.
    fn forget(mut self) {
        self.job.clear();
    }
}

/// Cloneable handle to the robot owner.
#[derive(Clone)]
pub struct RobotHandle {
    tx: mpsc::UnboundedSender<Msg>,
    arm: ArmLease,
}

impl RobotHandle {
    /// The owner of `robots` (at least one; all of one kind), holding `arm` on each.
    pub fn spawn(robots: Vec<Services>, arm: ArmLease, cancel: CancellationToken) -> Self {
        assert!(!robots.is_empty(), "a robot pool needs a robot");
        let (tx, rx) = mpsc::unbounded_channel();
        let owner = RobotOwner {
            rx,
            tx: tx.clone(),
            robots: robots.into_iter().map(|s| (s, None)).collect(),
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
        let lease = rx
            .await
            .map_err(|_| JobError::Failed("the robot owner has stopped".into()))?;
        self.hold_arm(job, lease).await
    }

    /// Every robot idle now (none while another job waits for one), each with its arm's lease,
    /// for a job that already holds one and can spread independent work across more. An arm
    /// leased to someone else is left out.
    pub async fn acquire_idle(&self, job: &str) -> Vec<Lease> {
        let (reply, rx) = oneshot::channel();
        let msg = Msg::AcquireIdle {
            job: job.into(),
            reply,
        };
        if self.tx.send(msg).is_err() {
            return vec![];
        }
        MAILBOX.sent();
        let mut held = vec![];
        for lease in rx.await.unwrap_or_default() {
            match self.hold_arm(job, lease).await {
                Ok(l) => held.push(l),
                Err(e) => tracing::warn!(job, "a robot of the pool left out: {e}"),
            }
        }
        held
    }

    /// Takes the arm's lease on the leased robot's server and keeps it while the lease lives.
    async fn hold_arm(&self, job: &str, mut lease: Lease) -> Result<Lease, JobError> {
        let mut robot = lease.services.robot.clone();
        match robot
            .acquire_lease(&self.arm.id, &self.arm.holder, self.arm.ttl)
            .await
        {
            Ok(_) => {}
            Err(InterfaceError::Rejected(m)) => return Err(JobError::Precondition(m)),
            Err(e) => tracing::warn!(job, robot = lease.robot, "arm lease not taken yet: {e}"),
        }
        let stop = CancellationToken::new();
        tokio::spawn(keep_arm_lease(robot, self.arm.clone(), stop.clone()));
        lease._arm = Some(stop.drop_guard());
        Ok(lease)
    }

    /// The job holding each robot now.
    pub async fn holders(&self) -> Vec<Option<String>> {
        let (reply, rx) = oneshot::channel();
        if self.tx.send(Msg::Holders { reply }).is_err() {
            return vec![];
        }
        MAILBOX.sent();
        rx.await.unwrap_or_default()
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clients::{GrpcPerception, SimEnv};
    use miles_proto::client::ClientSecurity;

    /// A pool of `n` robots at addresses nobody listens on (the arm lease is then only
    /// warned about, as for a robot server not up yet).
    fn pool(n: usize) -> RobotHandle {
        let conn = || {
            ClientSecurity::default()
                .connect_lazy("127.0.0.1:9")
                .unwrap()
        };
        let robots = (0..n)
            .map(|_| Services {
                robot: GrpcRobot::new(conn(), 64),
                sim: SimEnv::new(conn()),
                perception: GrpcPerception::new(conn()),
            })
            .collect();
        let arm = ArmLease {
            id: "0123456789abcdef".into(),
            holder: "test".into(),
            ttl: Duration::from_secs(60),
        };
        RobotHandle::spawn(robots, arm, CancellationToken::new())
    }

    async fn holders(h: &RobotHandle) -> Vec<Option<&'static str>> {
        let names = ["a", "b", "c", "d"];
        h.holders()
            .await
            .into_iter()
            .map(|o| o.map(|j| *names.iter().find(|n| **n == j).unwrap()))
            .collect()
    }

    #[tokio::test]
    async fn jobs_take_free_robots_and_wait_in_line_for_the_rest() {
        let h = pool(2);
        let a = h.acquire("a").await.unwrap();
        let b = h.acquire("b").await.unwrap();
        assert_eq!((a.robot, b.robot), (0, 1));
        let waiter = {
            let h = h.clone();
            tokio::spawn(async move { h.acquire("c").await.map(|l| l.robot) })
        };
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!waiter.is_finished(), "no robot is free for c");
        drop(b);
        assert_eq!(
            waiter.await.unwrap().unwrap(),
            1,
            "c gets the robot b let go"
        );
        drop(a);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(holders(&h).await, [None, None]);
    }

    #[tokio::test]
    async fn a_job_takes_the_idle_robots_only_while_nobody_waits() {
        let h = pool(3);
        let a = h.acquire("a").await.unwrap();
        let extra = h.acquire_idle("a").await;
        assert_eq!(extra.iter().map(|l| l.robot).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(holders(&h).await, [Some("a"); 3]);
        // b waits for a robot: a fanning out further gets none, b gets the first one let go.
        let waiter = {
            let h = h.clone();
            tokio::spawn(async move { h.acquire("b").await.map(|l| l.robot) })
        };
        tokio::time::sleep(Duration::from_millis(50)).await;
        drop(extra);
        assert_eq!(waiter.await.unwrap().unwrap(), 1);
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert_eq!(holders(&h).await, [Some("a"), None, None]);
        assert_eq!(h.acquire_idle("a").await.len(), 2, "nobody waits any more");
        drop(a);
    }
}
