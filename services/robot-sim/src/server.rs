//! The gRPC edge: validates every request, forwards it to the simulator actor, and maps errors
//! to `tonic::Status` in one place ([`status`]). Health and reflection (v1 and v1alpha, so both
//! current and older grpcurl builds work) are served beside the two services.

use std::pin::Pin;
use std::sync::Arc;
use tonic::server::NamedService;
use tonic::service::Routes;

use miles::robot::ImageEncoding;
use miles::validate;
use miles_proto::security::Security;
use miles_proto::v1::{
    self,
    robot_control_server::{RobotControl, RobotControlServer},
    sim_control_server::{SimControl, SimControlServer},
};
use miles_proto::{
    encoding_from_pb, gripper_from_pb, image_to_pb, observation_to_pb, pose_from_pb, pose_to_pb,
    state_to_pb,
};
use tokio::net::TcpListener;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use crate::actor::{ImageSpec, SimError, SimHandle};
use crate::camera::{DEFAULT_WRIST_SIZE, WRIST_SIZES};
use crate::episode::{GraspRange, Variation};
use crate::lease::{LeaseHandle, lease_status};
use crate::motion::{MotionResult, MoveSpec};
use crate::tasks::{Task, TaskInfo, TaskKind};
use crate::world::{Outcome, Placement, RobotConfig, camera_in_ee};

/// Largest message either side may send: the largest image, a 1920x1080 RGB8 overview (6.2 MB),
/// with headroom (a 224² observation is 150 kB).
pub const MAX_MESSAGE_BYTES: usize = 8 * 1024 * 1024;

/// How the server starts.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub robot: RobotConfig,
    pub task: Task,
    pub seed: u64,
    /// Pace motions to wall-clock time instead of running as fast as possible.
    pub realtime: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            robot: RobotConfig::default(),
            task: TaskKind::UsbInsertion.into(),
            seed: 0,
            realtime: false,
        }
    }
}

/// The one place where simulator errors become gRPC status codes.
pub fn status(e: SimError) -> Status {
    match e {
        SimError::InvalidArgument(m) => Status::invalid_argument(m),
        SimError::Busy(m) => Status::failed_precondition(m),
        SimError::Failed(m) => Status::aborted(m),
        SimError::Unavailable => Status::unavailable("the simulator has shut down"),
        e @ SimError::Overloaded(_) => Status::resource_exhausted(e.to_string()),
    }
}

fn invalid(e: miles::ValidationError) -> Status {
    status(e.into())
}

/// Serves RobotControl, SimControl, health and reflection on `listener` until `shutdown`.
pub async fn serve(
    listener: TcpListener,
    config: ServerConfig,
    security: Security,
    shutdown: CancellationToken,
) -> Result<(), tonic::transport::Error> {
    let handle = SimHandle::spawn(
        config.robot.clone(),
        config.task,
        config.seed,
        config.realtime,
        shutdown.clone(),
    );
    let workers = vec![handle.liveness().ended()];
    let svc = SimService {
        sim: handle,
        config: Arc::new(config.robot),
        leases: LeaseHandle::spawn(shutdown.clone()),
        boot_id: boot_id().into(),
    };
    if let Ok(addr) = listener.local_addr() {
        tracing::info!(%addr, "miles-sim listening");
    }
    let services = Routes::new(
        RobotControlServer::new(svc.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    )
    .add_service(
        SimControlServer::new(svc)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
    );
    let names = [
        RobotControlServer::<SimService>::NAME,
        SimControlServer::<SimService>::NAME,
    ];
    miles_proto::server::serve(
        listener,
        services,
        &names,
        &security,
        workers,
        shutdown.cancelled_owned(),
    )
    .await
}

/// A fresh id per server start (time and process), so clients can tell a restart.
fn boot_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or_default();
    format!("{nanos:x}-{:x}", std::process::id())
}

#[derive(Clone)]
struct SimService {
    sim: SimHandle,
    config: Arc<RobotConfig>,
    leases: LeaseHandle,
    boot_id: Arc<str>,
}

impl SimService {
    /// Refuses a motion from anyone but the lease's holder (FAILED_PRECONDITION, naming it).
    async fn check_lease<T>(&self, req: &Request<T>) -> Result<(), Status> {
        self.leases
            .check(req.metadata())
            .await
            .map_err(lease_status)
    }
}

fn image_spec(req: Option<&v1::ImageRequest>) -> Result<ImageSpec, Status> {
    let (size, enc) = req.map(|r| (r.size, r.encoding)).unwrap_or((0, 0));
    let size = if size == 0 { DEFAULT_WRIST_SIZE } else { size };
    if !WRIST_SIZES.contains(&size) {
        return Err(Status::invalid_argument(format!(
            "image size {size} is not supported; use one of {WRIST_SIZES:?} (0 = {DEFAULT_WRIST_SIZE})"
        )));
    }
    let encoding = encoding_from_pb("image.encoding", enc).map_err(invalid)?;
    Ok(ImageSpec {
        size,
        encoding,
        depth: false,
    })
}

fn task_info_to_pb(t: &TaskInfo, objects: Vec<String>) -> v1::TaskInfo {
    v1::TaskInfo {
        name: t.name.into(),
        description: t.description.into(),
        stages: t.stages.iter().map(|s| s.to_string()).collect(),
        step_budget: t.step_budget,
        object_position_range_m: t.object_position_range_m,
        object_yaw_range_rad: t.object_yaw_range_rad,
        starts_grasped: t.starts_grasped,
        objects,
    }
}

/// An optional positive number: 0 means "use the default".
fn positive_or_default(field: &str, v: f64, default: f64, max: f64) -> Result<f64, Status> {
    if v == 0.0 {
        return Ok(default);
    }
    validate::in_range(field, v, f64::MIN_POSITIVE, max).map_err(invalid)
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl RobotControl for SimService {
    async fn get_info(
        &self,
        _: Request<v1::GetInfoRequest>,
    ) -> Result<Response<v1::RobotInfo>, Status> {
        let c = &self.config;
        let (lease_holder, remaining) = self.leases.holder().await.unwrap_or_default();
        Ok(Response::new(v1::RobotInfo {
            boot_id: self.boot_id.to_string(),
            lease_holder,
            lease_remaining_s: remaining.as_secs_f64(),
            name: "miles-sim (rapier3d free-flying Cartesian arm, two-finger gripper)".into(),
            workspace_min: Some(miles_proto::vec3_to_pb(&c.workspace.min)),
            workspace_max: Some(miles_proto::vec3_to_pb(&c.workspace.max)),
            control_period_s: c.control_period_s,
            max_force_n: c.max_force_n,
            max_torque_nm: c.max_torque_nm,
            max_action_translation_m: c.max_action_translation_m,
            max_action_rotation_rad: c.max_action_rotation_rad,
            image_sizes: WRIST_SIZES.to_vec(),
            default_image_size: DEFAULT_WRIST_SIZE,
            camera_fov_rad: c.camera_fov_rad,
            camera_in_ee: Some(pose_to_pb(&camera_in_ee())),
            gripper_max_width: c.gripper_max_width,
            default_position_tolerance_m: c.position_tolerance_m,
            default_rotation_tolerance_rad: c.rotation_tolerance_rad,
        }))
    }

    async fn get_state(
        &self,
        _: Request<v1::GetStateRequest>,
    ) -> Result<Response<v1::RobotState>, Status> {
        let s = self.sim.state().await.map_err(status)?;
        Ok(Response::new(state_to_pb(&s)))
    }

    async fn capture(
        &self,
        req: Request<v1::CaptureRequest>,
    ) -> Result<Response<v1::Observation>, Status> {
        let mut img = image_spec(req.get_ref().image.as_ref())?;
        img.depth = req.get_ref().depth;
        let (o, depth) = self.sim.capture(img).await.map_err(status)?;
        let mut pb = observation_to_pb(&o);
        pb.wrist_depth = depth.map(|metres| {
            miles_proto::depth_to_pb(&miles::robot::DepthImage {
                width: img.size,
                height: img.size,
                metres,
            })
        });
        Ok(Response::new(pb))
    }

    async fn move_to(
        &self,
        req: Request<v1::MoveToRequest>,
    ) -> Result<Response<v1::MoveToResponse>, Status> {
        self.check_lease(&req).await?;
        let r = req.get_ref();
        let c = &self.config;
        let target = pose_from_pb("target", r.target.as_ref()).map_err(invalid)?;
        validate::in_workspace("target.position", &target, &c.workspace).map_err(invalid)?;
        let spec = MoveSpec {
            target,
            gripper: gripper_from_pb("gripper", r.gripper).map_err(invalid)?,
            position_tolerance_m: positive_or_default(
                "position_tolerance_m",
                r.position_tolerance_m,
                c.position_tolerance_m,
                0.1,
            )?,
            rotation_tolerance_rad: positive_or_default(
                "rotation_tolerance_rad",
                r.rotation_tolerance_rad,
                c.rotation_tolerance_rad,
                1.0,
            )?,
            timeout_s: positive_or_default("timeout_s", r.timeout_s, 0.0, 600.0)?,
            max_linear_speed: positive_or_default(
                "max_linear_speed",
                r.max_linear_speed,
                c.default_linear_speed,
                1.0,
            )?,
            max_angular_speed: positive_or_default(
                "max_angular_speed",
                r.max_angular_speed,
                c.default_angular_speed,
                3.0,
            )?,
        };
        let (m, state) = self.sim.move_to(spec).await.map_err(status)?;
        Ok(Response::new(move_response(&m, &state)))
    }

    async fn apply_action(
        &self,
        req: Request<v1::ApplyActionRequest>,
    ) -> Result<Response<v1::ApplyActionResponse>, Status> {
        self.check_lease(&req).await?;
        let r = req.get_ref();
        let c = &self.config;
        let delta = pose_from_pb("delta", r.delta.as_ref()).map_err(invalid)?;
        let t = delta.translation.vector.norm();
        if t > c.max_action_translation_m {
            return Err(Status::invalid_argument(format!(
                "delta translation {:.1} mm exceeds the per-step limit of {:.1} mm; split the motion into smaller actions",
                t * 1e3,
                c.max_action_translation_m * 1e3
            )));
        }
        let a = delta.rotation.angle();
        if a > c.max_action_rotation_rad {
            return Err(Status::invalid_argument(format!(
                "delta rotation {:.2} deg exceeds the per-step limit of {:.2} deg",
                a.to_degrees(),
                c.max_action_rotation_rad.to_degrees()
            )));
        }
        let gripper = gripper_from_pb("gripper", r.gripper).map_err(invalid)?;
        let duration = positive_or_default("duration_s", r.duration_s, c.control_period_s, 2.0)?;
        let observe = r
            .observe
            .as_ref()
            .map(|o| image_spec(Some(o)))
            .transpose()?;
        // The target must stay in the workspace.
        let state = self.sim.state().await.map_err(status)?;
        let target = state.ee_pose * delta;
        validate::in_workspace("resulting target", &target, &c.workspace).map_err(invalid)?;
        let reply = self
            .sim
            .action(delta, gripper, duration, observe)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::ApplyActionResponse {
            state: Some(state_to_pb(&reply.state)),
            outcome: miles_proto::motion_outcome_to_pb(reply.result.outcome) as i32,
            peak_force_n: reply.result.peak_force_n,
            peak_torque_nm: reply.result.peak_torque_nm,
            observation: reply.observation.as_ref().map(observation_to_pb),
        }))
    }

    type StreamObservationsStream = BoxStream<v1::Observation>;

    async fn stream_observations(
        &self,
        req: Request<v1::StreamObservationsRequest>,
    ) -> Result<Response<Self::StreamObservationsStream>, Status> {
        let r = req.get_ref();
        let rate = validate::in_range("rate_hz", r.rate_hz, 0.1, 60.0).map_err(invalid)?;
        let img = image_spec(r.image.as_ref())?;
        let rx = self
            .sim
            .subscribe(rate, img, r.max_frames)
            .map_err(status)?;
        let stream = ReceiverStream::new(rx).map(|o| Ok(observation_to_pb(&o)));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn stop(
        &self,
        _: Request<v1::StopRequest>,
    ) -> Result<Response<v1::StopResponse>, Status> {
        let (interrupted, s) = self.sim.stop().await.map_err(status)?;
        Ok(Response::new(v1::StopResponse {
            state: Some(state_to_pb(&s)),
            interrupted,
        }))
    }

    async fn acquire_lease(
        &self,
        req: Request<v1::AcquireLeaseRequest>,
    ) -> Result<Response<v1::Lease>, Status> {
        let r = req.into_inner();
        let ttl = validate::in_range("ttl_s", r.ttl_s, 0.0, 1e6).map_err(invalid)?;
        let holder = r.holder.clone();
        let granted = self
            .leases
            .acquire(
                r.lease_id,
                r.holder,
                std::time::Duration::from_secs_f64(ttl),
            )
            .await
            .map_err(lease_status)?;
        Ok(Response::new(v1::Lease {
            holder,
            ttl_s: granted.as_secs_f64(),
        }))
    }

    async fn release_lease(
        &self,
        req: Request<v1::ReleaseLeaseRequest>,
    ) -> Result<Response<v1::ReleaseLeaseResponse>, Status> {
        let released = self.leases.release(req.into_inner().lease_id).await;
        Ok(Response::new(v1::ReleaseLeaseResponse { released }))
    }
}

fn move_response(m: &MotionResult, s: &miles::RobotState) -> v1::MoveToResponse {
    v1::MoveToResponse {
        state: Some(state_to_pb(s)),
        settled: m.settled && m.outcome == Outcome::Settled,
        outcome: miles_proto::motion_outcome_to_pb(m.outcome) as i32,
        peak_force_n: m.peak_force_n,
        peak_torque_nm: m.peak_torque_nm,
        position_error_m: m.position_error_m,
        rotation_error_rad: m.rotation_error_rad,
        duration_s: m.duration_s,
    }
}

fn variation_from_pb(v: Option<&v1::Variation>) -> Result<Variation, Status> {
    let Some(v) = v else {
        return Ok(Variation::default());
    };
    Ok(Variation {
        lighting: validate::in_range("variation.lighting", v.lighting, 0.0, 1.0)
            .map_err(invalid)?,
        camera_noise: validate::in_range("variation.camera_noise", v.camera_noise, 0.0, 50.0)
            .map_err(invalid)?,
        distractors: if v.distractors > 4 {
            return Err(Status::invalid_argument(format!(
                "variation.distractors = {} is out of range: at most 4",
                v.distractors
            )));
        } else {
            v.distractors
        },
        shadows: v.shadows,
        wrench_noise: validate::in_range("variation.wrench_noise", v.wrench_noise, 0.0, 10.0)
            .map_err(invalid)?,
        placement: placement_from_pb(v)?,
        grasp: GraspRange {
            offset_m: validate::in_range("variation.grasp_offset_m", v.grasp_offset_m, 0.0, 0.005)
                .map_err(invalid)?,
            yaw_rad: validate::in_range("variation.grasp_yaw_rad", v.grasp_yaw_rad, 0.0, 0.1)
                .map_err(invalid)?,
        },
        distractors_in_view: v.distractors_in_view,
    })
}

/// The placement range: both half-ranges 0 = the task's own; one given, the other keeps the
/// task's.
fn placement_from_pb(v: &v1::Variation) -> Result<Option<Placement>, Status> {
    let p = validate::in_range(
        "variation.placement_position_m",
        v.placement_position_m,
        0.0,
        0.12,
    )
    .map_err(invalid)?;
    let y = validate::in_range("variation.placement_yaw_rad", v.placement_yaw_rad, 0.0, 0.8)
        .map_err(invalid)?;
    if p == 0.0 && y == 0.0 {
        return Ok(None);
    }
    let task = Placement::default();
    Ok(Some(Placement {
        position_m: if p > 0.0 { p } else { task.position_m },
        yaw_rad: if y > 0.0 { y } else { task.yaw_rad },
    }))
}

fn parse_task(name: &str) -> Result<Task, Status> {
    Task::from_name(name).ok_or_else(|| {
        Status::invalid_argument(format!(
            "unknown task {name:?}; known tasks: {}",
            Task::names().join(", ")
        ))
    })
}

#[tonic::async_trait]
impl SimControl for SimService {
    async fn list_tasks(
        &self,
        _: Request<v1::ListTasksRequest>,
    ) -> Result<Response<v1::ListTasksResponse>, Status> {
        let tasks = tokio::task::spawn_blocking(|| {
            Task::all()
                .iter()
                .map(|t| {
                    // Object names of the task's scene as built for seed 0.
                    let ep = crate::episode::Episode::reset(
                        *t,
                        0,
                        Variation::default(),
                        RobotConfig::default(),
                    );
                    task_info_to_pb(&t.info(), ep.object_names())
                })
                .collect()
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?;
        Ok(Response::new(v1::ListTasksResponse { tasks }))
    }

    async fn reset(
        &self,
        req: Request<v1::ResetRequest>,
    ) -> Result<Response<v1::ResetResponse>, Status> {
        self.check_lease(&req).await?;
        let r = req.get_ref();
        let task = parse_task(&r.task)?;
        let variation = variation_from_pb(r.variation.as_ref())?;
        let reset = self
            .sim
            .reset(task, r.seed, variation)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::ResetResponse {
            task: Some(task_info_to_pb(&reset.info, reset.objects)),
            state: Some(state_to_pb(&reset.state)),
        }))
    }

    type RunDemonstratorStream = BoxStream<v1::DemonstrationFrame>;

    async fn run_demonstrator(
        &self,
        req: Request<v1::RunDemonstratorRequest>,
    ) -> Result<Response<Self::RunDemonstratorStream>, Status> {
        self.check_lease(&req).await?;
        let r = req.get_ref();
        let hz = positive_or_default("record_hz", r.record_hz, 10.0, 60.0)?;
        let img = image_spec(r.image.as_ref())?;
        let rx = self.sim.demonstrate(hz, img).map_err(status)?;
        let stream = ReceiverStream::new(rx).map(|f| {
            f.map(|f| v1::DemonstrationFrame {
                observation: Some(observation_to_pb(&f.observation)),
                stage: f.stage,
                stage_start: f.stage_start,
            })
            .map_err(status)
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_ground_truth(
        &self,
        _: Request<v1::GetGroundTruthRequest>,
    ) -> Result<Response<v1::GroundTruth>, Status> {
        let (task, seed, gt) = self.sim.ground_truth().await.map_err(status)?;
        Ok(Response::new(v1::GroundTruth {
            task: task.info().name.into(),
            seed,
            success: gt.evaluation.success,
            disturbed: gt.disturbed,
            disturbance: gt.disturbance,
            objects: gt
                .objects
                .iter()
                .map(|o| v1::ObjectState {
                    name: o.name.clone(),
                    pose: Some(pose_to_pb(&o.pose)),
                    moved_m: o.moved_m,
                    rotated_rad: o.rotated_rad,
                })
                .collect(),
            stage: gt.evaluation.stage,
            progress: gt.evaluation.progress,
        }))
    }

    async fn render_overview(
        &self,
        req: Request<v1::RenderOverviewRequest>,
    ) -> Result<Response<v1::Image>, Status> {
        let r = req.get_ref();
        let (w, h) = (
            if r.width == 0 { 640 } else { r.width },
            if r.height == 0 { 480 } else { r.height },
        );
        if !(16..=1920).contains(&w) || !(16..=1080).contains(&h) {
            return Err(Status::invalid_argument(format!(
                "overview size {w}x{h} is out of range: width 16..=1920, height 16..=1080 (0 = 640x480)"
            )));
        }
        let enc = match encoding_from_pb("encoding", r.encoding).map_err(invalid)? {
            ImageEncoding::Rgb8 if r.encoding == 0 => ImageEncoding::Png,
            e => e,
        };
        let img = self.sim.overview(w, h, enc).await.map_err(status)?;
        Ok(Response::new(image_to_pb(&img)))
    }
}
