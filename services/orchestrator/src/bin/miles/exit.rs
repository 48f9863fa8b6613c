//! `miles`'s exit statuses: what a script tells apart without parsing messages.
//!
//! | status | meaning |
//! |---|---|
//! | 0 | done (a job that was watched succeeded) |
//! | 1 | any other error |
//! | 2 | usage: bad flags or arguments, or the daemon refused the request's content (INVALID_ARGUMENT, NOT_FOUND, OUT_OF_RANGE) |
//! | 3 | the job failed |
//! | 4 | the job was cancelled |
//! | 69 | unavailable: no daemon at the address, or it answered UNAVAILABLE (sysexits' EX_UNAVAILABLE) |
//! | 77 | not allowed: a missing or wrong token (UNAUTHENTICATED, PERMISSION_DENIED; EX_NOPERM) |
//! | 130 | `miles run` interrupted (Ctrl-C or SIGTERM): its job cancelled, its services stopped |

use miles_proto::client::ConnectError;
use miles_proto::v1;

pub const OTHER: u8 = 1;
pub const USAGE: u8 = 2;
pub const JOB_FAILED: u8 = 3;
pub const JOB_CANCELLED: u8 = 4;
pub const UNAVAILABLE: u8 = 69;
pub const NOT_ALLOWED: u8 = 77;
pub const INTERRUPTED: u8 = 130;

/// An error that carries its exit status; its message is what the user reads.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Failed {
    pub status: u8,
    pub message: String,
}

/// A usage error: the command line asked for something that cannot be.
pub fn usage(message: impl Into<String>) -> anyhow::Error {
    Failed {
        status: USAGE,
        message: message.into(),
    }
    .into()
}

/// A daemon's refusal, its gRPC code kept as the exit status.
pub fn rpc(s: tonic::Status) -> anyhow::Error {
    use tonic::Code;
    let status = match s.code() {
        Code::InvalidArgument | Code::NotFound | Code::OutOfRange => USAGE,
        Code::Unavailable => UNAVAILABLE,
        Code::Unauthenticated | Code::PermissionDenied => NOT_ALLOWED,
        _ => OTHER,
    };
    Failed {
        status,
        message: s.message().to_string(),
    }
    .into()
}

/// A job that ended without succeeding: failed or cancelled.
pub fn job_ended(j: &v1::Job) -> Option<anyhow::Error> {
    let status = match v1::JobState::try_from(j.state) {
        Ok(v1::JobState::Succeeded) => return None,
        Ok(v1::JobState::Cancelled) => JOB_CANCELLED,
        _ => JOB_FAILED,
    };
    let state = if status == JOB_CANCELLED {
        "cancelled"
    } else {
        "failed"
    };
    Some(
        Failed {
            status,
            message: format!("job {} {state}: {}", j.id, j.error),
        }
        .into(),
    )
}

/// The exit status an error ends `miles` with.
pub fn status_of(e: &anyhow::Error) -> u8 {
    for cause in e.chain() {
        if let Some(f) = cause.downcast_ref::<Failed>() {
            return f.status;
        }
        if let Some(c) = cause.downcast_ref::<ConnectError>() {
            return match c {
                ConnectError::Connect { .. } => UNAVAILABLE,
                ConnectError::Address { .. } => USAGE,
                ConnectError::Header | ConnectError::Tls { .. } => OTHER,
            };
        }
    }
    OTHER
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_codes_become_distinct_statuses() {
        let of = |s| status_of(&rpc(s));
        assert_eq!(of(tonic::Status::not_found("no job x")), USAGE);
        assert_eq!(of(tonic::Status::invalid_argument("bad")), USAGE);
        assert_eq!(of(tonic::Status::unavailable("down")), UNAVAILABLE);
        assert_eq!(of(tonic::Status::unauthenticated("token")), NOT_ALLOWED);
        assert_eq!(of(tonic::Status::internal("bug")), OTHER);
        let ctx = rpc(tonic::Status::not_found("no job x")).context("miles get");
        assert_eq!(status_of(&ctx), USAGE, "a context keeps the status");
    }

    #[test]
    fn a_job_that_did_not_succeed_ends_with_its_own_status() {
        let job = |state: v1::JobState| v1::Job {
            id: "j1".into(),
            state: state as i32,
            error: "why".into(),
            ..Default::default()
        };
        assert!(job_ended(&job(v1::JobState::Succeeded)).is_none());
        let failed = job_ended(&job(v1::JobState::Failed)).unwrap();
        assert_eq!(status_of(&failed), JOB_FAILED);
        assert_eq!(failed.to_string(), "job j1 failed: why");
        let cancelled = job_ended(&job(v1::JobState::Cancelled)).unwrap();
        assert_eq!(status_of(&cancelled), JOB_CANCELLED);
    }
}
