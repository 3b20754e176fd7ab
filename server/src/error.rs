//! Every way a Plan can fail, and its gRPC status code, in one place.
//!
//! Handlers return [`PlanError`]; the one `From<PlanError> for Status` impl maps
//! each variant to its code, so the mapping is reviewed and tested once
//! (text-embeddings-inference does the same).

use tonic::{Code, Status};

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum PlanError {
    /// The request is malformed; `field` is the protobuf field path.
    #[error("{field}: {problem}")]
    InvalidArgument { field: String, problem: String },
    /// The bounded queue is full: back off and retry.
    #[error("server overloaded: the request queue is full ({capacity} waiting); retry with backoff")]
    QueueFull { capacity: usize },
    /// The gRPC deadline passed before the model could compute the plan.
    #[error("deadline exceeded before the plan was computed ({waited_ms:.1} ms after receipt)")]
    DeadlineExceeded { waited_ms: f64 },
    /// The server is starting, draining or its model thread has stopped.
    #[error("planner unavailable: {0}")]
    Unavailable(String),
    /// A model error for this request only; the server keeps serving.
    #[error("model error: {0}")]
    Internal(String),
}

impl PlanError {
    pub fn invalid(field: impl Into<String>, problem: impl Into<String>) -> Self {
        PlanError::InvalidArgument { field: field.into(), problem: problem.into() }
    }

    /// The gRPC code this error is reported with.
    pub fn code(&self) -> Code {
        match self {
            PlanError::InvalidArgument { .. } => Code::InvalidArgument,
            PlanError::QueueFull { .. } => Code::ResourceExhausted,
            PlanError::DeadlineExceeded { .. } => Code::DeadlineExceeded,
            PlanError::Unavailable(_) => Code::Unavailable,
            PlanError::Internal(_) => Code::Internal,
        }
    }
}

impl From<PlanError> for Status {
    fn from(e: PlanError) -> Self {
        Status::new(e.code(), e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_maps_to_its_code_and_keeps_the_field_name() {
        let s: Status = PlanError::invalid("frames[1].data", "expected 150528 bytes, got 3").into();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().starts_with("frames[1].data:"), "{}", s.message());
        assert_eq!(Status::from(PlanError::QueueFull { capacity: 4 }).code(), Code::ResourceExhausted);
        assert_eq!(Status::from(PlanError::DeadlineExceeded { waited_ms: 1.0 }).code(), Code::DeadlineExceeded);
        assert_eq!(Status::from(PlanError::Unavailable("draining".into())).code(), Code::Unavailable);
        assert_eq!(Status::from(PlanError::Internal("nan".into())).code(), Code::Internal);
    }
}

impl From<worldfly_proto::frame::FrameError> for PlanError {
    fn from(e: worldfly_proto::frame::FrameError) -> Self {
        PlanError::InvalidArgument { field: e.field, problem: e.problem }
    }
}
