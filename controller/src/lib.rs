//! The paper's data-driven multi-step NMPC: SSMP offline model (LSTM + MLP), online residual
//! MLP, gradient-descent NMPC with analytic Jacobians, and the PID baseline.
//!
//! Pure computation: no I/O in the hot path, no allocation per tick after construction.
#![deny(missing_docs)]
// Index loops mirror the equations (joints, horizon steps, gates) in the numeric code.
#![allow(clippy::needless_range_loop)]

pub mod align;
pub mod config;
pub mod error;
pub mod kernels;
pub mod model;
pub mod nmpc;
pub mod online;
pub mod pid;
#[cfg(test)]
mod reference;
pub mod rng;
#[cfg(feature = "train")]
pub mod train;

pub use error::{Error, StepError};
