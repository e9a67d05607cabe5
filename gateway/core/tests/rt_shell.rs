//! The real-time shell in real time: the core on the tokio loop, the simulated machine on
//! another thread behind the in-process channel bus, and a remote station on loopback UDP
//! speaking the authenticated link. Checks the 50 Hz tick, the link (mode request,
//! telemetry, a forged datagram dropped and counted, an oversized one dropped at the socket),
//! and that shutdown leaves the safe state as the last frames on the bus.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use drivers::BusMessage;
use drivers::link::{
    AuthSuite, Direction, LinkKey, LinkMessage, LinkReceiver, LinkSender, MAX_PACKET_LEN,
    ModeRequest, OperatingMode, ReceiverLimits,
};
use drivers::valve::ValveState;
use gateway_core::clock::Clock;
use gateway_core::config::GatewayConfig;
use gateway_core::control::{ControlError, ControlInput, ControlLaw, ControlOutput, ControlStep};
use gateway_core::core::{Gateway, GatewayOptions};
use gateway_core::link::LinkEndpoint;
use gateway_core::outputs::Outputs;
use gateway_core::rt::{self, RtIo, RtStats};
use gateway_core::transport::{CanPort, Transport, channel};

/// A law that holds still: zero valve command at the lowest gear.
struct Hold {
    rpm: f64,
}

impl ControlStep for Hold {
    fn horizon(&self) -> usize {
        10
    }
    fn start_task(&mut self) {}
    fn observe(&mut self, _: &ControlInput<'_>) -> Result<(), ControlError> {
        Ok(())
    }
    fn step(&mut self, _: &ControlInput<'_>, out: &mut ControlOutput) -> Result<(), ControlError> {
        out.u = [0.0; 3];
        out.engine_rpm = self.rpm;
        Ok(())
    }
}

fn config() -> GatewayConfig {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    GatewayConfig::embedded_demo(&dir).unwrap()
}

/// The simulated machine at the gateway's start pose (the plant file's own initial pose is for
/// other scenarios), in real time behind the channel bus.
fn spawn_plant(
    cfg: &GatewayConfig,
    peer: channel::ChannelPeer,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<channel::PeerLog> {
    let mut plant_cfg = cfg.plant.clone().expect("demo config has [plant]");
    plant_cfg.initial.swing_deg = cfg.machine.start_pose_deg[0];
    plant_cfg.initial.boom_deg = cfg.machine.start_pose_deg[1];
    plant_cfg.initial.arm_deg = cfg.machine.start_pose_deg[2];
    let tables = plant::MachineTables {
        plant: plant_cfg,
        kinematics: cfg.kinematics,
        bus: cfg.bus,
    };
    channel::spawn_simulated_machine(&tables, peer, stop, Duration::from_micros(500), true, None)
        .unwrap()
}

#[test]
fn shell_ticks_at_50_hz_serves_the_link_and_leaves_the_safe_state() {
    let mut cfg = config();
    cfg.link.enabled = true;
    let key = LinkKey::from_bytes([0x5A; 32]);
    let clock = Clock::monotonic();
    let opts = GatewayOptions {
        link_key: Some(key.clone()),
        link_session: drivers::link::SessionId::from_bytes([0xEE; 16]),
        ..GatewayOptions::default()
    };
    let rpm = cfg.machine.gears_rpm[0];
    let mut gw = Gateway::new(
        &cfg,
        ControlLaw::Custom(Box::new(Hold { rpm })),
        clock.clone(),
        opts,
    )
    .unwrap();
    let (port, peer) = channel::pair(1024);
    let stop = Arc::new(AtomicBool::new(false));
    let plant = spawn_plant(&cfg, peer, stop.clone());

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let station_sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let station_addr = station_sock.local_addr().unwrap();
    let gw_sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let gw_addr = gw_sock.local_addr().unwrap();

    let (stats, telemetry) = rt.block_on(async {
        let mut io = RtIo {
            transport: Transport::from_port(CanPort::Channel(port), "sim0"),
            link: Some(LinkEndpoint::from_std(gw_sock, Some(station_addr)).unwrap()),
            log: None,
            live: None,
            state: None,
            journal: None,
        };
        let mut out = Outputs::new(4096);
        let mut stats = RtStats::default();
        let station = async {
            station_sock.set_nonblocking(true).unwrap();
            let s = tokio::net::UdpSocket::from_std(station_sock).unwrap();
            let unix = || {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap()
                    .as_nanos() as u64
            };
            let mut tx = LinkSender::new(
                &key,
                AuthSuite::ChaCha20Poly1305,
                Direction::StationToGateway,
                drivers::link::SessionId::from_bytes([77; 16]),
            );
            let mut rx = LinkReceiver::new(
                &key,
                AuthSuite::ChaCha20Poly1305,
                Direction::GatewayToStation,
                ReceiverLimits {
                    max_age_ns: 500_000_000,
                    max_future_ns: 100_000_000,
                },
            );
            let mut buf = [0u8; MAX_PACKET_LEN];
            let mut telemetry = Vec::new();
            let t0 = Instant::now();
            let mut k = 0u32;
            while t0.elapsed() < Duration::from_millis(2500) {
                // Heartbeat every 100 ms; run request at 0.5 s; a forged packet at 1 s; an
                // oversized datagram at 1.2 s.
                let n = tx
                    .seal(&LinkMessage::Heartbeat { counter: k }, unix(), &mut buf)
                    .unwrap();
                s.send_to(&buf[..n], gw_addr).await.unwrap();
                if k == 5 {
                    let n = tx
                        .seal(&LinkMessage::Mode(ModeRequest::Run), unix(), &mut buf)
                        .unwrap();
                    s.send_to(&buf[..n], gw_addr).await.unwrap();
                }
                if k == 10 {
                    let n = tx
                        .seal(&LinkMessage::Heartbeat { counter: 999 }, unix(), &mut buf)
                        .unwrap();
                    buf[n - 1] ^= 0x01;
                    s.send_to(&buf[..n], gw_addr).await.unwrap();
                }
                if k == 12 {
                    s.send_to(&[0u8; MAX_PACKET_LEN + 10], gw_addr)
                        .await
                        .unwrap();
                }
                k += 1;
                let until = tokio::time::Instant::now() + Duration::from_millis(100);
                loop {
                    let r = tokio::time::timeout_at(until, s.recv_from(&mut buf)).await;
                    let Ok(Ok((n, _))) = r else { break };
                    if let Ok(p) = rx.open(&mut buf[..n], unix())
                        && let LinkMessage::Telemetry(t) = p.msg
                    {
                        telemetry.push((t0.elapsed(), t));
                    }
                }
            }
            telemetry
        };
        let shutdown = tokio::time::sleep(Duration::from_millis(2600));
        let (exit, telemetry) = tokio::join!(
            rt::run(
                &mut gw,
                cfg.period_ns(),
                &mut io,
                &mut out,
                &mut stats,
                shutdown
            ),
            station
        );
        assert_eq!(exit.unwrap(), rt::Exit::Shutdown);
        stats.tx_dropped += io.link.as_ref().unwrap().counters().rx_oversize * 1000;
        (stats, telemetry)
    });
    stop.store(true, Ordering::Relaxed);
    let frames = plant.join().unwrap().received;

    // 2.6 s at 50 Hz.
    assert!((125..=131).contains(&stats.ticks), "{} ticks", stats.ticks);
    assert_eq!(stats.missed_ticks, 0);
    // The oversized datagram was counted at the socket (folded into tx_dropped above).
    assert_eq!(
        stats.tx_dropped, 1000,
        "one oversized datagram, no frame dropped"
    );
    let c = gw.counters();
    assert_eq!(
        c.link_dropped[gateway_core::record::LinkDrop::Tag as usize],
        1,
        "{c:?}"
    );
    assert!(c.link_accepted >= 24, "{c:?}");

    // Telemetry at the configured period, showing the run request took effect.
    let period_ms = f64::from(cfg.link.telemetry_period_ms);
    let expect = 2500.0 / period_ms;
    assert!(
        (telemetry.len() as f64) > 0.8 * expect && (telemetry.len() as f64) < 1.2 * expect,
        "{} telemetry datagrams in 2.5 s at {period_ms} ms",
        telemetry.len()
    );
    let modes: Vec<_> = telemetry
        .iter()
        .map(|(d, t)| (d.as_millis(), t.mode, t.faults))
        .collect();
    assert!(
        telemetry.iter().any(|(_, t)| t.mode == OperatingMode::Run),
        "mode never became run: {modes:?}"
    );

    // Valve commands for all three sections at 50 Hz reached the machine.
    let map = gw.bus_map();
    let valves: Vec<_> = frames
        .iter()
        .filter_map(|(t, f)| match map.classify(f) {
            Ok(BusMessage::ValveCommand { joint, command }) => Some((*t, joint, command)),
            _ => None,
        })
        .collect();
    // 2.6 s at 50 Hz, less the first 250 ms (and the tick that notices it) while the
    // address claim settles: nothing but the claim goes out before.
    let per_joint = valves.len() / 3;
    assert!(
        (105..=122).contains(&per_joint),
        "{per_joint} commands per section"
    );
    // The last command of every section is Block with zero flow: the safe state at exit.
    for j in drivers::Joint::ALL {
        let last = valves.iter().rev().find(|(_, jj, _)| *jj == j).unwrap();
        assert_eq!(last.2.state, ValveState::Block, "{j:?}");
        assert_eq!(last.2.to_u(), 0.0);
    }
    assert_eq!(stats.shutdown_frames, 4);
    // And the TSC1 override is released.
    let last_tsc1 = frames
        .iter()
        .rev()
        .find_map(|(_, f)| match map.classify(f) {
            Ok(BusMessage::Tsc1(t)) => Some(t),
            _ => None,
        })
        .unwrap();
    assert_eq!(
        last_tsc1.override_mode,
        drivers::engine::OverrideMode::Disabled
    );
    println!(
        "{{\"test\":\"rt_shell\",\"ticks\":{},\"jitter_us_p99\":{},\"tick_to_tx_us_p99\":{},\"rx_to_handled_us_p99\":{}}}",
        stats.ticks,
        stats.jitter.percentile_us(0.99),
        stats.tick_to_tx.percentile_us(0.99),
        stats.rx_to_handled.percentile_us(0.99)
    );
}

/// A "disk" that takes `cap` bytes, then fails every write with ENOSPC.
struct FullAfter {
    cap: u64,
    pos: u64,
    len: u64,
}

impl std::io::Write for FullAfter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.pos + buf.len() as u64 > self.cap {
            return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
        }
        self.pos += buf.len() as u64;
        self.len = self.len.max(self.pos);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl std::io::Seek for FullAfter {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.pos = match pos {
            std::io::SeekFrom::Start(p) => p,
            std::io::SeekFrom::End(o) => self.len.saturating_add_signed(o),
            std::io::SeekFrom::Current(o) => self.pos.saturating_add_signed(o),
        };
        Ok(self.pos)
    }
}

/// Issue 13 finding 6 (c): the disk fills during a run; the shell reports the writer's state
/// and the core latches `log_failure` (visible in the faults, telemetry and the exit status).
#[test]
fn a_log_that_fails_during_the_run_latches_log_failure() {
    use gateway_core::logging::{LogGuard, LogOptions, LogState, LogWriter};
    let cfg = config();
    let mut gw = Gateway::new(
        &cfg,
        ControlLaw::Custom(Box::new(Hold {
            rpm: cfg.machine.gears_rpm[0],
        })),
        Clock::monotonic(),
        GatewayOptions::default(),
    )
    .unwrap();
    let writer = LogWriter::create_on(
        LogOptions {
            path: "/full-disk/gateway.mcap".into(),
            compression: gateway_core::config::Compression::None,
            chunk_period_ms: 100,
            queue_records: 1 << 16,
            bus_names: vec!["sim0".into()],
            unix_offset_ns: 0,
            metadata: Vec::new(),
        },
        Box::new(FullAfter {
            cap: 64 << 10,
            pos: 0,
            len: 0,
        }),
        LogGuard::none(),
    )
    .unwrap();
    let (port, peer) = channel::pair(1024);
    let stop = Arc::new(AtomicBool::new(false));
    let plant = spawn_plant(&cfg, peer, stop.clone());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut io = RtIo {
            transport: Transport::from_port(CanPort::Channel(port), "sim0"),
            link: None,
            log: Some(writer.sink()),
            live: None,
            state: None,
            journal: None,
        };
        let mut out = Outputs::new(4096);
        let mut stats = RtStats::default();
        let shutdown = tokio::time::sleep(Duration::from_millis(2000));
        let exit = rt::run(
            &mut gw,
            cfg.period_ns(),
            &mut io,
            &mut out,
            &mut stats,
            shutdown,
        )
        .await;
        assert_eq!(exit.unwrap(), rt::Exit::Shutdown);
    });
    stop.store(true, Ordering::Relaxed);
    let _ = plant.join();
    let summary = writer.finish(Vec::new()).unwrap();
    assert_eq!(summary.state, Some(LogState::WriteFailed), "{summary:?}");
    assert!(
        gw.faults()
            .contains(gateway_core::safety::Fault::LogFailure),
        "{:?}",
        gw.faults()
    );
    assert_eq!(gw.mode(), gateway_core::record::Mode::Faulted);
    assert_eq!(gw.log_state(), Some(LogState::WriteFailed));
}
