//! The data-driven multi-step NMPC (paper eq. 7 to 12, Algorithm 1) around the SSMP model and
//! the online model.
//!
//! # One tick
//! 1. [`Nmpc::prepare`]: records the cell `[X_t, U_{t-1}]` (normalised, and its LSTM input term
//!    computed once, when it arrives), runs the LSTM over the last `h` cells, forms G's and H's
//!    first-layer terms on the history, and turns tick `t - N`, whose outcome is now known, into
//!    a training sample for H: the actual change minus G's prediction with the inputs actually
//!    applied (one G forward from the cached history term of that tick; no second LSTM pass).
//! 2. [`Nmpc::solve`]: projected gradient descent on the valve inputs `U_t .. U_{t+N-1}` from
//!    zero (or warm), through `G + H` by their vector-Jacobian products, with the per-joint step
//!    of eq. 12; then the gear; then the command (mean of the sequence, or its first element).
//! 3. [`Nmpc::learn`]: the online update of H ([`OnlineModel::train`]). Call it after the
//!    command has been sent: it is the most expensive phase and the command does not need it.
//!
//! # Engine gear
//! The engine speed is one of three gears, at most one change per `cooldown_ms`. Because the
//! cooldown (1 s) is longer than the horizon (0.2 s at `N = 10`), the gear is held over the
//! whole horizon: the decision is which gear to hold. With [`GearSearch::AfterGd`] (default),
//! the valves are optimised at the current gear, then `J` of eq. 10 is evaluated at every
//! admissible gear with those valves (one forward pass each) and the cheapest is taken; with
//! [`GearSearch::PerGear`] the valves are optimised separately for every admissible gear (up to
//! three GD runs) and the cheapest solution is taken. While the cooldown runs, only the current
//! gear is admissible. A change needs a cost lower than staying by the relative
//! `gear_switch_margin`. Far from the target, a higher gear moves more per valve opening and
//! lowers the position term; at rest on the target the position terms are equal and the engine
//! term `c (w / 1000)^2` picks the lowest gear.
//!
//! # Tuning
//! Eq. 12 scales the step by the position error in rad once it is below
//! `error_threshold_rad`, and the paper starts every solve from zero: the command near the
//! target is then roughly `step_size * error^2`-sized, so `step_size` must be large enough to
//! act on the smallest error that matters (see the closed-loop test on the synthetic flow
//! model, which settles within 5 mrad with `step_size = 20`, `error_threshold_rad = 0.02`).
//! The warm start removes most of that sensitivity (`nmpc-bench --study warm-start`).
//!
//! Measured on the simulated excavator (`gateway experiment paper`, docs/experiments): with the
//! paper's scaling (`error_threshold_rad = 0.02`) the demo task hovered ~0.017 rad off every
//! waypoint for 5 to 7 s (45 s task, 608 kJ); without it (`error_threshold_rad = 0`) it took
//! 25.6 s. Two input terms not in the paper, both 0 by default in this struct and set in the
//! shipped machine file: `opening_weight` (`w sum v^2`, the flow the solution asks of the
//! positive-flow pump) cut the final waypoint errors from 0.016-0.019 to 0.002-0.015 rad;
//! `rate_weight` (`d sum (v_i - v_{i-1})^2`) on the swing made the task slower and costlier
//! (more swing crossover-relief loss), so it ships at 0. The warm start made the swing ring
//! and the task fail (no-response trip); it ships off.
//!
//! `disturbance_gain` (offset-free MPC: the model's drift on the last completed window,
//! filtered, added to the prediction as a constant rate) removes the offset of a drift the
//! model lacks (`disturbance_estimate_removes_the_offset_of_an_unmodelled_drift`: 4.7 to 0.8
//! mrad). On the demo task with gain 0.05 and a 0.02 rad/s bound it cut the engine energy from
//! 473.5 to 455.6 kJ (swing crossover relief 59 to 47 kJ) and the largest final error from
//! 0.0149 to 0.0106 rad, but the task took 26.8 s instead of 25.9 s and the boom oscillation
//! while held rose from 0.18 to 0.22 deg (over the 0.2 deg the control issue allows); on the
//! boom alone it trades oscillation for energy, on swing and arm alone it changes little. It
//! ships off; `gateway experiment paper` carries it as an ablation.
//!
//! # Dead zone
//! A closed-centre spool passes no flow until the command leaves its overlap (about 0.2 of
//! the range): a model of the valve commands is flat there, its gradient is zero, and the GD,
//! started from zero, never leaves it (the machine stops short of every target). A model
//! whose metadata names a `valve_dead_zone` is trained on the compensated opening
//! `v = sign(u) max(0, |u| - d) / (1 - d)` instead, which moves the joint from `v = 0` on;
//! the NMPC records the applied commands as openings, optimises openings, and commands
//! `u = sign(v) (d + (1 - d) |v|)`, the dead-zone compensation of a valve driver (and of the
//! paper's PID baseline).
//!
//! # Status and errors
//! Every solve returns a [`SolveStatus`] (iterations, initial and final cost, converged or
//! stopped at the iteration limit, gear costs). A non-finite input, prediction, cost, gradient
//! or command is a [`StepError`], never a command; since all of them are checked, every
//! returned status and command is finite.
//!
//! # Memory
//! Everything is allocated in [`Nmpc::new`]: the packed models, a history ring of `h + N + 2`
//! ticks (`13 + 4jp + jp + 3` floats each), H's sample ring and scratch. Nothing allocates
//! afterwards (`tests/alloc_free.rs`).

mod cost;

use std::path::Path;

pub use cost::{CostWeights, evaluate as evaluate_cost};

use crate::align::AlignedBuf;
use crate::config::{Blocking, ControllerConfig, Gear, GearSearch, OutputRule};
use crate::error::{Error, StepError};
use crate::kernels::Isa;
use crate::mlp::MlpTape;
use crate::model::meta::{opening_to_valve, valve_to_opening};
use crate::model::{CELL_DIM, CELL_PAD, INPUT_DIM, JOINTS, STATE_DIM, Ssmp, SsmpWeights};
use crate::online::{OnlineModel, TrainStatus};

/// The command of one tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    /// Valve commands `[swing, boom, arm]` in `[-1, 1]` (within the configured box).
    pub valves: [f32; JOINTS],
    /// Engine speed request (rpm) of `gear`.
    pub engine_rpm: f32,
    /// The selected gear.
    pub gear: Gear,
}

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Termination {
    /// The largest valve change of a step fell to `tolerance` or below.
    Converged,
    /// `max_iterations` steps were taken.
    IterationLimit,
}

/// What a solve did. Every value is finite (non-finite results are errors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveStatus {
    /// GD steps taken (for the selected gear).
    pub iterations: u32,
    /// Cost of the initial sequence.
    pub initial_cost: f32,
    /// Cost of the optimised sequence at the selected gear.
    pub final_cost: f32,
    /// Converged or stopped at the limit.
    pub termination: Termination,
    /// Cost of each gear that was admissible and evaluated.
    pub gear_costs: [Option<f32>; 3],
    /// The gear changed this tick.
    pub gear_changed: bool,
    /// The cooldown kept the gear.
    pub cooldown_active: bool,
    /// The solve started from the shifted previous solution.
    pub warm_started: bool,
}

/// Command and status of one tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Solution {
    /// What to send (after the safety filter).
    pub command: Command,
    /// How it was found.
    pub status: SolveStatus,
}

/// The reference over the horizon, time-major: `[r_{t+1}(3), r_{t+2}(3), ..]`.
#[derive(Clone, Copy, Debug)]
pub struct Reference<'a> {
    /// Joint angles (rad), `3N`.
    pub position_rad: &'a [f32],
    /// Joint rates (rad/s), `3N`.
    pub velocity_rad_s: &'a [f32],
}

/// The measurements of one tick.
#[derive(Clone, Copy, Debug)]
pub struct TickInput<'a> {
    /// Monotonic time of the measurement.
    pub now_ns: u64,
    /// `X_t = [q(3), q-dot(3), q-ddot(3)]`.
    pub state: [f32; STATE_DIM],
    /// `U_{t-1}` as actually sent (after the safety filter): valves and engine rpm.
    pub applied: [f32; INPUT_DIM],
    /// Reference for `t+1 .. t+N`.
    pub reference: Reference<'a>,
}

/// Ring of the last `cap` ticks.
#[derive(Clone, Debug)]
struct History {
    cap: usize,
    /// Ticks recorded since construction.
    ticks: u64,
    q: Vec<[f32; JOINTS]>,
    cells: Vec<[f32; CELL_PAD]>,
    proj: AlignedBuf,
    cg: AlignedBuf,
    /// Tick whose G history term sits in the slot (`u64::MAX`: none).
    cg_tick: Vec<u64>,
}

impl History {
    fn slot(&self, tick: u64) -> usize {
        (tick % self.cap as u64) as usize
    }
}

/// The NMPC controller. See the module docs.
#[derive(Clone, Debug)]
pub struct Nmpc {
    isa: Isa,
    /// The model's `valve_dead_zone`: valve commands in, openings inside, commands out.
    dead_zone: [f32; JOINTS],
    model: Ssmp,
    online: OnlineModel,
    use_h: bool,
    h: usize,
    n: usize,
    jp: usize,
    up: usize,
    cost: CostWeights,
    /// Weight on the opening's step-to-step change (`nmpc.rate_weight`).
    rate: [f32; JOINTS],
    /// Weight on the opening (`nmpc.opening_weight`).
    effort: [f32; JOINTS],
    /// Compensation fade band (`nmpc.dead_band_rad`).
    dead_band: [f32; JOINTS],
    eta: f32,
    threshold: f32,
    max_iter: u32,
    tol: f32,
    output: OutputRule,
    warm_start: bool,
    blocking: Blocking,
    gear_search: GearSearch,
    margin: f32,
    valve_min: [f32; JOINTS],
    valve_max: [f32; JOINTS],
    brake_by_closing: [f32; JOINTS],
    /// `nmpc.disturbance_gain`, `nmpc.disturbance_max_rad_s` (as rad per period).
    dist_gain: [f32; JOINTS],
    dist_max: [f32; JOINTS],
    /// The filtered drift of the model, rad per period (see [`Self::disturbance`]).
    dist: [f32; JOINTS],
    /// This tick's box for the openings: the configured one, narrowed by
    /// `brake_by_closing` to the side of the motion.
    lo: [f32; JOINTS],
    hi: [f32; JOINTS],
    gear_rpm: [f32; 3],
    cooldown_ns: u64,
    initial_gear: Gear,
    hist: History,
    task_start: u64,
    /// First tick of the current run of consecutive periods.
    run_start: u64,
    period_ns: u64,
    last_now: Option<u64>,
    gear: Gear,
    last_switch: Option<u64>,
    // Per-tick data.
    ready: bool,
    y_prev: [f32; JOINTS],
    y_now: [f32; JOINTS],
    /// The opening applied at `t - 1` (the rate term's first difference).
    v_applied: [f32; JOINTS],
    r_pos: AlignedBuf,
    r_vel: AlignedBuf,
    now_ns: u64,
    // Scratch.
    gates: AlignedBuf,
    c: AlignedBuf,
    feat: AlignedBuf,
    ch: AlignedBuf,
    /// H's history term of the sample being formed (the disturbance estimate).
    ch_sample: AlignedBuf,
    h_hist: AlignedBuf,
    sample: AlignedBuf,
    target: AlignedBuf,
    g_tape: MlpTape,
    h_tape: MlpTape,
    u: AlignedBuf,
    u_norm: AlignedBuf,
    g_u: AlignedBuf,
    /// Gradient of the rate term on the physical openings (`4N`, the engine column zero).
    g_rate: AlignedBuf,
    g_y: AlignedBuf,
    z: AlignedBuf,
    pred: AlignedBuf,
    best_u: AlignedBuf,
    best_pred: AlignedBuf,
    prev_u: AlignedBuf,
    prev_valid: bool,
    solution: Option<Solution>,
}

/// Checks a loaded model against the configuration; `meta_path` labels the errors.
///
/// # Errors
/// [`Error::ModelMismatch`] naming the field.
pub fn check_model(cfg: &ControllerConfig, w: &SsmpWeights, meta_path: &Path) -> Result<(), Error> {
    let m = &w.meta;
    let mismatch = |field: &'static str, model: String, config: String| Error::ModelMismatch {
        path: meta_path.to_path_buf(),
        field,
        model,
        config,
    };
    let pairs = [
        ("history_len", m.history_len, cfg.model.history_len),
        ("horizon", m.horizon, cfg.model.horizon),
        ("hidden", m.hidden, cfg.model.hidden),
        ("period_ms", m.period_ms as usize, cfg.period_ms as usize),
    ];
    for (field, model, config) in pairs {
        if model != config {
            return Err(mismatch(field, model.to_string(), config.to_string()));
        }
    }
    let (lo, hi) = (m.input_min[CELL_DIM - 1], m.input_max[CELL_DIM - 1]);
    for (g, &rpm) in cfg.gears.rpm.iter().enumerate() {
        if !(lo..=hi).contains(&rpm) {
            return Err(mismatch(
                "input_min[12]..input_max[12] (engine rpm range)",
                format!("[{lo}, {hi}]"),
                format!("gears.rpm[{g}] = {rpm}"),
            ));
        }
    }
    Ok(())
}

impl Nmpc {
    /// Loads the model files named in `cfg.model` (relative to `base_dir`) and builds the
    /// controller.
    ///
    /// # Errors
    /// Invalid configuration, unreadable or malformed files, or a model that does not match.
    pub fn load(cfg: &ControllerConfig, base_dir: &Path) -> Result<Self, Error> {
        cfg.validate()?;
        let (wp, mp) = cfg.model.paths_in(base_dir);
        let w = SsmpWeights::load(&wp, &mp)?;
        check_model(cfg, &w, &mp)?;
        Self::new(cfg, &w)
    }

    /// Builds the controller from weights already in memory. All allocation happens here.
    ///
    /// # Errors
    /// Invalid configuration, or a model that does not match it.
    pub fn new(cfg: &ControllerConfig, w: &SsmpWeights) -> Result<Self, Error> {
        cfg.validate()?;
        check_model(cfg, w, &cfg.model.metadata_path)?;
        let isa = cfg.isa()?;
        let model = Ssmp::new(w, isa);
        let (h, n, jp, up, op) = (
            model.history_len,
            model.horizon,
            model.jp,
            model.up,
            model.op,
        );
        let online = OnlineModel::new(INPUT_DIM * n, CELL_DIM * h, JOINTS * n, &cfg.online, isa);
        let cap = h + n + 2;
        let hist = History {
            cap,
            ticks: 0,
            q: vec![[0.0; JOINTS]; cap],
            cells: vec![[0.0; CELL_PAD]; cap],
            proj: AlignedBuf::zeros(cap * 4 * jp),
            cg: AlignedBuf::zeros(cap * jp),
            cg_tick: vec![u64::MAX; cap],
        };
        let z = AlignedBuf::zeros;
        let nc = &cfg.nmpc;
        Ok(Self {
            isa,
            dead_zone: w.meta.valve_dead_zone,
            g_tape: MlpTape::new(model.g()),
            h_tape: online.tape(),
            ch: z(online.hidden_len()),
            ch_sample: z(online.hidden_len()),
            h_hist: z(online.input_len() - online.history_offset()),
            sample: z(online.input_len()),
            use_h: cfg.online.enabled,
            online,
            h,
            n,
            jp,
            up,
            cost: CostWeights {
                position: nc.position_weight,
                velocity: nc.velocity_weight,
                engine_per_krpm2: nc.engine_weight_per_krpm2,
                dt_s: cfg.period_ms as f32 * 1e-3,
            },
            rate: nc.rate_weight,
            effort: nc.opening_weight,
            dead_band: nc.dead_band_rad,
            eta: nc.step_size,
            threshold: nc.error_threshold_rad,
            max_iter: nc.max_iterations,
            tol: nc.tolerance,
            output: nc.output,
            warm_start: nc.warm_start,
            blocking: nc.blocking,
            gear_search: nc.gear_search,
            margin: nc.gear_switch_margin,
            valve_min: nc.valve_min,
            valve_max: nc.valve_max,
            brake_by_closing: nc.brake_by_closing_rad_s,
            dist_gain: nc.disturbance_gain,
            dist_max: nc.disturbance_max_rad_s.map(|v| {
                if v > 0.0 {
                    v * cfg.period_ms as f32 * 1e-3
                } else {
                    f32::INFINITY
                }
            }),
            dist: [0.0; JOINTS],
            lo: nc.valve_min,
            hi: nc.valve_max,
            gear_rpm: cfg.gears.rpm,
            cooldown_ns: u64::from(cfg.gears.cooldown_ms) * 1_000_000,
            initial_gear: cfg.gears.initial,
            hist,
            task_start: 0,
            run_start: 0,
            period_ns: u64::from(cfg.period_ms) * 1_000_000,
            last_now: None,
            gear: cfg.gears.initial,
            last_switch: None,
            ready: false,
            y_prev: [0.0; JOINTS],
            y_now: [0.0; JOINTS],
            v_applied: [0.0; JOINTS],
            r_pos: z(JOINTS * n),
            r_vel: z(JOINTS * n),
            now_ns: 0,
            gates: z(4 * jp),
            c: z(jp),
            feat: z(jp),
            target: z(op),
            u: z(INPUT_DIM * n),
            u_norm: z(up),
            g_u: z(up),
            g_rate: z(INPUT_DIM * n),
            g_y: z(op),
            z: z(op),
            pred: z(JOINTS * n),
            best_u: z(INPUT_DIM * n),
            best_pred: z(JOINTS * n),
            prev_u: z(INPUT_DIM * n),
            prev_valid: false,
            solution: None,
            model,
        })
    }

    /// The kernel variant in use.
    #[must_use]
    pub const fn isa(&self) -> Isa {
        self.isa
    }

    /// `(h, N)`.
    #[must_use]
    pub const fn dims(&self) -> (usize, usize) {
        (self.h, self.n)
    }

    /// Consecutive ticks needed before the first solve: `h + 1` (the LSTM window and
    /// `y_{t-1}`). A tick more than 1.5 periods after the previous one starts the count again.
    #[must_use]
    pub const fn warm_up_ticks(&self) -> usize {
        self.h + 1
    }

    /// The current gear.
    #[must_use]
    pub const fn gear(&self) -> Gear {
        self.gear
    }

    /// The offline model.
    #[must_use]
    pub const fn model(&self) -> &Ssmp {
        &self.model
    }

    /// The online model.
    #[must_use]
    pub const fn online(&self) -> &OnlineModel {
        &self.online
    }

    /// The last solution, if the last tick produced one.
    #[must_use]
    pub const fn solution(&self) -> Option<&Solution> {
        self.solution.as_ref()
    }

    /// Predicted joint angles `Y_{t+1..t+N}` (`3N`, rad) of the commanded sequence.
    #[must_use]
    pub fn prediction(&self) -> &[f32] {
        &self.pred
    }

    /// The optimised input sequence `U_t .. U_{t+N-1}` (`4N`, valves and rpm), the valves as
    /// the model sees them (openings, when the model compensates a dead zone).
    #[must_use]
    pub fn sequence(&self) -> &[f32] {
        &self.u
    }

    /// Start of a task (paper Fig. 4): the online model goes back to its initial weights and an
    /// empty sample ring, the warm start and the gear state are cleared. The measured history
    /// is kept; samples are only formed from ticks prepared after this call.
    pub fn start_task(&mut self) {
        self.online.reset();
        self.dist = [0.0; JOINTS];
        self.prev_valid = false;
        self.gear = self.initial_gear;
        self.last_switch = None;
        self.task_start = self.hist.ticks;
        self.solution = None;
    }

    /// Fills the history with `h + 1` copies of a stationary tick (for a machine at rest when
    /// the controller starts), so the first solve need not wait `h + 1` periods. No training
    /// samples are formed from these ticks.
    ///
    /// # Errors
    /// A non-finite value.
    pub fn prefill(
        &mut self,
        state: [f32; STATE_DIM],
        applied: [f32; INPUT_DIM],
    ) -> Result<(), StepError> {
        check_finite("state", &state)?;
        check_finite("applied", &applied)?;
        self.run_start = self.hist.ticks;
        for _ in 0..=self.h {
            self.record(&state, &applied);
        }
        self.task_start = self.hist.ticks;
        // The filled ticks stand for the periods just before the next measurement.
        self.last_now = None;
        Ok(())
    }

    fn record(&mut self, state: &[f32; STATE_DIM], applied: &[f32; INPUT_DIM]) {
        let mut cell = [0.0; CELL_DIM];
        cell[..STATE_DIM].copy_from_slice(state);
        cell[STATE_DIM..].copy_from_slice(applied);
        for k in 0..JOINTS {
            cell[STATE_DIM + k] = valve_to_opening(applied[k], self.dead_zone[k]);
        }
        let tick = self.hist.ticks;
        let s = self.hist.slot(tick);
        let g4 = 4 * self.jp;
        let mut norm = [0.0; CELL_PAD];
        self.model.normalize_cell(&cell, &mut norm);
        self.hist.cells[s] = norm;
        self.model
            .project_cell(&norm, &mut self.hist.proj[s * g4..(s + 1) * g4]);
        self.hist.q[s] = [state[0], state[1], state[2]];
        self.hist.cg_tick[s] = u64::MAX;
        self.hist.ticks = tick + 1;
    }

    /// Copies the `h` normalised cells ending at `tick` into `dst` (`13h`, time-major).
    fn gather_window(hist: &History, h: usize, tick: u64, dst: &mut [f32]) {
        for k in 0..h {
            let s = hist.slot(tick + 1 - h as u64 + k as u64);
            dst[k * CELL_DIM..(k + 1) * CELL_DIM].copy_from_slice(&hist.cells[s][..CELL_DIM]);
        }
    }

    /// Phase 1 of a tick (see module docs).
    ///
    /// # Errors
    /// Non-finite inputs, wrong reference lengths, time going backwards, or a history shorter
    /// than [`Self::warm_up_ticks`] (the tick is still recorded).
    pub fn prepare(&mut self, input: &TickInput<'_>) -> Result<(), StepError> {
        self.ready = false;
        self.solution = None;
        let n3 = JOINTS * self.n;
        check_finite("state", &input.state)?;
        check_finite("applied", &input.applied)?;
        let (rp, rv) = (input.reference.position_rad, input.reference.velocity_rad_s);
        if rp.len() != n3 {
            return Err(StepError::ReferenceLength {
                field: "position_rad",
                expected: n3,
                got: rp.len(),
            });
        }
        if rv.len() != n3 {
            return Err(StepError::ReferenceLength {
                field: "velocity_rad_s",
                expected: n3,
                got: rv.len(),
            });
        }
        check_finite("reference.position_rad", rp)?;
        check_finite("reference.velocity_rad_s", rv)?;
        if let Some(last) = self.last_now
            && input.now_ns < last
        {
            return Err(StepError::ClockBackwards {
                now_ns: input.now_ns,
                last_ns: last,
            });
        }
        // The model was trained on consecutive periods: after a gap (a missed or rejected
        // tick) the history starts again and the controller waits for h + 1 fresh ticks.
        if let Some(last) = self.last_now
            && input.now_ns - last > self.period_ns * 3 / 2
        {
            self.run_start = self.hist.ticks;
        }
        self.last_now = Some(input.now_ns);
        self.now_ns = input.now_ns;
        self.record(&input.state, &input.applied);
        let have = (self.hist.ticks - self.run_start).min(self.hist.cap as u64) as usize;
        if have < self.h + 1 {
            return Err(StepError::HistoryNotReady {
                have,
                need: self.h + 1,
            });
        }
        self.r_pos.copy_from_slice(rp);
        self.r_vel.copy_from_slice(rv);
        for k in 0..JOINTS {
            // A positive opening drives the joint positive (as the PID's e = r - q does).
            let (qd, b) = (input.state[JOINTS + k], self.brake_by_closing[k]);
            // The bounds are on the valve command; the GD works on the opening behind the
            // dead zone, so it is bounded by their inverse images.
            self.lo[k] = valve_to_opening(self.valve_min[k], self.dead_zone[k]);
            self.hi[k] = valve_to_opening(self.valve_max[k], self.dead_zone[k]);
            if b > 0.0 && qd > b {
                self.lo[k] = self.lo[k].max(0.0).min(self.hi[k]);
            } else if b > 0.0 && qd < -b {
                self.hi[k] = self.hi[k].min(0.0).max(self.lo[k]);
            }
        }
        let t = self.hist.ticks - 1;
        let (h, jp) = (self.h, self.jp);
        let first = self.hist.slot(t + 1 - h as u64);
        self.model.features(
            &self.hist.proj,
            self.hist.cap,
            first,
            &mut self.gates,
            &mut self.c,
            &mut self.feat,
        );
        let s = self.hist.slot(t);
        self.model
            .g()
            .history_term(&self.feat, &mut self.hist.cg[s * jp..(s + 1) * jp]);
        self.hist.cg_tick[s] = t;
        self.y_now = self.hist.q[s];
        for k in 0..JOINTS {
            self.v_applied[k] = valve_to_opening(input.applied[k], self.dead_zone[k]);
        }
        self.y_prev = self.hist.q[self.hist.slot(t - 1)];
        if self.use_h || self.dist_gain.iter().any(|&g| g > 0.0) {
            self.residual_sample(t);
        }
        if self.use_h {
            Self::gather_window(&self.hist, h, t, &mut self.h_hist);
            self.online.mlp().history_term(&self.h_hist, &mut self.ch);
        }
        self.ready = true;
        Ok(())
    }

    /// Turns tick `t - N` into a training sample for H, if it was prepared in this task.
    fn residual_sample(&mut self, t: u64) {
        let n = self.n as u64;
        if t < n + 1 || t - n < self.task_start {
            return;
        }
        let s = t - n;
        let ss = self.hist.slot(s);
        // Prepared in the current run, so s - 1 .. t are consecutive periods.
        if self.hist.cg_tick[ss] != s || s < self.run_start + self.h as u64 {
            return;
        }
        let (h, jp, up) = (self.h, self.jp, self.up);
        // Inputs actually applied at s .. s+N-1 sit in the cells of ticks s+1 .. s+N.
        self.sample.fill(0.0);
        for i in 0..self.n {
            let cell = &self.hist.cells[self.hist.slot(s + 1 + i as u64)];
            self.sample[i * INPUT_DIM..(i + 1) * INPUT_DIM]
                .copy_from_slice(&cell[STATE_DIM..CELL_DIM]);
        }
        Self::gather_window(&self.hist, h, s, &mut self.sample[up..]);
        let cg = &self.hist.cg[ss * jp..(ss + 1) * jp];
        self.model
            .g()
            .forward(cg, &self.sample[..up], &mut self.g_tape);
        let q0 = self.hist.q[self.hist.slot(s - 1)];
        let n3 = JOINTS * self.n;
        for i in 0..self.n {
            let q = self.hist.q[self.hist.slot(s + 1 + i as u64)];
            for k in 0..JOINTS {
                self.pred[i * JOINTS + k] = q[k] - q0[k];
            }
        }
        // pred holds the actual change here; it is overwritten by solve().
        self.model.normalize_output(&self.pred, &mut self.target);
        for i in 0..n3 {
            self.target[i] -= self.g_tape.out[i];
        }
        if !self.target[..n3].iter().all(|v| v.is_finite()) {
            return;
        }
        if self.dist_gain.iter().any(|&g| g > 0.0) {
            self.update_disturbance();
        }
        if self.use_h {
            self.online.push_sample(&self.sample, &self.target);
        }
    }

    /// Fits the error of `G + H` on the sample just formed (`self.target` is the actual
    /// change minus G's, normalised) as a constant rate and filters it into `self.dist`.
    fn update_disturbance(&mut self) {
        let n3 = JOINTS * self.n;
        let up = self.up;
        if self.use_h {
            let mlp = self.online.mlp();
            mlp.history_term(&self.sample[up..], &mut self.ch_sample);
            mlp.forward(&self.ch_sample, &self.sample[..up], &mut self.h_tape);
        }
        let range = self.model.output_range();
        // Least squares of e_i = d (i + 2): d = sum e_i (i + 2) / sum (i + 2)^2.
        let mut num = [0.0f32; JOINTS];
        let mut den = 0.0f32;
        for i in 0..self.n {
            let w = (i + 2) as f32;
            den += w * w;
            for (k, nk) in num.iter_mut().enumerate() {
                let idx = i * JOINTS + k;
                let h = if self.use_h {
                    self.h_tape.out[idx]
                } else {
                    0.0
                };
                *nk += w * (self.target[idx] - h) * range[idx];
            }
        }
        debug_assert!(n3 <= self.target.len());
        for k in 0..JOINTS {
            let g = self.dist_gain[k];
            let d = (num[k] / den).clamp(-self.dist_max[k], self.dist_max[k]);
            if g > 0.0 && d.is_finite() {
                self.dist[k] += g * (d - self.dist[k]);
            }
        }
    }

    /// The filtered drift of `G + H` per joint (rad/s) that the prediction is corrected by
    /// (`nmpc.disturbance_gain`; zero when off).
    #[must_use]
    pub fn disturbance(&self) -> [f32; JOINTS] {
        let per_s = 1e9 / self.period_ns as f32;
        self.dist.map(|d| d * per_s)
    }

    /// Evaluates `J` at `self.u` (prediction into `self.pred`); with `grad`, also the gradient
    /// on the normalised inputs into `self.g_u`.
    fn eval(&mut self, grad: bool) -> Result<f32, StepError> {
        let n3 = JOINTS * self.n;
        let cg_s = self.hist.slot(self.hist.ticks - 1) * self.jp;
        self.model.normalize_future(&self.u, &mut self.u_norm);
        self.model.g().forward(
            &self.hist.cg[cg_s..cg_s + self.jp],
            &self.u_norm,
            &mut self.g_tape,
        );
        self.z.copy_from_slice(&self.g_tape.out);
        if self.use_h {
            self.online
                .mlp()
                .forward(&self.ch, &self.u_norm, &mut self.h_tape);
            for (z, &hz) in self.z.iter_mut().zip(self.h_tape.out.iter()) {
                *z += hz;
            }
        }
        self.model.denormalize_output(&self.z, &mut self.pred);
        for i in 0..self.n {
            let steps = (i + 2) as f32;
            for k in 0..JOINTS {
                self.pred[i * JOINTS + k] += self.y_prev[k] + steps * self.dist[k];
            }
        }
        if !self.pred.iter().all(|v| v.is_finite()) {
            return Err(StepError::NonFinite {
                stage: "prediction",
            });
        }
        let g = if grad {
            Some(&mut self.g_y[..n3])
        } else {
            None
        };
        let j = cost::evaluate(
            &self.cost,
            &self.pred,
            &self.y_now,
            &self.r_pos,
            &self.r_vel,
            &self.u[3..],
            INPUT_DIM,
            g,
        );
        let j = j + self.rate_term(grad);
        if !j.is_finite() {
            return Err(StepError::NonFinite { stage: "cost" });
        }
        if grad {
            // dJ/dz = dJ/dY * (max - min); the padding of g_y stays zero.
            let range = self.model.output_range();
            for (g, &r) in self.g_y.iter_mut().zip(range).take(n3) {
                *g *= r;
            }
            // Both VJPs add: G's and H's gradients sum in g_u.
            self.g_u.fill(0.0);
            self.model
                .g()
                .vjp(&mut self.g_tape, &self.g_y, &mut self.g_u);
            if self.use_h {
                self.online
                    .mlp()
                    .vjp(&mut self.h_tape, &self.g_y, &mut self.g_u);
            }
        }
        Ok(j)
    }

    /// The input terms `sum_k sum_i d_k (v_ik - v_(i-1)k)^2 + w_k v_ik^2`, `v_(-1)` the applied
    /// opening; with `grad`, their gradient on the physical openings into `self.g_rate`.
    fn rate_term(&mut self, grad: bool) -> f32 {
        let mut j = 0.0f32;
        if grad {
            self.g_rate.fill(0.0);
        }
        for k in 0..JOINTS {
            let (w, we) = (self.rate[k], self.effort[k]);
            if w == 0.0 && we == 0.0 {
                continue;
            }
            let mut prev = self.v_applied[k];
            for i in 0..self.n {
                let idx = i * INPUT_DIM + k;
                let d = self.u[idx] - prev;
                let v = self.u[idx];
                j += w * d * d + we * v * v;
                if grad {
                    self.g_rate[idx] += 2.0 * w * d + 2.0 * we * v;
                    if i > 0 {
                        self.g_rate[idx - INPUT_DIM] -= 2.0 * w * d;
                    }
                }
                prev = self.u[idx];
            }
        }
        j
    }

    /// Sets the engine speed of every step of `self.u` to `gear`.
    fn set_gear(&mut self, gear: Gear) {
        let rpm = self.gear_rpm[gear.index()];
        for step in self.u.chunks_exact_mut(INPUT_DIM) {
            step[JOINTS] = rpm;
        }
    }

    /// The initial valve sequence: zero (projected into the box) or the shifted previous one.
    fn init_sequence(&mut self) -> bool {
        let warm = self.warm_start && self.prev_valid;
        let n = self.n;
        for i in 0..n {
            for k in 0..JOINTS {
                let v = if warm {
                    self.prev_u[(i + 1).min(n - 1) * INPUT_DIM + k]
                } else {
                    0.0
                }
                .clamp(self.lo[k], self.hi[k]);
                self.u[i * INPUT_DIM + k] = v;
            }
        }
        warm
    }

    /// Projected GD on the valves at the engine speed already in `self.u`.
    /// Returns `(iterations, initial cost, final cost, termination)`; leaves the prediction
    /// of the final sequence in `self.pred`.
    fn gd(&mut self) -> Result<(u32, f32, f32, Termination), StepError> {
        // Eq. 12, per joint: the full step far from the reference, scaled by the error near it.
        let mut eta = [0.0f32; JOINTS];
        for k in 0..JOINTS {
            let e = (self.r_pos[k] - self.y_now[k]).abs();
            eta[k] = if e >= self.threshold {
                self.eta
            } else {
                self.eta * e
            };
        }
        let scale = [
            self.model.input_scale(0),
            self.model.input_scale(1),
            self.model.input_scale(2),
        ];
        let mut initial = f32::NAN;
        let mut termination = Termination::IterationLimit;
        let mut iterations = 0;
        for it in 0..self.max_iter {
            let j = self.eval(true)?;
            if it == 0 {
                initial = j;
            }
            let mut max_step = 0.0f32;
            let mut finite = true;
            // The gradient on the physical openings: the models' (on the normalised inputs)
            // times the input scale, plus the rate term's.
            for i in 0..self.n {
                for k in 0..JOINTS {
                    let idx = i * INPUT_DIM + k;
                    self.g_u[idx] = self.g_u[idx] * scale[k] + self.g_rate[idx];
                }
            }
            if self.blocking == Blocking::Hold {
                // One parameter per joint: d J / d v = the sum over the steps it is held.
                for k in 0..JOINTS {
                    let s: f32 = (0..self.n).map(|i| self.g_u[i * INPUT_DIM + k]).sum();
                    for i in 0..self.n {
                        self.g_u[i * INPUT_DIM + k] = s;
                    }
                }
            }
            for i in 0..self.n {
                for k in 0..JOINTS {
                    let idx = i * INPUT_DIM + k;
                    let g = self.g_u[idx];
                    finite &= g.is_finite();
                    let old = self.u[idx];
                    let new = (old - eta[k] * g).clamp(self.lo[k], self.hi[k]);
                    max_step = max_step.max((new - old).abs());
                    self.u[idx] = new;
                }
            }
            if !finite {
                return Err(StepError::NonFinite { stage: "gradient" });
            }
            iterations = it + 1;
            if max_step <= self.tol {
                termination = Termination::Converged;
                break;
            }
        }
        let final_cost = self.eval(false)?;
        Ok((iterations, initial, final_cost, termination))
    }

    /// Phase 2 of a tick (see module docs). Requires a successful [`Self::prepare`].
    ///
    /// # Errors
    /// [`StepError::HistoryNotReady`] without a prepared tick; [`StepError::NonFinite`] or
    /// [`StepError::OutOfRange`] when the result cannot be commanded.
    pub fn solve(&mut self) -> Result<&Solution, StepError> {
        if !self.ready {
            let have = (self.hist.ticks - self.run_start).min(self.hist.cap as u64) as usize;
            return Err(StepError::HistoryNotReady {
                have,
                need: self.h + 1,
            });
        }
        self.ready = false;
        let cooldown_active = self
            .last_switch
            .is_some_and(|t| self.now_ns.saturating_sub(t) < self.cooldown_ns);
        let current = self.gear;
        let mut gear_costs = [None; 3];
        let warm = self.init_sequence();
        self.set_gear(current);
        let (mut iterations, mut initial, mut final_cost, mut termination) = self.gd()?;
        gear_costs[current.index()] = Some(final_cost);
        let mut chosen = current;
        if !cooldown_active {
            self.best_u.copy_from_slice(&self.u);
            self.best_pred.copy_from_slice(&self.pred);
            let stay = final_cost;
            let mut best = stay;
            for g in Gear::ALL {
                if g == current {
                    continue;
                }
                let result = match self.gear_search {
                    GearSearch::AfterGd => {
                        self.u.copy_from_slice(&self.best_u);
                        self.set_gear(g);
                        (iterations, initial, self.eval(false)?, termination)
                    }
                    GearSearch::PerGear => {
                        self.init_sequence();
                        self.set_gear(g);
                        self.gd()?
                    }
                };
                gear_costs[g.index()] = Some(result.2);
                if result.2 < best && result.2 < stay * (1.0 - self.margin) {
                    best = result.2;
                    chosen = g;
                    (iterations, initial, final_cost, termination) = result;
                    // AfterGd: best_u keeps the valves; only the engine column differs.
                    if self.gear_search == GearSearch::PerGear {
                        self.best_u.copy_from_slice(&self.u);
                    }
                    self.best_pred.copy_from_slice(&self.pred);
                }
            }
            self.u.copy_from_slice(&self.best_u);
            self.set_gear(chosen);
            self.pred.copy_from_slice(&self.best_pred);
        }
        let gear_changed = chosen != current;
        if gear_changed {
            self.gear = chosen;
            self.last_switch = Some(self.now_ns);
        }
        let command = self.command(chosen)?;
        self.prev_u.copy_from_slice(&self.u);
        self.prev_valid = true;
        let status = SolveStatus {
            iterations,
            initial_cost: initial,
            final_cost,
            termination,
            gear_costs,
            gear_changed,
            cooldown_active,
            warm_started: warm,
        };
        Ok(self.solution.insert(Solution { command, status }))
    }

    fn command(&self, gear: Gear) -> Result<Command, StepError> {
        let mut valves = [0.0f32; JOINTS];
        for (k, v) in valves.iter_mut().enumerate() {
            *v = match self.output {
                OutputRule::First => self.u[k],
                OutputRule::Mean => {
                    let s: f32 = (0..self.n).map(|i| self.u[i * INPUT_DIM + k]).sum();
                    // The mean of values inside the box is inside it; clamp away rounding.
                    (s / self.n as f32).clamp(self.lo[k], self.hi[k])
                }
            };
        }
        for (k, v) in valves.iter_mut().enumerate() {
            // Near the target the compensation fades (see `NmpcConfig::dead_band_rad`).
            let band = self.dead_band[k];
            let fade = if band > 0.0 {
                ((self.r_pos[k] - self.y_now[k]).abs() / band).min(1.0)
            } else {
                1.0
            };
            // Clamped again after the map: the round trip may overshoot a bound by an ulp.
            *v = opening_to_valve(*v, self.dead_zone[k] * fade)
                .clamp(self.valve_min[k], self.valve_max[k]);
        }
        let engine_rpm = self.gear_rpm[gear.index()];
        for (k, &v) in valves.iter().enumerate() {
            if !v.is_finite() {
                return Err(StepError::NonFinite { stage: "command" });
            }
            if !(self.valve_min[k]..=self.valve_max[k]).contains(&v) {
                return Err(StepError::OutOfRange {
                    index: k,
                    value: v,
                    min: self.valve_min[k],
                    max: self.valve_max[k],
                });
            }
        }
        Ok(Command {
            valves,
            engine_rpm,
            gear,
        })
    }

    /// Phase 3 of a tick: the online update of H (see [`OnlineModel::train`]).
    pub fn learn(&mut self) -> TrainStatus {
        self.online.train()
    }

    /// The online model's dense reference route ([`OnlineModel::set_dense_reference`]), the
    /// baseline of `nmpc-bench --baseline`.
    #[doc(hidden)]
    pub fn set_online_dense_reference(&mut self, on: bool) {
        self.online.set_dense_reference(on);
    }

    /// [`OnlineModel::set_sparse_w1_update`], for `nmpc-bench --sparse-w1`.
    #[doc(hidden)]
    pub fn set_online_sparse_w1_update(&mut self, on: bool) {
        self.online.set_sparse_w1_update(on);
    }

    /// [`Self::prepare`] then [`Self::solve`]; call [`Self::learn`] after sending the command.
    ///
    /// # Errors
    /// As [`Self::prepare`] and [`Self::solve`].
    pub fn step(&mut self, input: &TickInput<'_>) -> Result<&Solution, StepError> {
        self.prepare(input)?;
        self.solve()
    }

    /// Cost and gradient (w.r.t. the physical valve inputs, `3N` written time-major into
    /// `grad`) of an arbitrary valve sequence at `gear`, at the prepared tick. For gradient
    /// checks and diagnostics: it overwrites the buffers behind [`Self::sequence`] and
    /// [`Self::prediction`] (the returned [`Solution`] of the tick stays valid).
    ///
    /// # Errors
    /// Without a prepared tick, or for non-finite results.
    pub fn cost_gradient(
        &mut self,
        valves: &[f32],
        gear: Gear,
        grad: &mut [f32],
    ) -> Result<f32, StepError> {
        if !self.ready {
            return Err(StepError::HistoryNotReady {
                have: 0,
                need: self.h + 1,
            });
        }
        for i in 0..self.n {
            self.u[i * INPUT_DIM..i * INPUT_DIM + JOINTS]
                .copy_from_slice(&valves[i * JOINTS..(i + 1) * JOINTS]);
        }
        self.set_gear(gear);
        let j = self.eval(true)?;
        for i in 0..self.n {
            for k in 0..JOINTS {
                grad[i * JOINTS + k] = self.g_u[i * INPUT_DIM + k] * self.model.input_scale(k)
                    + self.g_rate[i * INPUT_DIM + k];
            }
        }
        Ok(j)
    }
}

fn check_finite(field: &'static str, v: &[f32]) -> Result<(), StepError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(StepError::NonFiniteInput { field, index }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests;
