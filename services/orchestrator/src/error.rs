//! One error type for jobs and the daemon, mapped to `tonic::Status` once, in `server.rs`.

use miles::interfaces::InterfaceError;
use miles::miles::{CollectError, DeployError};
use miles_store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The request itself is wrong (unknown kind or task, a config that does not parse).
    #[error("{0}")]
    Invalid(String),
    /// What the job needs is not there yet (no demo recorded, no dataset, no policy).
    #[error("{0}")]
    Precondition(String),
    #[error("no job {0}")]
    NotFound(String),
    /// The robot or perception service went away and did not come back in time.
    #[error("service unavailable: {0}")]
    Unavailable(String),
    #[error("cancelled")]
    Cancelled,
    #[error("{0}")]
    Failed(String),
}

impl JobError {
    pub fn failed(e: impl std::fmt::Display) -> Self {
        Self::Failed(e.to_string())
    }
}

impl From<InterfaceError> for JobError {
    fn from(e: InterfaceError) -> Self {
        match e {
            InterfaceError::Unavailable(m) => Self::Unavailable(m),
            other => Self::Failed(other.to_string()),
        }
    }
}

impl From<CollectError> for JobError {
    fn from(e: CollectError) -> Self {
        match e {
            CollectError::Robot(i) | CollectError::Perception(i) => i.into(),
            other => Self::Failed(other.to_string()),
        }
    }
}

impl From<DeployError> for JobError {
    fn from(e: DeployError) -> Self {
        match e {
            DeployError::Robot(i)
            | DeployError::Policy(i)
            | DeployError::Perception(i)
            | DeployError::Servo(miles::servo::ServoError::Robot(i)) => i.into(),
            other => Self::Failed(other.to_string()),
        }
    }
}

impl From<miles::self_replay::SelfReplayError> for JobError {
    fn from(e: miles::self_replay::SelfReplayError) -> Self {
        match e {
            miles::self_replay::SelfReplayError::Robot(e)
            | miles::self_replay::SelfReplayError::Servo(miles::servo::ServoError::Robot(e)) => {
                e.into()
            }
            other => Self::Failed(other.to_string()),
        }
    }
}

impl From<StoreError> for JobError {
    fn from(e: StoreError) -> Self {
        Self::Failed(format!("data store: {e}"))
    }
}

impl From<kube::Error> for JobError {
    fn from(e: kube::Error) -> Self {
        match &e {
            kube::Error::Api(s) if s.is_forbidden() => Self::Precondition(format!(
                "the Kubernetes API refused ({}): give the daemon's service account the trainer role (deploy/k8s)",
                s.message
            )),
            kube::Error::Api(_) => Self::Failed(format!("Kubernetes API: {e}")),
            _ => Self::Unavailable(format!("Kubernetes API: {e}")),
        }
    }
}

impl From<std::io::Error> for JobError {
    fn from(e: std::io::Error) -> Self {
        Self::Failed(format!("i/o: {e}"))
    }
}

impl From<serde_json::Error> for JobError {
    fn from(e: serde_json::Error) -> Self {
        Self::Failed(format!("json: {e}"))
    }
}

impl From<JobError> for tonic::Status {
    fn from(e: JobError) -> Self {
        let m = e.to_string();
        match e {
            JobError::Invalid(_) => Self::invalid_argument(m),
            JobError::Precondition(_) => Self::failed_precondition(m),
            JobError::NotFound(_) => Self::not_found(m),
            JobError::Unavailable(_) => Self::unavailable(m),
            JobError::Cancelled => Self::cancelled(m),
            JobError::Failed(_) => Self::internal(m),
        }
    }
}
