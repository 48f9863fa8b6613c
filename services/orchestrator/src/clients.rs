//! The library's [`Robot`], [`Perception`] and [`Policy`] traits over gRPC: `RobotControl`
//! (the simulator or a real arm's driver) and `Perception`. Plus [`SimEnv`], the simulator-only
//! `SimControl` calls the pipeline uses as the human (scene resets, the demonstrator) and the
//! evaluation harness uses as the judge — never the learner.

use miles::interfaces::{InterfaceError, MoveResult, Perception, Policy, Robot};
use miles::miles::{RgbdCamera, RgbdLook};
use miles::robot::{Gripper, Image, Observation, Workspace};
use miles::se3::Pose;
use miles::self_replay::{StageInference, StageNetworks};
use miles::vision::PatchSimilarity;
use miles_proto::client::Conn;
use miles_proto::v1::{
    self, perception_client::PerceptionClient, robot_control_client::RobotControlClient,
    sim_control_client::SimControlClient,
};
use miles_proto::{
    gripper_from_pb, gripper_to_pb, image_to_pb, motion_outcome_from_pb, observation_from_pb,
    observation_to_pb, pose_from_pb, pose_to_pb, state_from_pb,
};
use tokio_stream::StreamExt;

use crate::error::JobError;
use crate::recording::{Sample, Tap};

/// The connections a stage drives. The robot part is handed out by the robot owner, one job
/// at a time.
#[derive(Clone)]
pub struct Services {
    pub robot: GrpcRobot,
    /// Simulator-only: scene resets, the demonstrator as the human, the judge's ground truth.
    pub sim: SimEnv,
    pub perception: GrpcPerception,
}

impl Services {
    /// From now on, what the robot, perception and policies report also goes to `tap`.
    pub fn record_to(&mut self, tap: &Tap) {
        self.robot.tap = Some(tap.clone());
        self.perception.tap = Some(tap.clone());
    }
}

/// Sends a sample to the tap, if there is one (the sample is built only then).
fn tapped(tap: &Option<Tap>, sample: impl FnOnce() -> Sample) {
    if let Some(t) = tap {
        t.send(sample());
    }
}

/// Loads the newest version of a policy into the perception service (a missing policy is a
/// precondition: train it first).
pub async fn load_model(p: &GrpcPerception, name: &str) -> Result<(), JobError> {
    p.client()
        .load_model(v1::LoadModelRequest {
            name: name.into(),
            version: 0,
        })
        .await
        .map_err(|s| match s.code() {
            tonic::Code::NotFound => JobError::Precondition(format!(
                "the perception service has no policy {name}: train it first ({})",
                s.message()
            )),
            tonic::Code::Unavailable => JobError::Unavailable(s.message().into()),
            _ => JobError::Failed(format!("loading {name}: {}", s.message())),
        })?;
    Ok(())
}

const BIG: usize = 64 * 1024 * 1024;

/// A call cut off by a connection that went away mid-call: tonic reports it as `Unknown`
/// ("transport error", the transport error as its source), not as `Unavailable`.
fn connection_lost(s: &tonic::Status) -> bool {
    let mut source = std::error::Error::source(s);
    while let Some(e) = source {
        if e.is::<tonic::transport::Error>() {
            return true;
        }
        source = e.source();
    }
    s.code() == tonic::Code::Unknown && s.message().contains("transport error")
}

fn status(s: tonic::Status) -> InterfaceError {
    if connection_lost(&s) {
        return InterfaceError::Unavailable(format!("connection lost: {}", s.message()));
    }
    match s.code() {
        tonic::Code::Unavailable | tonic::Code::DeadlineExceeded | tonic::Code::Cancelled => {
            InterfaceError::Unavailable(s.message().to_string())
        }
        tonic::Code::InvalidArgument
        | tonic::Code::FailedPrecondition
        | tonic::Code::NotFound
        | tonic::Code::OutOfRange => InterfaceError::Rejected(s.message().to_string()),
        _ => InterfaceError::Other(format!("{:?}: {}", s.code(), s.message())),
    }
}

fn invalid(e: impl std::fmt::Display) -> InterfaceError {
    InterfaceError::Other(format!("bad reply: {e}"))
}

fn image_request(size: u32) -> Option<v1::ImageRequest> {
    Some(v1::ImageRequest {
        size,
        encoding: v1::ImageEncoding::Rgb8 as i32,
    })
}

/// A robot behind `RobotControl`.
#[derive(Clone)]
pub struct GrpcRobot {
    client: RobotControlClient<Conn>,
    image_size: u32,
    tap: Option<Tap>,
}

impl GrpcRobot {
    pub fn new(channel: Conn, image_size: u32) -> Self {
        Self {
            client: RobotControlClient::new(channel).max_decoding_message_size(BIG),
            image_size,
            tap: None,
        }
    }
}

/// An arm's workspace and settling tolerances, from its `GetInfo`.
#[derive(Debug, Clone, Copy)]
pub struct ArmLimits {
    pub workspace: Workspace,
    pub position_tolerance_m: f64,
    pub rotation_tolerance_rad: f64,
}

impl GrpcRobot {
    async fn info(&mut self) -> Result<v1::RobotInfo, InterfaceError> {
        let info = self.client.get_info(v1::GetInfoRequest {}).await;
        Ok(info.map_err(status)?.into_inner())
    }

    /// The robot server's boot id: it changes when the server restarts.
    pub async fn boot_id(&mut self) -> Result<String, InterfaceError> {
        Ok(self.info().await?.boot_id)
    }

    /// What collection must respect of this arm (`GetInfo`): its workspace and the
    /// tolerances it settles to.
    pub async fn limits(&mut self) -> Result<ArmLimits, InterfaceError> {
        let info = self.info().await?;
        let vec =
            |name: &str, v: Option<&v1::Vec3>| miles_proto::vec3_from_pb(name, v).map_err(invalid);
        Ok(ArmLimits {
            workspace: Workspace {
                min: vec("workspace_min", info.workspace_min.as_ref())?,
                max: vec("workspace_max", info.workspace_max.as_ref())?,
            },
            position_tolerance_m: info.default_position_tolerance_m,
            rotation_tolerance_rad: info.default_rotation_tolerance_rad,
        })
    }

    /// `RobotControl.AcquireLease` (also its renewal): the ttl granted.
    pub async fn acquire_lease(
        &mut self,
        lease_id: &str,
        holder: &str,
        ttl: std::time::Duration,
    ) -> Result<std::time::Duration, InterfaceError> {
        let l = self
            .client
            .acquire_lease(v1::AcquireLeaseRequest {
                lease_id: lease_id.into(),
                holder: holder.into(),
                ttl_s: ttl.as_secs_f64(),
            })
            .await
            .map_err(status)?;
        Ok(std::time::Duration::from_secs_f64(l.into_inner().ttl_s))
    }

    pub async fn release_lease(&mut self, lease_id: &str) -> Result<bool, InterfaceError> {
        let r = self
            .client
            .release_lease(v1::ReleaseLeaseRequest {
                lease_id: lease_id.into(),
            })
            .await
            .map_err(status)?;
        Ok(r.into_inner().released)
    }

    /// `RobotControl.Stop`: halts any motion (what cancelling a job does to the arm).
    pub async fn stop(&mut self) -> Result<(), InterfaceError> {
        self.client.stop(v1::StopRequest {}).await.map_err(status)?;
        Ok(())
    }
}

impl Robot for GrpcRobot {
    async fn observe(&mut self) -> Result<Observation, InterfaceError> {
        let o = self
            .client
            .capture(v1::CaptureRequest {
                image: image_request(self.image_size),
                depth: false,
            })
            .await
            .map_err(status)?
            .into_inner();
        let o = observation_from_pb(&o).map_err(invalid)?;
        tapped(&self.tap, || Sample::Observation(Box::new(o.clone())));
        Ok(o)
    }

    async fn move_to(
        &mut self,
        target: Pose,
        gripper: Gripper,
        speed: f64,
    ) -> Result<MoveResult, InterfaceError> {
        tapped(&self.tap, || Sample::Target {
            pose: target,
            gripper,
        });
        let r = self
            .client
            .move_to(v1::MoveToRequest {
                target: Some(pose_to_pb(&target)),
                gripper: gripper_to_pb(gripper) as i32,
                max_linear_speed: speed,
                timeout_s: 20.0,
                ..Default::default()
            })
            .await
            .map_err(status)?
            .into_inner();
        let state =
            state_from_pb(r.state.as_ref().ok_or_else(|| invalid("no state"))?).map_err(invalid)?;
        let moved = MoveResult {
            outcome: motion_outcome_from_pb("outcome", r.outcome).map_err(invalid)?,
            pose: state.ee_pose,
            peak_force_n: r.peak_force_n,
        };
        tapped(&self.tap, || Sample::Moved(moved.clone()));
        Ok(moved)
    }

    async fn apply_action(
        &mut self,
        delta: Pose,
        gripper: Gripper,
        duration_s: f64,
    ) -> Result<(MoveResult, Observation), InterfaceError> {
        let r = self
            .client
            .apply_action(v1::ApplyActionRequest {
                delta: Some(pose_to_pb(&delta)),
                gripper: gripper_to_pb(gripper) as i32,
                duration_s,
                observe: image_request(self.image_size),
            })
            .await
            .map_err(status)?
            .into_inner();
        let o = observation_from_pb(
            r.observation
                .as_ref()
                .ok_or_else(|| invalid("no observation"))?,
        )
        .map_err(invalid)?;
        tapped(&self.tap, || Sample::Observation(Box::new(o.clone())));
        Ok((
            MoveResult {
                outcome: motion_outcome_from_pb("outcome", r.outcome).map_err(invalid)?,
                pose: o.state.ee_pose,
                peak_force_n: r.peak_force_n,
            },
            o,
        ))
    }
}

/// Side of B.1's RGB-D looks: the largest wrist size (more points on a far object).
pub const LOOK_SIZE: u32 = 224;

impl RgbdCamera for GrpcRobot {
    async fn look(&mut self) -> Result<RgbdLook, InterfaceError> {
        let info = self.info().await?;
        let camera_in_ee =
            pose_from_pb("camera_in_ee", info.camera_in_ee.as_ref()).map_err(invalid)?;
        let o = self
            .client
            .capture(v1::CaptureRequest {
                image: image_request(LOOK_SIZE),
                depth: true,
            })
            .await
            .map_err(status)?
            .into_inner();
        let depth = miles_proto::depth_from_pb(
            o.wrist_depth
                .as_ref()
                .ok_or_else(|| invalid("this robot sent no depth: B.1 needs an RGB-D camera"))?,
        )
        .map_err(invalid)?;
        let o = observation_from_pb(&o).map_err(invalid)?;
        Ok(RgbdLook {
            camera: o.state.ee_pose * camera_in_ee,
            rgb: o.wrist_rgb,
            depth,
            fov_y: info.camera_fov_rad,
        })
    }
}

/// The perception service's DINO references and checks.
#[derive(Clone)]
pub struct GrpcPerception {
    client: PerceptionClient<Conn>,
    tap: Option<Tap>,
}

impl GrpcPerception {
    pub fn new(channel: Conn) -> Self {
        Self {
            client: PerceptionClient::new(channel).max_decoding_message_size(BIG),
            tap: None,
        }
    }

    pub fn client(&self) -> PerceptionClient<Conn> {
        self.client.clone()
    }
}

impl GrpcPerception {
    /// The full disturbance check against a cached reference, at any threshold (calibration
    /// sweeps several).
    pub async fn check(
        &self,
        reference_id: &str,
        live: &Image,
        threshold: f64,
    ) -> Result<v1::DisturbanceCheck, InterfaceError> {
        Ok(self
            .client()
            .check_disturbance(v1::CheckDisturbanceRequest {
                reference: Some(v1::check_disturbance_request::Reference::ReferenceId(
                    reference_id.into(),
                )),
                image: Some(image_to_pb(live)),
                threshold,
            })
            .await
            .map_err(status)?
            .into_inner())
    }
}

impl Perception for GrpcPerception {
    async fn set_reference(&mut self, id: &str, image: &Image) -> Result<(), InterfaceError> {
        self.client
            .set_reference(v1::SetReferenceRequest {
                id: id.into(),
                image: Some(image_to_pb(image)),
            })
            .await
            .map_err(status)?;
        Ok(())
    }

    async fn similarity(
        &mut self,
        id: &str,
        live: &Image,
    ) -> Result<PatchSimilarity, InterfaceError> {
        let r = self
            .client
            .check_disturbance(v1::CheckDisturbanceRequest {
                reference: Some(v1::check_disturbance_request::Reference::ReferenceId(
                    id.into(),
                )),
                image: Some(image_to_pb(live)),
                threshold: 0.94,
            })
            .await
            .map_err(status)?
            .into_inner();
        let similarity = PatchSimilarity {
            mean: r.mean_similarity,
            min: r.min_similarity,
            p05: r.p05_similarity,
            fraction_below: r.fraction_below_threshold,
            threshold: 0.94,
            patches: 0,
        };
        tapped(&self.tap, || Sample::Similarity {
            reference: id.into(),
            similarity,
        });
        Ok(similarity)
    }
}

/// A policy session in the perception service.
pub struct GrpcPolicy {
    client: PerceptionClient<Conn>,
    model: String,
    session: Option<u64>,
    tap: Option<Tap>,
}

impl GrpcPolicy {
    pub fn new(perception: &GrpcPerception, model: &str) -> Self {
        Self {
            client: perception.client(),
            model: model.into(),
            session: None,
            tap: perception.tap.clone(),
        }
    }
}

impl Policy for GrpcPolicy {
    async fn reset(&mut self) -> Result<(), InterfaceError> {
        if let Some(id) = self.session.take() {
            let _ = self
                .client
                .close_session(v1::SessionRequest { session_id: id })
                .await;
        }
        let s = self
            .client
            .create_session(v1::CreateSessionRequest {
                model: self.model.clone(),
            })
            .await
            .map_err(status)?
            .into_inner();
        self.session = Some(s.session_id);
        Ok(())
    }

    async fn act(&mut self, observation: &Observation) -> Result<(Pose, Gripper), InterfaceError> {
        let id = self
            .session
            .ok_or_else(|| InterfaceError::Rejected("act before reset".into()))?;
        let r = self
            .client
            .act(v1::ActRequest {
                session_id: id,
                observation: Some(observation_to_pb(observation)),
            })
            .await
            .map_err(status)?
            .into_inner();
        let delta = pose_from_pb("delta", r.delta.as_ref()).map_err(invalid)?;
        tracing::trace!(
            step = r.step,
            dx_mm = delta.translation.x * 1e3,
            dy_mm = delta.translation.y * 1e3,
            dz_mm = delta.translation.z * 1e3,
            rot_deg = delta.rotation.angle().to_degrees(),
            z = observation.state.ee_pose.translation.z,
            "act"
        );
        let g = gripper_from_pb("gripper", r.gripper)
            .map_err(invalid)?
            .unwrap_or(Gripper::Open);
        tapped(&self.tap, || Sample::Action { delta, gripper: g });
        Ok((delta, g))
    }
}

/// Self-Replay's networks (stage recognition, reaching, reached) in a perception session of a
/// `"self_replay"` model.
pub struct GrpcStageNetworks {
    client: PerceptionClient<Conn>,
    session: u64,
}

impl GrpcStageNetworks {
    pub async fn new(perception: &GrpcPerception, model: &str) -> Result<Self, InterfaceError> {
        let mut client = perception.client();
        let s = client
            .create_session(v1::CreateSessionRequest {
                model: model.into(),
            })
            .await
            .map_err(status)?
            .into_inner();
        Ok(Self {
            client,
            session: s.session_id,
        })
    }

    pub async fn close(mut self) {
        let _ = self
            .client
            .close_session(v1::SessionRequest {
                session_id: self.session,
            })
            .await;
    }
}

impl StageNetworks for GrpcStageNetworks {
    async fn infer(&mut self, observation: &Observation) -> Result<StageInference, InterfaceError> {
        let r = self
            .client
            .act(v1::ActRequest {
                session_id: self.session,
                observation: Some(observation_to_pb(observation)),
            })
            .await
            .map_err(status)?
            .into_inner();
        if r.stage_probabilities.is_empty() {
            return Err(InterfaceError::Rejected(
                "the model is not a Self-Replay network (no stage output)".into(),
            ));
        }
        Ok(StageInference {
            stage_probabilities: r.stage_probabilities.iter().map(|p| *p as f64).collect(),
            action: pose_from_pb("delta", r.delta.as_ref()).map_err(invalid)?,
            reached: r.reached_probability.unwrap_or(0.0) as f64,
        })
    }
}

/// Simulator-only: scene resets, the scripted demonstrator, ground truth.
#[derive(Clone)]
pub struct SimEnv {
    client: SimControlClient<Conn>,
}

pub struct GroundTruth {
    pub success: bool,
    pub disturbed: bool,
    /// What the simulator saw disturbed (object and how far it moved), empty when intact.
    pub disturbance: String,
    pub progress: f64,
    /// Every object's pose (name, pose).
    pub objects: Vec<(String, Pose)>,
}

impl SimEnv {
    pub fn new(channel: Conn) -> Self {
        Self {
            client: SimControlClient::new(channel).max_decoding_message_size(BIG),
        }
    }

    pub async fn reset(
        &mut self,
        task: &str,
        seed: u64,
        variation: Option<v1::Variation>,
    ) -> Result<(), InterfaceError> {
        self.client
            .reset(v1::ResetRequest {
                task: task.into(),
                seed,
                variation,
            })
            .await
            .map_err(status)?;
        Ok(())
    }

    /// Runs the scripted demonstrator (the "human") and returns its frames at `hz`.
    pub async fn demonstrate(
        &mut self,
        hz: f64,
        size: u32,
    ) -> Result<Vec<Observation>, InterfaceError> {
        let mut stream = self
            .client
            .run_demonstrator(v1::RunDemonstratorRequest {
                record_hz: hz,
                image: image_request(size),
            })
            .await
            .map_err(status)?
            .into_inner();
        let mut frames = Vec::new();
        while let Some(f) = stream.next().await {
            let f = f.map_err(status)?;
            let o = f
                .observation
                .as_ref()
                .ok_or_else(|| invalid("no observation"))?;
            frames.push(observation_from_pb(o).map_err(invalid)?);
        }
        Ok(frames)
    }

    pub async fn ground_truth(&mut self) -> Result<GroundTruth, InterfaceError> {
        let g = self
            .client
            .get_ground_truth(v1::GetGroundTruthRequest {})
            .await
            .map_err(status)?
            .into_inner();
        Ok(GroundTruth {
            success: g.success,
            disturbed: g.disturbed,
            disturbance: g.disturbance,
            progress: g.progress,
            objects: g
                .objects
                .iter()
                .map(|o| Ok((o.name.clone(), pose_from_pb("pose", o.pose.as_ref())?)))
                .collect::<Result<_, miles::ValidationError>>()
                .map_err(invalid)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_connection_lost_mid_call_is_unavailable_and_bad_input_is_rejected() {
        let lost = tonic::Status::new(tonic::Code::Unknown, "transport error");
        assert!(matches!(status(lost), InterfaceError::Unavailable(_)));
        let other = tonic::Status::new(tonic::Code::Unknown, "the server panicked");
        assert!(matches!(status(other), InterfaceError::Other(_)));
        let bad = tonic::Status::invalid_argument("target.position.x is NaN");
        assert!(matches!(status(bad), InterfaceError::Rejected(_)));
    }
}
