//! Rerun recordings of jobs (`miles-orchestrator --rerun`): what the robot saw and did — wrist
//! images, the hand's pose and trajectory in 3-D, motion targets, the wrist wrench, DINO
//! similarity, the policy's actions — and the job's events, one recording per job, to a `.rrd`
//! file or a live viewer.
//!
//! The gRPC clients (`clients.rs`) hold an optional [`Tap`] and send it a [`Sample`] after
//! every call that succeeded; the recorder task turns samples into Rerun archetypes. A tap never
//! blocks the control loop: when the recorder falls behind, sensor samples are dropped and
//! counted (`miles_recording_dropped_total`); job events never are. The recorder itself is compiled only with the `rerun`
//! feature; without it, asking for a recording is refused at start-up.

#[cfg(feature = "rerun")]
mod rerun_log;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use miles::interfaces::MoveResult;
use miles::robot::{Gripper, Observation};
use miles::se3::Pose;
use miles::vision::PatchSimilarity;
use thiserror::Error;
use tokio::sync::{mpsc, oneshot};

use crate::events::Event;

/// Whether this binary was built with the Rerun recorder (the `rerun` feature).
pub const AVAILABLE: bool = cfg!(feature = "rerun");

/// Where recordings go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RerunTarget {
    /// One `<dir>/<job id>.rrd` per job.
    Dir(PathBuf),
    /// A running viewer's gRPC proxy, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Viewer(String),
}

impl RerunTarget {
    /// `rerun+http://…` (or `rerun+https://…`) is a viewer; anything else a directory.
    pub fn parse(s: &str) -> Self {
        if s.starts_with("rerun+http://") || s.starts_with("rerun+https://") {
            Self::Viewer(s.into())
        } else {
            Self::Dir(s.into())
        }
    }
}

#[derive(Debug, Error)]
pub enum RecordingError {
    #[error(
        "this miles-orchestrator was built without Rerun: rebuild it with \
         `cargo build --release -p miles-orchestrator --features rerun`"
    )]
    NotBuilt,
    #[error("creating the recording directory {0}: {1}")]
    Dir(PathBuf, std::io::Error),
    #[error("opening the Rerun recording: {0}")]
    Rerun(String),
}

/// One thing worth recording, as the clients saw it.
#[derive(Debug, Clone)]
pub enum Sample {
    /// Proprioception, wrist image and wrench (a capture, or the end of an action).
    Observation(Box<Observation>),
    /// A Cartesian motion was asked for …
    Target { pose: Pose, gripper: Gripper },
    /// … and ended so.
    Moved(MoveResult),
    /// DINO patch similarity of the live wrist image to a reference.
    Similarity {
        reference: String,
        similarity: PatchSimilarity,
    },
    /// The policy's relative action and gripper command.
    Action { delta: Pose, gripper: Gripper },
    /// A job event (stage, kind, message).
    Event(Event),
}

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
enum Msg {
    Sample(Sample),
    Finish(oneshot::Sender<()>),
}

/// Cheap to clone; sends samples to one job's recorder without ever waiting.
#[derive(Clone)]
pub struct Tap {
    tx: mpsc::UnboundedSender<Msg>,
    /// Samples sent and not yet written.
    pending: Arc<AtomicUsize>,
}

impl Tap {
    pub fn send(&self, sample: Sample) {
        let sensor = !matches!(sample, Sample::Event(_));
        if sensor && self.pending.load(Ordering::Relaxed) >= QUEUE {
            metrics::counter!("miles_recording_dropped_total").increment(1);
            return;
        }
        self.pending.fetch_add(1, Ordering::Relaxed);
        let _ = self.tx.send(Msg::Sample(sample));
    }
}

/// Samples in flight before the tap drops them (a few seconds of a 10 Hz control loop).
const QUEUE: usize = 256;

/// The writer's end of a tap.
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
struct Inbox {
    rx: mpsc::UnboundedReceiver<Msg>,
    pending: Arc<AtomicUsize>,
}

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
impl Inbox {
    fn recv(&mut self) -> Option<Msg> {
        let msg = self.rx.blocking_recv()?;
        if matches!(msg, Msg::Sample(_)) {
            self.pending.fetch_sub(1, Ordering::Relaxed);
        }
        Some(msg)
    }
}

/// One job's recording: the tap its clients send to, and the task that writes it.
pub struct Recorder {
    tap: Tap,
    task: tokio::task::JoinHandle<()>,
}

impl Recorder {
    /// Opens the recording of job `job` (`kind` names it in the viewer).
    pub fn start(target: &RerunTarget, job: &str, kind: &str) -> Result<Self, RecordingError> {
        if let RerunTarget::Dir(dir) = target {
            std::fs::create_dir_all(dir).map_err(|e| RecordingError::Dir(dir.clone(), e))?;
        }
        let (tx, rx) = mpsc::unbounded_channel();
        let pending = Arc::new(AtomicUsize::new(0));
        let task = spawn_writer(
            target,
            job,
            kind,
            Inbox {
                rx,
                pending: pending.clone(),
            },
        )?;
        Ok(Self {
            tap: Tap { tx, pending },
            task,
        })
    }

    pub fn tap(&self) -> Tap {
        self.tap.clone()
    }

    /// Writes what is queued and closes the recording (a `.rrd` is complete once this returns).
    pub async fn finish(self) {
        let (done, wait) = oneshot::channel();
        if self.tap.tx.send(Msg::Finish(done)).is_ok() {
            let _ = wait.await;
        }
        let _ = self.task.await;
    }
}

#[cfg(feature = "rerun")]
fn spawn_writer(
    target: &RerunTarget,
    job: &str,
    kind: &str,
    inbox: Inbox,
) -> Result<tokio::task::JoinHandle<()>, RecordingError> {
    let log = rerun_log::RerunLog::open(target, job, kind)?;
    Ok(tokio::task::spawn_blocking(move || log.run(inbox)))
}

#[cfg(not(feature = "rerun"))]
fn spawn_writer(
    _target: &RerunTarget,
    _job: &str,
    _kind: &str,
    _inbox: Inbox,
) -> Result<tokio::task::JoinHandle<()>, RecordingError> {
    Err(RecordingError::NotBuilt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tap_drops_sensor_samples_past_its_queue_but_never_events() {
        let (tx, rx) = mpsc::unbounded_channel();
        let pending = Arc::new(AtomicUsize::new(0));
        let tap = Tap {
            tx,
            pending: pending.clone(),
        };
        let action = || Sample::Action {
            delta: Pose::identity(),
            gripper: Gripper::Open,
        };
        for _ in 0..QUEUE + 10 {
            tap.send(action());
        }
        let event = Event {
            stage: "collect".into(),
            kind: "kept".into(),
            message: "kept".into(),
            current: 1,
            total: 1,
            detail: serde_json::Value::Null,
        };
        for _ in 0..5 {
            tap.send(Sample::Event(event.clone()));
        }
        assert_eq!(pending.load(Ordering::Relaxed), QUEUE + 5);
        // The writer catching up makes room again.
        let mut inbox = Inbox { rx, pending };
        let drained = std::thread::spawn(move || {
            for _ in 0..QUEUE + 5 {
                inbox.recv().unwrap();
            }
            inbox
        })
        .join()
        .unwrap();
        assert_eq!(drained.pending.load(Ordering::Relaxed), 0);
        tap.send(action());
        assert_eq!(drained.pending.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn a_viewer_address_is_a_viewer_and_anything_else_a_directory() {
        assert_eq!(
            RerunTarget::parse("rerun+http://127.0.0.1:9876/proxy"),
            RerunTarget::Viewer("rerun+http://127.0.0.1:9876/proxy".into())
        );
        assert_eq!(
            RerunTarget::parse("out/rrd"),
            RerunTarget::Dir("out/rrd".into())
        );
    }
}
