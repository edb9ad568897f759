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
    /// A study folder, or a file in one, cannot be used as asked (in use, incomplete, not
    /// matching its summary). The path is shown whole: it is the user's own, never input text.
    #[error("{path}: {reason}")]
    Study {
        /// The folder or file.
        path: PathBuf,
        /// What is wrong, and what to do.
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
    /// The caller stopped the run (its cancel flag, e.g. Ctrl-C in Python); nothing was
    /// published.
    #[error("interrupted: the run was stopped before it completed; nothing was written")]
    Interrupted,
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
            value: clip(&value.to_string()),
            reason: reason.into(),
        }
    }

    /// A scenario error whose `reason` comes from a parser: every quoted value in it is cut
    /// with [`clip`], since serde and toml quote the offending input whole.
    pub(crate) fn scenario(
        file: impl Into<String>,
        field: impl Into<String>,
        reason: &str,
    ) -> Self {
        Error::Scenario {
            file: file.into(),
            field: field.into(),
            reason: clip_quoted(reason),
        }
    }

    pub(crate) fn study(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Study {
            path: path.into(),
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

/// Longest quoted value an error shows whole [characters]: a field name or a typical number
/// or word fits, a pasted file does not.
pub const MAX_VALUE_CHARS: usize = 64;

/// `text` on one line (control characters escaped, so an error stays one line) and cut to
/// [`MAX_VALUE_CHARS`] characters with an ellipsis and the original length, e.g.
/// `xxxx... (10485760 chars)`.
pub fn clip(text: &str) -> String {
    let n = text.chars().count();
    let mut out = String::new();
    for c in text.chars().take(MAX_VALUE_CHARS) {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    if n > MAX_VALUE_CHARS {
        out.push_str(&format!("... ({n} chars)"));
    }
    out
}

/// `message` with every segment quoted in backticks or double quotes cut by [`clip`], and
/// each line cut to a readable length: parser messages quote the input (an unknown variant, a
/// source line) whole.
pub fn clip_quoted(message: &str) -> String {
    // Quoted segments alternate with plain text; an unpaired quote leaves the tail plain.
    let mut out = String::new();
    let mut rest = message;
    while let Some(open) = rest.find(['`', '"']) {
        let q = rest[open..].chars().next().unwrap_or('`');
        let body = &rest[open + 1..];
        let Some(close) = body.find(q) else { break };
        out.push_str(&rest[..=open]);
        out.push_str(&clip(&body[..close]));
        out.push(q);
        rest = &body[close + 1..];
    }
    out.push_str(rest);
    // A source line echoed by the TOML parser has no quotes around it.
    out.lines()
        .map(|l| {
            let n = l.chars().count();
            if n > LINE_CHARS {
                let head: String = l.chars().take(LINE_CHARS).collect();
                format!("{head}... ({n} chars)")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Longest line of a parser message kept whole [characters].
const LINE_CHARS: usize = 4 * MAX_VALUE_CHARS;
