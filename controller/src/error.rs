//! The crate's errors: [`Error`] for construction, loading and configuration (may allocate,
//! names files and fields), and the `Copy` [`StepError`] for the per-tick hot path.

use std::path::PathBuf;

/// Everything that can go wrong outside the tick: configuration, model files, training.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value broke a rule.
    #[error("{field} = {value}: {rule}")]
    Config {
        /// Field path, e.g. `controller.nmpc.step_size`.
        field: String,
        /// The offending value as written.
        value: String,
        /// What it should have been.
        rule: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A model file is malformed (parse error, missing tensor, wrong shape or dtype, NaN).
    #[error("{}: {message}", path.display())]
    Model {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A well-formed model does not fit the controller configuration.
    #[error("{}: model has {field} = {model}, the controller configuration has {config}", path.display())]
    ModelMismatch {
        /// The metadata file.
        path: PathBuf,
        /// The field that differs.
        field: &'static str,
        /// The model's value.
        model: String,
        /// The configuration's value.
        config: String,
    },
    /// A tick failed.
    #[error(transparent)]
    Step(#[from] StepError),
    /// The training framework failed.
    #[cfg(feature = "train")]
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// A [`Error::Config`] from displayable parts.
    pub(crate) fn config(
        field: impl Into<String>,
        value: impl core::fmt::Debug,
        rule: impl Into<String>,
    ) -> Self {
        Self::Config {
            field: field.into(),
            value: format!("{value:?}"),
            rule: rule.into(),
        }
    }
}

/// Why a tick produced no command. `Copy` and allocation-free: the caller latches its safe
/// state and may log it.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum StepError {
    /// A measured state, applied input or reference value is NaN or infinite.
    #[error("input {field}[{index}] is not finite")]
    NonFiniteInput {
        /// Which input.
        field: &'static str,
        /// Element index.
        index: usize,
    },
    /// A reference slice has the wrong length.
    #[error("reference {field} has {got} values, expected {expected}")]
    ReferenceLength {
        /// Which slice.
        field: &'static str,
        /// `3 N`.
        expected: usize,
        /// What was passed.
        got: usize,
    },
    /// Fewer measured ticks than the model's history length since construction or reset.
    #[error("history holds {have} of the {need} ticks the model needs")]
    HistoryNotReady {
        /// Ticks recorded.
        have: usize,
        /// `h`.
        need: usize,
    },
    /// A computed quantity is NaN or infinite; nothing is commanded.
    #[error("{stage} is not finite")]
    NonFinite {
        /// `"prediction"`, `"cost"`, `"gradient"` or `"command"`.
        stage: &'static str,
    },
    /// A command left its box (cannot happen after projection; checked anyway).
    #[error("command {index} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// `0..3` valves, `3` engine speed.
        index: usize,
        /// The value.
        value: f32,
        /// Lower bound.
        min: f32,
        /// Upper bound.
        max: f32,
    },
    /// `now_ns` is earlier than a previous tick's.
    #[error("time went backwards: {now_ns} ns after {last_ns} ns")]
    ClockBackwards {
        /// This tick.
        now_ns: u64,
        /// The latest earlier tick.
        last_ns: u64,
    },
}
