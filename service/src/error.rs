//! The service's errors and their one mapping to gRPC status codes.

/// What can go wrong serving a call.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed; names the offending field.
    #[error("{field}: {reason}")]
    InvalidArgument {
        /// Path of the field, e.g. `escorts[2].nav.heading`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The model failed.
    #[error("model error: {0}")]
    Model(#[from] policy::Error),
}

impl ServiceError {
    /// An invalid-argument error for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The gRPC status code for this error.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::InvalidArgument { .. } => tonic::Code::InvalidArgument,
            Self::Model(_) => tonic::Code::Internal,
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}
