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
    /// Two calls for one swarm overlapped and the later tick was
    /// recorded first.
    #[error("{0}")]
    Conflict(String),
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
            Self::Conflict(_) => tonic::Code::Aborted,
            Self::Model(_) => tonic::Code::Internal,
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}

/// Why an admin call (a load, a rollback, an override) was refused.
#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    /// The checkpoint failed validation; the serving version is unchanged.
    #[error("checkpoint refused: {0}")]
    Refused(String),
    /// That version is kept already.
    #[error("version {0} is already loaded; use Rollback to serve it again")]
    Exists(String),
    /// The request is malformed.
    #[error("{0}")]
    BadRequest(String),
    /// An upload is larger than allowed.
    #[error("upload exceeds the {0} bytes allowed")]
    TooLarge(u64),
    /// No such version or swarm.
    #[error("{0}")]
    NotFound(String),
    /// The service could not do it (disk, threads).
    #[error("{0}")]
    Internal(String),
}

impl AdminError {
    /// The gRPC status code for this error.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::Refused(_) => tonic::Code::FailedPrecondition,
            Self::Exists(_) => tonic::Code::AlreadyExists,
            Self::BadRequest(_) => tonic::Code::InvalidArgument,
            Self::TooLarge(_) => tonic::Code::ResourceExhausted,
            Self::NotFound(_) => tonic::Code::NotFound,
            Self::Internal(_) => tonic::Code::Internal,
        }
    }
}

impl From<AdminError> for tonic::Status {
    fn from(e: AdminError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}
