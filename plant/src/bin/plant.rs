//! `plant`: the simulated excavator on a real bus.
//!
//! ```text
//! plant --config configs/excavator-22t.toml --can vcan0          # SocketCAN, real time
//! plant --config configs/excavator-22t.toml --udp 0.0.0.0:20000:10.0.0.2:20000
//!                                                # cannelloni CAN-over-UDP: listen:peer
//! plant --can vcan0 --payload-at 12.0:1500 --payload-at 30:0      # attach 1.5 t at 12 s, release at 30 s
//! plant bench --json                             # real-time factor, one JSON line per result
//! plant --can vcan0 --inject 127.0.0.1:47200      # fault injection: `echo "boom frozen" | nc -u 127.0.0.1 47200`
//! ```
//! With `--inject ADDR` the plant takes fault-injection commands, one per UDP datagram
//! (`plant::inject`: `boom silent`, `swing offset 10`, `valve boom stuck -0.4`, `clear all`, …),
//! applies each on receipt and answers `ok` or `error: …` to the sender. Meant for loopback:
//! anyone who can reach the port can break the simulated machine.
//! The machine itself is `plant::SimulatedMachine` (sans-I/O); this binary only moves frames
//! between it and a socket and feeds it the wall clock. The payload can also be attached and
//! released over the bus with the simulation-only payload message (`configs/excavator.dbc`,
//! `SIM_Payload`).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use drivers::{CanFrame, Joint};
use plant::{Inputs, MachineTables, Physics, SimulatedMachine};
use socketcan::{EmbeddedFrame, ExtendedId, Frame, Id, StandardId};

#[derive(Parser, Debug)]
#[command(
    about = "Simulated 22-t excavator: physics behind virtual ECUs on SocketCAN or CAN-over-UDP"
)]
struct Args {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// Machine TOML ([plant], [kinematics] and [bus] are read).
    #[arg(long, default_value = "configs/excavator-22t.toml", global = true)]
    config: PathBuf,
    /// SocketCAN interface to run on (e.g. vcan0).
    #[arg(long, conflicts_with = "udp")]
    can: Option<String>,
    /// Cannelloni CAN-over-UDP tunnel: `LISTEN:PEER`, e.g. `0.0.0.0:20000:192.168.1.10:20000`.
    #[arg(long)]
    udp: Option<String>,
    /// Attach (KG > 0) or release (KG = 0) the payload at simulated time T seconds; repeatable.
    #[arg(long = "payload-at", value_name = "T:KG")]
    payload_at: Vec<String>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Take fault-injection commands on this UDP address (e.g. 127.0.0.1:47200).
    #[arg(long, value_name = "ADDR")]
    inject: Option<SocketAddr>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Measure the real-time factor with all hydraulics working.
    Bench {
        /// Print one JSON line per result (the only output format; kept for the documented CLI).
        #[arg(long)]
        json: bool,
        /// Simulated seconds per measurement.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
    },
}

fn main() -> Result<()> {
    let args = Args::parse();
    let tables = MachineTables::load(&args.config)
        .with_context(|| format!("loading {}", args.config.display()))?;
    if let Some(Cmd::Bench { json: _, seconds }) = args.cmd {
        return bench(&tables, seconds);
    }
    let mut schedule = parse_payload_schedule(&args.payload_at)?;
    schedule.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Tokio sockets register with the reactor when they are opened: open them inside it.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let transport = match (&args.can, &args.udp) {
            (Some(iface), None) => {
                let sock = socketcan::tokio::CanSocket::open(iface)
                    .with_context(|| format!("opening SocketCAN interface {iface}"))?;
                // The devices listen to the gateway (valve commands, TSC1, payload: all from
                // its source address) and to J1939 network management from anyone (Address
                // Claimed / Cannot Claim, PGN 60928, and Request, 59904, so a contender for a
                // device's address is seen), as their controllers filter in hardware: other
                // traffic, a flood included, never reaches this loop.
                let sa = u32::from(tables.bus.gateway_address);
                let eff = 0x8000_0000; // CAN_EFF_FLAG
                // PF (with DP/EDP) only: any priority, destination and source.
                let pf_mask = eff | 0x03FF_0000;
                socketcan::SocketOptions::set_filters(
                    &sock,
                    &[
                        socketcan::CanFilter::new(eff | sa, eff | 0xFF),
                        socketcan::CanFilter::new(eff | 0x00EE_0000, pf_mask),
                        socketcan::CanFilter::new(eff | 0x00EA_0000, pf_mask),
                    ],
                )
                .with_context(|| format!("setting the receive filter on {iface}"))?;
                Transport::Can(sock)
            }
            (None, Some(spec)) => {
                let (listen, peer) = parse_udp(spec)?;
                let sock = std::net::UdpSocket::bind(listen)
                    .with_context(|| format!("binding {listen}"))?;
                sock.set_nonblocking(true)?;
                Transport::Udp { sock, peer, seq: 0 }
            }
            _ => bail!("give --can IFACE or --udp LISTEN:PEER (or the bench subcommand)"),
        };
        let inject = match args.inject {
            Some(a) => Some(
                tokio::net::UdpSocket::bind(a)
                    .await
                    .with_context(|| format!("binding the injection port {a}"))?,
            ),
            None => None,
        };
        run(tables, transport, schedule, args.duration_s, inject).await
    })
}

fn parse_payload_schedule(items: &[String]) -> Result<Vec<(f64, f64)>> {
    items
        .iter()
        .map(|s| {
            let (t, kg) = s
                .split_once(':')
                .with_context(|| format!("--payload-at {s}: expected T:KG"))?;
            let t: f64 = t
                .trim()
                .parse()
                .with_context(|| format!("--payload-at {s}: time"))?;
            let kg: f64 = kg
                .trim()
                .parse()
                .with_context(|| format!("--payload-at {s}: mass"))?;
            if !(t >= 0.0 && t.is_finite() && (0.0..=64255.0).contains(&kg)) {
                bail!("--payload-at {s}: need T >= 0 and 0 <= KG <= 64255");
            }
            Ok((t, kg))
        })
        .collect()
}

/// Splits `LISTEN:PEER` at the colon where both halves are socket addresses.
fn parse_udp(spec: &str) -> Result<(SocketAddr, SocketAddr)> {
    for (i, _) in spec.match_indices(':') {
        if let (Ok(a), Ok(b)) = (spec[..i].parse(), spec[i + 1..].parse()) {
            return Ok((a, b));
        }
    }
    bail!("--udp {spec}: expected LISTEN:PEER, e.g. 0.0.0.0:20000:127.0.0.1:20001")
}

enum Transport {
    Can(socketcan::tokio::CanSocket),
    Udp {
        sock: std::net::UdpSocket,
        peer: SocketAddr,
        seq: u8,
    },
}

fn to_socketcan(f: &CanFrame) -> Option<socketcan::CanFrame> {
    let id: Id = if f.is_extended() {
        Id::Extended(ExtendedId::new(f.id())?)
    } else {
        Id::Standard(StandardId::new(f.id() as u16)?)
    };
    socketcan::CanFrame::new(id, f.data())
}

fn from_socketcan(f: &socketcan::CanFrame) -> Option<CanFrame> {
    if f.is_remote_frame() || f.is_error_frame() {
        return None;
    }
    match f.id() {
        Id::Extended(e) => CanFrame::new_extended(e.as_raw(), f.data()).ok(),
        Id::Standard(s) => CanFrame::new_standard(u32::from(s.as_raw()), f.data()).ok(),
    }
}

async fn run(
    tables: MachineTables,
    transport: Transport,
    schedule: Vec<(f64, f64)>,
    duration_s: Option<f64>,
    inject: Option<tokio::net::UdpSocket>,
) -> Result<()> {
    let mut machine = SimulatedMachine::new(&tables)?;
    let ramp = tables.plant.bodies.payload_ramp_s;
    let start = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut out: Vec<CanFrame> = Vec::with_capacity(256);
    let mut next_payload = 0;
    let mut tx_errors = 0u64;
    let mut rx_buf = vec![0u8; drivers::tunnel::UDP_PAYLOAD_SIZE];
    let mut tx_buf = vec![0u8; drivers::tunnel::UDP_PAYLOAD_SIZE];
    let mut rx_frames = [CanFrame::new_extended(0, &[]).expect("empty frame"); 128];
    let mut inject_buf = [0u8; 256];
    let mut injections = 0u64;
    let udp = match &transport {
        Transport::Udp { sock, .. } => Some(tokio::net::UdpSocket::from_std(sock.try_clone()?)?),
        Transport::Can(_) => None,
    };
    let mut udp_seq = match &transport {
        Transport::Udp { seq, .. } => *seq,
        Transport::Can(_) => 0,
    };
    eprintln!(
        "plant: running on {} (dt {} ms)",
        match &transport {
            Transport::Can(_) => "SocketCAN".to_string(),
            Transport::Udp { peer, .. } => format!("UDP tunnel to {peer}"),
        },
        tables.plant.sim.dt_s * 1e3
    );
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    loop {
        let now_ns = start.elapsed().as_nanos() as u64;
        if let Some(d) = duration_s
            && now_ns as f64 * 1e-9 >= d
        {
            break;
        }
        tokio::select! {
            _ = tick.tick() => {
                let now_ns = start.elapsed().as_nanos() as u64;
                while next_payload < schedule.len() && schedule[next_payload].0 * 1e9 <= now_ns as f64 {
                    machine.physics_mut().set_payload_ramped(schedule[next_payload].1, ramp);
                    next_payload += 1;
                }
                machine.advance_to(now_ns, &mut |f| out.push(f));
                match &transport {
                    Transport::Can(sock) => {
                        for f in &out {
                            let ok = match to_socketcan(f) {
                                Some(sf) => sock.write_frame(sf).await.is_ok(),
                                None => false,
                            };
                            tx_errors += u64::from(!ok);
                        }
                    }
                    Transport::Udp { peer, .. } => {
                        if let Some(u) = &udp {
                            for chunk in out.chunks(100) {
                                let n = drivers::tunnel::encode(udp_seq, chunk, &mut tx_buf)?;
                                udp_seq = udp_seq.wrapping_add(1);
                                tx_errors += u64::from(u.send_to(&tx_buf[..n], peer).await.is_err());
                            }
                        }
                    }
                }
                out.clear();
            }
            rx = recv_can(&transport) => {
                if let Some(f) = rx {
                    machine.handle_frame(start.elapsed().as_nanos() as u64, &f);
                }
            }
            rx = recv_udp(udp.as_ref(), &mut rx_buf) => {
                if let Some(n) = rx
                    && let Ok(sum) = drivers::tunnel::decode_into(&rx_buf[..n], &mut rx_frames)
                {
                    let t = start.elapsed().as_nanos() as u64;
                    for f in &rx_frames[..sum.decoded] {
                        machine.handle_frame(t, f);
                    }
                }
            }
            rx = recv_udp_from(inject.as_ref(), &mut inject_buf) => {
                if let (Some((n, from)), Some(sock)) = (rx, inject.as_ref()) {
                    let reply = match std::str::from_utf8(&inject_buf[..n])
                        .map_err(|_| "not UTF-8".to_string())
                        .and_then(|l| plant::inject::parse(l).map_err(|e| e.to_string()))
                    {
                        Ok(i) => {
                            machine.inject(i);
                            injections += 1;
                            eprintln!("plant: injected {i:?}");
                            "ok".to_string()
                        }
                        Err(e) => format!("error: {e}"),
                    };
                    let _ = sock.send_to(reply.as_bytes(), from).await;
                }
            }
            _ = tokio::signal::ctrl_c() => break,
            _ = sigterm.recv() => break,
        }
    }
    let c = machine.counters();
    eprintln!(
        "{{\"plant\":\"exit\",\"sim_s\":{:.3},\"emitted\":{},\"applied\":{},\"ignored\":{},\"dropped\":{},\"valve_timeouts\":{},\"tsc1_timeouts\":{},\"tx_errors\":{tx_errors},\"injections\":{injections}}}",
        machine.now_ns() as f64 * 1e-9,
        c.emitted,
        c.applied,
        c.ignored,
        c.dropped,
        c.valve_timeouts,
        c.tsc1_timeouts
    );
    Ok(())
}

async fn recv_can(t: &Transport) -> Option<CanFrame> {
    match t {
        Transport::Can(sock) => match sock.read_frame().await {
            Ok(f) => from_socketcan(&f),
            Err(_) => None,
        },
        Transport::Udp { .. } => std::future::pending().await,
    }
}

async fn recv_udp_from(
    u: Option<&tokio::net::UdpSocket>,
    buf: &mut [u8],
) -> Option<(usize, SocketAddr)> {
    match u {
        Some(u) => u.recv_from(buf).await.ok(),
        None => std::future::pending().await,
    }
}

async fn recv_udp(u: Option<&tokio::net::UdpSocket>, buf: &mut [u8]) -> Option<usize> {
    match u {
        Some(u) => u.recv_from(buf).await.ok().map(|(n, _)| n),
        None => std::future::pending().await,
    }
}

/// Real-time factor, measured two ways in the same run: the bare physics, and the whole
/// simulated machine (physics + virtual ECUs, commanded over frames through the codecs the
/// gateway uses). All three valves move continuously over their full range, so the pump,
/// relief, flow sharing and end stops all work.
fn bench(tables: &MachineTables, seconds: f64) -> Result<()> {
    let commands = |t: f64| -> [f64; 3] {
        [
            0.9 * (0.45 * t).sin(),
            0.95 * (0.7 * t + 0.5).sin(),
            0.95 * (0.9 * t + 1.0).sin(),
        ]
    };
    // Bare physics, after a short warm-up (page faults, caches, frequency ramp).
    let mut physics = Physics::new(&tables.plant, &tables.kinematics)?;
    let dt = physics.dt();
    for i in 0..(2.0 / dt) as u64 {
        let t = i as f64 * dt;
        physics.step(
            &Inputs {
                valves: commands(t),
                engine_speed_rpm: 1750.0,
            },
            dt,
        );
    }
    let mut physics = Physics::new(&tables.plant, &tables.kinematics)?;
    let steps = (seconds / dt).round() as u64;
    let t0 = Instant::now();
    for i in 0..steps {
        let t = i as f64 * dt;
        let gear = tables.plant.engine.gears_rpm[((t / 7.0) as usize) % 3];
        physics.step(
            &Inputs {
                valves: commands(t),
                engine_speed_rpm: gear,
            },
            dt,
        );
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "bench": "plant_physics",
            "sim_s": seconds,
            "wall_s": wall,
            "steps": steps,
            "us_per_step": wall / steps as f64 * 1e6,
            "realtime_factor": seconds / wall,
            "newton_not_converged": physics.stats().newton_not_converged,
            "efficiency_e": physics.energy().efficiency(),
        })
    );
    // Whole machine, driven through frames.
    let mut machine = SimulatedMachine::new(tables)?;
    let bus = *machine.bus();
    let mut emitted = 0u64;
    let period_ns = 20_000_000u64;
    let end_ns = (seconds * 1e9) as u64;
    let mut counter = drivers::engine::RollingCounter::default();
    let t0 = Instant::now();
    let mut t_ns = 0u64;
    while t_ns < end_ns {
        let t = t_ns as f64 * 1e-9;
        let u = commands(t);
        for (j, joint) in Joint::ALL.into_iter().enumerate() {
            machine.handle_frame(t_ns, &bus.encode_u(joint, u[j]));
        }
        let gear = tables.plant.engine.gears_rpm[((t / 7.0) as usize) % 3];
        machine.handle_frame(t_ns, &bus.encode_speed_request(gear, counter.next_value()));
        t_ns += period_ns;
        machine.advance_to(t_ns, &mut |_f| emitted += 1);
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "bench": "plant_machine",
            "sim_s": seconds,
            "wall_s": wall,
            "frames_emitted": emitted,
            "frames_dropped": machine.counters().dropped,
            "realtime_factor": seconds / wall,
            "required_realtime_factor": 200.0,
        })
    );
    Ok(())
}
