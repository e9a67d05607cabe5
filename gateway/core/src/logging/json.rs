//! JSON encoding of the core's log records, one function per MCAP channel, written into a
//! reused buffer by the writer thread (never on the tick).
//!
//! Field names carry units where they have them. JSON has no NaN or infinity: a non-finite
//! number is written as `null` (and the schemas allow `null` for every number that can be
//! NaN, e.g. the engine request while TSC1 is released). Enum values are their `snake_case`
//! names, fault sets both as bits and as a list of names, so Foxglove can plot the one and
//! show the other.

use std::fmt::Write as _;

use crate::fault::Fault;
use crate::record::{
    BusEvent, BusRecord, CanRecord, CommandRecord, CommandSource, LinkDrop, LinkEvent, LinkRecord,
    Mode, NmpcRecord, ReferenceRecord, SafetyEvent, SafetyRecord, StateRecord, StepOutcome,
    TaskEvent, TaskRecord,
};

/// Builds one JSON object in a `String`.
pub(crate) struct Obj<'a> {
    out: &'a mut String,
    first: bool,
}

impl<'a> Obj<'a> {
    pub(crate) fn new(out: &'a mut String) -> Self {
        out.push('{');
        Self { out, first: true }
    }

    fn key(&mut self, k: &str) {
        if !self.first {
            self.out.push(',');
        }
        self.first = false;
        self.out.push('"');
        self.out.push_str(k);
        self.out.push_str("\":");
    }

    pub(crate) fn u64(&mut self, k: &str, v: u64) -> &mut Self {
        self.key(k);
        let _ = write!(self.out, "{v}");
        self
    }

    pub(crate) fn i64(&mut self, k: &str, v: i64) -> &mut Self {
        self.key(k);
        let _ = write!(self.out, "{v}");
        self
    }

    pub(crate) fn opt_u64(&mut self, k: &str, v: Option<u64>) -> &mut Self {
        self.key(k);
        match v {
            Some(v) => {
                let _ = write!(self.out, "{v}");
            }
            None => self.out.push_str("null"),
        }
        self
    }

    pub(crate) fn f64(&mut self, k: &str, v: f64) -> &mut Self {
        self.key(k);
        num(self.out, v);
        self
    }

    pub(crate) fn bool(&mut self, k: &str, v: bool) -> &mut Self {
        self.key(k);
        self.out.push_str(if v { "true" } else { "false" });
        self
    }

    pub(crate) fn str(&mut self, k: &str, v: &str) -> &mut Self {
        self.key(k);
        string(self.out, v);
        self
    }

    /// `v`'s `Display` as a JSON string, or `null`.
    pub(crate) fn display(&mut self, k: &str, v: Option<&dyn core::fmt::Display>) -> &mut Self {
        self.key(k);
        match v {
            Some(v) => {
                let mut text = String::new();
                let _ = write!(text, "{v}");
                string(self.out, &text);
            }
            None => self.out.push_str("null"),
        }
        self
    }

    pub(crate) fn f64s(&mut self, k: &str, v: &[f64]) -> &mut Self {
        self.key(k);
        self.out.push('[');
        for (i, x) in v.iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            num(self.out, *x);
        }
        self.out.push(']');
        self
    }

    pub(crate) fn bools(&mut self, k: &str, v: &[bool]) -> &mut Self {
        self.key(k);
        self.out.push('[');
        for (i, x) in v.iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            self.out.push_str(if *x { "true" } else { "false" });
        }
        self.out.push(']');
        self
    }

    pub(crate) fn u8s(&mut self, k: &str, v: &[u8]) -> &mut Self {
        self.key(k);
        self.out.push('[');
        for (i, x) in v.iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            let _ = write!(self.out, "{x}");
        }
        self.out.push(']');
        self
    }

    pub(crate) fn faults(&mut self, bits: u64) -> &mut Self {
        self.u64("faults", bits);
        self.key("fault_names");
        self.out.push('[');
        let mut first = true;
        for f in Fault::ALL.iter().filter(|f| bits & f.bit() != 0) {
            if !first {
                self.out.push(',');
            }
            first = false;
            string(self.out, f.name());
        }
        self.out.push(']');
        self
    }

    pub(crate) fn end(self) {
        self.out.push('}');
    }
}

fn num(out: &mut String, v: f64) {
    if v.is_finite() {
        // Debug prints the shortest representation that round-trips, always with a decimal
        // point or an exponent ("1.0", "1e20", "1e-300"), all valid JSON numbers.
        let _ = write!(out, "{v:?}");
    } else {
        out.push_str("null");
    }
}

fn string(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

/// `snake_case` name of a command source.
#[must_use]
pub const fn source_name(s: CommandSource) -> &'static str {
    match s {
        CommandSource::Safe => "safe",
        CommandSource::Controller => "controller",
        CommandSource::CollectOpenLoop => "collect_open_loop",
        CommandSource::CollectClosedLoop => "collect_closed_loop",
        CommandSource::Reset => "reset",
    }
}

/// Every command source, for the reader.
pub const SOURCES: [CommandSource; 5] = [
    CommandSource::Safe,
    CommandSource::Controller,
    CommandSource::CollectOpenLoop,
    CommandSource::CollectClosedLoop,
    CommandSource::Reset,
];

/// Every mode, for the reader.
pub const MODES: [Mode; 6] = [
    Mode::Idle,
    Mode::Run,
    Mode::Collect,
    Mode::ResetToStart,
    Mode::Stopped,
    Mode::Faulted,
];

const fn outcome_name(o: StepOutcome) -> &'static str {
    match o {
        StepOutcome::Converged => "converged",
        StepOutcome::IterationLimit => "iteration_limit",
        StepOutcome::Error => "error",
        StepOutcome::NonFinite => "non_finite",
        StepOutcome::OutOfRange => "out_of_range",
        StepOutcome::OverBudget => "over_budget",
        StepOutcome::NotReady => "not_ready",
    }
}

const fn drop_name(d: LinkDrop) -> &'static str {
    match d {
        LinkDrop::Tag => "tag",
        LinkDrop::Replayed => "replayed",
        LinkDrop::Stale => "stale",
        LinkDrop::Malformed => "malformed",
        LinkDrop::Disabled => "disabled",
        LinkDrop::OutOfOrder => "out_of_order",
    }
}

/// `snake_case` name of a bus event.
#[must_use]
pub const fn bus_event_name(e: BusEvent) -> &'static str {
    match e {
        BusEvent::ErrorWarning => "error_warning",
        BusEvent::ErrorPassive => "error_passive",
        BusEvent::ErrorActive => "error_active",
        BusEvent::BusOff => "bus_off",
        BusEvent::Restarted => "restarted",
        BusEvent::RxOverflow => "rx_overflow",
        BusEvent::TxFailed => "tx_failed",
    }
}

/// `/can/<if>/rx` and `/can/<if>/tx`: the ROS `can_msgs/Frame` field set plus the J1939
/// fields and the two timestamps.
pub fn can(out: &mut String, r: &CanRecord, bus_name: &str) {
    let f = &r.frame;
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .opt_u64("kernel_ts_ns", r.kernel_ts_ns)
        .str("frame_id", bus_name)
        .u64("id", u64::from(f.id()))
        .str(
            "id_hex",
            &if f.is_extended() {
                format!("{:08X}", f.id())
            } else {
                format!("{:03X}", f.id())
            },
        )
        .bool("is_extended", f.is_extended())
        .bool("is_rtr", false)
        .bool("is_error", false)
        .u64("dlc", f.len() as u64)
        .u8s("data", f.data());
    if f.is_extended() {
        let id = drivers::J1939Id::from_raw(f.id());
        o.u64("pgn", u64::from(id.pgn()))
            .u64("source_address", u64::from(id.source()))
            .u64("priority", u64::from(id.priority()));
    }
    o.end();
}

/// `/state`.
pub fn state(out: &mut String, r: &StateRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .str("mode", r.mode.name())
        .f64s("q_rad", &r.x[0..3])
        .f64s("qd_rad_s", &r.x[3..6])
        .f64s("qdd_rad_s2", &r.x[6..9])
        .bools("valid", &r.valid)
        .f64s("u_prev", &r.u_prev)
        .f64("engine_rpm_measured", r.engine_rpm_measured)
        .f64s("grapple_pin_m", &r.grapple_pin_m)
        .bool("payload_attached", r.payload_attached)
        .f64("payload_kg", r.payload_kg)
        .faults(r.faults);
    o.end();
}

/// `/reference`.
pub fn reference(out: &mut String, r: &ReferenceRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .f64s("r_y_rad", &r.r_y)
        .f64s("r_yd_rad_s", &r.r_yd)
        .f64s("target_rad", &r.target)
        .u64("goal_id", u64::from(r.goal_id))
        .u64("waypoint", u64::from(r.waypoint));
    o.end();
}

/// `/command`.
pub fn command(out: &mut String, r: &CommandRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .str("source", source_name(r.source))
        .f64s("u_raw", &r.u_raw)
        .f64s("u", &r.u)
        .bool("safe", r.safe)
        .bool("limited", r.limited);
    o.end();
}

/// `/nmpc`.
pub fn nmpc(out: &mut String, r: &NmpcRecord) {
    let n = usize::from(r.horizon).min(crate::record::MAX_HORIZON);
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .str("outcome", outcome_name(r.outcome))
        .display(
            "error",
            r.error.as_ref().map(|e| e as &dyn core::fmt::Display),
        )
        .u64("iterations", u64::from(r.iterations))
        .f64("cost", r.cost)
        .u64("solve_ns", r.solve_ns)
        .f64("solve_ms", r.solve_ns as f64 * 1e-6)
        .u64("horizon", n as u64);
    let mut flat = [0f64; 3 * crate::record::MAX_HORIZON];
    for (d, s) in flat.iter_mut().zip(&r.prediction[..3 * n]) {
        *d = f64::from(*s);
    }
    o.f64s("prediction_rad", &flat[..3 * n]);
    o.end();
}

/// A J1939 NAME as `0x` and 16 upper-case hex digits (the number as `candump` shows the
/// claim's bytes reversed), without allocating.
struct HexName([u8; 18]);

impl HexName {
    fn as_str(&self) -> &str {
        core::str::from_utf8(&self.0).unwrap_or("")
    }
}

fn hex_name(n: u64) -> HexName {
    const D: &[u8; 16] = b"0123456789ABCDEF";
    let mut b = [b'0'; 18];
    b[1] = b'x';
    for i in 0..16 {
        b[17 - i] = D[((n >> (4 * i)) & 0xF) as usize];
    }
    HexName(b)
}

/// `/safety`.
pub fn safety(out: &mut String, r: &SafetyRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns);
    match r.event {
        SafetyEvent::Tripped {
            fault,
            value,
            limit,
        } => {
            o.str("event", "tripped")
                .str("fault", fault.name())
                .f64("value", value)
                .f64("limit", limit);
        }
        SafetyEvent::NotArmed { fault } => {
            o.str("event", "not_armed")
                .str("fault", fault.name())
                .str("needs", "reset_to_start");
        }
        SafetyEvent::ResetRequested => {
            o.str("event", "reset_requested");
        }
        SafetyEvent::ResetRejected { blocking } => {
            o.str("event", "reset_rejected")
                .str("fault", blocking.name());
        }
        SafetyEvent::ReArmed => {
            o.str("event", "re_armed");
        }
        SafetyEvent::CollectHalted { fault, value } => {
            o.str("event", "collect_halted")
                .str("fault", fault.name())
                .f64("value", value);
        }
        SafetyEvent::CollectResumed => {
            o.str("event", "collect_resumed");
        }
        SafetyEvent::RequestRefused { requested, current } => {
            o.str("event", "request_refused")
                .str("requested", requested.name())
                .str("current", current.name());
        }
        SafetyEvent::ModeChanged { from, to } => {
            o.str("event", "mode_changed")
                .str("from", from.name())
                .str("to", to.name());
        }
        SafetyEvent::AddressLost { address, contender } => {
            o.str("event", "address_lost")
                .u64("address", u64::from(address))
                .str("contender", hex_name(contender).as_str());
        }
        SafetyEvent::PeerName {
            address,
            expected,
            found,
        } => {
            o.str("event", "peer_name")
                .u64("address", u64::from(address))
                .str("expected", hex_name(expected).as_str())
                .str("found", hex_name(found).as_str());
        }
        SafetyEvent::PeerDtc {
            address,
            spn,
            fmi,
            occurrence,
        } => {
            o.str("event", "peer_dtc")
                .u64("address", u64::from(address))
                .u64("spn", u64::from(spn))
                .u64("fmi", u64::from(fmi))
                .u64("occurrence", u64::from(occurrence));
        }
    }
    o.faults(r.faults);
    o.end();
}

/// `/udp/link`.
pub fn link(out: &mut String, r: &LinkRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns);
    match r.event {
        LinkEvent::Accepted {
            kind,
            seq,
            session,
            age_ns,
        } => {
            o.str("event", "accepted")
                .u64("kind", u64::from(kind))
                .u64("seq", seq)
                .u64("session", u64::from(session))
                .i64("age_ns", age_ns)
                .f64("age_ms", age_ns as f64 * 1e-6);
        }
        LinkEvent::Dropped { reason, len, count } => {
            o.str("event", "dropped")
                .str("reason", drop_name(reason))
                .u64("len", u64::from(len))
                .u64("count", u64::from(count));
        }
        LinkEvent::Timeout => {
            o.str("event", "timeout");
        }
        LinkEvent::TelemetrySent { seq } => {
            o.str("event", "telemetry_sent").u64("seq", seq);
        }
    }
    o.end();
}

/// `/can/<if>/events`.
pub fn bus(out: &mut String, r: &BusRecord, bus_name: &str) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns)
        .str("frame_id", bus_name)
        .str("event", bus_event_name(r.event));
    o.end();
}

/// `/task`.
pub fn task(out: &mut String, r: &TaskRecord) {
    let mut o = Obj::new(out);
    o.u64("t_ns", r.t_ns).u64("goal_id", u64::from(r.goal_id));
    match r.event {
        TaskEvent::WaypointReached {
            index,
            final_error_rad,
            settle_s,
        } => {
            o.str("event", "waypoint_reached")
                .u64("index", u64::from(index))
                .f64("final_error_rad", final_error_rad)
                .f64("settle_s", settle_s);
        }
        TaskEvent::WaypointTimeout { index, error_rad } => {
            o.str("event", "waypoint_timeout")
                .u64("index", u64::from(index))
                .f64("final_error_rad", error_rad);
        }
        TaskEvent::Completed { goal_id } => {
            o.str("event", "completed")
                .u64("index", 0)
                .u64("completed_goal_id", u64::from(goal_id));
        }
        TaskEvent::Payload { attached, mass_kg } => {
            o.str("event", "payload")
                .bool("attached", attached)
                .f64("mass_kg", mass_kg);
        }
    }
    o.end();
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> serde_json::Value {
        serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}: {s}"))
    }

    #[test]
    fn numbers_round_trip_and_nan_is_null() {
        let mut s = String::new();
        let mut o = Obj::new(&mut s);
        o.f64s(
            "v",
            &[
                1.0,
                -0.1,
                1e-300,
                f64::NAN,
                f64::INFINITY,
                123456789.0,
                1e20,
            ],
        );
        o.end();
        let v = parse(&s);
        let a = v["v"].as_array().unwrap();
        assert_eq!(a[0].as_f64(), Some(1.0));
        assert!(a[0].is_f64());
        assert_eq!(a[1].as_f64(), Some(-0.1));
        assert_eq!(a[2].as_f64(), Some(1e-300));
        assert!(a[3].is_null() && a[4].is_null());
        assert_eq!(a[5].as_f64(), Some(123456789.0));
        assert_eq!(a[6].as_f64(), Some(1e20));
    }

    #[test]
    fn strings_are_escaped() {
        let mut s = String::new();
        let mut o = Obj::new(&mut s);
        o.str("a", "x\"y\\z\n");
        o.end();
        assert_eq!(parse(&s)["a"], "x\"y\\z\n");
    }

    #[test]
    fn can_record_has_the_ros_fields_and_j1939_parts() {
        let mut s = String::new();
        let frame = drivers::CanFrame::new_extended(0x0CFE_3127, &[0, 0xFD, 0x30]).unwrap();
        can(
            &mut s,
            &CanRecord {
                t_ns: 5,
                kernel_ts_ns: None,
                bus: 0,
                frame,
            },
            "vcan0",
        );
        let v = parse(&s);
        assert_eq!(v["id"], 0x0CFE_3127);
        assert_eq!(v["id_hex"], "0CFE3127");
        assert_eq!(v["dlc"], 3);
        assert_eq!(v["data"], serde_json::json!([0, 253, 48]));
        assert_eq!(v["pgn"], 0xFE31);
        assert_eq!(v["source_address"], 0x27);
        assert_eq!(v["priority"], 3);
        assert!(v["kernel_ts_ns"].is_null());
        assert_eq!(v["frame_id"], "vcan0");
    }

    #[test]
    fn state_and_safety_records() {
        let mut s = String::new();
        state(
            &mut s,
            &StateRecord {
                t_ns: 20_000_000,
                mode: Mode::Run,
                x: [0.1, 0.2, -1.5, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0],
                valid: [true; 3],
                u_prev: [0.0, 0.5, -0.5, 1450.0],
                engine_rpm_measured: f64::NAN,
                grapple_pin_m: [5.0, 0.0, 1.0],
                payload_attached: true,
                payload_kg: 1500.0,
                faults: Fault::BusOff.bit() | Fault::LinkLoss.bit(),
            },
        );
        let v = parse(&s);
        assert_eq!(v["mode"], "run");
        assert_eq!(v["q_rad"][2], -1.5);
        assert!(v["engine_rpm_measured"].is_null());
        assert_eq!(
            v["fault_names"],
            serde_json::json!(["link_loss", "bus_off"])
        );
        s.clear();
        safety(
            &mut s,
            &SafetyRecord {
                t_ns: 1,
                event: SafetyEvent::Tripped {
                    fault: Fault::JointLimit,
                    value: 1.2,
                    limit: 1.1,
                },
                faults: Fault::JointLimit.bit(),
            },
        );
        let v = parse(&s);
        assert_eq!(v["event"], "tripped");
        assert_eq!(v["fault"], "joint_limit");
    }
}
