//! The `plant` binary as a separate process on real SocketCAN (vcan0): its virtual devices
//! send at their rates, a valve command moves the boom in the inclinometer readings, and when
//! the commands stop the valve driver blocks and the engine leaves the requested speed.
//!
//! Run through `vcan-runner`, which builds the workspace binaries and sets EXCAVATOR_BIN_DIR.
//! Inside User-Mode Linux there is one slow CPU (≈ 1.4 ms CAN round trips), so rates are
//! checked with ±30 % tolerance and every read races a timeout.

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use drivers::engine::RollingCounter;
use drivers::valve::ValveState;
use drivers::{BusConfig, BusMap, BusMessage, CanFrame, Inclinometer, Joint};
use socketcan::tokio::CanSocket;
use socketcan::{EmbeddedFrame, ExtendedId, Id};

struct Plant(Child);

impl Drop for Plant {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_plant() -> Plant {
    let dir = std::env::var("EXCAVATOR_BIN_DIR")
        .expect("EXCAVATOR_BIN_DIR unset: run through `cargo run -p vcan_tests --bin vcan-runner`");
    // The boom-raise phase needs stroke above the machine's start: from the shipped start pose
    // (boom 35°) a 3 s raise at 0.8 runs into the cylinder's end and the relief valve, which
    // drags the engine below the TSC1 check. The plant starts lower here (boom 10°, arm -90°).
    let shipped = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/excavator-22t.toml");
    let text = std::fs::read_to_string(&shipped).expect("configs/excavator-22t.toml");
    let mut out = String::new();
    let mut in_initial = false;
    for l in text.lines() {
        if l.starts_with('[') {
            in_initial = l.starts_with("[plant.initial]");
        }
        let key = l.split('=').next().unwrap_or("").trim();
        match (in_initial, key) {
            (true, "boom_deg") => out.push_str("boom_deg = 10.0\n"),
            (true, "arm_deg") => out.push_str("arm_deg = -90.0\n"),
            _ => {
                out.push_str(l);
                out.push('\n');
            }
        }
    }
    let config = std::env::temp_dir().join(format!("plant-vcan-{}.toml", std::process::id()));
    std::fs::write(&config, out).unwrap();
    let child = Command::new(PathBuf::from(dir).join("plant"))
        .arg("--config")
        .arg(&config)
        .args(["--can", "vcan0"])
        .spawn()
        .expect("starting the plant binary");
    Plant(child)
}

fn to_driver(f: &socketcan::CanFrame) -> Option<CanFrame> {
    match f.id() {
        Id::Extended(e) if f.is_data_frame() => CanFrame::new_extended(e.as_raw(), f.data()).ok(),
        _ => None,
    }
}

fn to_socket(f: &CanFrame) -> socketcan::CanFrame {
    socketcan::CanFrame::new(ExtendedId::new(f.id()).expect("29-bit"), f.data()).expect("frame")
}

/// What the test saw on the bus in one phase.
#[derive(Default)]
struct Seen {
    count: HashMap<&'static str, usize>,
    boom_pitch: Vec<(Instant, f64)>,
    engine_rpm: Vec<(Instant, f64)>,
    boom_flow_block: Option<Instant>,
}

/// Listens for `dur`, sending `commands` every 20 ms when given.
async fn phase(
    sock: &CanSocket,
    bus: &BusMap,
    dur: Duration,
    mut commands: Option<&mut dyn FnMut() -> Vec<CanFrame>>,
) -> Seen {
    let mut seen = Seen::default();
    let end = Instant::now() + dur;
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    loop {
        let now = Instant::now();
        if now >= end {
            break;
        }
        tokio::select! {
            _ = tick.tick() => {
                if let Some(c) = commands.as_mut() {
                    for f in c() {
                        sock.write_frame(to_socket(&f)).await.expect("write command");
                    }
                }
            }
            r = tokio::time::timeout(end - now, sock.read_frame()) => {
                let Ok(Ok(f)) = r else { continue };
                let Some(f) = to_driver(&f) else { continue };
                let t = Instant::now();
                let name = match bus.classify(&f) {
                    Ok(BusMessage::Slope { sensor: Inclinometer::Boom, reading }) => {
                        if let Some(p) = reading.pitch.usable() {
                            seen.boom_pitch.push((t, p));
                        }
                        "boom inclinometer"
                    }
                    Ok(BusMessage::Slope { sensor: Inclinometer::Arm, .. }) => "arm inclinometer",
                    Ok(BusMessage::Swing(_)) => "swing encoder",
                    Ok(BusMessage::Eec1(e)) => {
                        if let Some(rpm) = e.engine_speed_rpm.value() {
                            seen.engine_rpm.push((t, rpm));
                        }
                        "EEC1"
                    }
                    Ok(BusMessage::EstimatedFlow { joint, flow }) => {
                        if joint == Joint::Boom && flow.state == ValveState::Block && seen.boom_flow_block.is_none() {
                            seen.boom_flow_block = Some(t);
                        }
                        "estimated flow"
                    }
                    _ => "other",
                };
                *seen.count.entry(name).or_default() += 1;
            }
        }
    }
    seen
}

#[tokio::test(flavor = "current_thread")]
async fn plant_runs_on_vcan0_moves_on_command_and_blocks_when_commands_stop() {
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let sock = CanSocket::open("vcan0").expect("vcan0 (run through vcan-runner)");
    let mut plant = start_plant();

    // Startup: the first frame within 10 s (process start inside UML is slow).
    let t0 = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no frame from the plant within 10 s"
        );
        if let Ok(Ok(f)) = tokio::time::timeout(Duration::from_millis(500), sock.read_frame()).await
            && to_driver(&f).is_some()
        {
            break;
        }
    }

    // 1. Rates, idle machine.
    let secs = 3.0;
    let idle = phase(&sock, &bus, Duration::from_secs_f64(secs), None).await;
    println!("rates over {secs} s: {:?}", idle.count);
    for (name, hz) in [
        ("boom inclinometer", 100.0),
        ("arm inclinometer", 100.0),
        ("swing encoder", 100.0),
        ("EEC1", 50.0),
        ("estimated flow", 30.0),
    ] {
        let rate = *idle.count.get(name).unwrap_or(&0) as f64 / secs;
        assert!(
            (0.7 * hz..=1.3 * hz).contains(&rate),
            "{name}: {rate:.1} Hz, expected {hz} Hz ± 30 %"
        );
    }
    let pitch_before = idle.boom_pitch.last().expect("boom readings").1;

    // 2. Boom raise at 0.8 and the high gear, commanded every 20 ms for 3 s.
    let mut counter = RollingCounter::default();
    let mut cmd = || {
        vec![
            bus.encode_u(Joint::Swing, 0.0),
            bus.encode_u(Joint::Boom, 0.8),
            bus.encode_u(Joint::Arm, 0.0),
            bus.encode_speed_request(1750.0, counter.next_value()),
        ]
    };
    let moving = phase(&sock, &bus, Duration::from_secs(3), Some(&mut cmd)).await;
    let pitch_moving = moving.boom_pitch.last().expect("boom readings").1;
    let rpm_moving = moving.engine_rpm.last().expect("EEC1").1;
    println!(
        "boom pitch {:.2}° → {:.2}°, engine {rpm_moving:.0} rpm",
        pitch_before.to_degrees(),
        pitch_moving.to_degrees()
    );
    assert!(
        pitch_moving - pitch_before > 5f64.to_radians(),
        "the boom rose"
    );
    assert!(rpm_moving > 1650.0, "engine followed TSC1: {rpm_moving}");

    // 3. Commands stop: the driver blocks within its 200 ms timeout (+ one 100 ms report).
    let stopped_at = Instant::now();
    let quiet = phase(&sock, &bus, Duration::from_secs(2), None).await;
    let block = quiet
        .boom_flow_block
        .expect("an estimated-flow report with state Block");
    let delay = block.duration_since(stopped_at);
    println!(
        "block reported {:.0} ms after the last command",
        delay.as_secs_f64() * 1e3
    );
    assert!(delay < Duration::from_millis(500), "{delay:?}");
    // Once blocked, the boom holds (it rings around one angle): no further rise.
    let late: Vec<f64> = quiet
        .boom_pitch
        .iter()
        .filter(|(t, _)| t.duration_since(stopped_at) > Duration::from_millis(1000))
        .map(|p| p.1)
        .collect();
    let mean = late.iter().sum::<f64>() / late.len() as f64;
    let at_stop = quiet.boom_pitch.first().expect("readings").1;
    assert!(
        mean - at_stop < 2f64.to_radians(),
        "boom kept rising: {:.2}° → {:.2}°",
        at_stop.to_degrees(),
        mean.to_degrees()
    );
    // And the engine, without TSC1, heads for idle.
    let rpm_end = quiet.engine_rpm.last().expect("EEC1").1;
    assert!(
        rpm_end < rpm_moving - 300.0,
        "engine still at {rpm_end} rpm"
    );

    // 4. Clean shutdown on SIGTERM.
    let pid = plant.0.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let t_kill = Instant::now();
    loop {
        if let Some(status) = plant.0.try_wait().unwrap() {
            assert!(status.success(), "plant exited with {status}");
            break;
        }
        assert!(
            t_kill.elapsed() < Duration::from_secs(5),
            "plant ignored SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
