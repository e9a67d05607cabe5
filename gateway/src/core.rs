//! [`Gateway`]: the sans-I/O core. A plain state machine holding the estimator, the
//! supervisor, the control law, the task and collect logic and the mode; driven by timestamped
//! events and by [`Gateway::tick`] every control period. Both shells (real time, lockstep
//! simulation) drive this same object, so the demo, the tests, replay and the vcan runs
//! exercise one code path.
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
//!
//! No allocation after [`Gateway::new`] (tests/alloc_free.rs).

use drivers::busmap::BusMessage;
use drivers::engine::RollingCounter;
use drivers::link::{
    Direction, Goal, LinkKey, LinkMessage, LinkReceiver, LinkSender, ModeRequest, ReceiverLimits,
    Telemetry,
};
use drivers::payload::PayloadCommand;
use drivers::{BusMap, CanFrame, DecodeError, Joint, LinkError};

use crate::clock::Clock;
use crate::collect::{CollectCommand, Collector};
use crate::config::{GatewayConfig, TaskConfig};
use crate::control::{ControlInput, ControlLaw, ControlOutput, ControlStep};
use crate::error::GatewayError;
use crate::estimator::{Estimate, Estimator, History};
use crate::outputs::{Datagram, Outputs};
use crate::record::{
    BusEvent, BusRecord, CanRecord, CommandRecord, CommandSource, LinkDrop, LinkEvent, LinkRecord,
    MAX_HORIZON, Mode, NmpcRecord, Record, ReferenceRecord, SafetyEvent, SafetyRecord, StateRecord,
    StepOutcome, TaskEvent, TaskRecord,
};
use crate::reference::Segment;
use crate::safety::reset::{ResetStatus, ResetToStart};
use crate::safety::{Fault, Latch, OutputFilter, Supervisor, Trip, ValveFeedback};
use crate::task::{TaskAction, TaskRunner, WaypointResult};

const MS: u64 = 1_000_000;

/// Construction options that are not configuration.
pub struct GatewayOptions {
    /// The supervisory-link key (read from `[link] key_file` by the shell); `None` drops every
    /// datagram as `Disabled`.
    pub link_key: Option<LinkKey>,
    /// Session id of our telemetry (fresh and random at every start: the AEAD nonce is
    /// session ‖ sequence).
    pub link_session: u32,
    /// The PID baseline that tracks collect mode's closed-loop references; `None` runs the
    /// open-loop phases only.
    pub collect_pid: Option<Box<dyn ControlStep>>,
}

impl core::fmt::Debug for GatewayOptions {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("GatewayOptions")
            .field("link_key", &self.link_key)
            .field("link_session", &self.link_session)
            .field("collect_pid", &self.collect_pid.is_some())
            .finish()
    }
}

impl Default for GatewayOptions {
    fn default() -> Self {
        Self {
            link_key: None,
            link_session: 1,
            collect_pid: None,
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
    /// Frames that carried the gateway's own source address (another master, or loopback).
    pub can_rx_own_address: u64,
    /// Frames sent.
    pub can_tx: u64,
    /// Datagrams accepted.
    pub link_accepted: u64,
    /// Datagrams dropped, by [`LinkDrop`] (tag, replayed, stale, malformed, disabled).
    pub link_dropped: [u64; 5],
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

/// Who asked for the current moving mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Origin {
    Link,
    Local,
}

/// The sans-I/O gateway core. See the module docs.
pub struct Gateway {
    busmap: BusMap,
    clock: Clock,
    period_ns: u64,
    task_cfg: TaskConfig,
    machine: crate::config::MachineConfig,
    reset_cfg: crate::config::ResetConfig,
    budget_ns: u64,
    max_failures: u32,
    cmd_max_age_ns: u64,
    release_frames: u32,
    link_enabled: bool,
    telemetry_period_ns: u64,

    estimator: Estimator,
    history: History,
    supervisor: Supervisor,
    latch: Latch,
    filter: OutputFilter,
    law: ControlLaw,
    law_out: ControlOutput,
    horizon: usize,
    r_y: Vec<f32>,
    r_yd: Vec<f32>,
    collector: Collector,

    mode: Mode,
    origin: Origin,
    pending_mode: Option<(ModeRequest, Origin)>,
    pending_goal: Option<Goal>,
    runner: Option<TaskRunner>,
    hold: Segment,
    reset: Option<ResetToStart>,
    results: Vec<WaypointResult>,

    u_sent: [f64; 3],
    engine_req: Option<f64>,
    u_prev: [f64; 4],
    last_cmd: Option<(u64, [f64; 3], f64)>,
    /// This tick's command is the held previous one.
    held: bool,
    failures: u32,
    tsc1: RollingCounter,
    release_left: u32,
    payload: Payload,
    pending_payload: Option<PayloadCommand>,
    valve_fb: [Option<ValveFeedback>; 3],
    last_estimate: Estimate,

    link_rx: Option<LinkReceiver>,
    link_tx: Option<LinkSender>,
    last_link_rx_ns: Option<u64>,
    next_telemetry_ns: u64,
    link_timed_out: bool,

    learn_pending: bool,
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

fn drop_reason(e: &LinkError) -> LinkDrop {
    match e {
        LinkError::Tag => LinkDrop::Tag,
        LinkError::Replayed(_) => LinkDrop::Replayed,
        LinkError::Stale { .. } | LinkError::Future { .. } | LinkError::OldSession(_) => {
            LinkDrop::Stale
        }
        _ => LinkDrop::Malformed,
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
        Ok(Self {
            busmap,
            clock,
            period_ns,
            task_cfg: cfg.task.clone(),
            machine: cfg.machine.clone(),
            reset_cfg: cfg.safety.reset.clone(),
            budget_ns: (cfg.safety.controller_budget_ms * 1e6) as u64,
            max_failures: cfg.safety.max_controller_failures,
            cmd_max_age_ns: u64::from(cfg.safety.command_max_age_ms) * MS,
            release_frames: cfg.safety.tsc1_release_frames,
            link_enabled: cfg.link.enabled,
            telemetry_period_ns: u64::from(cfg.link.telemetry_period_ms) * MS,
            estimator,
            history: History::new(history_len),
            supervisor: Supervisor::new(cfg),
            latch: Latch::default(),
            filter: OutputFilter::new(&cfg.safety, period_ns as f64 * 1e-9),
            law,
            law_out: ControlOutput::default(),
            horizon,
            r_y: vec![0.0; 3 * horizon],
            r_yd: vec![0.0; 3 * horizon],
            collector: Collector::new(cfg, opts.collect_pid),
            mode: Mode::Idle,
            origin: Origin::Local,
            pending_mode: None,
            pending_goal: None,
            runner: None,
            hold: Segment::hold(0, cfg.machine.start_pose_rad()),
            reset: None,
            results: Vec::with_capacity(drivers::link::MAX_WAYPOINTS),
            u_sent: [0.0; 3],
            engine_req: None,
            u_prev: [0.0, 0.0, 0.0, f64::NAN],
            last_cmd: None,
            held: false,
            failures: 0,
            tsc1: RollingCounter::default(),
            release_left: 0,
            payload: Payload {
                attached: false,
                kg: 0.0,
            },
            pending_payload: None,
            valve_fb: [None; 3],
            last_estimate: Estimate {
                q: nan3,
                qd: nan3,
                qdd: nan3,
                valid: [false; 3],
            },
            link_rx,
            link_tx,
            last_link_rx_ns: None,
            next_telemetry_ns: 0,
            link_timed_out: false,
            learn_pending: false,
            counters: Counters::default(),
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

    /// The first trip since the last reset, with its time.
    #[must_use]
    pub const fn first_trip(&self) -> Option<(u64, Trip)> {
        self.latch.first()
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
        self.u_sent
    }

    /// The engine speed requested in the last TSC1 (`None`: released).
    #[must_use]
    pub const fn engine_request(&self) -> Option<f64> {
        self.engine_req
    }

    /// The control law's horizon N.
    #[must_use]
    pub const fn horizon(&self) -> usize {
        self.horizon
    }

    /// The model history.
    #[must_use]
    pub const fn history(&self) -> &History {
        &self.history
    }

    /// Waypoint results of the current goal.
    #[must_use]
    pub fn waypoint_results(&self) -> &[WaypointResult] {
        &self.results
    }

    /// The current goal finished (every waypoint done).
    #[must_use]
    pub fn task_done(&self) -> bool {
        self.runner.as_ref().is_some_and(TaskRunner::is_done)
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
    /// counter: what a shell sends on shutdown.
    pub fn safe_state_frames(&mut self) -> [CanFrame; 4] {
        let c = self.tsc1.next_value();
        self.busmap.safe_state(c)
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
        if self.latch.trip(now_ns, t) {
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
        if to != Mode::ResetToStart {
            self.reset = None;
        }
        self.record_safety(out, now_ns, SafetyEvent::ModeChanged { from, to });
    }

    /// A received CAN frame. `kernel_ts_ns` must be on the same scale as `now_ns` (the shell
    /// converts the kernel's clock).
    pub fn handle_can(
        &mut self,
        now_ns: u64,
        bus: u8,
        frame: &CanFrame,
        kernel_ts_ns: Option<u64>,
        out: &mut Outputs,
    ) {
        self.counters.can_rx += 1;
        out.push_record(Record::CanRx(CanRecord {
            t_ns: now_ns,
            kernel_ts_ns,
            bus,
            frame: *frame,
        }));
        let msg = match self.busmap.classify(frame) {
            Ok(m) => m,
            Err(DecodeError::NotExtended(_)) => {
                self.counters.can_rx_foreign += 1;
                return;
            }
            Err(_) => {
                self.counters.can_rx_malformed += 1;
                return;
            }
        };
        let verdict = match msg {
            BusMessage::Slope { sensor, reading } => {
                self.estimator
                    .on_slope(sensor, now_ns, kernel_ts_ns, &reading)
            }
            BusMessage::Swing(r) => self.estimator.on_swing(now_ns, kernel_ts_ns, &r),
            BusMessage::Eec1(e) => {
                self.estimator.on_engine(now_ns, e.engine_speed_rpm);
                Ok(())
            }
            BusMessage::EstimatedFlow { joint, flow } => {
                let signed = flow.flow_hr_percent.value().map_or_else(
                    || {
                        let ext = flow.extend_percent.value().unwrap_or(0.0);
                        let ret = flow.retract_percent.value().unwrap_or(0.0);
                        (ext - ret) / 100.0
                    },
                    |p| p / 100.0,
                );
                self.valve_fb[joint.index()] = Some(ValveFeedback {
                    t_ns: now_ns,
                    flow: signed,
                    error: flow.state == drivers::valve::ValveState::Error,
                });
                Ok(())
            }
            BusMessage::ValveCommand { .. } | BusMessage::Tsc1(_) | BusMessage::Payload(_) => {
                // Our own address on the bus: another master, or our frames looped back.
                self.counters.can_rx_own_address += 1;
                Ok(())
            }
            BusMessage::Foreign(_) => {
                self.counters.can_rx_foreign += 1;
                Ok(())
            }
        };
        if let Err(f) = verdict {
            self.counters.can_rx_rejected += 1;
            self.trip(now_ns, Trip::new(f.fault, f.value, f.limit), out);
        }
    }

    /// A bus event from the transport.
    pub fn handle_bus_event(&mut self, now_ns: u64, bus: u8, event: BusEvent, out: &mut Outputs) {
        self.counters.bus_events += 1;
        out.push_record(Record::Bus(BusRecord {
            t_ns: now_ns,
            bus,
            event,
        }));
        match event {
            BusEvent::BusOff => {
                if let Some(t) = self.supervisor.bus_state(true) {
                    self.trip(now_ns, t, out);
                }
            }
            BusEvent::Restarted | BusEvent::ErrorActive => {
                // The bus is usable again; the latch stays until the operator resets.
                let _ = self.supervisor.bus_state(false);
            }
            BusEvent::ErrorWarning
            | BusEvent::ErrorPassive
            | BusEvent::RxOverflow
            | BusEvent::TxFailed => {}
        }
    }

    /// The shell's interval fell behind by `missed` ticks.
    pub fn handle_missed_ticks(&mut self, now_ns: u64, missed: u32, out: &mut Outputs) {
        self.counters.overruns += u64::from(missed);
        if let Some(t) = self.supervisor.missed_ticks(missed) {
            self.trip(now_ns, t, out);
        }
    }

    /// A supervisory-link datagram (decrypted in place when the suite encrypts).
    pub fn handle_link(&mut self, now_ns: u64, datagram: &mut [u8], out: &mut Outputs) {
        let len = u16::try_from(datagram.len()).unwrap_or(u16::MAX);
        let unix_ns = self.clock.unix_ns(now_ns);
        let Some(rx) = self.link_rx.as_mut() else {
            self.counters.link_dropped[LinkDrop::Disabled as usize] += 1;
            out.push_record(Record::Link(LinkRecord {
                t_ns: now_ns,
                event: LinkEvent::Dropped {
                    reason: LinkDrop::Disabled,
                    len,
                },
            }));
            return;
        };
        match rx.open(datagram, unix_ns) {
            Ok(r) => {
                self.counters.link_accepted += 1;
                self.last_link_rx_ns = Some(now_ns);
                self.link_timed_out = false;
                out.push_record(Record::Link(LinkRecord {
                    t_ns: now_ns,
                    event: LinkEvent::Accepted {
                        kind: r.msg.kind(),
                        seq: r.seq,
                        session: r.session,
                        age_ns: unix_ns as i64 - r.t_send_ns as i64,
                    },
                }));
                match r.msg {
                    LinkMessage::Goal(g) => self.goal(now_ns, g),
                    LinkMessage::Mode(m) => self.pending_mode = Some((m, Origin::Link)),
                    LinkMessage::Heartbeat { .. } | LinkMessage::Telemetry(_) => {}
                }
            }
            Err(e) => {
                let reason = drop_reason(&e);
                self.counters.link_dropped[reason as usize] += 1;
                out.push_record(Record::Link(LinkRecord {
                    t_ns: now_ns,
                    event: LinkEvent::Dropped { reason, len },
                }));
                if let Some(t) = self.supervisor.link_reject(now_ns) {
                    self.trip(now_ns, t, out);
                }
            }
        }
    }

    /// A mode request from the local operator (CLI, task file). Applied at the next tick.
    pub fn request_mode(&mut self, _now_ns: u64, request: ModeRequest) {
        self.pending_mode = Some((request, Origin::Local));
    }

    /// A goal from the local operator. In `Run` it replaces the current goal at the next tick;
    /// otherwise it waits for a run request.
    pub fn set_goal(&mut self, now_ns: u64, goal: Goal) {
        self.goal(now_ns, goal);
    }

    fn goal(&mut self, _now_ns: u64, goal: Goal) {
        self.pending_goal = Some(goal);
    }

    // ----- the tick -----

    fn motion_allowed(&self, now_ns: u64) -> bool {
        self.supervisor
            .all_alive(now_ns, &self.estimator, self.valve_times())
            && self.last_estimate.all_valid()
    }

    fn valve_times(&self) -> [Option<u64>; 3] {
        [
            self.valve_fb[0].map(|f| f.t_ns),
            self.valve_fb[1].map(|f| f.t_ns),
            self.valve_fb[2].map(|f| f.t_ns),
        ]
    }

    /// Starts `goal`, unless its path leaves the hard limits: a goal is refused up front
    /// rather than driven into a trip. `false` when refused (the machine then holds).
    fn start_goal(&mut self, now_ns: u64, goal: Goal, out: &mut Outputs) -> bool {
        let from = if self.last_estimate.all_valid() {
            self.last_estimate.q
        } else {
            self.hold.target()
        };
        if !crate::task::path_inside(&goal, from, self.supervisor.limits()) {
            self.runner = None;
            self.hold = Segment::hold(now_ns, from);
            self.refuse(now_ns, Mode::Run, out);
            return false;
        }
        self.runner = Some(TaskRunner::new(&self.task_cfg, goal, now_ns, from));
        self.results.clear();
        self.law.as_step().start_task();
        true
    }

    fn refuse(&self, now_ns: u64, requested: Mode, out: &mut Outputs) {
        self.record_safety(
            out,
            now_ns,
            SafetyEvent::RequestRefused {
                requested,
                current: self.mode,
            },
        );
    }

    fn apply_requests(&mut self, now_ns: u64, out: &mut Outputs) {
        if let Some(goal) = self.pending_goal.take() {
            if self.mode == Mode::Run {
                self.start_goal(now_ns, goal, out);
            } else {
                // Kept until a run request starts it.
                self.pending_goal = Some(goal);
            }
        }
        let Some((req, origin)) = self.pending_mode.take() else {
            return;
        };
        let moving_ok = self.motion_allowed(now_ns);
        match (req, self.mode) {
            (ModeRequest::Reset, _) => {
                self.record_safety(out, now_ns, SafetyEvent::ResetRequested);
                if let Some(blocking) = self.reset_blocker(now_ns) {
                    self.record_safety(out, now_ns, SafetyEvent::ResetRejected { blocking });
                    return;
                }
                self.latch.clear();
                self.supervisor.reset();
                self.failures = 0;
                self.runner = None;
                let x = self.supervisor.limits().excess(self.last_estimate.q);
                self.reset = Some(ResetToStart::new(&self.reset_cfg, &self.machine, now_ns, x));
                self.origin = origin;
                self.set_mode(now_ns, Mode::ResetToStart, out);
            }
            (_, Mode::Faulted) => self.refuse(now_ns, requested_mode(req), out),
            (ModeRequest::Stop, _) => {
                self.runner = None;
                self.set_mode(now_ns, Mode::Stopped, out);
            }
            (ModeRequest::Idle, _) => {
                self.runner = None;
                self.set_mode(now_ns, Mode::Idle, out);
            }
            (ModeRequest::Run | ModeRequest::Collect, Mode::ResetToStart) => {
                self.refuse(now_ns, requested_mode(req), out)
            }
            (ModeRequest::Run | ModeRequest::Collect, _) if !moving_ok => {
                self.refuse(now_ns, requested_mode(req), out)
            }
            (ModeRequest::Run, _) => {
                self.origin = origin;
                self.hold = Segment::hold(now_ns, self.last_estimate.q);
                self.set_mode(now_ns, Mode::Run, out);
                match self.pending_goal.take() {
                    Some(g) => {
                        self.start_goal(now_ns, g, out);
                    }
                    None => {
                        self.runner = None;
                        self.law.as_step().start_task();
                    }
                }
            }
            (ModeRequest::Collect, _) => {
                self.origin = origin;
                self.runner = None;
                self.collector.start(now_ns);
                self.set_mode(now_ns, Mode::Collect, out);
            }
        }
    }

    /// A condition that makes a reset pointless (nothing could be driven safely).
    fn reset_blocker(&self, now_ns: u64) -> Option<Fault> {
        if self.supervisor.bus_off() {
            return Some(Fault::BusOff);
        }
        let s = self.estimator.last_sample_ns();
        let to = |f| match f {
            Fault::SwingSensorTimeout => 0,
            Fault::BoomSensorTimeout => 1,
            _ => 2,
        };
        for f in [
            Fault::SwingSensorTimeout,
            Fault::BoomSensorTimeout,
            Fault::ArmSensorTimeout,
        ] {
            if !self.last_estimate.valid[to(f)] || s[to(f)].is_none() {
                return Some(f);
            }
        }
        if let Some(t) = self
            .supervisor
            .liveness(now_ns, &self.estimator, self.valve_times())
        {
            return Some(t.fault);
        }
        if !self
            .supervisor
            .all_alive(now_ns, &self.estimator, self.valve_times())
        {
            return Some(if self.estimator.engine_time_ns().is_none() {
                Fault::EngineTimeout
            } else {
                Fault::ValveFeedbackTimeout
            });
        }
        None
    }

    fn checks(&mut self, now_ns: u64, out: &mut Outputs) {
        let e = self.last_estimate;
        let vt = self.valve_times();
        if let Some(t) = self.supervisor.liveness(now_ns, &self.estimator, vt) {
            self.trip(now_ns, t, out);
        }
        if let Some(t) = self.supervisor.consistency(&self.estimator, &e) {
            self.trip(now_ns, t, out);
        }
        // During reset-to-start the pose may still be outside: the reset controller's
        // "excess must not grow" rule replaces the geometric trip (see `reset_step`).
        if self.mode != Mode::ResetToStart
            && let Some(t) = self.supervisor.geometry(&e)
        {
            self.trip(now_ns, t, out);
        }
        let u = self.u_sent;
        if let Some(t) = self.supervisor.response(now_ns, &e, u) {
            self.trip(now_ns, t, out);
        }
        let fb = self.valve_fb;
        if let Some(t) = self.supervisor.valve_feedback(now_ns, &fb, u) {
            self.trip(now_ns, t, out);
        }
        let link_in_charge = self.link_enabled
            && matches!(self.mode, Mode::Run | Mode::Collect | Mode::ResetToStart)
            && self.origin == Origin::Link;
        if link_in_charge && let Some(t) = self.supervisor.link(now_ns, self.last_link_rx_ns) {
            if !self.link_timed_out {
                self.link_timed_out = true;
                out.push_record(Record::Link(LinkRecord {
                    t_ns: now_ns,
                    event: LinkEvent::Timeout,
                }));
            }
            self.trip(now_ns, t, out);
        }
    }

    /// The run-mode controller step, checked. `Some((u, rpm))` when its command may be used.
    fn controller_step(&mut self, now_ns: u64, out: &mut Outputs) -> Option<([f64; 3], f64)> {
        let seg = self.runner.as_ref().map_or(self.hold, |r| *r.segment());
        seg.horizon(now_ns, self.period_ns, &mut self.r_y, &mut self.r_yd);
        let input = ControlInput {
            now_ns,
            x: self.last_estimate.x(),
            u_prev: self.u_prev,
            history: self.history.as_slice(),
            r_y: &self.r_y,
            r_yd: &self.r_yd,
        };
        let t0 = self.clock.now_ns();
        let res = self.law.as_step().step(&input, &mut self.law_out);
        let solve_ns = self.clock.now_ns().saturating_sub(t0);
        self.counters.controller_steps += 1;
        let o = &self.law_out;
        let outcome = match res {
            Err(_) => StepOutcome::Error,
            Ok(()) if !(o.u.iter().all(|v| v.is_finite()) && o.engine_rpm.is_finite()) => {
                StepOutcome::NonFinite
            }
            Ok(())
                if !(o.u.iter().all(|v| (-1.0..=1.0).contains(v))
                    && self.is_gear(o.engine_rpm)) =>
            {
                StepOutcome::OutOfRange
            }
            Ok(()) if solve_ns > self.budget_ns => StepOutcome::OverBudget,
            Ok(()) if o.converged => StepOutcome::Converged,
            Ok(()) => StepOutcome::IterationLimit,
        };
        let mut prediction = [0.0f32; 3 * MAX_HORIZON];
        let h = usize::from(o.horizon).min(MAX_HORIZON);
        prediction[..3 * h].copy_from_slice(&o.prediction[..3 * h]);
        out.push_record(Record::Nmpc(NmpcRecord {
            t_ns: now_ns,
            outcome,
            iterations: o.iterations,
            cost: o.cost,
            solve_ns,
            horizon: h as u8,
            prediction,
        }));
        if matches!(
            outcome,
            StepOutcome::Converged | StepOutcome::IterationLimit
        ) {
            self.failures = 0;
            self.learn_pending = true;
            Some((o.u, o.engine_rpm))
        } else {
            self.counters.controller_failures += 1;
            self.failures += 1;
            if self.failures >= self.max_failures {
                self.trip(
                    now_ns,
                    Trip::new(
                        Fault::ControllerFault,
                        f64::from(self.failures),
                        f64::from(self.max_failures),
                    ),
                    out,
                );
            }
            None
        }
    }

    fn is_gear(&self, rpm: f64) -> bool {
        self.machine
            .gears_rpm
            .iter()
            .any(|g| (g - rpm).abs() <= 1.0)
    }

    /// The command of a moving mode: fresh `(u, rpm, source, raw)`, or the held one while fresh.
    fn moving_command(
        &mut self,
        now_ns: u64,
        out: &mut Outputs,
    ) -> Option<([f64; 3], f64, CommandSource)> {
        let fresh = match self.mode {
            Mode::Run => self
                .controller_step(now_ns, out)
                .map(|(u, r)| (u, r, CommandSource::Controller)),
            Mode::Collect => {
                let e = self.last_estimate;
                let cmd = self
                    .collector
                    .tick(now_ns, &e, &self.u_prev, self.history.as_slice());
                match cmd {
                    CollectCommand::Excite {
                        u,
                        rpm,
                        closed_loop,
                    } => Some((
                        u,
                        rpm,
                        if closed_loop {
                            CommandSource::CollectClosedLoop
                        } else {
                            CommandSource::CollectOpenLoop
                        },
                    )),
                    CollectCommand::Halted {
                        fault,
                        value,
                        u,
                        rpm,
                    } => {
                        self.record_safety(
                            out,
                            now_ns,
                            SafetyEvent::CollectHalted { fault, value },
                        );
                        // "Halts at once": this tick blocks, bypassing the rate limit.
                        self.u_sent = [0.0; 3];
                        Some((u, rpm, CommandSource::Reset))
                    }
                    CollectCommand::Returning { u, rpm } => Some((u, rpm, CommandSource::Reset)),
                    CollectCommand::Resumed { u, rpm } => {
                        self.record_safety(out, now_ns, SafetyEvent::CollectResumed);
                        Some((u, rpm, CommandSource::CollectOpenLoop))
                    }
                    CollectCommand::Failed(t) => {
                        self.trip(now_ns, t, out);
                        None
                    }
                }
            }
            Mode::ResetToStart => self.reset_step(now_ns, out),
            _ => None,
        };
        if let Some((u, rpm, src)) = fresh {
            self.last_cmd = Some((now_ns, u, rpm));
            return Some((u, rpm, src));
        }
        if self.mode == Mode::Faulted
            || !matches!(self.mode, Mode::Run | Mode::Collect | Mode::ResetToStart)
        {
            return None;
        }
        // Command freshness: hold the last good command while it is young enough.
        match self.last_cmd {
            Some((t, u, rpm)) if now_ns.saturating_sub(t) <= self.cmd_max_age_ns => {
                self.held = true;
                Some((u, rpm, CommandSource::Controller))
            }
            last => {
                let age = last.map_or(f64::INFINITY, |(t, _, _)| {
                    now_ns.saturating_sub(t) as f64 * 1e-6
                });
                self.trip(
                    now_ns,
                    Trip::new(Fault::CommandStale, age, self.cmd_max_age_ns as f64 * 1e-6),
                    out,
                );
                None
            }
        }
    }

    fn reset_step(
        &mut self,
        now_ns: u64,
        out: &mut Outputs,
    ) -> Option<([f64; 3], f64, CommandSource)> {
        let e = self.last_estimate;
        let limits = *self.supervisor.limits();
        let rpm = self.machine.gear_rpm(self.reset_cfg.gear);
        let r = self.reset.as_mut()?;
        let best = r.best_excess();
        let (u, x) = r.command(now_ns, &e, &limits);
        // The one geometric rule while resetting: the violation must not grow.
        let grow_rad = self.reset_cfg.max_violation_growth_deg.to_radians();
        let grow_m = self.reset_cfg.max_violation_growth_m;
        if x.joint_rad > best.joint_rad + grow_rad || x.workspace_m > best.workspace_m + grow_m {
            let (fault, v, l) = if x.joint_rad > best.joint_rad + grow_rad {
                (Fault::JointLimit, x.joint_rad, best.joint_rad)
            } else {
                (Fault::Workspace, x.workspace_m, best.workspace_m)
            };
            self.trip(now_ns, Trip::new(fault, v, l), out);
            return None;
        }
        match r.status(now_ns, &e, x) {
            ResetStatus::Driving => Some((u, rpm, CommandSource::Reset)),
            ResetStatus::Arrived => {
                self.record_safety(out, now_ns, SafetyEvent::ReArmed);
                self.set_mode(now_ns, Mode::Idle, out);
                None
            }
            ResetStatus::TimedOut => {
                let t = Trip::new(
                    Fault::ResetTimeout,
                    (now_ns as f64) * 1e-9,
                    self.reset_cfg.timeout_s,
                );
                self.trip(now_ns, t, out);
                None
            }
        }
    }

    fn send(&mut self, out: &mut Outputs, now_ns: u64, frame: CanFrame) {
        if out.push_frame(0, frame) {
            self.counters.can_tx += 1;
            out.push_record(Record::CanTx(CanRecord {
                t_ns: now_ns,
                kernel_ts_ns: None,
                bus: 0,
                frame,
            }));
        }
    }

    fn emit_frames(&mut self, now_ns: u64, cmd: Option<([f64; 3], f64)>, out: &mut Outputs) {
        match cmd {
            Some((u, rpm)) => {
                for j in Joint::ALL {
                    let f = self.busmap.encode_u(j, u[j.index()]);
                    self.send(out, now_ns, f);
                }
                let c = self.tsc1.next_value();
                let f = self.busmap.encode_speed_request(rpm, c);
                self.send(out, now_ns, f);
                self.release_left = self.release_frames;
                self.engine_req = Some(rpm);
            }
            None => {
                let c = self.tsc1.next_value();
                let safe = self.busmap.safe_state(c);
                for f in &safe[..3] {
                    self.send(out, now_ns, *f);
                }
                // TSC1 released `tsc1_release_frames` times, then no TSC1 at all: the engine
                // falls back on its own governor.
                if self.release_left > 0 || self.engine_req.is_some() {
                    if self.engine_req.is_some() {
                        self.release_left = self.release_frames;
                    }
                    self.send(out, now_ns, safe[3]);
                    self.release_left = self.release_left.saturating_sub(1);
                }
                self.engine_req = None;
            }
        }
        if let Some(p) = self.pending_payload.take() {
            let f = self.busmap.encode_payload(&p);
            self.send(out, now_ns, f);
        }
    }

    fn task_update(&mut self, now_ns: u64, out: &mut Outputs) {
        let e = self.last_estimate;
        let Some(r) = self.runner.as_mut() else {
            return;
        };
        let goal_id = r.goal_id();
        let was_done = r.is_done();
        let (action, result) = r.update(now_ns, e.q, e.qd);
        let done = r.is_done();
        if let Some(res) = result {
            if self.results.len() < self.results.capacity() {
                self.results.push(res);
            }
            let event = if res.reached {
                TaskEvent::WaypointReached {
                    index: res.index,
                    final_error_rad: res.final_error_rad,
                    settle_s: res.settle_s,
                }
            } else {
                TaskEvent::WaypointTimeout {
                    index: res.index,
                    error_rad: res.final_error_rad,
                }
            };
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event,
            }));
        }
        if let TaskAction::Payload { attach } = action {
            let ramp_ms = u16::try_from(self.task_cfg.payload_ramp_ms).unwrap_or(u16::MAX);
            let kg = if attach {
                self.task_cfg.payload_kg
            } else {
                0.0
            };
            self.pending_payload = Some(if attach {
                PayloadCommand::Attach {
                    mass_kg: kg
                        .round()
                        .clamp(0.0, f64::from(drivers::payload::MAX_MASS_KG))
                        as u16,
                    ramp_ms,
                }
            } else {
                PayloadCommand::Release { ramp_ms }
            });
            self.payload = Payload {
                attached: attach,
                kg,
            };
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event: TaskEvent::Payload {
                    attached: attach,
                    mass_kg: kg,
                },
            }));
        }
        if done && !was_done {
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event: TaskEvent::Completed { goal_id },
            }));
        }
    }

    /// One control step at `now_ns`. Appends the frames to send, the telemetry datagram when
    /// due and the tick's records to `out`.
    pub fn tick(&mut self, now_ns: u64, out: &mut Outputs) {
        let t_start = self.clock.now_ns();
        if self.learn_pending {
            // The shell did not call `after_send`: learn now, before this tick's step.
            self.after_send();
        }
        self.counters.ticks += 1;
        if let Some(t) = self.supervisor.tick_started(now_ns) {
            self.trip(now_ns, t, out);
        }
        self.counters.overruns = self.supervisor.overruns();
        self.last_estimate = self.estimator.estimate(now_ns);
        self.checks(now_ns, out);
        self.apply_requests(now_ns, out);
        if self.mode == Mode::Run {
            self.task_update(now_ns, out);
        }

        self.held = false;
        let moving = self.moving_command(now_ns, out);
        let raw = match moving {
            Some((u, _, _)) if !self.held => u,
            _ => [f64::NAN; 3],
        };
        let (cmd, limited, source) = match (moving, self.mode) {
            (Some((u, rpm, src)), Mode::Run | Mode::Collect | Mode::ResetToStart) => {
                let (f, limited) = self.filter.apply(u, self.u_sent);
                (Some((f, rpm)), limited, src)
            }
            _ => (None, false, CommandSource::Safe),
        };
        if cmd.is_none() {
            // Not commanding: keep the law's history continuous.
            let input = ControlInput {
                now_ns,
                x: self.last_estimate.x(),
                u_prev: self.u_prev,
                history: self.history.as_slice(),
                r_y: &self.r_y,
                r_yd: &self.r_yd,
            };
            let _ = self.law.as_step().observe(&input);
        }
        self.emit_frames(now_ns, cmd, out);
        self.u_sent = cmd.map_or([0.0; 3], |c| c.0);
        let u_now = [
            self.u_sent[0],
            self.u_sent[1],
            self.u_sent[2],
            self.engine_req.unwrap_or(self.estimator.engine_rpm()),
        ];

        let x = self.last_estimate.x();
        let pose = self
            .supervisor
            .limits()
            .workspace
            .kinematics()
            .forward(self.last_estimate.q);
        out.push_record(Record::State(StateRecord {
            t_ns: now_ns,
            mode: self.mode,
            x,
            valid: self.last_estimate.valid,
            u_prev: self.u_prev,
            engine_rpm_measured: self.estimator.engine_rpm(),
            grapple_pin_m: pose.grapple_pin,
            payload_attached: self.payload.attached,
            payload_kg: self.payload.kg,
            faults: self.latch.faults().bits(),
        }));
        if matches!(self.mode, Mode::Run) {
            let seg = self.runner.as_ref().map_or(self.hold, |r| *r.segment());
            let (p, v) = seg.sample(now_ns + self.period_ns);
            out.push_record(Record::Reference(ReferenceRecord {
                t_ns: now_ns,
                r_y: p,
                r_yd: v,
                target: seg.target(),
                goal_id: self.runner.as_ref().map_or(0, TaskRunner::goal_id),
                waypoint: self.runner.as_ref().map_or(0, |r| r.index() as u8),
            }));
        } else if let Some((p, v, target)) = self
            .collector
            .reference(now_ns + self.period_ns)
            .filter(|_| self.mode == Mode::Collect)
        {
            out.push_record(Record::Reference(ReferenceRecord {
                t_ns: now_ns,
                r_y: p,
                r_yd: v,
                target,
                goal_id: 0,
                waypoint: 0,
            }));
        }
        out.push_record(Record::Command(CommandRecord {
            t_ns: now_ns,
            source,
            u_raw: raw,
            u: [
                u_now[0],
                u_now[1],
                u_now[2],
                self.engine_req.unwrap_or(f64::NAN),
            ],
            safe: cmd.is_none(),
            limited,
        }));
        // History cell for the next tick pairs X_{t+1} with this U_t; this tick's cell is
        // [X_t, U_{t-1}].
        if self.last_estimate.all_valid()
            && u_now.iter().all(|v| v.is_finite())
            && self.u_prev.iter().all(|v| v.is_finite())
        {
            self.history.push(&x, &self.u_prev);
        } else {
            self.history.clear();
        }
        self.u_prev = u_now;
        self.telemetry(now_ns, out);

        let compute = self.clock.now_ns().saturating_sub(t_start);
        self.counters.tick_compute_ns_max = self.counters.tick_compute_ns_max.max(compute);
        if let Some(t) = self.supervisor.tick_finished(compute) {
            self.trip(now_ns, t, out);
            // The frames of this tick are already out: command the safe state now too.
            self.emit_frames(now_ns, None, out);
            self.u_sent = [0.0; 3];
        }
    }

    /// Call once the tick's frames have been handed to the transport: runs the control law's
    /// learning phase (the NMPC's online update) off the frame path.
    pub fn after_send(&mut self) {
        if self.learn_pending {
            self.learn_pending = false;
            self.law.as_step().learn();
        }
    }

    fn telemetry(&mut self, now_ns: u64, out: &mut Outputs) {
        if now_ns < self.next_telemetry_ns {
            return;
        }
        let Some(tx) = self.link_tx.as_mut() else {
            return;
        };
        self.next_telemetry_ns = now_ns + self.telemetry_period_ns;
        let e = &self.last_estimate;
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let c = &self.counters;
        let t = Telemetry {
            mode: self.mode.operating_mode(),
            q_rad: f(e.q),
            qd_rad_s: f(e.qd),
            u: f(self.u_sent),
            engine_rpm: self.engine_req.unwrap_or(f64::NAN) as f32,
            faults: self.latch.faults().bits(),
            counters: [
                c.ticks as u32,
                c.overruns as u32,
                (c.can_rx_malformed + c.can_rx_rejected) as u32,
                c.link_drops() as u32,
            ],
            goal_id: self.runner.as_ref().map_or(0, TaskRunner::goal_id),
            waypoint: self.runner.as_ref().map_or(0, |r| r.index() as u8),
        };
        let unix = self.clock.unix_ns(now_ns);
        let seq = tx.next_seq();
        if let Some(d) =
            Datagram::from_fn(|buf| tx.seal(&LinkMessage::Telemetry(t), unix, buf).ok())
            && out.push_datagram(d)
        {
            self.counters.telemetry_sent += 1;
            out.push_record(Record::Link(LinkRecord {
                t_ns: now_ns,
                event: LinkEvent::TelemetrySent { seq },
            }));
        }
    }
}

const fn requested_mode(r: ModeRequest) -> Mode {
    match r {
        ModeRequest::Idle => Mode::Idle,
        ModeRequest::Run => Mode::Run,
        ModeRequest::Collect => Mode::Collect,
        ModeRequest::Reset => Mode::ResetToStart,
        ModeRequest::Stop => Mode::Stopped,
    }
}
