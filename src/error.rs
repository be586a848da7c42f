//! Typed errors. Every rejection names the problem and is raised before any
//! state changes, so a caller may retry or carry on after an error.

use thiserror::Error;

/// What went wrong with a request to the engine.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// A configuration field is out of range or unknown.
    #[error("invalid config: {field} {reason}")]
    InvalidConfig {
        /// The offending field, as named in the contract (`dim`, `ridge`, ...).
        field: &'static str,
        /// Why the value was refused.
        reason: String,
    },
    /// The batch's row length does not match the run's `dim`.
    #[error("wrong embedding length: expected rows of {expected} values, got {got}")]
    WrongDim {
        /// The run's `dim`.
        expected: usize,
        /// What the caller sent (a row length, or the flat length when it is
        /// not a multiple of `dim`).
        got: usize,
    },
    /// The batch has no rows.
    #[error("empty batch: at least one embedding is required")]
    EmptyBatch,
    /// A NaN or infinite value in the batch.
    #[error("non-finite value {value} at {at}, column {column}")]
    NonFinite {
        /// Row of the first offending value.
        at: At,
        /// Column of the first offending value.
        column: usize,
        /// The value itself (NaN, inf or -inf).
        value: f64,
    },
    /// `env_ids` are missing where the scope needs them, or do not match the batch.
    #[error("env ids: {0}")]
    EnvIds(String),
    /// A rollout whose parts do not fit together (its masks' shapes, no envs).
    #[error("rollout: {0}")]
    Rollout(String),
    /// Finite input whose arithmetic would leave float64's range.
    #[error("refused, its arithmetic would overflow: {reason}")]
    Overflow {
        /// Which row or counter, and the limit it would pass.
        reason: String,
    },
    /// A state or message that could not be serialised; nothing was written.
    #[error("could not encode: {0}")]
    Encode(String),
    /// Exported state bytes that cannot be imported.
    #[error("invalid state: {0}")]
    InvalidState(String),
}

impl Error {
    /// A stable, machine-readable code for the error kind (used by transports).
    pub fn code(&self) -> &'static str {
        match self {
            Error::InvalidConfig { .. } => "invalid_config",
            Error::WrongDim { .. } => "wrong_dim",
            Error::EmptyBatch => "empty_batch",
            Error::NonFinite { .. } => "non_finite",
            Error::EnvIds(_) => "bad_env_ids",
            Error::Rollout(_) => "bad_rollout",
            Error::Overflow { .. } => "overflow",
            Error::InvalidState(_) => "invalid_state",
            Error::Encode(_) => "encode_failed",
        }
    }
}

/// Where a refused row is: its index in a batch, or its step and env in a
/// rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum At {
    /// Row `i` of a batch.
    Row(usize),
    /// Sub-env `env`'s row at step `step` of a rollout.
    Step {
        /// The step, from 0.
        step: usize,
        /// The sub-env, from 0.
        env: usize,
    },
}

impl std::fmt::Display for At {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            At::Row(row) => write!(f, "row {row}"),
            At::Step { step, env } => write!(f, "step {step}, env {env}"),
        }
    }
}

/// `text` quoted and escaped for a message or a log line, cut after its
/// first 64 characters: what a client sent is never echoed at length, and a
/// newline in it cannot forge a log line.
pub fn quoted(text: &str) -> String {
    const SHOWN: usize = 64;
    match text.char_indices().nth(SHOWN) {
        None => format!("{text:?}"),
        Some((cut, _)) => format!("{:?}... ({} bytes)", &text[..cut], text.len()),
    }
}

/// Shorthand for results of engine calls.
pub type Result<T> = std::result::Result<T, Error>;
