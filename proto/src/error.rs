//! The errors a twintune service returns, and the one place they become
//! `tonic::Status` codes.

use crate::SpecError;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The request is wrong; `field` names the offending field.
    #[error("invalid {field}: {message}")]
    InvalidArgument { field: String, message: String },
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    #[error("{0}")]
    FailedPrecondition(String),
    /// A configured limit is reached (running campaigns); retry later.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// The coordinator is draining or its store is unreachable; retry later.
    #[error("unavailable: {0}")]
    Unavailable(String),
    #[error("internal: {0}")]
    Internal(String),
}

impl ServiceError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ServiceError::InvalidArgument {
            field: field.into(),
            message: message.into(),
        }
    }

    pub fn code(&self) -> tonic::Code {
        match self {
            ServiceError::InvalidArgument { .. } => tonic::Code::InvalidArgument,
            ServiceError::NotFound { .. } => tonic::Code::NotFound,
            ServiceError::FailedPrecondition(_) => tonic::Code::FailedPrecondition,
            ServiceError::ResourceExhausted(_) => tonic::Code::ResourceExhausted,
            ServiceError::Unavailable(_) => tonic::Code::Unavailable,
            ServiceError::Internal(_) => tonic::Code::Internal,
        }
    }
}

impl From<SpecError> for ServiceError {
    fn from(e: SpecError) -> Self {
        ServiceError::InvalidArgument {
            field: e.field,
            message: e.message,
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}

/// Whether a client's error is the coordinator refusing its token
/// (UNAUTHENTICATED or PERMISSION_DENIED anywhere in the chain): retrying
/// will not make it right. An `anyhow::Error` goes in as `e.as_ref()`.
pub fn refused(e: &(dyn std::error::Error + 'static)) -> bool {
    std::iter::successors(Some(e), |e| e.source()).any(|e| {
        e.downcast_ref::<tonic::Status>().is_some_and(|s| {
            matches!(
                s.code(),
                tonic::Code::Unauthenticated | tonic::Code::PermissionDenied
            )
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_argument_status_names_the_field() {
        let s: tonic::Status =
            ServiceError::invalid("bounds.kp_c", "min 3 must be below max 1").into();
        assert_eq!(s.code(), tonic::Code::InvalidArgument);
        assert!(s.message().contains("bounds.kp_c"), "{}", s.message());
    }

    #[test]
    fn refused_finds_an_auth_status_anywhere_in_the_chain() {
        #[derive(Debug, thiserror::Error)]
        #[error("session")]
        struct Wrapped(#[source] tonic::Status);
        let denied = || tonic::Status::permission_denied("wrong role");
        assert!(refused(&tonic::Status::unauthenticated("no token")));
        assert!(refused(&denied()));
        assert!(refused(&Wrapped(denied())));
        assert!(!refused(&tonic::Status::unavailable("down")));
        assert!(!refused(&Wrapped(tonic::Status::internal("x"))));
    }

    #[test]
    fn each_error_kind_has_its_own_code() {
        let codes = [
            ServiceError::NotFound {
                what: "campaign",
                id: "x".into(),
            }
            .code(),
            ServiceError::FailedPrecondition("x".into()).code(),
            ServiceError::Unavailable("x".into()).code(),
            ServiceError::Internal("x".into()).code(),
        ];
        assert_eq!(
            codes,
            [
                tonic::Code::NotFound,
                tonic::Code::FailedPrecondition,
                tonic::Code::Unavailable,
                tonic::Code::Internal
            ]
        );
    }
}
