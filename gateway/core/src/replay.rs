//! `gateway replay LOG.mcap`: re-runs a control law on a recorded log in simulated time and
//! reports how its commands differ from the recorded ones (shadow mode: the replayed commands
//! act on nothing; the sensor data is what the recorded commands produced).
//!
//! A fresh core, built from the log's own config (metadata `config`) or a given one (a new
//! controller to try before it drives iron), with a replay clock, is fed in file order:
//! every received frame (`/can/<bus>/rx`) at its time with its kernel timestamp, every bus
//! event, and the operator's requests reconstructed from `/safety` (mode changes, resets,
//! refused requests); it ticks at every recorded `/state` time. The link is disabled in the
//! replayed core (recorded datagrams are encrypted and single-use by design); a goal that
//! came over the link is reconstructed as a joint goal from the first `/reference` target
//! carrying its id, one tick after the recorded core started it. A task from `[task] file`
//! starts exactly as recorded.
//!
//! Compared per tick where the recorded command came from the run-mode controller: valve
//! commands (RMS and max difference per joint), engine requests, and ticks where one side
//! commanded the safe state and the other did not.
//!
//! # A candump log ([`replay_candump`])
//! A can-utils log (`candump -l`, [`crate::candump`]) holds only the bus, so the config comes
//! from `--config`. Every frame of the config's interface (else of the first interface in the
//! log) is fed at its time, with that time as its kernel stamp, except the recorded gateway's
//! own frames (source address `bus.gateway_address`): those are the recorded commands (the
//! valve commands decoded per section), and fed back they would be a second node commanding
//! in the gateway's name. The core ticks every control period from the first frame. A candump
//! log holds no operator requests, so the replayed core stays in the mode it starts in: the
//! report says what the supervisor made of the recorded bus (its faults, the safe-state
//! ticks against the recorded ones); `controller_ticks` counts the ticks where the recorded
//! gateway commanded motion.

use std::path::Path;

use drivers::link::{Goal, ModeRequest};
use serde::Serialize;

use crate::GatewayError;
use crate::clock::{Clock, SimTime};
use crate::config::GatewayConfig;
use crate::control::ControlLaw;
use crate::core::{Gateway, GatewayOptions};
use crate::logging::reader::{self, LogReader};
use crate::outputs::Outputs;
use crate::record::{CommandRecord, CommandSource, Mode, Record};

/// Per-joint statistics of the command difference.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Diff {
    /// RMS of replayed − recorded, `[swing, boom, arm]`.
    pub rms: [f64; 3],
    /// Largest |replayed − recorded|.
    pub max_abs: [f64; 3],
}

/// What a replay found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReplayReport {
    /// The log.
    pub log: String,
    /// Ticks in the log.
    pub ticks_recorded: u64,
    /// Ticks replayed.
    pub ticks_replayed: u64,
    /// Received frames fed to the replayed core.
    pub frames: u64,
    /// Mode requests reconstructed and injected.
    pub requests: u64,
    /// Goals reconstructed from `/reference` (link goals).
    pub goals_reconstructed: u64,
    /// Ticks where the recorded command came from the run-mode controller.
    pub controller_ticks: u64,
    /// Of those, ticks where the replayed core's controller commanded too (the compared ones).
    pub compared_ticks: u64,
    /// Valve command difference over the compared ticks.
    pub valves: Diff,
    /// Compared ticks whose engine requests differ by more than 1 rpm.
    pub engine_mismatch_ticks: u64,
    /// Ticks where exactly one side was in the safe state.
    pub safe_state_mismatch_ticks: u64,
    /// Ticks where the modes differ.
    pub mode_mismatch_ticks: u64,
    /// Fault bits latched in the recording at its end.
    pub recorded_faults: u64,
    /// … and in the replay.
    pub replayed_faults: u64,
    /// The log ended early (crash): replayed up to there.
    pub truncated: bool,
    /// `mcap` or `candump`.
    pub format: &'static str,
    /// candump: the recorded gateway's own frames (not fed; its valve commands are the
    /// recorded commands).
    pub own_frames: u64,
    /// candump: remote, error and CAN FD frames, and frames of other interfaces (not fed).
    pub other_frames: u64,
    /// candump: the interface whose frames were fed.
    pub interface: Option<String>,
}

struct Acc {
    sum_sq: [f64; 3],
    max_abs: [f64; 3],
}

/// Replays `path` through `law` with `cfg` (usually [`log_config`] of the same file, perhaps
/// with a different `[controller]`).
///
/// # Errors
/// The log cannot be read, or the core not built.
pub fn replay(
    path: &Path,
    cfg: &GatewayConfig,
    law: ControlLaw,
) -> Result<ReplayReport, GatewayError> {
    let mut cfg = cfg.clone();
    cfg.link.enabled = false;
    let time = SimTime::new();
    let mut r = LogReader::open(path)?;
    // Faults the recorded run restored from its state file (`gateway run`): the replay
    // starts from the same latched set.
    let mut restored_faults = crate::safety::FaultSet::EMPTY;
    if let Some(names) = r
        .metadata_named("run")
        .and_then(|m| m.get("restored_faults"))
    {
        for f in names.split(',').filter_map(crate::fault::Fault::from_name) {
            restored_faults.insert(f);
        }
    }
    let mut gw = Gateway::new(
        &cfg,
        law,
        Clock::replay(time.clone()),
        GatewayOptions {
            restored_faults,
            ..GatewayOptions::default()
        },
    )?;
    let mut seen_goals = std::collections::BTreeSet::new();
    seen_goals.insert(0u32);
    if let Some(file) = &cfg.task.file {
        let task = crate::task::TaskFile::load(&cfg.resolve_path(file))?;
        let (Goal::Task { goal_id, .. } | Goal::Joints { goal_id, .. }) = task.goal;
        seen_goals.insert(goal_id);
        gw.set_goal(0, task.goal);
    }
    let mut out = Outputs::new(4096);
    let mut rep = ReplayReport {
        log: path.display().to_string(),
        format: "mcap",
        ..ReplayReport::default()
    };
    let mut acc = Acc {
        sum_sq: [0.0; 3],
        max_abs: [0.0; 3],
    };
    let mut replayed: Option<(u64, CommandRecord, Mode)> = None;
    let mut recorded_mode = Mode::Idle;
    while let Some(m) = r.next_message() {
        let m = match m {
            Ok(m) => m,
            Err(GatewayError::Io(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                rep.truncated = true;
                break;
            }
            Err(e) => return Err(e),
        };
        let t_ns = m.body["t_ns"].as_u64().unwrap_or(0);
        let topic = m.topic.as_str();
        if topic.starts_with("/can/") && topic.ends_with("/rx") {
            if let Some(c) = reader::decode_can(&m.body) {
                time.set_ns(c.t_ns);
                gw.handle_can(c.t_ns, 0, &c.frame, c.kernel_ts_ns, &mut out);
                rep.frames += 1;
            }
        } else if topic.starts_with("/can/") && topic.ends_with("/events") {
            if let Some(e) = bus_event(m.body["event"].as_str().unwrap_or("")) {
                time.set_ns(t_ns);
                gw.handle_bus_event(t_ns, 0, e, &mut out);
            }
        } else if topic == "/safety" {
            if let Some(req) = request_of(&m.body) {
                gw.request_mode(t_ns, req);
                rep.requests += 1;
            }
        } else if topic == "/reference" {
            let gid = m.body["goal_id"].as_u64().unwrap_or(0) as u32;
            if seen_goals.insert(gid)
                && let Some(rr) = reader::decode_reference(&m.body)
            {
                gw.set_goal(
                    t_ns,
                    Goal::Joints {
                        goal_id: gid,
                        q_rad: rr.target.map(|v| v as f32),
                    },
                );
                rep.goals_reconstructed += 1;
            }
        } else if topic == "/state" {
            if let Some(s) = reader::decode_state(&m.body) {
                rep.ticks_recorded += 1;
                recorded_mode = s.mode;
                rep.recorded_faults = s.faults;
                time.set_ns(s.t_ns);
                gw.tick(s.t_ns, &mut out);
                gw.after_send();
                rep.ticks_replayed += 1;
                let cmd = out.records.iter().rev().find_map(|r| match r {
                    Record::Command(c) => Some(*c),
                    _ => None,
                });
                replayed = cmd.map(|c| (s.t_ns, c, gw.mode()));
                rep.replayed_faults = gw.faults().bits();
            }
        } else if topic == "/command"
            && let (Some(rec), Some((t, rp, mode))) =
                (reader::decode_command(&m.body), replayed.take())
            && rec.t_ns == t
        {
            compare(&rec, &rp, recorded_mode, mode, &mut rep, &mut acc);
        }
        out.clear();
    }
    let n = rep.compared_ticks.max(1) as f64;
    rep.valves = Diff {
        rms: acc.sum_sq.map(|s| (s / n).sqrt()),
        max_abs: acc.max_abs,
    };
    Ok(rep)
}

/// Replays a candump log through `law` with `cfg` (see the module docs, *A candump log*).
///
/// # Errors
/// The file cannot be read, a line is malformed ([`GatewayError::Candump`] with its number),
/// the log holds no data frame, or the core not built.
pub fn replay_candump(
    path: &Path,
    cfg: &GatewayConfig,
    law: ControlLaw,
) -> Result<ReplayReport, GatewayError> {
    use std::io::BufRead as _;
    let mut cfg = cfg.clone();
    cfg.link.enabled = false;
    let time = SimTime::new();
    let mut gw = Gateway::new(
        &cfg,
        law,
        Clock::replay(time.clone()),
        GatewayOptions::default(),
    )?;
    let own = cfg.bus.gateway_address;
    let period_ns = cfg.period_ns();
    let open = || std::fs::File::open(path).map_err(|e| crate::error::context(path.display(), e));
    // The config's interface if the log has it, else the first one in the log.
    let mentions_cfg = std::io::BufReader::new(open()?)
        .lines()
        .map_while(Result::ok)
        .any(|l| l.split_ascii_whitespace().nth(1) == Some(cfg.transport.interface.as_str()));
    let file = open()?;
    let mut out = Outputs::new(4096);
    let mut rep = ReplayReport {
        log: path.display().to_string(),
        format: "candump",
        ..ReplayReport::default()
    };
    let mut acc = Acc {
        sum_sq: [0.0; 3],
        max_abs: [0.0; 3],
    };
    // The recorded commands: the newest valve command per section ([u; 3], blocked?).
    let mut recorded = [(0.0f64, true); 3];
    let mut t0: Option<u64> = None;
    let mut next_tick = 0u64;
    let mut interface: Option<String> = mentions_cfg.then(|| cfg.transport.interface.clone());
    let mut line_no = 0usize;
    let mut last_t = 0u64;
    let candump_error = |line: usize, message: &'static str, text: &str| GatewayError::Candump {
        path: path.display().to_string(),
        line,
        message,
        text: text.chars().take(120).collect(),
    };
    for line in std::io::BufReader::new(file).lines() {
        line_no += 1;
        let line =
            line.map_err(|e| crate::error::context(format!("{}:{line_no}", path.display()), e))?;
        let parsed =
            crate::candump::parse_line(&line).map_err(|e| candump_error(line_no, e.0, &line))?;
        let (t_unix, frame) = match parsed {
            crate::candump::DumpLine::Blank => continue,
            crate::candump::DumpLine::Other { .. } => {
                rep.other_frames += 1;
                continue;
            }
            crate::candump::DumpLine::Frame {
                t_unix_ns,
                interface: iface,
                frame,
            } => {
                let want = interface.get_or_insert_with(|| iface.to_string());
                if want != iface {
                    rep.other_frames += 1;
                    continue;
                }
                (t_unix_ns, frame)
            }
        };
        // Core time: ns since the first frame, plus one period so the first tick is not 0.
        let base = *t0.get_or_insert(t_unix);
        let Some(t) = t_unix.checked_sub(base).map(|d| d + period_ns) else {
            return Err(candump_error(
                line_no,
                "time stamp earlier than the line before (a log of one interface runs forward)",
                &line,
            ));
        };
        if t < last_t {
            return Err(candump_error(
                line_no,
                "time stamp earlier than the line before (a log of one interface runs forward)",
                &line,
            ));
        }
        if t - last_t > MAX_GAP_NS {
            return Err(candump_error(
                line_no,
                "more than 600 s without a frame before this line (two sessions in one file?)",
                &line,
            ));
        }
        last_t = t;
        if next_tick == 0 {
            next_tick = t;
        }
        while next_tick <= t {
            time.set_ns(next_tick);
            gw.tick(next_tick, &mut out);
            gw.after_send();
            rep.ticks_replayed += 1;
            if let Some(c) = out.records.iter().rev().find_map(|r| match r {
                Record::Command(c) => Some(*c),
                _ => None,
            }) {
                compare_recorded(&recorded, &c, &mut rep, &mut acc);
            }
            out.clear();
            next_tick += period_ns;
        }
        let sa = drivers::J1939Id::from_frame(&frame).map(|id| id.source());
        if sa == Ok(own) {
            rep.own_frames += 1;
            if let Ok(drivers::busmap::BusMessage::ValveCommand { joint, command }) =
                gw.bus_map().classify(&frame)
            {
                recorded[joint as usize] = (
                    command.to_u(),
                    command.state == drivers::valve::ValveState::Block,
                );
            }
            continue;
        }
        time.set_ns(t);
        gw.handle_can(t, 0, &frame, Some(t), &mut out);
        rep.frames += 1;
        out.clear();
    }
    if rep.frames == 0 && rep.own_frames == 0 {
        return Err(GatewayError::CandumpEmpty {
            path: path.display().to_string(),
        });
    }
    rep.ticks_recorded = rep.ticks_replayed;
    rep.replayed_faults = gw.faults().bits();
    rep.interface = interface;
    let n = rep.compared_ticks.max(1) as f64;
    rep.valves = Diff {
        rms: acc.sum_sq.map(|s| (s / n).sqrt()),
        max_abs: acc.max_abs,
    };
    Ok(rep)
}

/// The longest gap between two frames a candump replay ticks through.
const MAX_GAP_NS: u64 = 600_000_000_000;

/// One tick of a candump replay against the recorded valve commands.
fn compare_recorded(
    recorded: &[(f64, bool); 3],
    rp: &CommandRecord,
    rep: &mut ReplayReport,
    acc: &mut Acc,
) {
    let rec_safe = recorded.iter().all(|(u, blocked)| *blocked && *u == 0.0);
    if rec_safe != rp.safe {
        rep.safe_state_mismatch_ticks += 1;
    }
    if rec_safe {
        return;
    }
    rep.controller_ticks += 1;
    if rp.source != CommandSource::Controller {
        return;
    }
    rep.compared_ticks += 1;
    for (j, (u, _)) in recorded.iter().enumerate() {
        let d = rp.u[j] - u;
        if d.is_finite() {
            acc.sum_sq[j] += d * d;
            acc.max_abs[j] = acc.max_abs[j].max(d.abs());
        }
    }
}

/// Whether `path` is a candump log (its first line that is not blank or a comment starts
/// with `(`) rather than MCAP.
///
/// # Errors
/// The file cannot be read.
pub fn is_candump(path: &Path) -> Result<bool, GatewayError> {
    use std::io::Read as _;
    let mut head = [0u8; 512];
    let mut f = std::fs::File::open(path).map_err(|e| crate::error::context(path.display(), e))?;
    let n = f
        .read(&mut head)
        .map_err(|e| crate::error::context(path.display(), e))?;
    Ok(crate::candump::looks_like_candump(&head[..n]))
}

fn compare(
    rec: &CommandRecord,
    rp: &CommandRecord,
    rec_mode: Mode,
    rp_mode: Mode,
    rep: &mut ReplayReport,
    acc: &mut Acc,
) {
    if rec.safe != rp.safe {
        rep.safe_state_mismatch_ticks += 1;
    }
    if rec_mode != rp_mode {
        rep.mode_mismatch_ticks += 1;
    }
    if rec.source != CommandSource::Controller {
        return;
    }
    rep.controller_ticks += 1;
    if rp.source != CommandSource::Controller {
        return;
    }
    rep.compared_ticks += 1;
    for j in 0..3 {
        let d = rp.u[j] - rec.u[j];
        if d.is_finite() {
            acc.sum_sq[j] += d * d;
            acc.max_abs[j] = acc.max_abs[j].max(d.abs());
        }
    }
    let (a, b) = (rec.u[3], rp.u[3]);
    if a.is_nan() != b.is_nan() || (a - b).abs() > 1.0 {
        rep.engine_mismatch_ticks += 1;
    }
}

fn bus_event(name: &str) -> Option<crate::record::BusEvent> {
    use crate::record::BusEvent as E;
    Some(match name {
        "error_warning" => E::ErrorWarning,
        "error_passive" => E::ErrorPassive,
        "error_active" => E::ErrorActive,
        "bus_off" => E::BusOff,
        "restarted" => E::Restarted,
        "rx_overflow" => E::RxOverflow,
        "tx_failed" => E::TxFailed,
        _ => return None,
    })
}

/// The operator request behind a `/safety` record, if it shows one.
fn request_of(v: &serde_json::Value) -> Option<ModeRequest> {
    let mode = |s: &str| match s {
        "run" => Some(ModeRequest::Run),
        "collect" => Some(ModeRequest::Collect),
        "stopped" => Some(ModeRequest::Stop),
        "idle" => Some(ModeRequest::Idle),
        _ => None,
    };
    match v["event"].as_str()? {
        "reset_requested" => Some(ModeRequest::Reset),
        "request_refused" => mode(v["requested"].as_str()?),
        "mode_changed" => {
            let (from, to) = (v["from"].as_str()?, v["to"].as_str()?);
            match to {
                // Automatic transitions: a trip, the end of reset-to-start.
                "faulted" | "reset_to_start" => None,
                "idle" if from == "reset_to_start" || from == "faulted" => None,
                t => mode(t),
            }
        }
        _ => None,
    }
}

/// The config a log was recorded with (its `config` metadata), relative paths resolved
/// against `configs_dir` (the model, the task file).
///
/// # Errors
/// The log has no config metadata, or it no longer validates.
pub fn log_config(path: &Path, configs_dir: &Path) -> Result<GatewayConfig, GatewayError> {
    let mut r = LogReader::open(path)?;
    // The config metadata is written before the first message.
    let text = r
        .metadata_named("config")
        .and_then(|m| m.get("toml"))
        .cloned();
    let text = match text {
        Some(t) => t,
        None => {
            // Read on in case it comes later (older writers).
            while let Some(Ok(_)) = r.next_message() {
                if r.metadata_named("config").is_some() {
                    break;
                }
            }
            r.metadata_named("config")
                .and_then(|m| m.get("toml"))
                .cloned()
                .ok_or_else(|| {
                    GatewayError::Io(std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!("{}: no config metadata; pass --config", path.display()),
                    ))
                })?
        }
    };
    Ok(GatewayConfig::from_toml_str(&text, configs_dir)?)
}

/// The report as a table.
#[must_use]
pub fn table(r: &ReplayReport, controller: &str, fallback: Option<&str>) -> String {
    let mut s = format!(
        "replay of {} with controller {controller}{}\n",
        r.log,
        fallback.map_or(String::new(), |f| format!(" (NMPC unavailable: {f})"))
    );
    let row = |s: &mut String, k: &str, v: String| s.push_str(&format!("  {k:<34} {v}\n"));
    row(
        &mut s,
        "ticks recorded / replayed",
        format!("{} / {}", r.ticks_recorded, r.ticks_replayed),
    );
    row(&mut s, "frames fed", r.frames.to_string());
    if r.format == "candump" {
        row(
            &mut s,
            "candump: interface / own / other",
            format!(
                "{} / {} recorded gateway frames (its commands) / {} not fed",
                r.interface.as_deref().unwrap_or("-"),
                r.own_frames,
                r.other_frames
            ),
        );
        row(
            &mut s,
            "note",
            "a candump log holds no operator requests: the replayed core stays idle".into(),
        );
    }
    row(
        &mut s,
        "requests / goals reconstructed",
        format!("{} / {}", r.requests, r.goals_reconstructed),
    );
    row(
        &mut s,
        "controller ticks recorded / compared",
        format!("{} / {}", r.controller_ticks, r.compared_ticks),
    );
    row(
        &mut s,
        "valve diff RMS [swing boom arm]",
        format!(
            "{:.4} {:.4} {:.4}",
            r.valves.rms[0], r.valves.rms[1], r.valves.rms[2]
        ),
    );
    row(
        &mut s,
        "valve diff max [swing boom arm]",
        format!(
            "{:.4} {:.4} {:.4}",
            r.valves.max_abs[0], r.valves.max_abs[1], r.valves.max_abs[2]
        ),
    );
    row(
        &mut s,
        "engine request mismatches",
        r.engine_mismatch_ticks.to_string(),
    );
    row(
        &mut s,
        "safe-state mismatches",
        r.safe_state_mismatch_ticks.to_string(),
    );
    row(&mut s, "mode mismatches", r.mode_mismatch_ticks.to_string());
    row(
        &mut s,
        "faults recorded / replayed",
        format!(
            "{} / {:?}",
            if r.format == "candump" {
                "- (a candump log holds none)".to_string()
            } else {
                format!("{:?}", crate::fault::fault_names(r.recorded_faults))
            },
            crate::fault::fault_names(r.replayed_faults)
        ),
    );
    if r.truncated {
        row(
            &mut s,
            "note",
            "the log ends early (crash); replayed up to there".into(),
        );
    }
    s
}
