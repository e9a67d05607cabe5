//! can-utils round trip (issue 14, item 4): a session recorded with `candump -l`, then
//!
//! 1. `gateway replay --config` of that log (the file candump wrote, not a rewrite): the
//!    plant's frames are fed, the recorded gateway's own frames are its recorded commands,
//!    and the motion the recorded gateway commanded is seen;
//! 2. the same log decoded with cantools and `configs/excavator.dbc` (the venv `vcan-runner`
//!    makes, `VCAN_CANTOOLS_PYTHON`): every sensor, valve and engine frame decodes, as many of
//!    each message as the gateway's own decoder finds, and the boom inclinometer's pitch agrees
//!    with the gateway's decoder frame by frame;
//! 3. `canplayer` plays the plant's frames of the log (the recorded gateway's taken out) into
//!    vcan0 with no plant running, and a second gateway, which never saw the real plant,
//!    follows the recorded motion: its `/state` swing angle reaches what the recorded
//!    gateway's `/state` reached.
//!
//! Launches happen before each gateway starts, as in the other vcan tests.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use drivers::link::ModeRequest;
use drivers::{BusConfig, BusMap, BusMessage};
use gateway_core::candump::{DumpLine, parse_line};

/// The gateway's J1939 source address on the bench (`[bus] gateway_address`).
const GATEWAY_SA: u32 = 0x27;

/// Sends `sig` to `p` and waits up to 10 s for it to exit.
fn stop(p: &mut Proc, sig: i32) -> std::process::ExitStatus {
    signal(p.0.id(), sig);
    let end = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(s) = p.0.try_wait().unwrap() {
            return s;
        }
        assert!(Instant::now() < end, "{} ignored signal {sig}", p.1);
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn start_gateway(dir: &Path, cfg: &Path, name: &str) -> (Proc, PathBuf) {
    let stderr_path = dir.join(format!("{name}.stderr"));
    let p = Proc(
        Command::new(bin("gateway"))
            .args(["run", "--config"])
            .arg(cfg)
            .args(["--rt-priority", "10"])
            .env("RUST_LOG", "info")
            .stderr(std::fs::File::create(&stderr_path).unwrap())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
        "gateway",
    );
    (p, stderr_path)
}

/// The only `*.mcap` in `dir`.
fn the_mcap(dir: &Path) -> PathBuf {
    let logs: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    assert_eq!(logs.len(), 1, "MCAP logs in {}: {logs:?}", dir.display());
    logs[0].clone()
}

/// `/state` swing angles (deg) of an MCAP log, in order.
fn state_swing_deg(log: &Path) -> Vec<f64> {
    let mut r = gateway_core::logging::reader::LogReader::open(log).unwrap();
    let mut v = Vec::new();
    while let Some(m) = r.next_message() {
        let m = m.unwrap();
        if m.topic == "/state"
            && let Some(q) = m.body["q_rad"][0].as_f64()
        {
            v.push(q.to_degrees());
        }
    }
    v
}

/// What cantools makes of the log: messages per name, unknown ids, the boom SSI2 pitches.
const CANTOOLS_SCRIPT: &str = r#"
import cantools, json, sys
from cantools.logreader import Parser
db = cantools.database.load_file(sys.argv[1])
counts, unknown, pitch, errors = {}, {}, [], []
with open(sys.argv[2]) as f:
    for entry in Parser(f):
        if entry is None:
            continue
        try:
            m = db.get_message_by_frame_id(entry.frame_id)
        except KeyError:
            k = '%08X' % entry.frame_id
            unknown[k] = unknown.get(k, 0) + 1
            continue
        try:
            s = m.decode(bytes(entry.data), decode_choices=False)
        except Exception as e:
            errors.append('%s %s: %s' % (m.name, bytes(entry.data).hex(), e))
            continue
        counts[m.name] = counts.get(m.name, 0) + 1
        if m.name == 'BOOM_SSI2':
            pitch.append(float(s['SSI2_PitchAngle']))
print(json.dumps({'counts': counts, 'unknown': unknown, 'boom_pitch_deg': pitch, 'errors': errors[:5]}))
"#;

#[test]
fn a_candump_l_session_replays_decodes_in_cantools_and_drives_a_gateway_through_canplayer() {
    let dir = workdir("can-utils");
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let b = bench();

    // ----- the recording: candump -l (its own file name, in `dir`), the plant, a gateway run
    let mut candump = Proc(
        Command::new("nice")
            .args(["-n", "-15", "candump", "-l", "-r", "4194304", "vcan0"])
            .current_dir(&dir)
            .spawn()
            .expect("candump (can-utils)"),
        "candump",
    );
    // candump's socket is bound before the plant claims its addresses: the log starts with
    // the plant's Address Claimed frames, which the replayed core needs (else peer_missing).
    std::thread::sleep(Duration::from_millis(500));
    let mut plant = Proc(
        Command::new("nice")
            .args(["-n", "-15"])
            .arg(bin("plant"))
            .arg("--config")
            .arg(repo().join("configs/excavator-22t.toml"))
            .args(["--can", "vcan0"])
            .spawn()
            .unwrap(),
        "plant",
    );
    let (_, _, timing) = probe_and_timing(&b);
    let (cfg, key) = gateway_config(&dir, "pid", &timing);
    let replayed_logs = dir.join("logs-canplayer");
    let (cfg2, _) = gateway_config_with(
        &dir,
        "canplayer",
        "pid",
        &timing,
        &Extra {
            logging: format!("dir = \"{}\"\n", replayed_logs.display()),
            ..Extra::default()
        },
    );
    let (mut gateway, stderr_path) = start_gateway(&dir, &cfg, "gateway");
    let mut station = Station::start(&key);
    station.gateway_stderr = Some(stderr_path.clone());
    station.until(Duration::from_secs(20), "mode idle and no fault", |v| {
        mode_is(v, "idle") && v["faults"] == 0
    });
    station.goal(7, [15.0, 35.0, -100.0]);
    station.mode(ModeRequest::Run);
    station.until(Duration::from_secs(10), "mode run, goal 7", |v| {
        mode_is(v, "run") && v["goal_id"] == 7
    });
    let v = station.until(Duration::from_secs(30), "swing above 12°", |v| {
        v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() > 12.0 || !mode_is(v, "run")
    });
    assert!(mode_is(&v, "run"), "the recorded run stopped: {v}");
    let st = stop(&mut gateway, libc::SIGTERM);
    assert!(st.success(), "gateway exit {st}");
    drop(station);
    std::thread::sleep(Duration::from_millis(300));
    stop(&mut plant, libc::SIGTERM);
    // SIGINT: candump closes its log file (SIGKILL would lose what stdio still buffers).
    stop(&mut candump, libc::SIGINT);
    let dump: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("candump-"))
        })
        .collect();
    assert_eq!(dump.len(), 1, "candump -l files: {dump:?}");
    let dump = &dump[0];
    let text = std::fs::read_to_string(dump).unwrap();
    let recorded_swing = state_swing_deg(&the_mcap(&dir.join("logs")));
    let recorded_max = recorded_swing.iter().copied().fold(f64::MIN, f64::max);
    println!(
        "recorded: {} candump lines in {}, first: {:?}; recorded /state swing max {recorded_max:.2}°",
        text.lines().count(),
        dump.display(),
        text.lines().next()
    );

    // The gateway's own decode of the log: messages per kind, boom pitches.
    let mut ours = std::collections::BTreeMap::<&str, u64>::new();
    let mut our_pitch = Vec::new();
    let mut plant_only = String::new();
    let mut n_frames = 0u64;
    for (i, l) in text.lines().enumerate() {
        let parsed = parse_line(l).unwrap_or_else(|e| panic!("line {}: {e}: {l}", i + 1));
        let DumpLine::Frame { frame, .. } = parsed else {
            continue;
        };
        n_frames += 1;
        if !(frame.is_extended() && frame.id() & 0xFF == GATEWAY_SA) {
            plant_only.push_str(l);
            plant_only.push('\n');
        }
        let kind = match bus.classify(&frame) {
            Ok(BusMessage::Slope { sensor, reading }) => {
                if sensor == drivers::Inclinometer::Boom
                    && let drivers::j1939::Param::Valid(p) = reading.pitch.value
                {
                    our_pitch.push(p.to_degrees());
                }
                "slope"
            }
            Ok(BusMessage::Swing(_)) => "swing",
            Ok(BusMessage::ValveCommand { .. }) => "valve_command",
            Ok(BusMessage::EstimatedFlow { .. }) => "estimated_flow",
            Ok(BusMessage::Tsc1(_)) => "tsc1",
            Ok(BusMessage::Eec1(_)) => "eec1",
            Ok(BusMessage::Payload(_)) => "payload",
            Ok(BusMessage::Foreign(_)) => "foreign",
            Err(_) => "undecoded",
        };
        *ours.entry(kind).or_default() += 1;
    }
    println!("gateway decoder: {ours:?}");

    // ----- 1. gateway replay of the candump -l file
    let out = Command::new(bin("gateway"))
        .arg("replay")
        .arg(dump)
        .arg("--config")
        .arg(&cfg)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "gateway replay: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let r: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    println!("gateway replay of the candump -l file: {r}");
    assert_eq!(r["format"], "candump");
    assert_eq!(r["interface"], "vcan0");
    let n_valve = ours["valve_command"];
    // The recorded gateway's frames (valve commands, TSC1, payload, claims, requests, DM1)
    // are its commands, not fed; every other frame is.
    assert_eq!(
        r["own_frames"].as_u64().unwrap(),
        n_frames - plant_only.lines().count() as u64
    );
    assert!(r["own_frames"].as_u64().unwrap() >= n_valve);
    assert_eq!(
        r["frames"].as_u64().unwrap() + r["other_frames"].as_u64().unwrap(),
        plant_only.lines().count() as u64
    );
    // The recorded gateway moved for at least a second (50 Hz).
    assert!(
        r["controller_ticks"].as_u64().unwrap() >= 50,
        "recorded motion ticks {}",
        r["controller_ticks"]
    );
    // The replayed core saw every device claim its address, as the recorded one did (its
    // valve_mismatch is expected: the recorded motion against its own safe state).
    let replayed = r["replayed_faults"].as_u64().unwrap();
    let claims = gateway_core::fault::Fault::PeerMissing.bit()
        | gateway_core::fault::Fault::PeerName.bit()
        | gateway_core::fault::Fault::AddressLost.bit();
    assert_eq!(
        replayed & claims,
        0,
        "replayed faults {:?}",
        gateway_core::fault::fault_names(replayed)
    );
    // Without --config a candump log is refused with the fix named.
    let out = Command::new(bin("gateway"))
        .arg("replay")
        .arg(dump)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--config"), "{err}");

    // ----- 2. cantools with the DBC
    let py = std::env::var("VCAN_CANTOOLS_PYTHON").expect(
        "VCAN_CANTOOLS_PYTHON unset: run through vcan-runner, which makes the cantools venv",
    );
    let out = Command::new(&py)
        .arg("-c")
        .arg(CANTOOLS_SCRIPT)
        .arg(repo().join("configs/excavator.dbc"))
        .arg(dump)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "cantools: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    let count = |names: &[&str]| -> u64 {
        names
            .iter()
            .map(|n| c["counts"][*n].as_u64().unwrap_or(0))
            .sum()
    };
    println!(
        "cantools: counts {} unknown ids {} errors {}",
        c["counts"], c["unknown"], c["errors"]
    );
    assert_eq!(
        c["errors"].as_array().map(Vec::len),
        Some(0),
        "{}",
        c["errors"]
    );
    assert_eq!(
        count(&["BOOM_SSI", "BOOM_SSI2", "ARM_SSI", "ARM_SSI2"]),
        ours["slope"]
    );
    assert_eq!(count(&["SWING_ENCODER"]), ours["swing"]);
    assert_eq!(count(&["AVC_SWING", "AVC_BOOM", "AVC_ARM"]), n_valve);
    assert_eq!(
        count(&["AVEF_SWING", "AVEF_BOOM", "AVEF_ARM"]),
        ours["estimated_flow"]
    );
    assert_eq!(count(&["TSC1"]), ours["tsc1"]);
    assert_eq!(count(&["EEC1"]), ours["eec1"]);
    assert!(n_valve > 300 && ours["swing"] > 300, "{ours:?}");
    let pitch: Vec<f64> = c["boom_pitch_deg"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(serde_json::Value::as_f64)
        .collect();
    assert_eq!(pitch.len(), our_pitch.len());
    assert!(!pitch.is_empty());
    let worst = pitch
        .iter()
        .zip(&our_pitch)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "cantools: {} boom SSI2 pitches, worst difference to the gateway's decoder {worst:.2e}°",
        pitch.len()
    );
    // One LSB of SSI2 pitch is 3.05e-5°.
    assert!(worst < 1e-4, "{worst}");

    // ----- 3. canplayer → vcan0 → a second gateway (no plant)
    let plant_log = dir.join("plant-only.log");
    std::fs::write(&plant_log, &plant_only).unwrap();
    let mut player = Proc(
        Command::new("nice")
            .args(["-n", "-15", "canplayer", "-I"])
            .arg(&plant_log)
            .spawn()
            .expect("canplayer (can-utils)"),
        "canplayer",
    );
    let (mut gateway2, stderr2) = start_gateway(&dir, &cfg2, "gateway-canplayer");
    let end = Instant::now() + Duration::from_secs(180);
    let played = loop {
        if let Some(s) = player.0.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < end, "canplayer still playing after 180 s");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(played.success(), "canplayer exit {played}");
    let st = stop(&mut gateway2, libc::SIGTERM);
    let stderr2 = std::fs::read_to_string(&stderr2).unwrap_or_default();
    assert!(
        st.code().is_some(),
        "gateway on the replayed bus: {st}\n{stderr2}"
    );
    let replayed_swing = state_swing_deg(&the_mcap(&replayed_logs));
    let replayed_max = replayed_swing.iter().copied().fold(f64::MIN, f64::max);
    println!(
        "{}",
        serde_json::json!({
            "test": "can_utils", "in_uml": in_uml(),
            "candump_lines": text.lines().count(),
            "replay": {"frames": r["frames"], "own_frames": r["own_frames"],
                       "controller_ticks": r["controller_ticks"],
                       "faults": r["replayed_faults"]},
            "cantools_boom_pitch_worst_diff_deg": worst,
            "state_samples": {"recorded": recorded_swing.len(), "canplayer": replayed_swing.len()},
            "swing_max_deg": {"recorded": recorded_max, "canplayer": replayed_max},
        })
    );
    assert!(
        replayed_swing.len() > 200,
        "{} /state samples from the replayed bus\n{stderr2}",
        replayed_swing.len()
    );
    assert!(
        (replayed_max - recorded_max).abs() < 1.0,
        "swing max: recorded {recorded_max:.2}°, on the canplayer bus {replayed_max:.2}°\n{stderr2}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
