//! The service's errors and their one mapping to gRPC status codes: each
//! type has one `code()`, and every `Status` the service sends is built
//! from one of them ([`ServiceError`] for `PolicyService`, [`AdminError`]
//! for `PolicyAdmin`; a refused checkpoint says why in a [`Refusal`]).

/// What can go wrong serving a call.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed; names the offending field.
    #[error(transparent)]
    Invalid(#[from] wire::Invalid),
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
        Self::Invalid(wire::Invalid::new(field, reason))
    }

    /// The gRPC status code for this error.
    pub fn code(&self) -> tonic::Code {
        match self {
            Self::Invalid(e) => e.code(),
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

/// Why a checkpoint was refused (the serving version is unchanged).
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// Its manifest or weights failed the checks of `policy::checkpoint`
    /// (format, hash, dtype, finiteness, names and shapes).
    #[error(transparent)]
    Checkpoint(#[from] policy::Error),
    /// The warm-up forward failed.
    #[error("warm-up {step} failed: {source}")]
    WarmUp {
        /// `observe` or `forward`.
        step: &'static str,
        /// What the model said.
        source: policy::Error,
    },
    /// The warm-up forward gave actions that are not finite or out of range.
    #[error("warm-up forward gave non-finite or out-of-range actions: {0}")]
    WarmUpActions(String),
    /// The warm-up forward took longer than its budget.
    #[error("warm-up forward took {took_ms:.0} ms, more than the {budget_ms} ms budget")]
    WarmUpSlow {
        /// How long it took, ms.
        took_ms: f64,
        /// The budget, ms.
        budget_ms: u128,
    },
}

/// Why an admin call (a load, a rollback, an override) was refused.
#[derive(Debug, thiserror::Error)]
pub enum AdminError {
    /// The checkpoint failed validation; the serving version is unchanged.
    #[error("checkpoint refused: {0}")]
    Refused(#[from] Refusal),
    /// That version is in memory already (kept, or held by live episodes).
    #[error("version {0} is already loaded; use Rollback to serve it again")]
    Exists(String),
    /// The request is malformed.
    #[error("{0}")]
    BadRequest(String),
    /// The caller did not present the admin token.
    #[error("{0}")]
    Unauthenticated(&'static str),
    /// An upload is larger than allowed.
    #[error("upload exceeds the {0} bytes allowed")]
    TooLarge(u64),
    /// No such version or swarm.
    #[error("{0}")]
    NotFound(String),
    /// Not now: a canary runs (or none does, for a canary order).
    #[error("{0}")]
    Conflict(String),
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
            Self::Unauthenticated(_) => tonic::Code::Unauthenticated,
            Self::TooLarge(_) => tonic::Code::ResourceExhausted,
            Self::NotFound(_) => tonic::Code::NotFound,
            Self::Conflict(_) => tonic::Code::FailedPrecondition,
            Self::Internal(_) => tonic::Code::Internal,
        }
    }
}

impl From<AdminError> for tonic::Status {
    fn from(e: AdminError) -> Self {
        tonic::Status::new(e.code(), e.to_string())
    }
}
