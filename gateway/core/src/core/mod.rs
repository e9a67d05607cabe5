//! [`Gateway`]: the sans-I/O core. A plain state machine holding the estimator, the
//! supervisor, the control law, the task and collect logic and the mode; driven by timestamped
//! events and by [`Gateway::tick`] every control period. Both shells (real time, lockstep
//! simulation) drive this same object, so the demo, the tests, replay and the vcan runs
//! exercise one code path.
//!
//! Files: this one holds the state (grouped as settings, command, link and task state) and
//! its construction; `events.rs` the inputs below; `modes.rs` what each mode allows;
//! `tick.rs` one control period as a pipeline.
//!
//! # Events
//! - [`Gateway::handle_can`]: a received frame (with the kernel timestamp if the transport has
//!   one, on the same time scale as `now_ns`): decoded, plausibility-checked, fed to the
//!   estimator; a failed check latches its fault at once.
//! - [`Gateway::handle_bus_event`]: error-passive, bus-off, restarted… Bus-off latches; a
//!   restart only clears the bus-off *condition*, never the latch.
//! - [`Gateway::handle_link`]: a supervisory-link datagram: authenticated and replay-checked
//!   by `drivers::link`, dropped and counted otherwise.
//! - [`Gateway::request_mode`] / [`Gateway::set_goal`]: the local operator (task file, CLI);
//!   the same path the link's messages take.
//! - [`Gateway::tick`]: the control step; [`Gateway::after_send`] once its frames are out.
//!
//! # One tick
//! overrun check → estimate → supervisor checks (liveness, consistency, limits, link, valve
//! feedback, output/input mismatch) → pending mode requests → the mode's command (controller,
//! collect excitation or reset-to-start; the controller's result is timed and checked) →
//! output filter → frames: three valve commands and a TSC1 (or the safe state) → records →
//! telemetry. Any trip during the tick makes this same tick's frames the safe state.
//!
//! # Modes
//! `Idle` (armed, outputs safe) ↔ `Run` / `Collect` on request; any trip → `Faulted`;
//! only an operator reset leaves `Faulted`, into `ResetToStart`, which ends in `Idle` at the
//! start pose with every check passing. Never back into `Run` or `Collect` by itself.
//! `Stopped`: the operator's stop (outputs safe, no fault; moving again needs a request).
//! Faults restored from the previous run ([`GatewayOptions::restored_faults`]) start the core
//! in `Faulted` with them latched (logged as trips, value and limit null, at the first tick).
//!
//! No allocation after [`Gateway::new`] (tests/alloc_free.rs).

use drivers::busmap::BusMessage;
use drivers::engine::RollingCounter;
use drivers::link::{
    Direction, Goal, LinkKey, LinkMessage, LinkReceiver, LinkSender, ModeRequest, ReceiverLimits,
    SessionId, Telemetry,
};
use drivers::payload::PayloadCommand;
use drivers::{BusMap, CanFrame, DecodeError, Joint, LinkError};

use crate::clock::Clock;
use crate::collect::{CollectCommand, Collector};
use crate::config::{GatewayConfig, TaskConfig};
use crate::control::{ControlInput, ControlLaw, ControlOutput, ControlStep};
use crate::error::GatewayError;
use crate::estimator::{Estimate, Estimator};
use crate::outputs::{Datagram, Outputs};
use crate::record::{
    BusEvent, BusRecord, CanRecord, CommandRecord, CommandSource, LinkDrop, LinkEvent, LinkRecord,
    MAX_HORIZON, Mode, NmpcRecord, Record, ReferenceRecord, SafetyEvent, SafetyRecord, StateRecord,
    StepOutcome, TaskEvent, TaskRecord,
};
use crate::safety::reset::{ResetStatus, ResetToStart};
use crate::safety::{Fault, Latch, OutputFilter, Supervisor, Trip, ValveFeedback};
use crate::task::{TaskAction, TaskRunner, WaypointResult};
use crate::trajectory::Segment;
use drivers::units::MS;

mod events;
mod j1939;
mod modes;
mod tick;

pub use j1939::{GIT_COMMIT, PEERS, VERSION, dm1_of};

use events::DropLog;
pub use events::{DROP_RECORD_INTERVAL_NS, LinkOutcome};

/// How long a run or collect request waits for the devices to come alive before it is refused
/// (start-up: the request is made before the first frames arrive).
pub const REQUEST_WAIT_NS: u64 = 2_000_000_000;

/// Construction options that are not configuration.
pub struct GatewayOptions {
    /// The supervisory-link key (read from `[link] key_file` by the shell); `None` drops every
    /// datagram as `Disabled`.
    pub link_key: Option<LinkKey>,
    /// Session id of our telemetry (fresh and random at every start: it salts the session's
    /// key).
    pub link_session: drivers::link::SessionId,
    /// The PID baseline that tracks collect mode's closed-loop references; `None` runs the
    /// open-loop phases only.
    pub collect_pid: Option<Box<dyn ControlStep>>,
    /// Faults latched when the previous run ended, or `unclean_shutdown` / `state_file`
    /// ([`crate::persist::restore`]): non-empty, the core starts `Faulted` with them latched,
    /// and only an operator reset (→ reset-to-start) clears them.
    pub restored_faults: crate::safety::FaultSet,
}

impl core::fmt::Debug for GatewayOptions {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("GatewayOptions")
            .field("link_key", &self.link_key)
            .field("link_session", &self.link_session)
            .field("collect_pid", &self.collect_pid.is_some())
            .field("restored_faults", &self.restored_faults)
            .finish()
    }
}

impl Default for GatewayOptions {
    fn default() -> Self {
        Self {
            link_key: None,
            link_session: drivers::link::SessionId::from_bytes([1; 16]),
            collect_pid: None,
            restored_faults: crate::safety::FaultSet::EMPTY,
        }
    }
}

/// Counters, for telemetry and the summary at exit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Ticks run.
    pub ticks: u64,
    /// Late ticks (and ticks the shell reported missed).
    pub overruns: u64,
    /// Frames received.
    pub can_rx: u64,
    /// Frames for other nodes.
    pub can_rx_foreign: u64,
    /// Frames that matched a device but did not decode.
    pub can_rx_malformed: u64,
    /// Frames that failed a plausibility check.
    pub can_rx_rejected: u64,
    /// Frames on the gateway's command PGNs that carried its own source address: another node
    /// commanding in its name (each trips `foreign_commander`).
    pub can_rx_own_address: u64,
    /// Frames sent.
    pub can_tx: u64,
    /// Frames not sent because our address claim did not hold (before it held, or after it
    /// was lost): valve commands, TSC1, safe state, DM1, answers.
    pub can_tx_unclaimed: u64,
    /// Datagrams accepted.
    pub link_accepted: u64,
    /// Datagrams dropped, by [`LinkDrop`] (tag, replayed, stale, malformed, disabled, out of
    /// order).
    pub link_dropped: [u64; 6],
    /// Telemetry datagrams sealed.
    pub telemetry_sent: u64,
    /// Controller steps.
    pub controller_steps: u64,
    /// Controller steps whose command was dropped.
    pub controller_failures: u64,
    /// Faults latched.
    pub trips: u64,
    /// Bus events.
    pub bus_events: u64,
    /// Longest tick computation (ns, on the gateway's clock).
    pub tick_compute_ns_max: u64,
}

impl Counters {
    /// The counters as `(name, value)` rows: the log's `summary` metadata and the exit table.
    #[must_use]
    pub const fn rows(&self) -> [(&'static str, u64); 22] {
        let c = self;
        [
            ("ticks", c.ticks),
            ("overruns", c.overruns),
            ("can_rx", c.can_rx),
            ("can_rx_foreign", c.can_rx_foreign),
            ("can_rx_malformed", c.can_rx_malformed),
            ("can_rx_rejected", c.can_rx_rejected),
            ("can_rx_own_address", c.can_rx_own_address),
            ("can_tx", c.can_tx),
            ("can_tx_unclaimed", c.can_tx_unclaimed),
            ("link_accepted", c.link_accepted),
            ("link_dropped_tag", c.link_dropped[0]),
            ("link_dropped_replayed", c.link_dropped[1]),
            ("link_dropped_stale", c.link_dropped[2]),
            ("link_dropped_malformed", c.link_dropped[3]),
            ("link_dropped_disabled", c.link_dropped[4]),
            ("link_dropped_out_of_order", c.link_dropped[5]),
            ("telemetry_sent", c.telemetry_sent),
            ("controller_steps", c.controller_steps),
            ("controller_failures", c.controller_failures),
            ("trips", c.trips),
            ("bus_events", c.bus_events),
            ("tick_compute_us_max", c.tick_compute_ns_max / 1000),
        ]
    }

    /// Total link drops.
    #[must_use]
    pub fn link_drops(&self) -> u64 {
        self.link_dropped.iter().sum()
    }
}

/// The payload state as last commanded.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Payload {
    attached: bool,
    kg: f64,
}

/// Who asked for a mode: a station on the link (its session) or the local operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Origin {
    Link(SessionId),
    Local,
}

/// The configuration the core reads while running, copied once at construction.
#[derive(Debug, Clone)]
struct Settings {
    period_ns: u64,
    task: TaskConfig,
    machine: crate::config::MachineConfig,
    reset: crate::config::ResetConfig,
    /// `safety.controller_budget_ms`.
    budget_ns: u64,
    /// `safety.max_controller_failures`.
    max_failures: u32,
    /// `safety.command_max_age_ms`.
    cmd_max_age_ns: u64,
    /// `safety.tsc1_release_frames`.
    release_frames: u32,
    link_enabled: bool,
    telemetry_period_ns: u64,
    link_timeout_ns: u64,
    /// Most ticks in a row the law may be not ready before they count as failures: twice the
    /// history the law needs.
    max_not_ready: u32,
    /// Engine request while held not-ready: the controller's initial gear.
    not_ready_rpm: f64,
}

/// What the core last commanded and what the command path carries from tick to tick.
#[derive(Debug, Clone)]
struct CommandState {
    /// The valve commands of the last frames.
    u_sent: [f64; 3],
    /// The engine speed of the last TSC1 (`None`: released).
    engine_req: Option<f64>,
    /// `U_{t-1}` as sent: valves and engine (the measured speed while released).
    u_prev: [f64; 4],
    /// The last fresh command of the current mode. Cleared on every mode change, so a held
    /// command never crosses modes.
    last: Option<FreshCommand>,
    /// Controller steps in a row whose command was dropped.
    failures: u32,
    /// Ticks in a row the law was not ready (its history filling), held safely.
    not_ready: u32,
    /// The law stepped successfully: its learning phase runs once the frames are out
    /// ([`Gateway::after_send`], or at the next tick if the shell did not call it).
    learn_pending: bool,
    tsc1: RollingCounter,
    /// TSC1 release frames still to send after a command.
    release_left: u32,
    payload: Payload,
    pending_payload: Option<PayloadCommand>,
}

/// A fresh command of a moving mode, and when it was made.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FreshCommand {
    t_ns: u64,
    command: tick::Command,
}

/// The supervisory link: both directions, who supervises, drop records.
struct LinkState {
    rx: Option<LinkReceiver>,
    tx: Option<LinkSender>,
    /// The station supervising the current motion (while the link is enabled, every motion
    /// has one) and when it was last heard.
    commander: Option<(SessionId, u64)>,
    /// The newest heartbeat of the most recently heard sessions (as many as the receiver
    /// keeps replay windows for) and when it arrived.
    heartbeats: [Option<(SessionId, u64)>; drivers::link::SESSIONS],
    next_telemetry_ns: u64,
    /// The link timeout is recorded once per loss.
    timed_out: bool,
    drop_log: [DropLog; 6],
}

/// The operator's goal and its progress.
#[derive(Debug, Clone)]
struct TaskState {
    /// A goal waiting for a run request (or for the next tick in run mode).
    pending_goal: Option<Goal>,
    runner: Option<TaskRunner>,
    /// The reference without a goal: hold where run mode started.
    hold: Segment,
    /// Waypoint results of the current goal (capacity fixed at construction).
    results: Vec<WaypointResult>,
}

/// The run-mode control law with its output and the reference buffers it reads.
struct RunLaw {
    law: ControlLaw,
    out: ControlOutput,
    horizon: usize,
    /// R_Y, R_Ẏ over the horizon, `3N` each.
    r_y: Vec<f32>,
    r_yd: Vec<f32>,
}

impl RunLaw {
    fn as_step(&mut self) -> &mut dyn ControlStep {
        self.law.as_step()
    }

    /// Calls `f` with the law, what it sees this tick (estimate, `U_{t-1}`, the reference
    /// buffers) and its output buffer.
    fn with_input<R>(
        &mut self,
        now_ns: u64,
        e: &Estimate,
        u_prev: [f64; 4],
        f: impl FnOnce(&mut dyn ControlStep, &ControlInput<'_>, &mut ControlOutput) -> R,
    ) -> R {
        let input = ControlInput {
            now_ns,
            x: e.x(),
            u_prev,
            r_y: &self.r_y,
            r_yd: &self.r_yd,
        };
        f(self.law.as_step(), &input, &mut self.out)
    }
}

/// The sans-I/O gateway core. See the module docs.
pub struct Gateway {
    busmap: BusMap,
    clock: Clock,
    cfg: Settings,

    estimator: Estimator,
    supervisor: Supervisor,
    latch: Latch,
    filter: OutputFilter,
    law: RunLaw,
    collector: Collector,
    valve_fb: [Option<ValveFeedback>; 3],
    last_estimate: Estimate,

    mode: Mode,
    /// When the current mode was entered: a moving mode's first command may take up to
    /// `command_max_age_ms` from here.
    mode_since_ns: u64,
    /// A mode request, where it came from, and when.
    pending_mode: Option<(ModeRequest, Origin, u64)>,
    /// The pending mode request was made before the first tick.
    startup_request: bool,
    reset: Option<ResetToStart>,
    /// The faults the current reset cleared ([`Gateway::persistent_faults`]).
    reset_owed: crate::safety::FaultSet,
    /// Faults restored at construction, logged at the first tick.
    restored: crate::safety::FaultSet,
    /// The MCAP log stopped (the shell reports it; see [`Gateway::log_stopped`]).
    log_stop: Option<crate::logging::LogState>,
    /// A moving mode (run, collect, reset-to-start) has been entered since construction.
    moved: bool,
    /// Not armed because the machine stood outside the limits before it ever moved under
    /// this gateway (parked): [`Gateway::parked`].
    parked: bool,

    command: CommandState,
    link: LinkState,
    task: TaskState,
    j1939: j1939::J1939,
    counters: Counters,
}

impl core::fmt::Debug for Gateway {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Gateway")
            .field("mode", &self.mode)
            .field("faults", &self.latch.faults())
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl Gateway {
    /// Builds the core. `cfg` must be validated ([`GatewayConfig::load`] does).
    ///
    /// # Errors
    /// [`GatewayError::Config`] if the bus table is rejected or the law's horizon is not 1..=32.
    pub fn new(
        cfg: &GatewayConfig,
        law: ControlLaw,
        clock: Clock,
        opts: GatewayOptions,
    ) -> Result<Self, GatewayError> {
        let busmap =
            BusMap::new(cfg.bus).map_err(|e| crate::error::ConfigError::Table(e.to_string()))?;
        let j1939 = j1939::J1939::new(&cfg.bus)?;
        let mut law = law;
        let horizon = law.as_step().horizon();
        if !(1..=MAX_HORIZON).contains(&horizon) {
            return Err(GatewayError::Controller(format!(
                "horizon {horizon} outside 1..={MAX_HORIZON}"
            )));
        }
        let period_ns = cfg.period_ns();
        let history_len = cfg.controller.model.history_len;
        let limits = ReceiverLimits {
            max_age_ns: u64::from(cfg.link.max_age_ms) * MS,
            max_future_ns: u64::from(cfg.link.max_future_ms) * MS,
        };
        let (link_rx, link_tx) = match (&opts.link_key, cfg.link.enabled) {
            (Some(k), true) => (
                Some(LinkReceiver::new(
                    k,
                    cfg.link.suite,
                    Direction::StationToGateway,
                    limits,
                )),
                Some(LinkSender::new(
                    k,
                    cfg.link.suite,
                    Direction::GatewayToStation,
                    opts.link_session,
                )),
            ),
            _ => (None, None),
        };
        let estimator = Estimator::new(&cfg.sensors, &cfg.machine, &cfg.safety, &cfg.bus);
        let nan3 = [f64::NAN; 3];
        // Faults of the previous run (or its unclean end): latched from the start, so the
        // core comes up `Faulted` and only an operator reset clears them.
        let mut latch = Latch::default();
        for f in opts.restored_faults.iter() {
            latch.trip(0, Trip::new(f, f64::NAN, f64::NAN));
        }
        let mode = if opts.restored_faults.is_empty() {
            Mode::Idle
        } else {
            Mode::Faulted
        };
        Ok(Self {
            busmap,
            clock,
            cfg: Settings {
                period_ns,
                task: cfg.task.clone(),
                machine: cfg.machine.clone(),
                reset: cfg.safety.reset.clone(),
                budget_ns: (cfg.safety.controller_budget_ms * 1e6) as u64,
                max_failures: cfg.safety.max_controller_failures,
                cmd_max_age_ns: u64::from(cfg.safety.command_max_age_ms) * MS,
                release_frames: cfg.safety.tsc1_release_frames,
                link_enabled: cfg.link.enabled,
                telemetry_period_ns: u64::from(cfg.link.telemetry_period_ms) * MS,
                link_timeout_ns: u64::from(cfg.safety.link_timeout_ms) * MS,
                max_not_ready: 2 * (history_len as u32 + 1),
                not_ready_rpm: cfg.machine.gear_rpm(cfg.controller.gears.initial),
            },
            estimator,
            supervisor: Supervisor::new(cfg),
            latch,
            filter: OutputFilter::new(&cfg.safety, period_ns as f64 * 1e-9),
            law: RunLaw {
                law,
                out: ControlOutput::default(),
                horizon,
                r_y: vec![0.0; 3 * horizon],
                r_yd: vec![0.0; 3 * horizon],
            },
            collector: Collector::new(cfg, opts.collect_pid),
            valve_fb: [None; 3],
            last_estimate: Estimate {
                q: nan3,
                qd: nan3,
                qdd: nan3,
                valid: [false; 3],
            },
            mode,
            mode_since_ns: 0,
            pending_mode: None,
            startup_request: false,
            reset: None,
            reset_owed: crate::safety::FaultSet::EMPTY,
            restored: opts.restored_faults,
            log_stop: None,
            moved: false,
            parked: false,
            command: CommandState {
                u_sent: [0.0; 3],
                engine_req: None,
                u_prev: [0.0, 0.0, 0.0, f64::NAN],
                last: None,
                failures: 0,
                not_ready: 0,
                learn_pending: false,
                tsc1: RollingCounter::default(),
                release_left: 0,
                payload: Payload {
                    attached: false,
                    kg: 0.0,
                },
                pending_payload: None,
            },
            link: LinkState {
                rx: link_rx,
                tx: link_tx,
                commander: None,
                heartbeats: [None; drivers::link::SESSIONS],
                next_telemetry_ns: 0,
                timed_out: false,
                drop_log: [DropLog::default(); 6],
            },
            task: TaskState {
                pending_goal: None,
                runner: None,
                hold: Segment::hold(0, cfg.machine.start_pose_rad()),
                results: Vec::with_capacity(drivers::link::MAX_WAYPOINTS),
            },
            j1939,
            counters: Counters {
                trips: u64::from(opts.restored_faults.bits().count_ones()),
                ..Counters::default()
            },
        })
    }

    // ----- accessors -----

    /// Current mode.
    #[must_use]
    pub const fn mode(&self) -> Mode {
        self.mode
    }

    /// Latched faults.
    #[must_use]
    pub const fn faults(&self) -> crate::safety::FaultSet {
        self.latch.faults()
    }

    /// What a restart must come back with ([`crate::persist`]): the latched faults, and
    /// while reset-to-start is still under way, the faults the reset cleared (they are only
    /// paid off once the machine is back at the start pose and re-armed).
    #[must_use]
    pub fn persistent_faults(&self) -> crate::safety::FaultSet {
        if self.mode == Mode::ResetToStart {
            self.latch.faults().union(self.reset_owed)
        } else {
            self.latch.faults()
        }
    }

    /// The first trip since the last reset, with its time.
    #[must_use]
    pub const fn first_trip(&self) -> Option<(u64, Trip)> {
        self.latch.first()
    }

    /// Not armed because the machine was parked outside the limits: a joint-limit or
    /// workspace trip before anything moved under this gateway (a machine parked with the
    /// tool on the ground is outside the workspace). The fault is latched as any trip is (the
    /// safe state; only a reset-to-start re-arms); this only changes how it is shown: the
    /// `/safety` record `not_armed` comes before the trip, `gateway run` says "not armed:
    /// reset-to-start needed" with the command to type. Cleared by the reset.
    #[must_use]
    pub const fn parked(&self) -> bool {
        self.parked
    }

    /// Counters.
    #[must_use]
    pub const fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The latest estimate.
    #[must_use]
    pub const fn estimate(&self) -> &Estimate {
        &self.last_estimate
    }

    /// The valve commands in the last frames.
    #[must_use]
    pub const fn u_sent(&self) -> [f64; 3] {
        self.command.u_sent
    }

    /// The engine speed requested in the last TSC1 (`None`: released).
    #[must_use]
    pub const fn engine_request(&self) -> Option<f64> {
        self.command.engine_req
    }

    /// The control law's horizon N.
    #[must_use]
    pub const fn horizon(&self) -> usize {
        self.law.horizon
    }

    /// Waypoint results of the current goal.
    #[must_use]
    pub fn waypoint_results(&self) -> &[WaypointResult] {
        &self.task.results
    }

    /// The current goal finished (every waypoint done).
    #[must_use]
    pub fn task_done(&self) -> bool {
        self.task.runner.as_ref().is_some_and(TaskRunner::is_done)
    }

    /// The frame map.
    #[must_use]
    pub const fn bus_map(&self) -> &BusMap {
        &self.busmap
    }

    /// The clock.
    #[must_use]
    pub const fn clock(&self) -> &Clock {
        &self.clock
    }

    /// The safe-state frames (every section Block, TSC1 released) with the next TSC1
    /// counter: what a shell sends on shutdown. `None` while our address claim does not hold
    /// (not yet, or lost): nothing may be sent from an address that is not ours, not even the
    /// safe state; the valve drivers' command time-out blocks the sections then.
    pub fn safe_state_frames(&mut self) -> Option<[CanFrame; 4]> {
        if !self.address_claimed() {
            return None;
        }
        let c = self.command.tsc1.next_value();
        Some(self.busmap.safe_state(c))
    }

    // ----- events -----

    fn record_safety(&self, out: &mut Outputs, now_ns: u64, event: SafetyEvent) {
        out.push_record(Record::Safety(SafetyRecord {
            t_ns: now_ns,
            event,
            faults: self.latch.faults().bits(),
        }));
    }

    fn trip(&mut self, now_ns: u64, t: Trip, out: &mut Outputs) {
        // Outside the limits before anything moved: a parked machine, not a failure. Latched
        // all the same; only the presentation differs ([`Gateway::parked`]).
        let parked = !self.moved
            && !self.mode.is_moving()
            && matches!(t.fault, Fault::Workspace | Fault::JointLimit);
        if self.latch.trip(now_ns, t) {
            if parked {
                self.parked = true;
                self.record_safety(out, now_ns, SafetyEvent::NotArmed { fault: t.fault });
            }
            self.counters.trips += 1;
            self.record_safety(
                out,
                now_ns,
                SafetyEvent::Tripped {
                    fault: t.fault,
                    value: t.value,
                    limit: t.limit,
                },
            );
        }
        if self.mode != Mode::Faulted {
            self.set_mode(now_ns, Mode::Faulted, out);
        }
    }

    fn set_mode(&mut self, now_ns: u64, to: Mode, out: &mut Outputs) {
        let from = self.mode;
        if from == to {
            return;
        }
        self.mode = to;
        self.mode_since_ns = now_ns;
        self.moved |= to.is_moving();
        if to != Mode::ResetToStart {
            self.reset = None;
            self.reset_owed = crate::safety::FaultSet::EMPTY;
        }
        // Nothing of one mode survives into the next: a goal sent before a stop, an idle or a
        // reset does not run on the next `run`, and a held command is never resent in another
        // mode (issue 13 finding 10). A run request takes its goal before the change.
        self.task.pending_goal = None;
        self.command.last = None;
        self.command.not_ready = 0;
        if !to.is_moving() {
            self.link.commander = None;
        }
        self.record_safety(out, now_ns, SafetyEvent::ModeChanged { from, to });
    }
}
