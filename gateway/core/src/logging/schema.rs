//! JSON Schemas (draft 2020-12) of every channel, schema encoding `jsonschema`, so Foxglove
//! knows each field's type and plots every number. They describe exactly what
//! [`super::json`] writes; a test validates written messages against them field by field.

use serde_json::{Value, json};

/// A number that may be `null` (NaN or infinity in the record).
fn num_or_null(desc: &str) -> Value {
    json!({"type": ["number", "null"], "description": desc})
}

fn num(desc: &str) -> Value {
    json!({"type": "number", "description": desc})
}

fn int(desc: &str) -> Value {
    json!({"type": "integer", "minimum": 0, "description": desc})
}

fn nums(n: usize, desc: &str) -> Value {
    json!({"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n, "description": desc})
}

fn string(desc: &str) -> Value {
    json!({"type": "string", "description": desc})
}

fn faults() -> [(&'static str, Value); 2] {
    [
        (
            "faults",
            int("latched fault bits, 64 wide (bit n = fault n; fault_names spells them out)"),
        ),
        (
            "fault_names",
            json!({"type": "array", "items": {"type": "string"}, "description": "latched faults by name"}),
        ),
    ]
}

fn object(title: &str, desc: &str, props: Vec<(&'static str, Value)>, required: &[&str]) -> Value {
    let mut p = serde_json::Map::new();
    for (k, v) in props {
        p.insert(k.to_string(), v);
    }
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": desc,
        "type": "object",
        "properties": p,
        "required": required,
    })
}

/// Schema names (MCAP `Schema.name`), one per channel kind.
pub mod names {
    /// CAN frames.
    pub const CAN_FRAME: &str = "excavator_nmpc.CanFrame";
    /// Bus events.
    pub const BUS_EVENT: &str = "excavator_nmpc.BusEvent";
    /// `/state`.
    pub const STATE: &str = "excavator_nmpc.State";
    /// `/reference`.
    pub const REFERENCE: &str = "excavator_nmpc.Reference";
    /// `/command`.
    pub const COMMAND: &str = "excavator_nmpc.Command";
    /// `/nmpc`.
    pub const NMPC: &str = "excavator_nmpc.Nmpc";
    /// `/safety`.
    pub const SAFETY: &str = "excavator_nmpc.Safety";
    /// `/udp/link`.
    pub const LINK: &str = "excavator_nmpc.Link";
    /// `/task`.
    pub const TASK: &str = "excavator_nmpc.Task";
}

/// The schema of `name` (one of [`names`]).
#[must_use]
pub fn schema(name: &str) -> Option<Value> {
    Some(match name {
        names::CAN_FRAME => object(
            name,
            "A classical CAN frame, received or sent (ROS can_msgs/Frame field set plus J1939 parts)",
            vec![
                ("t_ns", int("gateway monotonic time at receive / send, ns")),
                (
                    "kernel_ts_ns",
                    json!({"type": ["integer", "null"], "description": "kernel receive timestamp on the gateway's time scale, ns"}),
                ),
                ("frame_id", string("bus name")),
                ("id", int("identifier, 11 or 29 bits")),
                ("id_hex", string("identifier in hex, as candump prints it")),
                ("is_extended", json!({"type": "boolean"})),
                ("is_rtr", json!({"type": "boolean"})),
                ("is_error", json!({"type": "boolean"})),
                ("dlc", int("data length")),
                (
                    "data",
                    json!({"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}, "maxItems": 8}),
                ),
                ("pgn", int("J1939 parameter group number (extended frames)")),
                ("source_address", int("J1939 source address (extended frames)")),
                ("priority", int("J1939 priority (extended frames)")),
            ],
            &["t_ns", "id", "is_extended", "dlc", "data"],
        ),
        names::BUS_EVENT => object(
            name,
            "A CAN controller event (error-passive, bus-off, restarted…)",
            vec![
                ("t_ns", int("gateway monotonic time, ns")),
                ("frame_id", string("bus name")),
                (
                    "event",
                    json!({"type": "string", "enum": ["error_warning", "error_passive", "error_active", "bus_off", "restarted", "rx_overflow", "tx_failed"]}),
                ),
            ],
            &["t_ns", "event"],
        ),
        names::STATE => object(
            name,
            "The estimate at a tick: X = [q, qd, qdd] of [swing, boom, arm], the input applied since the previous tick, mode and payload",
            [
                vec![
                    ("t_ns", int("tick time, gateway monotonic ns")),
                    (
                        "mode",
                        json!({"type": "string", "enum": ["idle", "run", "collect", "reset_to_start", "stopped", "faulted"]}),
                    ),
                    ("q_rad", nums(3, "joint angles [swing, boom, arm], rad")),
                    ("qd_rad_s", nums(3, "joint rates, rad/s")),
                    ("qdd_rad_s2", nums(3, "joint accelerations, rad/s^2")),
                    (
                        "valid",
                        json!({"type": "array", "items": {"type": "boolean"}, "minItems": 3, "maxItems": 3}),
                    ),
                    (
                        "u_prev",
                        nums(
                            4,
                            "U_{t-1} = [u_swing, u_boom, u_arm, engine_rpm] applied since the previous tick",
                        ),
                    ),
                    (
                        "engine_rpm_measured",
                        num_or_null("engine speed from EEC1, rpm"),
                    ),
                    ("grapple_pin_m", nums(3, "grapple pin in the machine frame, m")),
                    ("payload_attached", json!({"type": "boolean"})),
                    ("payload_kg", num("payload mass, kg")),
                ],
                faults().into(),
            ]
            .concat(),
            &[
                "t_ns",
                "mode",
                "q_rad",
                "qd_rad_s",
                "qdd_rad_s2",
                "valid",
                "u_prev",
                "payload_attached",
                "payload_kg",
                "faults",
            ],
        ),
        names::REFERENCE => object(
            name,
            "The reference at the next tick and the goal it heads for",
            vec![
                ("t_ns", int("tick time, ns")),
                ("r_y_rad", nums(3, "reference angles at t+1, rad")),
                ("r_yd_rad_s", nums(3, "reference rates at t+1, rad/s")),
                ("target_rad", nums(3, "current goal's target, rad")),
                ("goal_id", int("goal id, 0 for none")),
                ("waypoint", int("index of the waypoint approached")),
            ],
            &["t_ns", "r_y_rad", "r_yd_rad_s", "target_rad"],
        ),
        names::COMMAND => object(
            name,
            "What the tick decided and sent: U_t = [u_swing, u_boom, u_arm, engine_rpm]",
            vec![
                ("t_ns", int("tick time, ns")),
                (
                    "source",
                    json!({"type": "string", "enum": ["safe", "controller", "collect_open_loop", "collect_closed_loop", "reset"]}),
                ),
                ("u_raw", nums(3, "valve command before the safety filter (null: none computed)")),
                ("u", nums(4, "valve commands sent and engine request (rpm, null: TSC1 released)")),
                ("safe", json!({"type": "boolean", "description": "outputs are the safe state"})),
                ("limited", json!({"type": "boolean", "description": "the safety filter saturated or rate-limited"})),
            ],
            &["t_ns", "source", "u", "safe"],
        ),
        names::NMPC => object(
            name,
            "One controller step: outcome, iterations, cost, solve time, horizon prediction",
            vec![
                ("t_ns", int("tick time, ns")),
                (
                    "outcome",
                    json!({"type": "string", "enum": ["converged", "iteration_limit", "error", "non_finite", "out_of_range", "over_budget", "not_ready"]}),
                ),
                (
                    "error",
                    json!({"type": ["string", "null"], "description": "why the law gave no command (outcome error or not_ready), e.g. \"history holds 3 of the 20 ticks the model needs\""}),
                ),
                ("iterations", int("gradient-descent iterations")),
                ("cost", num_or_null("final cost J")),
                ("solve_ns", int("step duration, ns")),
                ("solve_ms", num("step duration, ms")),
                ("horizon", int("prediction horizon N")),
                (
                    "prediction_rad",
                    json!({"type": "array", "items": {"type": ["number", "null"]}, "description": "predicted joint angles y_{t+1..t+N}, rad, time-major [swing, boom, arm] per step"}),
                ),
            ],
            &["t_ns", "outcome", "iterations", "solve_ns"],
        ),
        names::SAFETY => object(
            name,
            "Supervisor events: trips, resets, re-arming, collect halts, mode changes",
            [
                vec![
                    ("t_ns", int("time, ns")),
                    (
                        "event",
                        json!({"type": "string", "enum": ["tripped", "not_armed", "reset_requested", "reset_rejected", "re_armed", "collect_halted", "collect_resumed", "request_refused", "mode_changed", "address_lost", "peer_name", "peer_dtc"]}),
                    ),
                    ("fault", string("the check that tripped / blocks / halted (not_armed: workspace or joint_limit, the machine parked outside them)")),
                    ("needs", string("not_armed: what re-arms the machine (reset_to_start)")),
                    ("value", num_or_null("measured value, units of the check")),
                    ("limit", num_or_null("threshold, units of the check")),
                    ("requested", string("mode requested")),
                    ("current", string("mode kept")),
                    ("from", string("previous mode")),
                    ("to", string("new mode")),
                    ("address", int("J1939 source address concerned (address_lost: ours; peer_name, peer_dtc: the device's)")),
                    ("contender", string("address_lost: the NAME that took our address, 0x + 16 hex digits")),
                    ("expected", string("peer_name: the NAME [bus.names] expects at the address")),
                    ("found", string("peer_name: the NAME heard claiming it")),
                    ("spn", int("peer_dtc: suspect parameter number")),
                    ("fmi", int("peer_dtc: failure mode identifier")),
                    ("occurrence", int("peer_dtc: occurrence count")),
                ],
                faults().into(),
            ]
            .concat(),
            &["t_ns", "event", "faults"],
        ),
        names::LINK => object(
            name,
            "Supervisory link: accepted and dropped datagrams, timeouts, telemetry",
            vec![
                ("t_ns", int("time, ns")),
                (
                    "event",
                    json!({"type": "string", "enum": ["accepted", "dropped", "timeout", "telemetry_sent"]}),
                ),
                ("kind", int("message kind: 1 goal, 2 mode, 3 heartbeat, 4 telemetry")),
                ("seq", int("sequence number")),
                ("session", int("sender session")),
                ("age_ns", json!({"type": "integer", "description": "receive minus send time, ns"})),
                ("age_ms", num("receive minus send time, ms")),
                (
                    "reason",
                    json!({"type": "string", "enum": ["tag", "replayed", "stale", "malformed", "disabled", "out_of_order"]}),
                ),
                ("len", int("datagram length, bytes (the last one of an aggregated drop)")),
                ("count", int("datagrams dropped for this reason since the previous drop record")),
            ],
            &["t_ns", "event"],
        ),
        names::TASK => object(
            name,
            "Task progress: waypoints reached or timed out, completion, payload",
            vec![
                ("t_ns", int("time, ns")),
                ("goal_id", int("goal id")),
                (
                    "event",
                    json!({"type": "string", "enum": ["waypoint_reached", "waypoint_timeout", "completed", "payload"]}),
                ),
                ("index", int("waypoint index")),
                ("final_error_rad", num_or_null("largest joint error, rad")),
                ("settle_s", num_or_null("from reference arrival to settled, s")),
                ("completed_goal_id", int("goal completed")),
                ("attached", json!({"type": "boolean"})),
                ("mass_kg", num("payload mass, kg")),
            ],
            &["t_ns", "event"],
        ),
        _ => return None,
    })
}

/// Checks `msg` against `schema`: every property present has the declared type (and enum
/// value, array length and item type), and every required one is present. This is the
/// subset of JSON Schema these schemas use; it lets tests prove writer and schema agree.
///
/// # Errors
/// A description of the first mismatch.
pub fn check(schema: &Value, msg: &Value) -> Result<(), String> {
    let obj = msg.as_object().ok_or("message is not an object")?;
    let props = schema["properties"]
        .as_object()
        .ok_or("schema has no properties")?;
    for r in schema["required"].as_array().into_iter().flatten() {
        let r = r.as_str().unwrap_or_default();
        if !obj.contains_key(r) {
            return Err(format!("required field {r} missing"));
        }
    }
    for (k, v) in obj {
        let p = props
            .get(k)
            .ok_or_else(|| format!("field {k} not in the schema"))?;
        check_value(p, v).map_err(|e| format!("{k}: {e}"))?;
    }
    Ok(())
}

fn type_ok(ty: &Value, v: &Value) -> bool {
    let one = |t: &str| match t {
        "number" => v.is_number(),
        "integer" => v.is_u64() || v.is_i64(),
        "string" => v.is_string(),
        "boolean" => v.is_boolean(),
        "array" => v.is_array(),
        "object" => v.is_object(),
        "null" => v.is_null(),
        _ => false,
    };
    match ty {
        Value::String(t) => one(t),
        Value::Array(ts) => ts.iter().any(|t| t.as_str().is_some_and(one)),
        _ => true,
    }
}

fn check_value(p: &Value, v: &Value) -> Result<(), String> {
    if !type_ok(&p["type"], v) {
        return Err(format!("{v} is not of type {}", p["type"]));
    }
    if let Some(e) = p["enum"].as_array()
        && !e.contains(v)
    {
        return Err(format!("{v} not in {}", p["enum"]));
    }
    if let Some(a) = v.as_array() {
        if let Some(n) = p["minItems"].as_u64()
            && (a.len() as u64) < n
        {
            return Err(format!("{} items, at least {n} required", a.len()));
        }
        if let Some(n) = p["maxItems"].as_u64()
            && a.len() as u64 > n
        {
            return Err(format!("{} items, at most {n} allowed", a.len()));
        }
        for item in a {
            if !type_ok(&p["items"]["type"], item) {
                return Err(format!("item {item} is not of type {}", p["items"]["type"]));
            }
        }
    }
    Ok(())
}
