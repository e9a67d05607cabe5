//! The hardware-in-the-loop gateway: transports, estimator, safety supervisor, the 50 Hz
//! control loop, MCAP field logging and configuration loading.
#![deny(missing_docs)]

pub mod clock;
pub mod collect;
pub mod commands;
pub mod config;
pub mod control;
pub mod core;
pub mod demo;
pub mod error;
pub mod estimator;
pub mod link;
pub mod logging;
pub mod outputs;
pub mod plot;
pub mod record;
pub mod reference;
pub mod remote;
pub mod replay;
pub mod rt;
pub mod safety;
pub mod sim;
pub mod task;
pub mod transport;

pub use error::GatewayError;
