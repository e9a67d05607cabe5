//! The crate's error type, [`GatewayError`], and the configuration error, [`ConfigError`].
//!
//! Start-up errors (config, key file, model) allocate and carry the file and field they are
//! about. Nothing on the tick path returns an error: a bad frame, datagram or controller output
//! becomes a counted drop or a latched fault ([`crate::safety::Fault`], which is `Copy`).

use thiserror::Error;

/// A configuration value broke a rule. `path` is the full TOML path (`safety.link_timeout_ms`).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ConfigError {
    /// A field's value is outside what the gateway accepts.
    #[error("{path} = {value}: {rule}")]
    Field {
        /// Full TOML path of the field.
        path: String,
        /// The offending value, formatted.
        value: String,
        /// The rule it broke.
        rule: String,
    },
    /// The text is not TOML, or does not match the schema (unknown key, wrong type, missing key).
    #[error("{file}: {message}")]
    Parse {
        /// File the text came from.
        file: String,
        /// The parser's message (names the key and the line).
        message: String,
    },
    /// A file named in the config could not be read.
    #[error("cannot read {path}: {message}")]
    Read {
        /// The file.
        path: String,
        /// The I/O error.
        message: String,
    },
    /// A table owned by another crate (`[bus]`, `[plant]`, `[kinematics]`, `[controller]`)
    /// was rejected by that crate's validation.
    #[error("{0}")]
    Table(String),
}

impl ConfigError {
    /// A [`ConfigError::Field`].
    pub(crate) fn field(
        path: impl Into<String>,
        value: impl core::fmt::Display,
        rule: impl Into<String>,
    ) -> Self {
        Self::Field {
            path: path.into(),
            value: value.to_string(),
            rule: rule.into(),
        }
    }
}

/// Errors of the gateway library.
#[derive(Debug, Error)]
pub enum GatewayError {
    /// The configuration was rejected.
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    /// The supervisory-link key file was rejected.
    #[error("link key {path}: {message}")]
    Key {
        /// Key file.
        path: String,
        /// What is wrong with it.
        message: String,
    },
    /// The control law could not be built (model files, dimensions).
    #[error("controller: {0}")]
    Controller(String),
    /// The simulated plant could not be built.
    #[error("plant: {0}")]
    Plant(String),
    /// An I/O error at the shell's boundary.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A line of a candump log could not be read ([`crate::candump`]).
    #[error("{path}:{line}: {message}: {text:?}")]
    Candump {
        /// The log file.
        path: String,
        /// Line number, from 1.
        line: usize,
        /// What is wrong with it.
        message: &'static str,
        /// The line (at most 120 characters of it).
        text: String,
    },
    /// A candump log with nothing to replay: no classical CAN data frame.
    #[error(
        "{path}: no classical CAN data frame in the log (empty, or only comments, remote, error or CAN FD frames)"
    )]
    CandumpEmpty {
        /// The log file.
        path: String,
    },
}

impl GatewayError {
    /// `true` when retrying the same operation may succeed (an interrupted or would-block I/O
    /// call); configuration, key and model errors never are.
    #[must_use]
    pub fn is_transient(&self) -> bool {
        match self {
            Self::Io(e) => matches!(
                e.kind(),
                std::io::ErrorKind::Interrupted
                    | std::io::ErrorKind::WouldBlock
                    | std::io::ErrorKind::TimedOut
            ),
            _ => false,
        }
    }
}

/// An I/O error with what it was about, keeping its kind (so `is_transient` still works).
pub fn context(what: impl core::fmt::Display, e: std::io::Error) -> GatewayError {
    GatewayError::Io(std::io::Error::new(e.kind(), format!("{what}: {e}")))
}

/// Why a step produced no command. `Copy`: the hot path never allocates. The controller
/// crate's reason is kept as it is, so `/nmpc` says why a step failed (history not ready,
/// which input was not finite, …).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// The NMPC or PID refused the tick or failed.
    #[error(transparent)]
    Step(#[from] controller::error::StepError),
    /// Another law's reason (test wrappers, an external law).
    #[error("{0}")]
    Other(&'static str),
}

impl ControlError {
    /// The law has too little consecutive history to step yet (the NMPC after a start or a
    /// tick gap): not a failure while it lasts no longer than its history takes to fill.
    #[must_use]
    pub const fn is_not_ready(&self) -> bool {
        matches!(
            self,
            Self::Step(controller::error::StepError::HistoryNotReady { .. })
        )
    }
}
