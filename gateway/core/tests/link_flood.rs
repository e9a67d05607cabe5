//! Issue 13 finding 6 (a, b): a stranger's datagrams never trip the machine (only a sustained
//! flood does, at a configured rate); authenticated anomalies still trip; drop records are
//! aggregated, so a flood writes a bounded log.

mod common;

use common::*;
use drivers::link::{LinkMessage, ModeRequest};
use gateway_core::record::{LinkDrop, LinkEvent, Mode, Record};
use gateway_core::safety::Fault;
use gateway_core::sim::Simulation;

/// Moving under the link: goal, run, heartbeats every 100 ms for 1 s.
fn moving_under_the_link() -> (Simulation, Log, Station) {
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let mut st = Station::new(77);
    let t = sim.now_ns();
    for msg in [
        LinkMessage::Goal(far_goal()),
        LinkMessage::Mode(ModeRequest::Run),
    ] {
        let mut d = st.seal(&msg, t);
        let (g, out) = sim.gateway_and_outputs();
        g.handle_link(t, &mut d, out);
    }
    for i in 0..10 {
        sim.run_for(0.1, &mut log.sink());
        heartbeat(&mut sim, &mut st, i);
    }
    assert_eq!(sim.gateway().mode(), Mode::Run, "{:?}", first_trip(&log));
    (sim, log, st)
}

fn heartbeat(sim: &mut Simulation, st: &mut Station, counter: u32) {
    let t = sim.now_ns();
    let mut d = st.seal(&LinkMessage::Heartbeat { counter }, t);
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut d, out);
}

/// Junk of every unauthenticated kind: a forged tag, garbage, a wrong version byte.
fn junk(st: &mut Station, t: u64) -> [Vec<u8>; 3] {
    let mut forged = st.seal(&LinkMessage::Mode(ModeRequest::Stop), t);
    let last = forged.len() - 1;
    forged[last] ^= 1;
    let mut version = st.seal(&LinkMessage::Heartbeat { counter: 0 }, t);
    version[2] = 0x7F;
    [forged, vec![1u8, 2, 3], version]
}

#[test]
fn a_strangers_junk_is_counted_and_dropped_never_tripped_on() {
    let (mut sim, mut log, mut st) = moving_under_the_link();
    // 30 junk datagrams in 100 ms (10 of each kind): far more than the old "3 in a second".
    for k in 0..10 {
        let t = sim.now_ns();
        for mut d in junk(&mut st, t) {
            let (g, out) = sim.gateway_and_outputs();
            g.handle_link(t, &mut d, out);
        }
        if k % 5 == 4 {
            heartbeat(&mut sim, &mut st, 100 + k);
        }
        sim.run_for(0.01, &mut log.sink());
    }
    sim.run_for(0.05, &mut log.sink());
    heartbeat(&mut sim, &mut st, 200);
    sim.run_for(0.05, &mut log.sink());
    assert_eq!(first_trip(&log), None);
    assert_eq!(sim.gateway().mode(), Mode::Run);
    let c = *sim.gateway().counters();
    assert_eq!(c.link_dropped[LinkDrop::Tag as usize], 10);
    assert_eq!(c.link_dropped[LinkDrop::Malformed as usize], 20);
}

#[test]
fn authenticated_replays_still_trip_link_rejects() {
    let (mut sim, mut log, mut st) = moving_under_the_link();
    let t = sim.now_ns();
    let good = st.seal(&LinkMessage::Heartbeat { counter: 99 }, t);
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut good.clone(), out);
    for _ in 0..3 {
        g.handle_link(t, &mut good.clone(), out);
    }
    sim.run_for(0.05, &mut log.sink());
    let (_, f) = first_trip(&log).expect("a trip");
    assert_eq!(f, Fault::LinkRejects);
    assert_eq!(
        sim.gateway().counters().link_dropped[LinkDrop::Replayed as usize],
        3
    );
}

/// A replayed header with a forged tag is junk, not an authenticated replay.
#[test]
fn a_forged_packet_claiming_an_old_sequence_number_is_junk() {
    let (mut sim, mut log, mut st) = moving_under_the_link();
    let t = sim.now_ns();
    let good = st.seal(&LinkMessage::Heartbeat { counter: 99 }, t);
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut good.clone(), out);
    for _ in 0..5 {
        let mut d = good.clone();
        let last = d.len() - 1;
        d[last] ^= 0x55;
        g.handle_link(t, &mut d, out);
    }
    sim.run_for(0.05, &mut log.sink());
    assert_eq!(first_trip(&log), None);
    assert_eq!(
        sim.gateway().counters().link_dropped[LinkDrop::Tag as usize],
        5
    );
}

/// 200 000 forged datagrams in 4 s (50 000/s): the flood trips `link_flood` once it has been
/// sustained, and the log holds a bounded number of drop records whose counts add up.
#[test]
fn a_flood_of_200k_forged_datagrams_trips_link_flood_and_writes_a_bounded_log() {
    let cfg = link_cfg();
    let (mut sim, mut log, mut st) = moving_under_the_link();
    let t0 = sim.now_ns();
    let [forged, _, _] = junk(&mut st, t0);
    let per_tick = 1_000;
    let ticks = 200;
    for k in 0..ticks {
        let t = sim.now_ns();
        let (g, out) = sim.gateway_and_outputs();
        for _ in 0..per_tick {
            g.handle_link(t, &mut forged.clone(), out);
        }
        // The station's heartbeats get through the flood.
        if k % 5 == 0 {
            heartbeat(&mut sim, &mut st, 1_000 + k);
        }
        sim.step(&mut log.sink());
    }
    sim.run_for(1.5, &mut log.sink());
    let c = *sim.gateway().counters();
    assert_eq!(c.link_dropped[LinkDrop::Tag as usize], 200_000);
    let mut records = 0u64;
    let mut counted = 0u64;
    let mut bytes = 0usize;
    let mut buf = String::new();
    for r in &log.0 {
        if let Record::Link(l) = r
            && let LinkEvent::Dropped { count, .. } = l.event
        {
            records += 1;
            counted += u64::from(count);
            buf.clear();
            gateway_core::logging::json::link(&mut buf, l);
            bytes += buf.len();
        }
    }
    eprintln!("200k forged datagrams: {records} drop records, {bytes} bytes of JSON");
    // Through the real MCAP writer (zstd), the flood's /udp/link channel stays small.
    let path = std::env::temp_dir().join(format!("gw-flood-{}.mcap", std::process::id()));
    let w = gateway_core::logging::LogWriter::create(gateway_core::logging::LogOptions {
        path: path.clone(),
        compression: gateway_core::config::Compression::Zstd,
        chunk_period_ms: 1000,
        queue_records: 1 << 16,
        bus_names: vec!["can0".into()],
        unix_offset_ns: gateway_core::clock::SIM_EPOCH_UNIX_NS,
        metadata: Vec::new(),
    })
    .unwrap();
    let sink = w.sink();
    for r in &log.0 {
        if matches!(r, Record::Link(_)) {
            sink.log_blocking(r);
        }
    }
    let summary = w.finish(Vec::new()).unwrap();
    let _ = std::fs::remove_file(&path);
    eprintln!(
        "/udp/link through the MCAP writer: {} messages, {} bytes",
        summary.total_messages(),
        summary.bytes
    );
    assert!(summary.bytes < 64 << 10, "{} bytes", summary.bytes);
    assert_eq!(counted, 200_000, "the counts add up to every drop");
    // One per second (4 s of flood), plus the first at once: ≤ 6.
    assert!(records <= 6, "{records} drop records");
    // The flood is sustained beyond the configured rate: it trips, within sustain_s + 1 s.
    let (t_trip, f) = first_trip(&log).expect("a trip");
    assert_eq!(f, Fault::LinkFlood);
    assert!(
        t_trip - t0 <= (u64::from(cfg.safety.link_flood_sustain_s) + 1) * S,
        "{} ms",
        (t_trip - t0) / MS
    );
}

/// A rate of 0 never trips on junk, however much.
#[test]
fn link_flood_rate_zero_only_counts() {
    let mut cfg = link_cfg();
    cfg.safety.link_flood_rate_per_s = 0;
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 0.5);
    let mut log = Log::default();
    let mut st = Station::new(3);
    let [forged, garbage, _] = junk(&mut st, sim.now_ns());
    for _ in 0..150 {
        let t = sim.now_ns();
        let (g, out) = sim.gateway_and_outputs();
        for _ in 0..200 {
            g.handle_link(t, &mut forged.clone(), out);
            g.handle_link(t, &mut garbage.clone(), out);
        }
        sim.step(&mut log.sink());
    }
    assert_eq!(first_trip(&log), None);
    assert_eq!(sim.gateway().counters().link_drops(), 60_000);
}
