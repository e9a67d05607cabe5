//! [`ControlLaw`]: the run-mode controller behind one interface, [`ControlStep`].
//!
//! The gateway calls, every tick: [`ControlStep::observe`] when the law is not commanding (so
//! its history stays continuous), or [`ControlStep::step`] when it is; after the frames of the
//! tick have been handed to the transport, [`ControlStep::learn`] (the NMPC's online update,
//! the costly phase the command does not wait for). [`ControlStep::start_task`] at every new
//! goal (the paper resets the online model at task start).
//!
//! The law's output is untrusted: the gateway times the step with its [`crate::Clock`],
//! rejects non-finite or out-of-range results and anything over `safety.controller_budget_ms`,
//! and passes the rest through the supervisor's filter. A wrapper that injects NaN or sleeps
//! ([`ControlLaw::Custom`]) is how the tests prove a bad controller never reaches a valve.

use crate::record::MAX_HORIZON;

/// What a control step sees.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// Tick time (ns).
    pub now_ns: u64,
    /// `X_t = [q, q̇, q̈]`.
    pub x: [f64; 9],
    /// `U_{t-1}` as sent: valves and engine rpm.
    pub u_prev: [f64; 4],
    /// The model history, `h × 13`, oldest first (docs/contracts.md layout).
    pub history: &'a [f32],
    /// R_Y over the horizon, `[r_{t+1}(3), r_{t+2}(3), …]` (rad), `3N`.
    pub r_y: &'a [f32],
    /// R_Ẏ over the horizon (rad/s), `3N`.
    pub r_yd: &'a [f32],
}

/// What a control step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// Valve commands `[swing, boom, arm]`.
    pub u: [f64; 3],
    /// Engine speed request (rpm), one of the configured gears.
    pub engine_rpm: f64,
    /// GD iterations (0 for a PID).
    pub iterations: u32,
    /// Final cost (NaN when the law has none).
    pub cost: f64,
    /// `true` when converged, `false` when stopped at the iteration limit.
    pub converged: bool,
    /// Entries of `prediction` in use / 3.
    pub horizon: u8,
    /// Predicted joint angles over the horizon (rad), time-major.
    pub prediction: [f32; 3 * MAX_HORIZON],
}

impl Default for ControlOutput {
    fn default() -> Self {
        Self {
            u: [0.0; 3],
            engine_rpm: f64::NAN,
            iterations: 0,
            cost: f64::NAN,
            converged: false,
            horizon: 0,
            prediction: [0.0; 3 * MAX_HORIZON],
        }
    }
}

/// A step that produced no command. `Copy`: the hot path never allocates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("control step failed: {0}")]
pub struct ControlError(pub &'static str);

/// A control law.
pub trait ControlStep: Send {
    /// Horizon N the law wants references for (1..=32).
    fn horizon(&self) -> usize;
    /// A new goal starts.
    fn start_task(&mut self);
    /// Record a tick without commanding (history continuity). Errors are counted, not fatal.
    ///
    /// # Errors
    /// The law rejected the measurement (e.g. non-finite).
    fn observe(&mut self, input: &ControlInput<'_>) -> Result<(), ControlError>;
    /// Compute this tick's command into `out`.
    ///
    /// # Errors
    /// No command this tick.
    fn step(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError>;
    /// After the tick's frames went out: learning, bookkeeping.
    fn learn(&mut self) {}
}

/// The run-mode control law.
pub enum ControlLaw {
    /// Any [`ControlStep`]: test wrappers, replayed commands, an external law.
    Custom(Box<dyn ControlStep>),
}

impl core::fmt::Debug for ControlLaw {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Custom(_) => f.write_str("ControlLaw::Custom"),
        }
    }
}

impl ControlLaw {
    /// The law as a [`ControlStep`].
    pub fn as_step(&mut self) -> &mut dyn ControlStep {
        match self {
            Self::Custom(c) => c.as_mut(),
        }
    }
}
