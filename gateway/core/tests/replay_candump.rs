//! Issue 14, item 4: `gateway replay` of a can-utils log (`candump -l`). A session on the
//! in-process bus is written out as candump lines (the plant's frames and the gateway's),
//! then replayed: every plant frame is fed, the recorded gateway's frames are taken as the
//! recorded commands (not fed: they would be a second node in its name), the replayed core
//! sees the recorded bus as the recorded one did (no fault when idle, the recorded motion as
//! valve flow it did not command); a malformed line is an error naming its line number.

mod common;

use std::fmt::Write as _;
use std::path::PathBuf;

use common::*;
use gateway_core::clock::SIM_EPOCH_UNIX_NS;
use gateway_core::record::Record;
use gateway_core::replay::{is_candump, replay_candump};
use gateway_core::safety::Fault;

fn candump_line(s: &mut String, t_ns: u64, f: &drivers::CanFrame) {
    let t = SIM_EPOCH_UNIX_NS + t_ns;
    let _ = write!(
        s,
        "({}.{:06}) vcan0 {:08X}#",
        t / 1_000_000_000,
        t % 1_000_000_000 / 1000,
        f.id()
    );
    for b in f.data() {
        let _ = write!(s, "{b:02X}");
    }
    s.push('\n');
}

/// The session as `candump -l` would have logged it on the bus: (rx, tx) frame counts.
fn write_session(log: &Log, path: &PathBuf) -> (u64, u64) {
    let mut frames: Vec<(u64, bool, drivers::CanFrame)> = log
        .0
        .iter()
        .filter_map(|r| match r {
            Record::CanRx(c) => Some((c.kernel_ts_ns.unwrap_or(c.t_ns), false, c.frame)),
            Record::CanTx(c) => Some((c.t_ns, true, c.frame)),
            _ => None,
        })
        .collect();
    frames.sort_by_key(|(t, _, _)| *t);
    let mut s = String::new();
    for (t, _, f) in &frames {
        candump_line(&mut s, *t, f);
    }
    std::fs::write(path, s).unwrap();
    let tx = frames.iter().filter(|(_, tx, _)| *tx).count() as u64;
    (frames.len() as u64 - tx, tx)
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("gw-candump-{}-{name}.log", std::process::id()))
}

#[test]
fn a_candump_log_of_an_idle_session_replays_unfaulted_in_the_safe_state() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    let mut log = Log::default();
    sim.run_for(5.0, &mut log.sink());
    assert!(sim.gateway().faults().is_empty());
    let path = tmp("idle");
    let (rx, tx) = write_session(&log, &path);
    assert!(is_candump(&path).unwrap());
    let r = replay_candump(&path, &cfg, pid_law(&cfg)).unwrap();
    eprintln!("replay_candump idle: {r:?}");
    assert_eq!(r.format, "candump");
    assert_eq!(r.frames, rx);
    assert_eq!(r.own_frames, tx);
    assert_eq!(r.interface.as_deref(), Some("vcan0"));
    // 5 s at 50 Hz.
    assert!(
        (245..=252).contains(&r.ticks_replayed),
        "{}",
        r.ticks_replayed
    );
    assert_eq!(
        r.replayed_faults,
        0,
        "{:?}",
        gateway_core::fault::fault_names(r.replayed_faults)
    );
    assert_eq!(r.controller_ticks, 0);
    assert_eq!(r.safe_state_mismatch_ticks, 0);
    // The table says what a candump replay is, and that the log holds no faults of its own.
    let t = gateway_core::replay::table(&r, "pid", None);
    assert!(
        t.contains(&format!("vcan0 / {tx} recorded gateway frames")),
        "{t}"
    );
    assert!(t.contains("- (a candump log holds none) / []"), "{t}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_candump_log_of_a_moving_session_shows_the_recorded_motion() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());
    start_moving(&mut sim, 2.0, &mut log);
    let path = tmp("moving");
    write_session(&log, &path);
    let r = replay_candump(&path, &cfg, pid_law(&cfg)).unwrap();
    eprintln!(
        "replay_candump moving: ticks {} recorded motion ticks {} safe-state mismatches {} faults {:?}",
        r.ticks_replayed,
        r.controller_ticks,
        r.safe_state_mismatch_ticks,
        gateway_core::fault::fault_names(r.replayed_faults)
    );
    // The recorded gateway moved for about 2 s; the idle shadow core commanded the safe state
    // all along, and its supervisor saw valve flow it had not commanded.
    assert!(r.controller_ticks >= 90, "{}", r.controller_ticks);
    assert!(r.safe_state_mismatch_ticks >= 90);
    let faults = gateway_core::safety::FaultSet::from_bits(r.replayed_faults);
    assert!(faults.contains(Fault::ValveMismatch), "{faults:?}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_malformed_candump_line_is_an_error_naming_the_line() {
    let cfg = demo_cfg();
    let path = tmp("bad");
    std::fs::write(
        &path,
        "(1767225600.000000) vcan0 0CF029E2#0011223344556677\n\n(1767225600.010000) vcan0 0CF029E2#00112233445566\n(1767225600.020000) vcan0 0CF029E2#00112G\n",
    )
    .unwrap();
    let e = replay_candump(&path, &cfg, pid_law(&cfg))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{}:4: data is not hex", path.display())),
        "{e}"
    );
    // Time running backwards, a gap of two sessions, bytes that are not text.
    for (text, what) in [
        (
            &b"(1767225600.000000) vcan0 0CF029E2#00\n(1767225599.990000) vcan0 0CF029E2#00\n"[..],
            ":2: time stamp earlier than the line before",
        ),
        (
            b"(1767225600.000000) vcan0 0CF029E2#00\n(1767225600.010000) vcan0 0CF029E2#00\n(1767229600.000000) vcan0 0CF029E2#00\n",
            ":3: more than 600 s without a frame",
        ),
        (
            b"(1767225600.000000) vcan0 0CF029E2#00\n(1767225600.010000) vcan0 0CF\xff\xfe#00\n",
            ":2: ",
        ),
    ] {
        std::fs::write(&path, text).unwrap();
        let e = replay_candump(&path, &cfg, pid_law(&cfg)).unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_missing_or_empty_candump_log_is_an_error_naming_the_file() {
    let cfg = demo_cfg();
    let path = tmp("missing");
    let _ = std::fs::remove_file(&path);
    let shown = path.display().to_string();
    let e = replay_candump(&path, &cfg, pid_law(&cfg))
        .unwrap_err()
        .to_string();
    assert!(e.contains(&shown) && e.contains("No such file"), "{e}");
    let e = is_candump(&path).unwrap_err().to_string();
    assert!(e.contains(&shown), "{e}");
    // Nothing to replay is an error too, not an empty report.
    std::fs::write(
        &path,
        "# only a comment\n\n(1767225600.000000) vcan0 123#R\n",
    )
    .unwrap();
    let e = replay_candump(&path, &cfg, pid_law(&cfg))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{shown}: no classical CAN data frame")),
        "{e}"
    );
    let _ = std::fs::remove_file(&path);
}
