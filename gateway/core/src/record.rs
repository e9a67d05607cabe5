//! Fixed-size, `Copy` log records: what the core hands to the IO side's MCAP writer through
//! [`crate::outputs::Outputs::records`]. One variant per MCAP channel (DESIGN.md "Logging"):
//!
//! | record | channel | when |
//! |---|---|---|
//! | [`Record::CanRx`] / [`Record::CanTx`] | `/can/<if>/rx`, `/can/<if>/tx` | every frame in / out |
//! | [`Record::State`] | `/state` | every tick: X, the applied U, mode, validity, payload |
//! | [`Record::Reference`] | `/reference` | every tick with a reference |
//! | [`Record::Command`] | `/command` | every tick: raw and filtered command, what was sent |
//! | [`Record::Nmpc`] | `/nmpc` | every controller step: status, cost, horizon prediction |
//! | [`Record::Safety`] | `/safety` | trips, resets, re-arming, collect halts |
//! | [`Record::Link`] | `/udp/link` | accepted and rejected datagrams, timeouts, telemetry |
//! | [`Record::Bus`] | `/can/<if>/rx` events | error-passive, bus-off, restarted |
//! | [`Record::Task`] | `/task` | waypoint reached (final error, settle time), task done |
//!
//! `/state` and `/command` together carry everything the trainer needs at every tick: X_t,
//! U_t as sent, mode and the payload flag. Times are the core's monotonic ns.

use drivers::CanFrame;

use crate::fault::Fault;

pub use crate::control::MAX_HORIZON;

/// The gateway's operating mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Armed, holding still, outputs safe.
    Idle,
    /// Tracking goals.
    Run,
    /// Data collection.
    Collect,
    /// Driving back to the start pose after an operator reset.
    ResetToStart,
    /// Stopped by the operator (outputs safe, no fault).
    Stopped,
    /// A fault is latched (outputs safe until an operator reset).
    Faulted,
}

impl Mode {
    /// The modes that drive the valves: run, collect and reset-to-start.
    #[must_use]
    pub const fn is_moving(self) -> bool {
        matches!(self, Self::Run | Self::Collect | Self::ResetToStart)
    }

    /// Lower-case name, as logged.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Run => "run",
            Self::Collect => "collect",
            Self::ResetToStart => "reset_to_start",
            Self::Stopped => "stopped",
            Self::Faulted => "faulted",
        }
    }

    /// The link's telemetry code.
    #[must_use]
    pub const fn operating_mode(self) -> drivers::link::OperatingMode {
        use drivers::link::OperatingMode as O;
        match self {
            Self::Idle => O::Idle,
            Self::Run => O::Run,
            Self::Collect => O::Collect,
            Self::ResetToStart => O::ResetToStart,
            Self::Stopped => O::Stopped,
            Self::Faulted => O::Faulted,
        }
    }
}

/// A raw CAN frame, in or out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanRecord {
    /// Host time at `handle_can` (rx) or at the tick that produced it (tx), ns.
    pub t_ns: u64,
    /// Kernel receive timestamp if the transport had one, ns (MCAP publish_time).
    pub kernel_ts_ns: Option<u64>,
    /// Bus index (0: the one `[bus]`).
    pub bus: u8,
    /// The frame.
    pub frame: CanFrame,
}

/// Where the tick's command came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CommandSource {
    /// Safe state / idle: nothing computed.
    Safe,
    /// The run-mode control law (also its last good command, held while fresh after a failed
    /// step: then `u_raw` is NaN, nothing was computed).
    Controller,
    /// Collect mode, open-loop sines.
    CollectOpenLoop,
    /// Collect mode, PID tracking random-sine references.
    CollectClosedLoop,
    /// Reset-to-start's position/speed controller.
    Reset,
}

/// `/state`: the estimate at a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRecord {
    /// Tick time, ns.
    pub t_ns: u64,
    /// Mode after this tick's transitions.
    pub mode: Mode,
    /// `X = [q(3), q̇(3), q̈(3)]` (rad, rad/s, rad/s²), contract order.
    pub x: [f64; 9],
    /// Validity per joint (the estimate had enough fresh samples).
    pub valid: [bool; 3],
    /// The input applied since the previous tick, `U_{t-1} = [u(3), ω_engine_rpm]`: what the
    /// model's newest history cell pairs with `X_t`.
    pub u_prev: [f64; 4],
    /// Engine speed reported by EEC1 (rpm), NaN before the first frame.
    pub engine_rpm_measured: f64,
    /// Grapple pin in the machine frame (m), from forward kinematics.
    pub grapple_pin_m: [f64; 3],
    /// The payload message last sent attached a load.
    pub payload_attached: bool,
    /// Mass of that load (kg), 0 when released.
    pub payload_kg: f64,
    /// Latched fault bits ([`Fault::bit`]).
    pub faults: u64,
}

/// `/reference`: the reference at the next tick and where it is heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceRecord {
    /// Tick time, ns.
    pub t_ns: u64,
    /// R_Y at t+1 (rad).
    pub r_y: [f64; 3],
    /// R_Ẏ at t+1 (rad/s).
    pub r_yd: [f64; 3],
    /// Current goal's target (rad).
    pub target: [f64; 3],
    /// Goal id (0: none / collect).
    pub goal_id: u32,
    /// Waypoint index being approached.
    pub waypoint: u8,
}

/// `/command`: what the tick decided and sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandRecord {
    /// Tick time, ns.
    pub t_ns: u64,
    /// Who computed it.
    pub source: CommandSource,
    /// The command before the safety filter (NaN where nothing was computed).
    pub u_raw: [f64; 3],
    /// The command in the valve frames, `U_t = [u(3), ω_engine_rpm]` (rpm NaN when TSC1 is
    /// released).
    pub u: [f64; 4],
    /// The outputs are the safe state.
    pub safe: bool,
    /// The safety filter saturated or rate-limited a channel.
    pub limited: bool,
}

/// Outcome class of a controller step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StepOutcome {
    /// Converged (tolerance met).
    Converged,
    /// Stopped at the iteration limit (a normal outcome for the paper's fixed-iteration GD).
    IterationLimit,
    /// The step returned an error; its command was dropped.
    Error,
    /// The command was not finite; dropped.
    NonFinite,
    /// The command was outside [−1, 1] or the gear was not one of the configured ones; dropped.
    OutOfRange,
    /// The step took longer than `safety.controller_budget_ms`; dropped.
    OverBudget,
    /// The law's history is still filling (after a start or a tick gap): the valves held at
    /// zero, not counted as a failure for up to `2 (h + 1)` ticks in a row.
    NotReady,
}

/// `/nmpc`: one controller step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NmpcRecord {
    /// Tick time, ns.
    pub t_ns: u64,
    /// Outcome.
    pub outcome: StepOutcome,
    /// Why the law gave no command ([`StepOutcome::Error`] and [`StepOutcome::NotReady`]).
    pub error: Option<crate::error::ControlError>,
    /// GD iterations (0 for the PID).
    pub iterations: u32,
    /// Final cost J (NaN for the PID).
    pub cost: f64,
    /// Step duration measured with the gateway's clock, ns.
    pub solve_ns: u64,
    /// Horizon length of `prediction` (0: none).
    pub horizon: u8,
    /// Predicted joint angles `ŷ_{t+1..t+N}` (rad), time-major; first `3 × horizon` used.
    pub prediction: [f32; 3 * MAX_HORIZON],
}

/// What happened on the safety side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SafetyEvent {
    /// A fault latched; `value` broke `limit`.
    Tripped {
        /// Which check.
        fault: Fault,
        /// Measured value (units of the check).
        value: f64,
        /// The threshold.
        limit: f64,
    },
    /// Not armed: the machine stood outside the limits (`fault`: workspace or joint limit)
    /// before it moved under this gateway, i.e. it is parked; reset-to-start is needed. Logged
    /// just before the `Tripped` record of the same fault, which latches as any trip does.
    NotArmed {
        /// Workspace or joint limit.
        fault: Fault,
    },
    /// The operator asked for a reset.
    ResetRequested,
    /// … and it was refused because `blocking` still holds.
    ResetRejected {
        /// A condition that prevents driving (dead sensor, bus off…).
        blocking: Fault,
    },
    /// Reset-to-start reached the start pose with every check passing: armed again.
    ReArmed,
    /// Collect mode left its volume: excitation halted, driving back to start.
    CollectHalted {
        /// Why (joint limit or workspace).
        fault: Fault,
        /// How far outside (rad or m).
        value: f64,
    },
    /// Collect mode back at the start pose: excitation goes on.
    CollectResumed,
    /// A mode request was refused (e.g. run while faulted).
    RequestRefused {
        /// The mode that was asked for.
        requested: Mode,
        /// The mode the gateway stayed in.
        current: Mode,
    },
    /// Mode changed.
    ModeChanged {
        /// From.
        from: Mode,
        /// To.
        to: Mode,
    },
    /// A higher-priority NAME took our address (with `address_lost` tripped).
    AddressLost {
        /// Our address.
        address: u8,
        /// The contender's NAME (J1939-81, 64 bits as sent, little-endian on the wire).
        contender: u64,
    },
    /// A device's address was claimed by a NAME other than `[bus.names]` expects.
    PeerName {
        /// The device's address.
        address: u8,
        /// The NAME the config expects there.
        expected: u64,
        /// The NAME heard.
        found: u64,
    },
    /// A device reported an active DTC in its DM1 (one record per code when its list
    /// changes).
    PeerDtc {
        /// The device's address.
        address: u8,
        /// Suspect parameter number.
        spn: u32,
        /// Failure mode identifier.
        fmi: u8,
        /// Occurrence count.
        occurrence: u8,
    },
}

/// `/safety`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyRecord {
    /// Time, ns.
    pub t_ns: u64,
    /// The event.
    pub event: SafetyEvent,
    /// Latched fault bits after it.
    pub faults: u64,
}

/// Why a datagram was dropped (the drivers' [`drivers::LinkError`], flattened).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinkDrop {
    /// Failed authentication (forged or corrupted).
    Tag,
    /// Sequence number already seen or left of the window.
    Replayed,
    /// Older than `link.max_age_ms`, or from the future, or from an evicted session.
    Stale,
    /// Bad length, magic, version, suite, kind or body.
    Malformed,
    /// The link is disabled in the config, or no key is loaded.
    Disabled,
    /// A goal or mode request older than the last accepted command (delivered out of order).
    OutOfOrder,
}

impl LinkDrop {
    /// Every reason, in discriminant order.
    pub const ALL: [Self; 6] = [
        Self::Tag,
        Self::Replayed,
        Self::Stale,
        Self::Malformed,
        Self::Disabled,
        Self::OutOfOrder,
    ];
}

/// What happened on the link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkEvent {
    /// An authenticated datagram.
    Accepted {
        /// Message kind (1 goal, 2 mode, 3 heartbeat, 4 telemetry).
        kind: u8,
        /// Its sequence number.
        seq: u64,
        /// Its session: the first four bytes of the 16-byte id (`SessionId::short`).
        session: u32,
        /// Our receive time minus its send time (ns, UNIX clocks; negative: sender ahead).
        age_ns: i64,
    },
    /// A dropped datagram.
    /// Dropped datagrams, aggregated: at most one record per reason per
    /// [`crate::core::DROP_RECORD_INTERVAL_NS`], carrying how many were dropped for that
    /// reason since the previous record (a flood writes a bounded log).
    Dropped {
        /// Why.
        reason: LinkDrop,
        /// The length of the last one.
        len: u16,
        /// How many (≥ 1).
        count: u32,
    },
    /// Heartbeat silence beyond `safety.link_timeout_ms`.
    Timeout,
    /// Telemetry sealed for sending.
    TelemetrySent {
        /// Its sequence number.
        seq: u64,
    },
}

/// `/udp/link`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkRecord {
    /// Time, ns.
    pub t_ns: u64,
    /// The event.
    pub event: LinkEvent,
}

/// A controller-level CAN event reported by the transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusEvent {
    /// Error counters above the warning level.
    ErrorWarning,
    /// Error-passive.
    ErrorPassive,
    /// Back to error-active.
    ErrorActive,
    /// Bus-off: nothing can be sent; latches `BusOff`.
    BusOff,
    /// The controller restarted after bus-off (never resumes motion by itself).
    Restarted,
    /// Frames were lost in the receive path (socket or controller overflow).
    RxOverflow,
    /// A frame could not be sent (queue full, no ack, timeout).
    TxFailed,
}

/// `/can/<if>` bus events.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusRecord {
    /// Time, ns.
    pub t_ns: u64,
    /// Bus index.
    pub bus: u8,
    /// The event.
    pub event: BusEvent,
}

/// Task progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TaskEvent {
    /// Waypoint `index` reached: within tolerance and settled.
    WaypointReached {
        /// Index in the task.
        index: u8,
        /// Largest joint error at that moment (rad).
        final_error_rad: f64,
        /// From the reference arriving at the waypoint to settled (s).
        settle_s: f64,
    },
    /// Waypoint `index` was not reached in `task.waypoint_timeout_s`.
    WaypointTimeout {
        /// Index in the task.
        index: u8,
        /// Largest joint error at the timeout (rad).
        error_rad: f64,
    },
    /// The goal's last waypoint was reached.
    Completed {
        /// Goal id.
        goal_id: u32,
    },
    /// A payload message was sent.
    Payload {
        /// Attached (`true`) or released.
        attached: bool,
        /// Mass (kg).
        mass_kg: f64,
    },
}

/// `/task`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskRecord {
    /// Time, ns.
    pub t_ns: u64,
    /// Goal id.
    pub goal_id: u32,
    /// The event.
    pub event: TaskEvent,
}

/// One log record.
#[derive(Debug, Clone, Copy, PartialEq)]
#[allow(
    clippy::large_enum_variant,
    reason = "fixed-size Copy records: boxing the NMPC horizon would allocate per tick"
)]
pub enum Record {
    /// `/can/<if>/rx`.
    CanRx(CanRecord),
    /// `/can/<if>/tx`.
    CanTx(CanRecord),
    /// `/state`.
    State(StateRecord),
    /// `/reference`.
    Reference(ReferenceRecord),
    /// `/command`.
    Command(CommandRecord),
    /// `/nmpc`.
    Nmpc(NmpcRecord),
    /// `/safety`.
    Safety(SafetyRecord),
    /// `/udp/link`.
    Link(LinkRecord),
    /// Bus events.
    Bus(BusRecord),
    /// `/task`.
    Task(TaskRecord),
}

impl Record {
    /// The record's time, ns.
    #[must_use]
    pub const fn t_ns(&self) -> u64 {
        match self {
            Self::CanRx(r) | Self::CanTx(r) => r.t_ns,
            Self::State(r) => r.t_ns,
            Self::Reference(r) => r.t_ns,
            Self::Command(r) => r.t_ns,
            Self::Nmpc(r) => r.t_ns,
            Self::Safety(r) => r.t_ns,
            Self::Link(r) => r.t_ns,
            Self::Bus(r) => r.t_ns,
            Self::Task(r) => r.t_ns,
        }
    }
}
