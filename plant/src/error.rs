//! The crate's one error type.
//!
//! Everything that can fail in `plant` fails at load time (reading and validating the machine
//! TOML, building the physics from it). The hot paths (`Physics::step`, the virtual ECUs'
//! frame handling) cannot fail: bad input there is clamped or dropped and counted, never an
//! error value and never a panic.

/// Errors of the plant crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value broke a rule; `field` is its full TOML path.
    #[error("config field `{field}` = {value}: {rule}")]
    Config {
        /// Full path of the field, e.g. `plant.pump.max_displacement_cc`.
        field: String,
        /// The offending value, formatted.
        value: String,
        /// The rule it broke, e.g. "must be in [0.001, 0.01]".
        rule: String,
    },
    /// The machine TOML is not valid TOML or does not match the schema (unknown key, wrong type).
    #[error("machine TOML: {0}")]
    Toml(#[from] toml::de::Error),
    /// The machine TOML could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file that could not be read.
        path: String,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The `[bus]` table (owned by `drivers`) was rejected.
    #[error("bus config: {0}")]
    Bus(String),
}

impl Error {
    /// Builds a [`Error::Config`] for a numeric field outside its range.
    pub(crate) fn range(field: &str, value: f64, lo: f64, hi: f64) -> Self {
        Error::Config {
            field: field.to_string(),
            value: format!("{value}"),
            rule: format!("must be in [{lo}, {hi}]"),
        }
    }

    /// Builds a [`Error::Config`] for a rule that is not a simple range.
    pub(crate) fn rule(field: &str, value: impl core::fmt::Display, rule: &str) -> Self {
        Error::Config {
            field: field.to_string(),
            value: value.to_string(),
            rule: rule.to_string(),
        }
    }
}
