//! The training pipeline of issue 6 (paper §III-A to §III-C, §IV-A, §IV-B): data collection in
//! collect mode, training the SSMP model and its baseline from MCAP logs, and the evaluation
//! that reproduces the paper's prediction tables. The numerics are `controller::train`; this
//! module is the I/O around it (logs, simulation runs, files, reports, progress).
//!
//! # Layout
//! - [`collect`]: `gateway collect`, collect mode against the simulated machine in lockstep.
//! - [`eval`]: `gateway eval`, the paper's prediction tables on held-out simulated data.
//! - [`plots`]: the report's PNGs.
//! - [`logs`]: MCAP logs → trajectories, with errors naming the file.
//! - [`train`]: `gateway train`, logs → `ssmp.*`, `baseline.*`, `training.json`.
//! - [`cli`]: the subcommands' arguments (clap) and what they do.
//! - [`progress`]: the indicatif progress bars of both commands.

pub mod cli;
pub mod collect;
pub mod eval;
pub mod logs;
pub mod plots;
pub mod progress;
pub mod train;
