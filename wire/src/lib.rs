//! The edge between Picket's binaries and the outside, written once: what
//! the policy service, the trainer and the sim client share about the wire.
//!
//! - [`convert`]: `picket.policy.v1` messages to [`domain`] types and back.
//!   A request is validated against the deployment's [`Limits`] (every
//!   problem an [`Invalid`] naming the field, INVALID_ARGUMENT on the wire);
//!   the service's `Act`, the trainer's ingest of logged episodes and the
//!   sim client all decode through [`convert::tick_from_request`].
//! - [`log`]: the MCAP episode log: its topics and schemas, and the reader
//!   the trainer and `sim-client plot` decode recordings with.
//! - [`upload`]: streamed uploads (a file as ordered chunks): the requests a
//!   client sends, and the receiving side's spool file with its size limit,
//!   hash and clean-up.
//! - [`net`]: what every listener and client does the same way: accepting
//!   with `TCP_NODELAY`, the bearer-token header, the shutdown signal.
//!
//! Plus two small helpers every binary needs: [`unix_ms`] and the
//! poison-tolerant [`lock`]. No model and no simulator here: this crate
//! knows messages, files and sockets.

pub mod convert;
pub mod log;
pub mod net;
pub mod upload;

mod limits;

pub use convert::Invalid;
pub use limits::{BadLimit, Limits};

/// Milliseconds since the Unix epoch (0 if the clock is before it).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Locks `m`, recovering the data from a poisoned lock: a panic while one
/// of the binaries' mutexes is held leaves consistent data (each critical
/// section writes whole values), and the process must keep answering.
pub fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
