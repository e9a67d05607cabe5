//! The real cannelloni (2.1.2, vendored in `third_party/`, built by `vcan-runner`) between the
//! plant on vcan0 and the gateway's `udp_tunnel` transport over loopback UDP, both ways:
//!
//! ```text
//! plant ──vcan0── cannelloni -I vcan0 -L 127.0.0.1 -l 47301 -R 127.0.0.1 -r 47300 -t 1000
//!                        ▲ UDP (cannelloni format) ▼
//!                 gateway [transport] udp_tunnel, listen 127.0.0.1:47300, peer 127.0.0.1:47301
//! ```
//!
//! Sensors travel plant → vcan0 → cannelloni → UDP → gateway: the gateway arms (idle, no
//! fault). Valve commands travel gateway → UDP → cannelloni → vcan0 → plant: after a goal
//! and a run request the swing moves, and candump sees the gateway's commands on vcan0 as
//! cannelloni wrote them. `-t 1000` (1 ms buffer timeout) is the command line the README
//! gives; check-config says nothing against it, and warns (naming `batched_arrival`) for the
//! same config that leaves cannelloni at its default 100 ms.
//!
//! Everything is launched before the gateway (a launch inside UML stalls its one CPU).

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use drivers::link::ModeRequest;
use drivers::{BusConfig, BusMap, Joint};

const TUNNEL_GATEWAY: &str = "127.0.0.1:47300";
const TUNNEL_CANNELLONI_PORT: &str = "47301";

fn cannelloni_bin() -> std::path::PathBuf {
    std::env::var("CANNELLONI_BIN")
        .expect("CANNELLONI_BIN unset: run through `cargo run -p vcan_tests --bin vcan-runner`")
        .into()
}

#[test]
fn plant_cannelloni_gateway_over_udp_both_directions() {
    let dir = workdir("cannelloni");
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let b = bench();
    let (candump, _plant, dump_path) = start_bus(&dir);
    // cannelloni stands for the cab computer's bridge: at the plant's niceness, so UML's
    // single CPU does not starve it into batching.
    let _cannelloni = Proc(
        Command::new("nice")
            .args(["-n", "-15"])
            .arg(cannelloni_bin())
            .args([
                "-I",
                "vcan0",
                "-L",
                "127.0.0.1",
                "-l",
                TUNNEL_CANNELLONI_PORT,
            ])
            .args(["-R", "127.0.0.1", "-r", "47300", "-t", "1000"])
            .stdout(std::fs::File::create(dir.join("cannelloni.log")).unwrap())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starting cannelloni"),
        "cannelloni",
    );
    let (lat_gw, lat_plant, timing) = probe_and_timing(&b);
    println!(
        "{}",
        serde_json::json!({
            "test": "cannelloni", "in_uml": in_uml(),
            "latency_probe": [lat_gw.json(), lat_plant.json()], "timing": timing.json(),
        })
    );
    let transport = |t_us: Option<u32>| Extra {
        transport: format!(
            "kind = \"udp_tunnel\"\ntunnel_listen = \"{TUNNEL_GATEWAY}\"\ntunnel_peer = \"127.0.0.1:{TUNNEL_CANNELLONI_PORT}\"\n{}",
            t_us.map(|t| format!("tunnel_buffer_timeout_us = {t}\n"))
                .unwrap_or_default()
        ),
        ..Extra::default()
    };
    // check-config: cannelloni's default -t against the (overlaid) sensor timeouts warns.
    let (default_cfg, _) = gateway_config_with(&dir, "default-t", "pid", &timing, &transport(None));
    let out = Command::new(bin("gateway"))
        .arg("check-config")
        .arg(&default_cfg)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    println!("check-config with cannelloni's default -t:\n{report}");
    // Asserted where the overlay leaves the timeouts below twice cannelloni's 100 ms (natively:
    // the bench's 50 ms); the shipped config's warning is a unit test in `gateway`.
    if timing.sensor_timeout_ms < 200 {
        assert!(
            report.contains("WARNING") && report.contains("batched_arrival"),
            "no batching warning for -t 100000 against {} ms sensor timeouts:\n{report}",
            timing.sensor_timeout_ms
        );
    }
    let (cfg, key) = gateway_config_with(&dir, "gateway", "pid", &timing, &transport(Some(1000)));
    let out = Command::new(bin("gateway"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(!report.contains("WARNING"), "-t 1000 warned:\n{report}");

    let stderr_path = dir.join("gateway.stderr");
    let mut gateway = Proc(
        Command::new(bin("gateway"))
            .args(["run", "--config"])
            .arg(&cfg)
            .args(["--rt-priority", "10"])
            .env("RUST_LOG", "info")
            .stderr(std::fs::File::create(&stderr_path).unwrap())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
        "gateway",
    );
    let mut station = Station::start(&key);
    station.gateway_stderr = Some(stderr_path.clone());
    let stderr = || std::fs::read_to_string(&stderr_path).unwrap_or_default();

    // Plant → cannelloni → gateway: armed.
    let t0 = Instant::now();
    let v = station.until(Duration::from_secs(20), "mode idle and no fault", |v| {
        mode_is(v, "idle") && v["faults"] == 0
    });
    if let Some(st) = gateway.0.try_wait().unwrap() {
        panic!("gateway exited at start ({st}):\n{}", stderr());
    }
    let t_armed = t0.elapsed().as_secs_f64();
    println!("armed over the tunnel after {t_armed:.1} s: {v}");

    // Gateway → cannelloni → plant: it moves.
    let t_run = unix_us();
    station.goal(7, [15.0, 35.0, -100.0]);
    station.mode(ModeRequest::Run);
    station.until(Duration::from_secs(10), "mode run, goal 7", |v| {
        mode_is(v, "run") && v["goal_id"] == 7
    });
    let v = station.until(Duration::from_secs(20), "swing above 5°", |v| {
        v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() > 5.0 || !mode_is(v, "run")
    });
    assert!(
        mode_is(&v, "run"),
        "the run over the tunnel stopped: {v}\n{}",
        stderr()
    );
    println!("moving over the tunnel: {v}");

    signal(gateway.0.id(), libc::SIGTERM);
    let end = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(s) = gateway.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < end,
            "gateway ignored SIGTERM:\n{}",
            stderr()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "gateway exit {status}:\n{}", stderr());
    drop(station);
    std::thread::sleep(Duration::from_millis(300));
    drop(candump);

    // On vcan0 the gateway's commands, as cannelloni wrote them: opening after the run request.
    let dump = parse_candump(&std::fs::read_to_string(&dump_path).unwrap());
    let cmds = valve_commands(&bus, &dump);
    let swing_open = cmds
        .iter()
        .filter(|c| c.1 == Joint::Swing && c.0 > t_run && !c.3)
        .count();
    assert!(
        swing_open > 10,
        "{swing_open} open swing commands on vcan0 after the run request"
    );
    let span = cmds
        .iter()
        .filter(|c| c.1 == Joint::Boom)
        .map(|c| c.0)
        .fold((f64::MAX, f64::MIN), |(a, b), t| (a.min(t), b.max(t)));
    let n_boom = cmds.iter().filter(|c| c.1 == Joint::Boom).count();
    let hz = (n_boom as f64 - 1.0) / ((span.1 - span.0) * 1e-6);
    // Inside UML a stall of cannelloni's process can still put a few frames of one id into
    // one datagram even at -t 1000: the gateway then says so (once) and re-spaces them; the
    // run above went on without a trip either way.
    let batched_seen = stderr().contains("frames with id");
    println!(
        "{}",
        serde_json::json!({
            "test": "cannelloni", "in_uml": in_uml(), "armed_after_s": t_armed,
            "boom_commands_on_vcan0_hz": (hz * 10.0).round() / 10.0,
            "open_swing_commands_after_run": swing_open,
            "gateway_reported_batched_datagram": batched_seen,
        })
    );
    assert!(
        (35.0..=60.0).contains(&hz),
        "boom commands at {hz:.1} Hz on vcan0"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
