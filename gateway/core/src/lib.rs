//! The gateway library (`gateway-core`): transports, estimator, safety supervisor, the 50 Hz
//! control loop, MCAP field logging and configuration loading. The `gateway` binary package
//! (`gateway/`) holds the CLI and its applications (demo, remote station, collect / train /
//! eval, plots) on top of it; this crate links neither clap, plotters, indicatif nor candle.
//!
//! One sans-I/O core ([`core::Gateway`]: timestamped events in, frames, datagrams and log
//! records out) driven by two shells: the real-time one ([`rt`]: SocketCAN or the CAN-over-UDP
//! tunnel, the supervisory UDP link, a 50 Hz timer, the MCAP writer thread) and the lockstep
//! simulation ([`sim`]: the simulated excavator in-process, as fast as the CPU allows,
//! deterministic). The demo, the tests, collect mode, replay and the vcan runs all exercise
//! that one core.
//!
//! Where things live in the workspace: a CAN signal is decoded and encoded in `drivers`; the
//! safety decision is made in [`safety`] (`gateway/core/src/safety`); the NMPC step is
//! `controller::nmpc` (`controller/src/nmpc`).
//!
//! # Layout (`gateway/core/src/`)
//! - [`config`]: [`config::GatewayConfig`], the whole machine / deployment TOML, validated;
//!   [`config::limits`], the joint limits and Cartesian workspace it describes;
//!   [`config::configs_dir`], where files resolve without a config file.
//! - [`core`]: the state machine: modes, the tick, the control law's checks, the safe state.
//! - [`estimator`]: joint angles, rates and accelerations (quadratic least-squares filter),
//!   frame plausibility, the sensor snapshot the supervisor checks. (The model's h-step
//!   history is the NMPC's own, in `controller::nmpc`.)
//! - [`fault`]: the fault vocabulary ([`fault::Fault`], [`fault::FaultSet`]).
//! - [`safety`]: trips and the latch, the output filter, the periodic supervisor checks on a
//!   sensor snapshot and the estimate, reset-to-start.
//! - [`trajectory`], [`task`]: goals and waypoint tasks turned into reference trajectories
//!   (R_Y, R_Ẏ over the horizon); task files.
//! - [`collect`]: collect mode's excitation (open-loop sines, closed-loop PID references).
//! - [`control`]: [`control::ControlLaw`] (NMPC, PID, test wrappers) behind one interface.
//! - [`clock`], [`outputs`], [`record`]: time sources and the real-time helpers
//!   (`SCHED_FIFO`, `mlockall`), the preallocated outputs, log records.
//! - [`sim`]: the lockstep shell and the in-process bus.
//! - [`transport`], [`link`], [`rt`], [`logging`], [`replay`]: the I/O side: transports, the
//!   link endpoint, the real-time shell, MCAP writing, reading and metadata, log replay (of
//!   MCAP logs and of can-utils logs, [`candump`]).
//! - [`error`]: [`GatewayError`], [`error::ConfigError`], [`error::ControlError`] and the
//!   I/O-context helper.
//! - [`journal`]: the `/safety` events as stderr lines, off the loop thread (a parked
//!   machine reads "not armed: reset-to-start needed" with the command to type).
//! - [`persist`]: the latched faults kept across a restart (`safety.state_file`).
//! - [`live`]: the live view, a Foxglove WebSocket server of the log's channels and a 3D scene
//!   of the arm, fed from the tick by a bounded queue.
#![deny(missing_docs)]

pub mod candump;
pub mod clock;
pub mod collect;
pub mod config;
pub mod control;
pub mod core;
pub mod error;
pub mod estimator;
pub mod fault;
pub mod journal;
pub mod link;
pub mod live;
pub mod logging;
pub mod outputs;
pub mod persist;
pub mod record;
pub mod replay;
pub mod rt;
pub mod safety;
pub mod sim;
pub mod task;
pub mod trajectory;
pub mod transport;

pub use error::GatewayError;
