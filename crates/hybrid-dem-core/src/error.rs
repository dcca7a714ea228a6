//! The one error type of the engine. Every variant carries the offending data so that a message
//! can name the parameter, the value and the valid range, or the particle and the step.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// An input parameter is outside its valid range, non-finite or inconsistent.
    #[error("invalid {parameter} = {value}: {expected}")]
    Config {
        /// Name of the parameter as the user spells it (Python keyword / case-file key).
        parameter: String,
        /// The offending value, printed.
        value: String,
        /// The valid range or the rule that was broken.
        expected: String,
    },
    /// The state became non-finite or left the domain during a run.
    #[error("numerical failure at step {step} (t = {time:.6e} s): particle {particle} {what} (position [{:.6e}, {:.6e}, {:.6e}] m)", position[0], position[1], position[2])]
    Numerical {
        step: u64,
        /// Simulated time [s].
        time: f64,
        /// Stable particle id.
        particle: u64,
        position: [f64; 3],
        what: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// A checkpoint file is not one, is damaged, truncated or of another format version.
    #[error("{path}: not a usable checkpoint: {message}")]
    Checkpoint { path: String, message: String },
}

impl Error {
    pub fn config(
        parameter: impl Into<String>,
        value: impl std::fmt::Display,
        expected: impl Into<String>,
    ) -> Self {
        Error::Config {
            parameter: parameter.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// Checks a scalar parameter against a range and returns a [`Error::Config`] that names it.
pub(crate) struct Check<'a> {
    pub name: &'a str,
    pub value: f64,
}

impl Check<'_> {
    pub fn finite(self) -> Result<Self> {
        if self.value.is_finite() {
            Ok(self)
        } else {
            Err(Error::config(
                self.name,
                self.value,
                "must be a finite number",
            ))
        }
    }
    pub fn positive(self, unit: &str) -> Result<Self> {
        let s = self.finite()?;
        if s.value > 0.0 {
            Ok(s)
        } else {
            Err(Error::config(
                s.name,
                s.value,
                format!("must be > 0 {unit}"),
            ))
        }
    }
    pub fn non_negative(self, unit: &str) -> Result<Self> {
        let s = self.finite()?;
        if s.value >= 0.0 {
            Ok(s)
        } else {
            Err(Error::config(
                s.name,
                s.value,
                format!("must be >= 0 {unit}"),
            ))
        }
    }
    /// `lo < value <= hi`.
    pub fn in_half_open(self, lo: f64, hi: f64) -> Result<Self> {
        let s = self.finite()?;
        if s.value > lo && s.value <= hi {
            Ok(s)
        } else {
            Err(Error::config(
                s.name,
                s.value,
                format!("valid range is ({lo}, {hi}]"),
            ))
        }
    }
}

pub(crate) fn check(name: &str, value: f64) -> Check<'_> {
    Check { name, value }
}
