//! `miles.v1.Orchestrator` over the job registry: wire messages in, registry calls, wire
//! messages out. Errors become `tonic::Status` here and nowhere else.

use std::path::PathBuf;
use std::pin::Pin;
use tonic::server::NamedService;
use tonic::service::Routes;

use miles_proto::v1::{
    self, orchestrator_server::Orchestrator, orchestrator_server::OrchestratorServer,
};
use tokio::net::TcpListener;
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use crate::clients::Services;
use crate::clients::{GrpcPerception, GrpcRobot, SimEnv};
use crate::config::JobConfig;
use crate::jobs::JobKind;
use crate::registry::{Environment, JobRecord, JobState, RegistryHandle, StoredEvent};
use crate::robot_owner::{ArmLease, RobotHandle};

/// What the daemon needs to start.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    /// Runs, jobs and calibration live here.
    pub data_root: PathBuf,
    /// The robot pool: each a RobotControl (+ SimControl for a simulator) server, all of one
    /// kind (at least one).
    pub robot_addrs: Vec<String>,
    pub perception_addr: String,
    /// Defaults every job's `config_json` is merged over.
    pub defaults: JobConfig,
    /// Restart the jobs a previous daemon left queued or running.
    pub resume: bool,
    /// The daemon's own token and TLS.
    pub security: miles_proto::security::Security,
    /// How it reaches the robot and perception (token, CA, deadlines).
    pub client: miles_proto::client::ClientSecurity,
    /// Record every job that moves the robot with Rerun (`--rerun`).
    pub rerun: Option<crate::recording::RerunTarget>,
    /// Publish every job's run and new policy versions to this object store (`--store`).
    pub store: Option<miles_store::remote::Remote>,
}

pub fn kind_from_pb(k: i32) -> Result<JobKind, Status> {
    Ok(match v1::JobKind::try_from(k) {
        Ok(v1::JobKind::Pipeline) => JobKind::Pipeline,
        Ok(v1::JobKind::Demo) => JobKind::Demo,
        Ok(v1::JobKind::Collect) => JobKind::Collect,
        Ok(v1::JobKind::Train) => JobKind::Train,
        Ok(v1::JobKind::Evaluate) => JobKind::Evaluate,
        Ok(v1::JobKind::Calibrate) => JobKind::Calibrate,
        Ok(v1::JobKind::SelfReplay) => JobKind::SelfReplay,
        Ok(v1::JobKind::MultiDemo) => JobKind::MultiDemo,
        Ok(v1::JobKind::MultiStage) => JobKind::MultiStage,
        _ => {
            return Err(Status::invalid_argument(format!(
                "kind = {k}: one of PIPELINE, DEMO, COLLECT, TRAIN, EVALUATE, CALIBRATE, SELF_REPLAY, MULTI_DEMO, MULTI_STAGE"
            )));
        }
    })
}

fn kind_to_pb(k: JobKind) -> v1::JobKind {
    match k {
        JobKind::Pipeline => v1::JobKind::Pipeline,
        JobKind::Demo => v1::JobKind::Demo,
        JobKind::Collect => v1::JobKind::Collect,
        JobKind::Train => v1::JobKind::Train,
        JobKind::Evaluate => v1::JobKind::Evaluate,
        JobKind::Calibrate => v1::JobKind::Calibrate,
        JobKind::SelfReplay => v1::JobKind::SelfReplay,
        JobKind::MultiDemo => v1::JobKind::MultiDemo,
        JobKind::MultiStage => v1::JobKind::MultiStage,
    }
}

pub fn state_to_pb(s: JobState) -> v1::JobState {
    match s {
        JobState::Queued => v1::JobState::Queued,
        JobState::Running => v1::JobState::Running,
        JobState::Succeeded => v1::JobState::Succeeded,
        JobState::Failed => v1::JobState::Failed,
        JobState::Cancelled => v1::JobState::Cancelled,
    }
}

fn job_to_pb(r: JobRecord) -> v1::Job {
    v1::Job {
        id: r.id,
        kind: kind_to_pb(r.kind) as i32,
        state: state_to_pb(r.state) as i32,
        task: r.task,
        run: r.run,
        stage: r.stage,
        progress_current: r.current,
        progress_total: r.total,
        message: r.message,
        created_unix_s: r.created_unix_s,
        started_unix_s: r.started_unix_s,
        finished_unix_s: r.finished_unix_s,
        config_json: serde_json::to_string(&r.config).unwrap_or_default(),
        result_json: if r.result.is_null() {
            String::new()
        } else {
            r.result.to_string()
        },
        error: r.error,
        resumes: r.resumes,
        events: r.events,
    }
}

fn event_to_pb(id: &str, e: StoredEvent) -> v1::JobEvent {
    v1::JobEvent {
        job_id: id.into(),
        seq: e.seq,
        time_unix_s: e.time_unix_s,
        stage: e.event.stage,
        kind: e.event.kind,
        message: e.event.message,
        current: e.event.current,
        total: e.event.total,
        detail_json: if e.event.detail.is_null() {
            String::new()
        } else {
            e.event.detail.to_string()
        },
        state: state_to_pb(e.state) as i32,
    }
}

fn check_id(id: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(Status::invalid_argument("id is empty"));
    }
    Ok(())
}

pub struct OrchestratorService {
    registry: RegistryHandle,
}

type EventStream = Pin<Box<dyn Stream<Item = Result<v1::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Orchestrator for OrchestratorService {
    async fn start_job(
        &self,
        req: Request<v1::StartJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let r = req.into_inner();
        let kind = kind_from_pb(r.kind)?;
        let overrides = if r.config_json.trim().is_empty() {
            serde_json::Value::Null
        } else {
            serde_json::from_str(&r.config_json)
                .map_err(|e| Status::invalid_argument(format!("config_json is not JSON: {e}")))?
        };
        let job = self.registry.start(kind, r.task, r.run, overrides).await?;
        Ok(Response::new(job_to_pb(job)))
    }

    async fn get_job(&self, req: Request<v1::GetJobRequest>) -> Result<Response<v1::Job>, Status> {
        let id = req.into_inner().id;
        check_id(&id)?;
        Ok(Response::new(job_to_pb(self.registry.get(&id).await?)))
    }

    async fn list_jobs(
        &self,
        req: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let states = req.into_inner().states;
        let jobs = self
            .registry
            .list()
            .await?
            .into_iter()
            .map(job_to_pb)
            .filter(|j| states.is_empty() || states.contains(&j.state))
            .collect();
        Ok(Response::new(v1::ListJobsResponse { jobs }))
    }

    type WatchJobStream = EventStream;

    async fn watch_job(
        &self,
        req: Request<v1::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let r = req.into_inner();
        check_id(&r.id)?;
        let watch = self.registry.watch(&r.id).await?;
        let (id, from) = (r.id, r.from_seq);
        let stream = async_stream(id, from, watch);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn cancel_job(
        &self,
        req: Request<v1::CancelJobRequest>,
    ) -> Result<Response<v1::Job>, Status> {
        let id = req.into_inner().id;
        check_id(&id)?;
        Ok(Response::new(job_to_pb(self.registry.cancel(&id).await?)))
    }
}

/// History from `from`, then live events until the one that ends the job.
fn async_stream(
    id: String,
    from: u64,
    watch: crate::registry::Watch,
) -> impl Stream<Item = Result<v1::JobEvent, Status>> + Send {
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    tokio::spawn(async move {
        let mut last = 0;
        for e in watch.history {
            last = e.seq;
            if e.seq >= from && tx.send(Ok(event_to_pb(&id, e))).await.is_err() {
                return;
            }
        }
        let Some(mut live) = watch.live else { return };
        loop {
            match live.recv().await {
                Ok(e) => {
                    if e.seq <= last {
                        continue;
                    }
                    last = e.seq;
                    let end = e.state.terminal() && e.event.kind == "state";
                    if e.seq >= from && tx.send(Ok(event_to_pb(&id, e))).await.is_err() {
                        return;
                    }
                    if end {
                        return;
                    }
                }
                Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                    tracing::warn!(job = id, "a watcher fell {n} events behind; skipping them");
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Runs the daemon on `listener` until `shutdown`: the registry (reopening `<data>/jobs`), the
/// robot owner, and the gRPC service with health and reflection. The robot and perception
/// services need not be up yet; jobs wait for them (with backoff) when they need them.
pub async fn serve(
    listener: TcpListener,
    cfg: DaemonConfig,
    shutdown: CancellationToken,
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let arm = ArmLease::for_data_dir(&cfg.data_root)?;
    if cfg.robot_addrs.is_empty() {
        return Err("the daemon needs at least one --robot".into());
    }
    let perception = GrpcPerception::new(cfg.client.connect_lazy(&cfg.perception_addr)?);
    let mut pool = vec![];
    for addr in &cfg.robot_addrs {
        let channel = cfg
            .client
            .clone()
            .with_lease(arm.id.clone())
            .connect_lazy(addr)?;
        pool.push(Services {
            robot: GrpcRobot::new(channel.clone(), cfg.defaults.image_size),
            sim: SimEnv::new(channel),
            perception: perception.clone(),
        });
    }
    let robot = RobotHandle::spawn(pool, arm, shutdown.clone());
    let registry = RegistryHandle::spawn(
        Environment {
            data_root: cfg.data_root.clone(),
            defaults: cfg.defaults.clone(),
            robot,
            perception,
            rerun: cfg.rerun.clone(),
            store: cfg.store.clone(),
        },
        cfg.resume,
        shutdown.clone(),
    );
    tracing::info!(data = %cfg.data_root.display(), robots = ?cfg.robot_addrs, perception = cfg.perception_addr, "miles-orchestrator serving");
    let services = Routes::new(OrchestratorServer::new(OrchestratorService { registry }));
    let names = [OrchestratorServer::<OrchestratorService>::NAME];
    miles_proto::server::serve(
        listener,
        services,
        &names,
        &cfg.security,
        Vec::new(),
        shutdown.cancelled_owned(),
    )
    .await?;
    Ok(())
}
