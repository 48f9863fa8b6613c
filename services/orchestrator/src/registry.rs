//! The job registry actor: owns every job's record and event history, persists them under
//! `<data>/jobs/<id>/` (`job.json` rewritten atomically on change, `events.jsonl` appended),
//! starts job tasks, fans events out to watchers and reopens everything on restart — jobs that
//! were queued or running when the daemon stopped are resumed.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use miles_proto::metrics::Mailbox;
use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio_util::sync::CancellationToken;

use crate::clients::GrpcPerception;
use crate::config::JobConfig;
use crate::error::JobError;
use crate::events::Event;
use crate::jobs::{self, JobCtx, JobKind, JobSink, Update};
use crate::recording::RerunTarget;
use crate::robot_owner::RobotHandle;
use crate::run_dir::RunDir;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    const ALL: [Self; 5] = [
        Self::Queued,
        Self::Running,
        Self::Succeeded,
        Self::Failed,
        Self::Cancelled,
    ];

    pub fn terminal(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }

    fn name(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }
}

/// What `job.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    pub id: String,
    pub kind: JobKind,
    pub state: JobState,
    pub task: String,
    pub run: String,
    pub stage: String,
    pub current: u32,
    pub total: u32,
    pub message: String,
    pub created_unix_s: f64,
    pub started_unix_s: f64,
    pub finished_unix_s: f64,
    pub config: JobConfig,
    pub result: serde_json::Value,
    pub error: String,
    pub resumes: u32,
    pub events: u64,
    /// Stages of a pipeline job already finished (a resumed job skips them).
    pub stages_done: Vec<String>,
}

/// An event as stored and streamed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredEvent {
    pub seq: u64,
    pub time_unix_s: f64,
    #[serde(flatten)]
    pub event: Event,
    pub state: JobState,
}

pub fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// What the daemon runs jobs with.
#[derive(Clone)]
pub struct Environment {
    pub data_root: PathBuf,
    pub defaults: JobConfig,
    pub robot: RobotHandle,
    pub perception: GrpcPerception,
    /// Where the jobs that move the robot are recorded (`--rerun`), if anywhere.
    pub rerun: Option<RerunTarget>,
    /// Where every job's results are published (`--store`), if anywhere.
    pub store: Option<miles_store::remote::Remote>,
}

enum Msg {
    Start {
        kind: JobKind,
        task: String,
        run: String,
        overrides: serde_json::Value,
        reply: oneshot::Sender<Result<JobRecord, JobError>>,
    },
    Get {
        id: String,
        reply: oneshot::Sender<Result<JobRecord, JobError>>,
    },
    List {
        reply: oneshot::Sender<Vec<JobRecord>>,
    },
    Watch {
        id: String,
        reply: oneshot::Sender<Result<Watch, JobError>>,
    },
    Cancel {
        id: String,
        reply: oneshot::Sender<Result<JobRecord, JobError>>,
    },
    Event {
        id: String,
        event: Event,
    },
    Update {
        id: String,
        update: Update,
    },
}

/// A watcher's view: the history so far, then live events (none when the job has ended).
pub struct Watch {
    pub history: Vec<StoredEvent>,
    pub live: Option<broadcast::Receiver<StoredEvent>>,
}

struct Entry {
    record: JobRecord,
    history: Vec<StoredEvent>,
    live: broadcast::Sender<StoredEvent>,
    cancel: CancellationToken,
}

struct Registry {
    rx: mpsc::UnboundedReceiver<Msg>,
    handle: RegistryHandle,
    env: Environment,
    jobs: HashMap<String, Entry>,
    next: u64,
    shutdown: CancellationToken,
}

/// Merges `overrides` (a JSON object) into `base`, recursively.
pub fn merge(base: &mut serde_json::Value, overrides: &serde_json::Value) {
    match (base, overrides) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                merge(b.entry(k.clone()).or_insert(serde_json::Value::Null), v);
            }
        }
        (b, o) => *b = o.clone(),
    }
}

fn job_dir(root: &Path, id: &str) -> PathBuf {
    root.join("jobs").join(id)
}

impl Registry {
    fn persist(&self, record: &JobRecord) {
        let dir = job_dir(&self.env.data_root, &record.id);
        let r = std::fs::create_dir_all(&dir)
            .map_err(|e| e.to_string())
            .and_then(|_| {
                miles_store::write_atomic(
                    &dir.join("job.json"),
                    &serde_json::to_vec_pretty(record).map_err(|e| e.to_string())?,
                )
                .map_err(|e| e.to_string())
            });
        if let Err(e) = r {
            tracing::error!(job = record.id, "cannot persist the job: {e}");
        }
    }

    fn append_event(&self, id: &str, e: &StoredEvent) {
        let path = job_dir(&self.env.data_root, id).join("events.jsonl");
        let r = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .and_then(|mut f| {
                let mut line = serde_json::to_vec(e).map_err(std::io::Error::other)?;
                line.push(b'\n');
                f.write_all(&line)
            });
        if let Err(err) = r {
            tracing::error!(job = id, "cannot append to {}: {err}", path.display());
        }
    }

    /// Reopens `<data>/jobs`: records and histories; returns the jobs to resume.
    fn load(&mut self) -> Vec<String> {
        let mut resume = vec![];
        let Ok(dirs) = std::fs::read_dir(self.env.data_root.join("jobs")) else {
            return resume;
        };
        for d in dirs.flatten() {
            let dir = d.path();
            let Ok(bytes) = std::fs::read(dir.join("job.json")) else {
                continue;
            };
            let record: JobRecord = match serde_json::from_slice(&bytes) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!("skipping {}: {e}", dir.display());
                    continue;
                }
            };
            // A torn last line (crash mid-append) is dropped.
            let history: Vec<StoredEvent> = std::fs::read_to_string(dir.join("events.jsonl"))
                .unwrap_or_default()
                .lines()
                .filter_map(|l| serde_json::from_str(l).ok())
                .collect();
            if let Some(n) = record
                .id
                .rsplit('-')
                .next()
                .and_then(|n| n.parse::<u64>().ok())
            {
                self.next = self.next.max(n + 1);
            }
            let mut record = record;
            if let Some(last) = history.last() {
                record.events = record.events.max(last.seq);
                record.message = last.event.message.clone();
                if !last.event.stage.is_empty() {
                    record.stage = last.event.stage.clone();
                }
                if let Some(e) = history.iter().rev().find(|e| e.event.total > 0) {
                    (record.current, record.total) = (e.event.current, e.event.total);
                }
            }
            if !record.state.terminal() {
                resume.push(record.id.clone());
            }
            let (live, _) = broadcast::channel(1024);
            self.jobs.insert(
                record.id.clone(),
                Entry {
                    record,
                    history,
                    live,
                    cancel: self.shutdown.child_token(),
                },
            );
        }
        resume
    }

    fn spawn_job(&mut self, id: &str, resume: bool) {
        let entry = self.jobs.get_mut(id).expect("known job");
        entry.cancel = self.shutdown.child_token();
        let r = &entry.record;
        let ctx = JobCtx {
            id: r.id.clone(),
            kind: r.kind,
            cfg: r.config.clone(),
            run: RunDir(self.env.data_root.join("runs").join(&r.run)),
            data_root: self.env.data_root.clone(),
            robot: self.env.robot.clone(),
            perception: self.env.perception.clone(),
            rerun: self.env.rerun.clone(),
            store: self.env.store.clone(),
            resume,
            stages_done: r.stages_done.clone(),
            cancel: entry.cancel.clone(),
            shutdown: self.shutdown.clone(),
        };
        tokio::spawn(jobs::run(ctx, self.handle.clone()));
    }

    fn record_event(&mut self, id: &str, event: Event) {
        let Some(entry) = self.jobs.get_mut(id) else {
            return;
        };
        let r = &mut entry.record;
        r.events += 1;
        if !event.stage.is_empty() {
            r.stage = event.stage.clone();
        }
        if event.total > 0 {
            r.current = event.current;
            r.total = event.total;
        }
        r.message = event.message.clone();
        let stored = StoredEvent {
            seq: r.events,
            time_unix_s: now(),
            event,
            state: r.state,
        };
        entry.history.push(stored.clone());
        let _ = entry.live.send(stored.clone());
        // Progress lives in events.jsonl (appended); job.json (fsynced) is rewritten only when
        // the state changes — reopening takes the progress fields from the last event.
        let record = (stored.event.kind == "state").then(|| entry.record.clone());
        self.append_event(id, &stored);
        if let Some(record) = record {
            self.persist(&record);
        }
    }

    /// `miles_jobs{state}`: how many of this daemon's jobs are in each state (Prometheus).
    fn count_states(&self) {
        for state in JobState::ALL {
            let n = self
                .jobs
                .values()
                .filter(|e| e.record.state == state)
                .count();
            metrics::gauge!("miles_jobs", "state" => state.name()).set(n as f64);
        }
    }

    fn state_event(&mut self, id: &str, state: JobState, message: String) {
        if let Some(e) = self.jobs.get_mut(id) {
            e.record.state = state;
            let stage = e.record.stage.clone();
            self.count_states();
            self.record_event(
                id,
                Event {
                    stage,
                    kind: "state".into(),
                    message,
                    current: 0,
                    total: 0,
                    detail: serde_json::json!({ "state": state }),
                },
            );
        }
    }

    fn start(
        &mut self,
        kind: JobKind,
        task: String,
        run: String,
        overrides: serde_json::Value,
    ) -> Result<JobRecord, JobError> {
        let mut base = serde_json::to_value(&self.env.defaults)?;
        if !overrides.is_null() && !overrides.is_object() {
            return Err(JobError::Invalid(
                "config_json must be a JSON object".into(),
            ));
        }
        // No config_json (null) means no overrides: the daemon's defaults as they are.
        if !overrides.is_null() {
            crate::config::check_overrides(&overrides, &base)?;
            merge(&mut base, &overrides);
        }
        if !task.is_empty() {
            base["task"] = task.into();
        }
        let config: JobConfig = serde_path_to_error::deserialize(base)
            .map_err(|e| JobError::Invalid(format!("config_json: {}: {}", e.path(), e.inner())))?;
        if config.task.is_empty() {
            return Err(JobError::Invalid("no task".into()));
        }
        crate::config::check_task(&config.task)?;
        if config.evaluation.seeds.is_empty()
            && matches!(
                kind,
                JobKind::Evaluate
                    | JobKind::Pipeline
                    | JobKind::SelfReplay
                    | JobKind::MultiDemo
                    | JobKind::MultiStage
            )
        {
            return Err(JobError::Invalid("evaluation.seeds is empty".into()));
        }
        match kind {
            JobKind::MultiDemo => config.multi_demo.check()?,
            JobKind::MultiStage => config.multi_stage.check()?,
            _ => {}
        }
        let run = if run.is_empty() {
            config.task.clone()
        } else {
            run
        };
        if run.contains(['/', '\\']) || run.starts_with('.') {
            return Err(JobError::Invalid(format!(
                "run {run:?}: a plain directory name, please"
            )));
        }
        // What a job needs from earlier jobs of its run must be there already. A chain's
        // evaluation (MILES B.6) runs on its stage runs: stage 0's demonstration starts it; a
        // B.5 evaluation runs on its training instances' runs: the first one's.
        let methods = &config.evaluation.methods;
        let only = |of: fn(&str) -> bool| !methods.is_empty() && methods.iter().all(|m| of(m));
        let needed_run = match kind {
            JobKind::Evaluate if only(|m| m.ends_with("-chain")) => format!("{}_s0", config.task),
            JobKind::Evaluate if only(|m| crate::config::B5_METHODS.contains(&m)) => {
                let first = config.evaluation.nearest_among.first();
                let first = first.ok_or_else(|| {
                    JobError::Invalid(
                        "miles-nearest chooses among the runs in evaluation.nearest_among, which is empty".into(),
                    )
                })?;
                crate::config::check_task(first)?;
                first.clone()
            }
            _ => run.clone(),
        };
        let dir = RunDir(self.env.data_root.join("runs").join(&needed_run));
        let needs = match kind {
            JobKind::Collect | JobKind::Evaluate => Some(("demo", dir.demo())),
            JobKind::Train => Some(("collect", dir.dataset())),
            _ => None,
        };
        if let Some((job, path)) = needs
            && !crate::run_dir::has_episodes(&path)
        {
            return Err(JobError::Precondition(format!(
                "run {needed_run:?} has no {} yet: run a {job} job for it first",
                path.file_name().unwrap_or_default().to_string_lossy()
            )));
        }
        let id = format!("{}-{:04}", kind.name(), self.next);
        self.next += 1;
        let record = JobRecord {
            id: id.clone(),
            kind,
            state: JobState::Queued,
            task: config.task.clone(),
            run,
            stage: String::new(),
            current: 0,
            total: 0,
            message: "queued".into(),
            created_unix_s: now(),
            started_unix_s: 0.0,
            finished_unix_s: 0.0,
            config,
            result: serde_json::Value::Null,
            error: String::new(),
            resumes: 0,
            events: 0,
            stages_done: vec![],
        };
        let (live, _) = broadcast::channel(1024);
        self.jobs.insert(
            id.clone(),
            Entry {
                record: record.clone(),
                history: vec![],
                live,
                cancel: self.shutdown.child_token(),
            },
        );
        self.persist(&record);
        self.state_event(&id, JobState::Queued, "queued".into());
        self.spawn_job(&id, false);
        Ok(self.jobs[&id].record.clone())
    }

    fn update(&mut self, id: &str, update: Update) {
        let Some(e) = self.jobs.get_mut(id) else {
            return;
        };
        match update {
            Update::Running => {
                e.record.started_unix_s = now();
                self.state_event(id, JobState::Running, "running".into());
            }
            Update::StageDone(s) => {
                e.record.stages_done.push(s);
                let record = e.record.clone();
                self.persist(&record);
            }
            Update::Finished(result) => {
                // A daemon shutting down leaves its jobs as they are, to resume on restart.
                if self.shutdown.is_cancelled() {
                    return;
                }
                e.record.finished_unix_s = now();
                let (state, msg) = match result {
                    Ok(v) => {
                        e.record.result = v;
                        (JobState::Succeeded, "succeeded".to_string())
                    }
                    Err(JobError::Cancelled) => (JobState::Cancelled, "cancelled".into()),
                    Err(err) => {
                        e.record.error = err.to_string();
                        (JobState::Failed, format!("failed: {err}"))
                    }
                };
                self.state_event(id, state, msg);
            }
        }
    }

    async fn run(mut self, resume: bool) {
        for id in self.load() {
            if resume {
                let e = self.jobs.get_mut(&id).expect("loaded");
                e.record.resumes += 1;
                tracing::info!(job = id, "resuming after a restart");
                self.state_event(
                    &id,
                    JobState::Queued,
                    "resuming after a daemon restart".into(),
                );
                self.spawn_job(&id, true);
            } else {
                let e = self.jobs.get_mut(&id).expect("loaded");
                e.record.error = "interrupted by a daemon restart".into();
                self.state_event(
                    &id,
                    JobState::Failed,
                    "interrupted by a daemon restart".into(),
                );
            }
        }
        loop {
            let msg = tokio::select! {
                m = self.rx.recv() => match m { Some(m) => m, None => return },
                _ = self.shutdown.cancelled() => return,
            };
            MAILBOX.taken();
            match msg {
                Msg::Start {
                    kind,
                    task,
                    run,
                    overrides,
                    reply,
                } => {
                    let _ = reply.send(self.start(kind, task, run, overrides));
                }
                Msg::Get { id, reply } => {
                    let _ = reply.send(
                        self.jobs
                            .get(&id)
                            .map(|e| e.record.clone())
                            .ok_or(JobError::NotFound(id)),
                    );
                }
                Msg::List { reply } => {
                    let mut all: Vec<JobRecord> =
                        self.jobs.values().map(|e| e.record.clone()).collect();
                    all.sort_by(|a, b| b.created_unix_s.total_cmp(&a.created_unix_s));
                    let _ = reply.send(all);
                }
                Msg::Watch { id, reply } => {
                    let _ = reply.send(
                        self.jobs
                            .get(&id)
                            .map(|e| Watch {
                                history: e.history.clone(),
                                live: (!e.record.state.terminal()).then(|| e.live.subscribe()),
                            })
                            .ok_or(JobError::NotFound(id)),
                    );
                }
                Msg::Cancel { id, reply } => {
                    let r = match self.jobs.get(&id) {
                        Some(e) => {
                            if !e.record.state.terminal() {
                                e.cancel.cancel();
                            }
                            Ok(e.record.clone())
                        }
                        None => Err(JobError::NotFound(id)),
                    };
                    let _ = reply.send(r);
                }
                Msg::Event { id, event } => self.record_event(&id, event),
                Msg::Update { id, update } => self.update(&id, update),
            }
        }
    }
}

/// The registry's mailbox in the metrics.
const MAILBOX: Mailbox = Mailbox("miles-orchestrator-registry");

/// Cloneable handle to the registry.
#[derive(Clone)]
pub struct RegistryHandle {
    tx: mpsc::UnboundedSender<Msg>,
}

impl RegistryHandle {
    /// Starts the registry: reopens `<data>/jobs` and, with `resume`, restarts the jobs that
    /// were queued or running. `shutdown` stops it and every job (which stay resumable).
    pub fn spawn(env: Environment, resume: bool, shutdown: CancellationToken) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        let handle = Self { tx };
        let registry = Registry {
            rx,
            handle: handle.clone(),
            env,
            jobs: HashMap::new(),
            next: 1,
            shutdown,
        };
        tokio::spawn(registry.run(resume));
        handle
    }

    /// Queues a message for the registry; false once it has stopped.
    fn send(&self, msg: Msg) -> bool {
        let sent = self.tx.send(msg).is_ok();
        if sent {
            MAILBOX.sent();
        }
        sent
    }

    async fn call<T>(&self, make: impl FnOnce(oneshot::Sender<T>) -> Msg) -> Result<T, JobError> {
        let (reply, rx) = oneshot::channel();
        if !self.send(make(reply)) {
            return Err(JobError::Unavailable("the daemon is shutting down".into()));
        }
        rx.await
            .map_err(|_| JobError::Unavailable("the daemon is shutting down".into()))
    }

    pub async fn start(
        &self,
        kind: JobKind,
        task: String,
        run: String,
        overrides: serde_json::Value,
    ) -> Result<JobRecord, JobError> {
        self.call(|reply| Msg::Start {
            kind,
            task,
            run,
            overrides,
            reply,
        })
        .await?
    }

    pub async fn get(&self, id: &str) -> Result<JobRecord, JobError> {
        self.call(|reply| Msg::Get {
            id: id.into(),
            reply,
        })
        .await?
    }

    pub async fn list(&self) -> Result<Vec<JobRecord>, JobError> {
        self.call(|reply| Msg::List { reply }).await
    }

    pub async fn watch(&self, id: &str) -> Result<Watch, JobError> {
        self.call(|reply| Msg::Watch {
            id: id.into(),
            reply,
        })
        .await?
    }

    pub async fn cancel(&self, id: &str) -> Result<JobRecord, JobError> {
        self.call(|reply| Msg::Cancel {
            id: id.into(),
            reply,
        })
        .await?
    }

    pub(crate) fn event(&self, id: &str, event: Event) {
        self.send(Msg::Event {
            id: id.into(),
            event,
        });
    }

    pub(crate) fn update(&self, id: &str, update: Update) {
        self.send(Msg::Update {
            id: id.into(),
            update,
        });
    }
}

impl JobSink for RegistryHandle {
    fn event(&self, id: &str, event: Event) {
        RegistryHandle::event(self, id, event);
    }
    fn update(&self, id: &str, update: Update) {
        RegistryHandle::update(self, id, update);
    }
}
