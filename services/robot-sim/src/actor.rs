//! The simulator actor: one thread owns the episode (physics world, robot, task) and serves
//! requests in arrival order. Motions and demonstrations advance a few physics steps at a time
//! between polls of the queue, so captures, streams and Stop are answered while the arm moves,
//! as on a real robot. Handles are cheap clones holding the sending end of the queue.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use miles::robot::{Gripper, Image, ImageEncoding, Observation, RobotState};
use miles::se3::Pose;
use thiserror::Error;
use tokio::sync::{mpsc as tmpsc, oneshot};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use crate::demo::{DemoFrame, DemoRun};
use crate::episode::{Episode, GroundTruth, Variation};
use crate::motion::{Motion, MotionResult, MoveSpec};
use crate::tasks::{Task, TaskInfo};
use crate::world::{DT, RobotConfig};
use miles_proto::metrics::Mailbox;

/// Physics steps between two looks at the request queue while something is moving (≈ 33 ms of
/// robot time, well under a millisecond of wall time).
const STEPS_PER_POLL: usize = 8;

/// Requests the actor holds before callers get RESOURCE_EXHAUSTED.
const QUEUE: usize = 256;

/// The simulator's mailbox in the metrics.
const MAILBOX: Mailbox = Mailbox("miles-sim");

/// How long the actor sleeps between tries when a demonstration's reader is behind.
const READER_WAIT: Duration = Duration::from_micros(200);

#[derive(Debug, Clone, PartialEq, Error)]
pub enum SimError {
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    Busy(String),
    #[error("{0}")]
    Failed(String),
    #[error("the simulator has shut down")]
    Unavailable,
    /// The actor's queue is full: back off and retry.
    #[error("the simulator is busy: {0} requests are waiting; retry later")]
    Overloaded(usize),
}

impl From<miles::ValidationError> for SimError {
    fn from(e: miles::ValidationError) -> Self {
        SimError::InvalidArgument(e.to_string())
    }
}

/// The reply to one relative action.
#[derive(Debug, Clone)]
pub struct ActionReply {
    pub result: MotionResult,
    pub state: RobotState,
    pub observation: Option<Observation>,
}

/// The reply to a reset: the task, where the robot starts, and the scene's object names.
#[derive(Debug, Clone)]
pub struct ResetReply {
    pub info: TaskInfo,
    pub state: RobotState,
    pub objects: Vec<String>,
}

/// An image the caller wants: square size and encoding.
#[derive(Debug, Clone, Copy)]
pub struct ImageSpec {
    pub size: u32,
    pub encoding: ImageEncoding,
    /// Also the depth image (`Capture` only).
    pub depth: bool,
}

type Reply<T> = oneshot::Sender<T>;

enum Request {
    State(Reply<RobotState>),
    Capture(ImageSpec, Reply<(Observation, Option<Vec<f32>>)>),
    MoveTo(
        MoveSpec,
        Reply<Result<(MotionResult, RobotState), SimError>>,
    ),
    Action {
        delta: Pose,
        gripper: Option<Gripper>,
        duration: f64,
        observe: Option<ImageSpec>,
        reply: Reply<Result<ActionReply, SimError>>,
    },
    Stop(Reply<(bool, RobotState)>),
    Subscribe {
        rate_hz: f64,
        image: ImageSpec,
        max_frames: u32,
        tx: tmpsc::Sender<Observation>,
    },
    Reset {
        task: Task,
        seed: u64,
        variation: Variation,
        reply: Reply<Result<ResetReply, SimError>>,
    },
    Demonstrate {
        record_hz: f64,
        image: ImageSpec,
        tx: tmpsc::Sender<Result<DemoFrame, SimError>>,
    },
    GroundTruth(Reply<(Task, u64, GroundTruth)>),
    Overview {
        width: u32,
        height: u32,
        encoding: ImageEncoding,
        reply: Reply<Image>,
    },
}

/// A cloneable handle to the simulator actor.
#[derive(Clone)]
pub struct SimHandle {
    tx: mpsc::SyncSender<Request>,
    liveness: miles_proto::server::Liveness,
}

impl SimHandle {
    /// Tells when the actor thread has ended (health turns NOT_SERVING).
    pub fn liveness(&self) -> &miles_proto::server::Liveness {
        &self.liveness
    }

    /// Starts the actor on its own thread with an initial episode.
    /// With `realtime`, motions are paced so that robot time advances no faster than wall time
    /// (for clients written against a real arm's timing); otherwise they run as fast as the CPU allows.
    pub fn spawn(
        config: RobotConfig,
        task: Task,
        seed: u64,
        realtime: bool,
        cancel: CancellationToken,
    ) -> Self {
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        let episode = Episode::reset(task, seed, Variation::default(), config.clone());
        let actor = SimActor {
            rx,
            config,
            episode,
            activity: None,
            subscribers: Vec::new(),
            realtime,
            pace: None,
            cancel,
        };
        let liveness = miles_proto::server::spawn_worker("miles-sim-actor", move || actor.run());
        Self { tx, liveness }
    }

    async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Request) -> Result<T, SimError> {
        let (reply, rx) = oneshot::channel();
        self.send(make(reply))?;
        rx.await.map_err(|_| SimError::Unavailable)
    }

    /// Queues a request; a full queue is `Overloaded`, never a wait.
    fn send(&self, req: Request) -> Result<(), SimError> {
        self.tx.try_send(req).map_err(|e| match e {
            mpsc::TrySendError::Full(_) => {
                MAILBOX.rejected();
                SimError::Overloaded(QUEUE)
            }
            mpsc::TrySendError::Disconnected(_) => SimError::Unavailable,
        })?;
        MAILBOX.sent();
        Ok(())
    }

    pub async fn state(&self) -> Result<RobotState, SimError> {
        self.call(Request::State).await
    }

    /// An observation, and the depth image when `image.depth` asks for it.
    pub async fn capture(
        &self,
        image: ImageSpec,
    ) -> Result<(Observation, Option<Vec<f32>>), SimError> {
        self.call(|r| Request::Capture(image, r)).await
    }

    /// Dropping the returned future (a cancelled RPC) interrupts the motion and holds the pose.
    pub async fn move_to(&self, spec: MoveSpec) -> Result<(MotionResult, RobotState), SimError> {
        self.call(|r| Request::MoveTo(spec, r)).await?
    }

    pub async fn action(
        &self,
        delta: Pose,
        gripper: Option<Gripper>,
        duration: f64,
        observe: Option<ImageSpec>,
    ) -> Result<ActionReply, SimError> {
        self.call(|reply| Request::Action {
            delta,
            gripper,
            duration,
            observe,
            reply,
        })
        .await?
    }

    pub async fn stop(&self) -> Result<(bool, RobotState), SimError> {
        self.call(Request::Stop).await
    }

    /// Frames at `rate_hz` of robot time into a bounded channel; frames are dropped when full.
    pub fn subscribe(
        &self,
        rate_hz: f64,
        image: ImageSpec,
        max_frames: u32,
    ) -> Result<tmpsc::Receiver<Observation>, SimError> {
        let (tx, rx) = tmpsc::channel(4);
        self.send(Request::Subscribe {
            rate_hz,
            image,
            max_frames,
            tx,
        })?;
        Ok(rx)
    }

    pub async fn reset(
        &self,
        task: Task,
        seed: u64,
        variation: Variation,
    ) -> Result<ResetReply, SimError> {
        self.call(|reply| Request::Reset {
            task,
            seed,
            variation,
            reply,
        })
        .await?
    }

    /// Runs the demonstrator; frames arrive on the channel, an error ends it early.
    pub fn demonstrate(
        &self,
        record_hz: f64,
        image: ImageSpec,
    ) -> Result<tmpsc::Receiver<Result<DemoFrame, SimError>>, SimError> {
        let (tx, rx) = tmpsc::channel(64);
        self.send(Request::Demonstrate {
            record_hz,
            image,
            tx,
        })?;
        Ok(rx)
    }

    pub async fn ground_truth(&self) -> Result<(Task, u64, GroundTruth), SimError> {
        self.call(Request::GroundTruth).await
    }

    pub async fn overview(
        &self,
        width: u32,
        height: u32,
        encoding: ImageEncoding,
    ) -> Result<Image, SimError> {
        self.call(|reply| Request::Overview {
            width,
            height,
            encoding,
            reply,
        })
        .await
    }
}

enum Activity {
    Move {
        motion: Motion,
        reply: Reply<Result<(MotionResult, RobotState), SimError>>,
    },
    Action {
        motion: Motion,
        observe: Option<ImageSpec>,
        reply: Reply<Result<ActionReply, SimError>>,
    },
    Demo {
        run: Box<DemoRun>,
        tx: tmpsc::Sender<Result<DemoFrame, SimError>>,
        /// The frame (or error) the reader has not taken yet: the demonstration waits for it.
        pending: Option<Result<DemoFrame, SimError>>,
        /// Ends once `pending` is delivered.
        ending: bool,
    },
}

impl Activity {
    fn name(&self) -> &'static str {
        match self {
            Activity::Move { .. } => "a MoveTo",
            Activity::Action { .. } => "an ApplyAction",
            Activity::Demo { .. } => "a demonstration",
        }
    }
    /// The caller went away (cancelled RPC): the robot stops safely.
    fn abandoned(&self) -> bool {
        match self {
            Activity::Move { reply, .. } => reply.is_closed(),
            Activity::Action { reply, .. } => reply.is_closed(),
            Activity::Demo { tx, .. } => tx.is_closed(),
        }
    }
}

struct Subscriber {
    period: f64,
    image: ImageSpec,
    remaining: Option<u32>,
    next_robot_time: f64,
    next_wall: Instant,
    tx: tmpsc::Sender<Observation>,
}

struct SimActor {
    rx: mpsc::Receiver<Request>,
    config: RobotConfig,
    episode: Episode,
    activity: Option<Activity>,
    subscribers: Vec<Subscriber>,
    realtime: bool,
    /// Wall clock and robot time when the current activity started (real-time pacing).
    pace: Option<(Instant, f64)>,
    cancel: CancellationToken,
}

impl SimActor {
    fn run(mut self) {
        info!(
            task = self.episode.task.info().name,
            seed = self.episode.seed,
            "simulator ready"
        );
        while !self.cancel.is_cancelled() {
            if self.activity.is_some() {
                loop {
                    match self.rx.try_recv() {
                        Ok(req) => self.handle(req),
                        Err(mpsc::TryRecvError::Empty) => break,
                        Err(mpsc::TryRecvError::Disconnected) => return,
                    }
                }
                // Real time: the batch about to run may not end before the wall clock does.
                if self.realtime && !self.wait_for_wall_clock(STEPS_PER_POLL as f64 * DT) {
                    return;
                }
                for _ in 0..STEPS_PER_POLL {
                    if self.activity.is_none() {
                        break;
                    }
                    self.step_activity();
                    self.feed_subscribers(false);
                }
            } else {
                self.pace = None;
                let wait = self.idle_wait();
                match self.rx.recv_timeout(wait) {
                    Ok(req) => self.handle(req),
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                    Err(mpsc::RecvTimeoutError::Disconnected) => return,
                }
                self.feed_subscribers(true);
            }
        }
        debug!("simulator actor stopped");
    }

    /// Real-time pacing: waits (still serving requests) until the wall clock has reached the
    /// robot time `ahead` seconds from now. Returns false when every handle is gone.
    fn wait_for_wall_clock(&mut self, ahead: f64) -> bool {
        let t = self.episode.world.time_s;
        let (wall0, robot0) = *self.pace.get_or_insert((Instant::now(), t));
        let due = wall0 + Duration::from_secs_f64((t + ahead - robot0).max(0.0));
        while let Some(wait) = due.checked_duration_since(Instant::now()) {
            match self.rx.recv_timeout(wait) {
                Ok(req) => self.handle(req),
                Err(mpsc::RecvTimeoutError::Timeout) => break,
                Err(mpsc::RecvTimeoutError::Disconnected) => return false,
            }
        }
        true
    }

    fn busy(&self) -> Option<SimError> {
        self.activity.as_ref().map(|a| {
            SimError::Busy(format!(
                "the robot is executing {}; wait for it to finish or call Stop",
                a.name()
            ))
        })
    }

    fn handle(&mut self, req: Request) {
        MAILBOX.taken();
        let busy = self.busy();
        let world = &mut self.episode.world;
        match req {
            Request::State(r) => {
                let _ = r.send(world.robot_state());
            }
            Request::Capture(img, r) => {
                let o = self.episode.capture(img.size, img.encoding);
                let depth = img.depth.then(|| self.episode.capture_depth(img.size));
                let _ = r.send((o, depth));
            }
            Request::MoveTo(spec, reply) => match busy {
                Some(e) => {
                    let _ = reply.send(Err(e));
                }
                None => {
                    let motion = Motion::move_to(world, &spec);
                    self.activity = Some(Activity::Move { motion, reply });
                }
            },
            Request::Action {
                delta,
                gripper,
                duration,
                observe,
                reply,
            } => match busy {
                Some(e) => {
                    let _ = reply.send(Err(e));
                }
                None => {
                    let motion = Motion::action(world, &delta, gripper, duration);
                    self.activity = Some(Activity::Action {
                        motion,
                        observe,
                        reply,
                    });
                }
            },
            Request::Stop(reply) => {
                let interrupted = self.interrupt();
                let _ = reply.send((interrupted, self.episode.world.robot_state()));
            }
            Request::Subscribe {
                rate_hz,
                image,
                max_frames,
                tx,
            } => {
                let period = 1.0 / rate_hz;
                self.subscribers.push(Subscriber {
                    period,
                    image,
                    remaining: (max_frames > 0).then_some(max_frames),
                    next_robot_time: world.time_s,
                    next_wall: Instant::now(),
                    tx,
                });
                self.feed_subscribers(true);
            }
            Request::Reset {
                task,
                seed,
                variation,
                reply,
            } => {
                self.interrupt();
                self.episode = Episode::reset(task, seed, variation, self.config.clone());
                info!(task = task.info().name, seed, "reset");
                let _ = reply.send(Ok(ResetReply {
                    info: task.info(),
                    state: self.episode.world.robot_state(),
                    objects: self.episode.object_names(),
                }));
            }
            Request::Demonstrate {
                record_hz,
                image,
                tx,
            } => match busy {
                Some(e) => {
                    let _ = tx.try_send(Err(e));
                }
                None => {
                    let run = DemoRun::new(&self.episode, record_hz, image.size, image.encoding);
                    info!(
                        task = self.episode.task.info().name,
                        "demonstration started"
                    );
                    self.activity = Some(Activity::Demo {
                        run: Box::new(run),
                        tx,
                        pending: None,
                        ending: false,
                    });
                }
            },
            Request::GroundTruth(r) => {
                let _ = r.send((
                    self.episode.task,
                    self.episode.seed,
                    self.episode.ground_truth(),
                ));
            }
            Request::Overview {
                width,
                height,
                encoding,
                reply,
            } => {
                let _ = reply.send(self.episode.render_overview(width, height, encoding));
            }
        }
    }

    /// Stops whatever is running and holds the pose; true if something was interrupted.
    fn interrupt(&mut self) -> bool {
        let Some(activity) = self.activity.take() else {
            return false;
        };
        let world = &mut self.episode.world;
        match activity {
            Activity::Move { mut motion, reply } => {
                let r = motion.interrupt(world);
                let _ = reply.send(Ok((r, world.robot_state())));
            }
            Activity::Action {
                mut motion, reply, ..
            } => {
                let result = motion.interrupt(world);
                let _ = reply.send(Ok(ActionReply {
                    result,
                    state: world.robot_state(),
                    observation: None,
                }));
            }
            Activity::Demo { tx, .. } => {
                crate::motion::hold_current_pose(world);
                let _ = tx.try_send(Err(SimError::Failed(
                    "the demonstration was stopped".into(),
                )));
            }
        }
        true
    }

    fn step_activity(&mut self) {
        if self.activity.as_ref().is_some_and(Activity::abandoned) {
            warn!("caller went away; stopping the robot");
            self.interrupt();
            return;
        }
        let ep = &mut self.episode;
        let done = match self.activity.as_mut().expect("called with an activity") {
            Activity::Move { motion, .. } | Activity::Action { motion, .. } => {
                motion.tick(&mut ep.world)
            }
            Activity::Demo {
                run,
                tx,
                pending,
                ending,
            } => {
                if let Some(item) = pending.take() {
                    match tx.try_send(item) {
                        Ok(()) => {}
                        Err(tmpsc::error::TrySendError::Full(item)) => {
                            // A slow reader pauses the demonstration (no frame is dropped) but
                            // never the actor: Stop and every other request are still served.
                            *pending = Some(item);
                            std::thread::sleep(READER_WAIT);
                            return;
                        }
                        Err(tmpsc::error::TrySendError::Closed(_)) => {
                            self.activity = None;
                            return;
                        }
                    }
                }
                if *ending {
                    self.activity = None;
                    return;
                }
                match run.tick(ep) {
                    Ok(Some(frame)) => *pending = Some(Ok(frame)),
                    Ok(None) => {}
                    Err(e) => {
                        crate::motion::hold_current_pose(&mut ep.world);
                        *pending = Some(Err(SimError::Failed(e)));
                        *ending = true;
                        return;
                    }
                }
                if run.is_finished() {
                    info!("demonstration finished");
                    *ending = true;
                }
                return;
            }
        };
        let Some(result) = done else { return };
        let world = &ep.world;
        match self.activity.take().expect("checked above") {
            Activity::Move { reply, .. } => {
                let _ = reply.send(Ok((result, world.robot_state())));
            }
            Activity::Action { observe, reply, .. } => {
                let observation = observe.map(|img| ep.capture(img.size, img.encoding));
                let _ = reply.send(Ok(ActionReply {
                    result,
                    state: world.robot_state(),
                    observation,
                }));
            }
            Activity::Demo { .. } => unreachable!("handled above"),
        }
    }

    /// How long the idle actor may sleep before a subscriber is due.
    fn idle_wait(&self) -> Duration {
        let now = Instant::now();
        self.subscribers
            .iter()
            .map(|s| s.next_wall.saturating_duration_since(now))
            .min()
            .unwrap_or(Duration::from_millis(200))
            .min(Duration::from_millis(200))
    }

    /// Sends frames to subscribers that are due: by robot time while moving, by wall time while idle.
    fn feed_subscribers(&mut self, idle: bool) {
        if self.subscribers.is_empty() {
            return;
        }
        let now = Instant::now();
        let t = self.episode.world.time_s;
        let ep = &self.episode;
        self.subscribers.retain_mut(|s| {
            if s.tx.is_closed() {
                return false;
            }
            let due = if idle {
                now >= s.next_wall
            } else {
                t + 1e-9 >= s.next_robot_time
            };
            if !due {
                return true;
            }
            s.next_robot_time = t + s.period;
            s.next_wall = now + Duration::from_secs_f64(s.period);
            let obs = ep.capture(s.image.size, s.image.encoding);
            match s.tx.try_send(obs) {
                Ok(()) => {
                    if let Some(n) = s.remaining.as_mut() {
                        *n -= 1;
                        return *n > 0;
                    }
                    true
                }
                Err(tmpsc::error::TrySendError::Full(_)) => true,
                Err(tmpsc::error::TrySendError::Closed(_)) => false,
            }
        });
    }
}
