//! The `gateway` and `plant` binaries as separate processes on real SocketCAN (vcan0), driven
//! over the authenticated UDP link on loopback by this test process itself (one station
//! session for heartbeats and commands, telemetry decoded here), observed with can-utils'
//! `candump`. The scenario runs twice: with the PID baseline and with the shipped NMPC.
//!
//! 0. latency probe: with the plant running, the gateway's tick mechanism (a `timerfd` tick
//!    at `SCHED_FIFO` 10, [`gateway_core::rt::Ticker`]) and the plant's (a 1 ms tokio interval
//!    at nice -15) are timed for a few seconds; the wake-up lateness histogram is printed as
//!    one JSON line, and inside User-Mode Linux the timing overlay merged over the bench
//!    config is derived from it (natively the bench config runs unchanged);
//! 1. start-up: the gateway claims its J1939 address first (candump: its Address Claimed,
//!    250 ms of nothing from it, its Request for Address Claimed, then its valve commands),
//!    and arms (idle, no fault) once the plant's devices are verified and their sensors
//!    arrive; candump sees its valve commands and TSC1 at 50 Hz;
//! 2. goal + run over the link: the machine moves towards the goal;
//! 3. injection of one boom-inclinometer frame with figure of merit "error" (written to vcan0
//!    from this process): the gateway latches a fault and the bus carries the safe state
//!    within one tick; no resume until a reset, which re-arms at the start pose;
//! 4. a bus-off error frame written to vcan0: latched, and the controller's "restarted" error
//!    frame does not resume motion;
//! 5. fault injection: SIGKILL the plant while moving: the dead sensors trip the gateway and
//!    the safe state is on the bus within the sensor timeout plus a tick;
//! 6. SIGTERM: the gateway's last frames are the safe state, it exits 0, and its MCAP log
//!    reads back (with the NMPC: its solve times, printed).
//!
//! No process is launched once the gateway runs (every launch stalls UML's single CPU for
//! tens of ms): the key, the configs and `check-config` come first, then candump and the
//! plant, the probe, the gateway; everything after is sockets and signals from this process.
//!
//! Run through `vcan-runner` (EXCAVATOR_BIN_DIR). Reaction times are asserted with
//! tolerances and printed as one JSON line per controller.

mod common;

use std::io::Write as _;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use drivers::inclinometer::{FigureOfMerit, SlopeAxis, SlopeReading};
use drivers::j1939::Param;
use drivers::link::ModeRequest;
use drivers::{BusConfig, BusMap, BusMessage, Inclinometer, Joint};

/// The whole scenario with `controller` ("pid" or "nmpc"), attempt `attempt`. `false` when it
/// failed after the monitor saw a stall beyond what the derived overlay covers (UML only; the
/// failure is printed, and the caller tries again with a fresh probe).
fn scenario(controller: &str, attempt: u32) -> bool {
    let dir = workdir(&format!("{controller}-{attempt}"));
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let b = bench();
    let (candump, mut plant, dump_path) = start_bus(&dir);
    // The sockets this process writes with, opened before anything is measured.
    let can = {
        use socketcan::Socket;
        socketcan::CanSocket::open("vcan0").expect("vcan0")
    };

    // 0. Latency probe with the plant running, and the timing derived from it.
    let (lat_gw, lat_plant, timing) = probe_and_timing(&b);
    println!(
        "{}",
        serde_json::json!({
            "test": "gateway_on_vcan", "controller": controller, "in_uml": in_uml(),
            "latency_probe": [lat_gw.json(), lat_plant.json()],
            "timing": timing.json(),
        })
    );
    let monitor = Monitor::start();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let (gw_cfg, key) = gateway_config(&dir, controller, &timing);
        println!(
            "gateway config:\n{}",
            std::fs::read_to_string(&gw_cfg).unwrap()
        );

        let gw_log = std::fs::File::create(dir.join("gateway.stderr")).unwrap();
        let mut gateway = Proc(
            Command::new(bin("gateway"))
                .args(["run", "--config"])
                .arg(&gw_cfg)
                .args(["--rt-priority", "10"])
                .env("RUST_LOG", "info")
                .stderr(gw_log)
                .stdout(Stdio::piped())
                .spawn()
                .unwrap(),
            "gateway",
        );
        let mut station = Station::start(&key);
        station.gateway_stderr = Some(dir.join("gateway.stderr"));
        let stderr = || std::fs::read_to_string(dir.join("gateway.stderr")).unwrap_or_default();

        // 1. Armed at the start pose: the plant starts there.
        let t_armed = Instant::now();
        let v = station.until(Duration::from_secs(20), "mode idle and no fault", |v| {
            mode_is(v, "idle") && v["faults"] == 0
        });
        if let Some(st) = gateway.0.try_wait().unwrap() {
            panic!("gateway exited at start ({st}):\n{}", stderr());
        }
        println!("armed after {:.1} s: {v}", t_armed.elapsed().as_secs_f64());
        // No wait: with the NMPC the run starts before its 21-tick history is full, and its
        // first steps hold the valves at zero (not_ready) instead of tripping.

        // 2. Goal + run over the link.
        station.goal(7, [15.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        let v = station.until(Duration::from_secs(10), "mode run, goal 7", |v| {
            mode_is(v, "run") && v["goal_id"] == 7
        });
        println!("running: {v}");
        let v = station.until(Duration::from_secs(20), "swing above 5°", |v| {
            v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() > 5.0 || !mode_is(v, "run")
        });
        assert!(
            mode_is(&v, "run"),
            "the run stopped before the swing moved: {v}"
        );
        println!("moving: {v}");

        // 3. One boom inclinometer frame with FOM "error", written to vcan0.
        let mut bad = SlopeReading::new(0.6, 0.0, 10.0);
        bad.pitch = SlopeAxis {
            value: Param::Valid(0.6),
            fom: FigureOfMerit::Error,
        };
        let bad_frame = bus.encode_slope(Inclinometer::Boom, &bad);
        let t_inject = unix_us();
        send_frame(&can, &bad_frame);
        let v = station.until(Duration::from_secs(5), "mode faulted", |v| {
            mode_is(v, "faulted")
        });
        let names = faults(&v);
        assert!(
            names.iter().any(|n| n.starts_with("boom_sensor")),
            "expected a boom sensor fault: {names:?}"
        );
        println!("after injection: {names:?}");
        // Stays latched without a reset.
        std::thread::sleep(Duration::from_secs(1));
        station.mode(ModeRequest::Run);
        std::thread::sleep(Duration::from_millis(500));
        let v = station.until(Duration::from_secs(3), "still faulted", |v| {
            mode_is(v, "faulted")
        });
        assert!(
            mode_is(&v, "faulted"),
            "run request while faulted must be refused"
        );
        station.mode(ModeRequest::Reset);
        let v = station.until(Duration::from_secs(60), "re-armed idle after reset", |v| {
            mode_is(v, "idle") && v["faults"] == 0
        });
        println!("re-armed: {v}");
        let t_rearmed = unix_us();

        // 4. Bus-off error frame, then "restarted": latched, no resume. The first run after the
        // reset moves (the first tick of a mode never trips command_stale).
        station.goal(8, [-10.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        station.until(Duration::from_secs(10), "mode run, goal 8", |v| {
            mode_is(v, "run") && v["goal_id"] == 8
        });
        let v = station.until(Duration::from_secs(20), "swing below -2°", |v| {
            v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() < -2.0 || !mode_is(v, "run")
        });
        assert!(mode_is(&v, "run"), "the run after the reset stopped: {v}");
        let t_busoff = unix_us();
        write_error_frame(&can, 0x040); // CAN_ERR_BUSOFF
        let v = station.until(Duration::from_secs(5), "faulted with bus_off", |v| {
            mode_is(v, "faulted") && faults(v).iter().any(|n| n == "bus_off")
        });
        println!("bus-off: {v}");
        write_error_frame(&can, 0x100); // CAN_ERR_RESTARTED
        std::thread::sleep(Duration::from_secs(1));
        let v = station.until(
            Duration::from_secs(3),
            "still faulted after restart",
            |_| true,
        );
        assert!(
            mode_is(&v, "faulted"),
            "a controller restart must not resume motion: {v}"
        );
        let t_after_restart = unix_us();
        station.mode(ModeRequest::Reset);
        station.until(
            Duration::from_secs(60),
            "re-armed idle after the bus-off reset",
            |v| mode_is(v, "idle") && v["faults"] == 0,
        );

        // 5. Moving, then SIGKILL the plant: its sensors die.
        station.goal(9, [20.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        station.until(Duration::from_secs(10), "mode run, goal 9", |v| {
            mode_is(v, "run") && v["goal_id"] == 9
        });
        let v = station.until(Duration::from_secs(20), "swing moving", |v| {
            v["qd_rad_s"][0].as_f64().unwrap_or(0.0).abs() > 0.02 || !mode_is(v, "run")
        });
        assert!(
            mode_is(&v, "run"),
            "the run stopped before the swing moved: {v}"
        );
        let t_kill = unix_us();
        plant.0.kill().unwrap();
        let _ = plant.0.wait();
        let v = station.until(
            Duration::from_secs(5),
            "faulted after the plant died",
            |v| mode_is(v, "faulted"),
        );
        let names = faults(&v);
        assert!(names.iter().any(|n| n.ends_with("_timeout")), "{names:?}");
        println!("plant killed: {names:?}");

        // 6. SIGTERM: safe state, exit 0, counters, log.
        signal(gateway.0.id(), libc::SIGTERM);
        let end = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = gateway.0.try_wait().unwrap() {
                break s;
            }
            assert!(
                Instant::now() < end,
                "gateway ignored SIGTERM; stderr:\n{}",
                stderr()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(
            status.success(),
            "gateway exit {status}; stderr:\n{}",
            stderr()
        );
        drop(station);
        let mut summary = String::new();
        let _ = std::io::Read::read_to_string(gateway.0.stdout.as_mut().unwrap(), &mut summary);
        assert!(summary.contains("safe_state_frames_at_exit"), "{summary}");
        println!("gateway summary:\n{summary}");
        std::thread::sleep(Duration::from_millis(300));
        drop(candump);

        let dump_text = std::fs::read_to_string(&dump_path).unwrap();
        let dump = parse_candump(&dump_text);
        let cmds = valve_commands(&bus, &dump);
        assert!(!cmds.is_empty(), "candump saw no valve command");
        j1939_start_up(&bus, &dump, &dump_text, cmds[0].0);
        // Rates while armed (between re-arm and the bus-off run): 50 Hz per section.
        let armed: Vec<_> = cmds
            .iter()
            .filter(|c| c.1 == Joint::Boom && c.0 > t_rearmed && c.0 < t_busoff)
            .collect();
        let span_s = (armed.last().unwrap().0 - armed.first().unwrap().0) * 1e-6;
        let hz = (armed.len() - 1) as f64 / span_s;
        assert!((40.0..=60.0).contains(&hz), "boom commands at {hz:.1} Hz");
        let tsc1 = dump
            .iter()
            .filter(|(_, f)| matches!(bus.classify(f), Ok(BusMessage::Tsc1(_))))
            .count();
        assert!(tsc1 > 0, "candump saw no TSC1");
        // Reaction times, measured on candump's kernel timestamps.
        let react = |from: f64| safe_state_after(&cmds, from).map(|t| (t - from) * 1e-3);
        // From the injected frame itself as candump saw it.
        let t_bad = dump
            .iter()
            .find(|(t, f)| *t >= t_inject && f == &bad_frame)
            .map(|(t, _)| *t)
            .expect("candump saw the injected frame");
        let r_inject = react(t_bad).expect("safe state after the injected frame");
        let r_busoff = react(t_busoff).expect("safe state after bus-off");
        let r_kill = react(t_kill).expect("safe state after the plant died");
        // One tick (20 ms) after the event, plus UML slowness.
        assert!(
            r_inject < 150.0,
            "safe state {r_inject:.1} ms after the bad frame"
        );
        assert!(
            r_busoff < 150.0,
            "safe state {r_busoff:.1} ms after bus-off"
        );
        // Sensor timeout + one tick, plus UML slowness.
        let kill_limit = f64::from(timing.sensor_timeout_ms) + 20.0 + 130.0;
        assert!(
            r_kill < kill_limit,
            "safe state {r_kill:.1} ms after the plant died (limit {kill_limit} ms)"
        );
        assert!(
            moving_after(&cmds, t_rearmed),
            "no valve opened after the re-arm (goal 8)"
        );
        let resumed_after_restart = cmds
            .iter()
            .any(|c| c.0 > t_busoff + r_busoff * 1e3 + 1.0 && c.0 < t_after_restart && !c.3);
        assert!(
            !resumed_after_restart,
            "a valve opened between bus-off and the operator reset"
        );
        // The last frames before exit are the safe state.
        let last_boom = cmds.iter().rev().find(|c| c.1 == Joint::Boom).unwrap();
        assert!(
            last_boom.3 && last_boom.0 >= t_kill,
            "last boom command is not Block"
        );

        // The MCAP log reads back, with ticks; the controller's solve times.
        let logs: Vec<_> = std::fs::read_dir(dir.join("logs"))
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        let log = logs
            .iter()
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .expect("an MCAP log");
        let ticks = gateway_core::logging::reader::LogReader::open(log)
            .unwrap()
            .ticks()
            .filter_map(Result::ok)
            .count();
        assert!(ticks > 500, "{ticks} ticks in the log");
        let ctl = controller_stats(log);
        if controller == "nmpc" {
            assert!(
                ctl["solve_ms"]["n"].as_u64().unwrap_or(0) > 50,
                "no NMPC steps in the log: {ctl}"
            );
        }
        // What the overlay had to cover, as it happened: the largest gap between two boom
        // inclinometer frames on the bus from the probe to the plant's kill (kernel timestamps;
        // sensor timeouts), and the gateway's own tick jitter (its summary; overrun tolerance).
        let boom_t: Vec<f64> = dump
            .iter()
            .filter(|(t, f)| {
                *t < t_kill
                    && *f != bad_frame
                    && matches!(
                        bus.classify(f),
                        Ok(BusMessage::Slope {
                            sensor: Inclinometer::Boom,
                            ..
                        })
                    )
            })
            .map(|(t, _)| *t)
            .collect();
        let boom_gap_max_ms = boom_t
            .windows(2)
            .map(|w| (w[1] - w[0]) * 1e-3)
            .fold(0.0, f64::max);
        let jitter = summary
            .lines()
            .find(|l| l.contains("tick_jitter_us"))
            .map(|l| l.split_whitespace().skip(2).collect::<Vec<_>>().join(" "))
            .unwrap_or_default();

        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
        let mut o = std::io::stdout();
        let _ = writeln!(
            o,
            "{}",
            serde_json::json!({
                "test": "gateway_on_vcan", "controller": controller, "kernel": kernel.trim(),
                "in_uml": in_uml(), "valve_hz": (hz * 10.0).round() / 10.0,
                "safe_state_ms_after_bad_frame": (r_inject * 10.0).round() / 10.0,
                "safe_state_ms_after_bus_off": (r_busoff * 10.0).round() / 10.0,
                "safe_state_ms_after_plant_kill": (r_kill * 10.0).round() / 10.0,
                "log_ticks": ticks, "controller_log": ctl,
                "gateway_tick_jitter_us_p50_p99_max": jitter,
                "boom_frame_gap_max_ms": (boom_gap_max_ms * 10.0).round() / 10.0,
                "timing": timing.json(),
            })
        );
        let _ = std::fs::remove_dir_all(&dir);
    }));
    let (mon_gw, mon_plant) = monitor.stop();
    let stalled =
        mon_gw.max_ms() > timing.covered_gw_ms || mon_plant.max_ms() > timing.covered_plant_ms;
    println!(
        "{}",
        serde_json::json!({
            "test": "gateway_on_vcan", "controller": controller, "attempt": attempt,
            "passed": result.is_ok(), "stall_beyond_overlay": stalled,
            "monitor_during_scenario": [mon_gw.json(), mon_plant.json()],
            "overlay_covers_lateness_ms": {"gateway": timing.covered_gw_ms, "plant": timing.covered_plant_ms},
        })
    );
    match result {
        Ok(()) => true,
        Err(_) if stalled => {
            println!(
                "gateway_on_vcan {controller} attempt {attempt}: failed after a stall beyond the derived overlay (gateway {:.1} ms, plant {:.1} ms against {} / {} ms covered): UML's host was starved; trying again with a fresh probe",
                mon_gw.max_ms(),
                mon_plant.max_ms(),
                timing.covered_gw_ms,
                timing.covered_plant_ms
            );
            false
        }
        Err(p) => std::panic::resume_unwind(p),
    }
}

/// J1939 start-up as candump saw it (issue 16): the gateway's first frame is its Address
/// Claimed with the configured NAME; nothing else comes from its address for 250 ms; its
/// first valve command comes after that, and after its Request for Address Claimed. Prints
/// the start-up excerpt (the claims, then the first traffic).
fn j1939_start_up(bus: &BusMap, dump: &[(f64, drivers::CanFrame)], text: &str, t_first_cmd: f64) {
    use drivers::claim::{ClaimMessage, Request};
    let sa = bus.config().gateway_address;
    let own = bus.config().names.gateway.name().unwrap();
    let ours: Vec<&(f64, drivers::CanFrame)> = dump
        .iter()
        .filter(|(_, f)| f.is_extended() && (f.id() & 0xFF) as u8 == sa)
        .collect();
    let (t_claim, first) = ours.first().expect("a frame from the gateway");
    assert_eq!(
        ClaimMessage::decode(first).ok(),
        Some(ClaimMessage::AddressClaimed {
            name: own,
            source: sa,
            destination: 255
        }),
        "the gateway's first frame is not its address claim: {first:?}"
    );
    let (t_second, _) = ours[1];
    assert!(
        t_second - t_claim >= 250_000.0,
        "a frame {:.1} ms after the claim (nothing but the claim for 250 ms)",
        (t_second - t_claim) * 1e-3
    );
    let t_req = ours
        .iter()
        .find(|(_, f)| Request::decode(f).is_ok_and(|r| r.pgn == 0xEE00))
        .map(|(t, _)| *t)
        .expect("the gateway's Request for Address Claimed");
    assert!(t_claim < &t_req && t_req <= t_first_cmd);
    // The devices' claims: every address the gateway reads or commands.
    for dev in [0xE2u8, 0xE3, 0xE4, 0x80, 0x00] {
        assert!(
            dump.iter().any(|(_, f)| matches!(ClaimMessage::decode(f),
                Ok(ClaimMessage::AddressClaimed { source, .. }) if source == dev)),
            "no claim of {dev:#04x} on the bus"
        );
    }
    let lines: Vec<&str> = text.lines().collect();
    let i_claim = lines
        .iter()
        .position(|l| l.contains(" 18EEFF27#"))
        .unwrap_or(0);
    let i_cmd = parse_candump(text)
        .iter()
        .position(|(t, _)| *t >= t_first_cmd)
        .unwrap_or(i_claim);
    println!(
        "gateway_on_vcan: J1939 start-up (claim {:.1} ms before the first valve command; request {:.1} ms after the claim); candump excerpt (the plant's first frames; then from the gateway's claim, its frames and network management only, until its first valve command; then everything):",
        (t_first_cmd - t_claim) * 1e-3,
        (t_req - t_claim) * 1e-3
    );
    for l in lines.iter().take(8) {
        println!("  {l}");
    }
    println!("  ...");
    let nm = |l: &str| {
        l.split_whitespace().nth(2).is_some_and(|f| {
            f.get(6..8) == Some("27") || f.get(2..4) == Some("EE") || f.get(2..4) == Some("EA")
        })
    };
    for l in lines[i_claim..i_cmd.min(lines.len())]
        .iter()
        .filter(|l| nm(l))
    {
        println!("  {l}");
    }
    for l in &lines[i_cmd.min(lines.len())..(i_cmd + 16).min(lines.len())] {
        println!("  {l}");
    }
}

/// Attempts of a scenario: a failure is retried only when a stall beyond the overlay's
/// measured cover preceded it.
const ATTEMPTS: u32 = 3;

fn run_scenario(controller: &str) {
    for attempt in 1..=ATTEMPTS {
        if scenario(controller, attempt) {
            return;
        }
    }
    panic!("gateway_on_vcan {controller}: every attempt ran into a UML stall beyond its overlay");
}

#[test]
fn pid_gateway_and_plant_on_vcan0_driven_over_the_link_observed_by_candump() {
    run_scenario("pid");
}

#[test]
fn nmpc_gateway_and_plant_on_vcan0_driven_over_the_link_observed_by_candump() {
    run_scenario("nmpc");
}
