//! Typed errors: library code returns these and never panics on user input.

use std::path::PathBuf;

/// Everything that can go wrong in quadbatch, each variant naming what was at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A parameter, state or setting failed validation.
    #[error("invalid `{field}` = {value}: {reason}")]
    InvalidParameter {
        /// Field path, e.g. `params[3].m`.
        field: String,
        /// The offending value, as text.
        value: String,
        /// What a valid value looks like.
        reason: String,
    },
    /// Two arrays that must have matching lengths do not.
    #[error("length mismatch for `{field}`: expected {expected}, got {got}")]
    LengthMismatch {
        /// Name of the array.
        field: String,
        /// Required length.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder involved.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file did not parse or lacks a required field.
    #[error("{path}: {reason}")]
    Json {
        /// The file involved.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A scenario file has an unknown key or a value of the wrong type.
    #[error("{file}: `{field}`: {reason}")]
    Scenario {
        /// The scenario file.
        file: String,
        /// Field path, e.g. `vehicle.m.max`.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// A requested backend or adapter is not available on this machine.
    #[error("backend unavailable: {0}")]
    BackendUnavailable(String),
    /// The batch does not fit on the device.
    #[error("batch of {requested} drones does not fit: {reason}")]
    BatchTooLarge {
        /// Drones requested.
        requested: u64,
        /// Which limit is exceeded, with numbers.
        reason: String,
    },
    /// The GPU reported an error (validation, out of memory, internal, device lost, mapping).
    #[error("GPU error: {0}")]
    Gpu(String),
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn invalid(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        reason: impl Into<String>,
    ) -> Self {
        Error::InvalidParameter {
            field: field.into(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
