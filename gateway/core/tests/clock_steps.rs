//! Issue 13 finding 5: wall-clock steps (NTP, `date -s`) must not touch liveness.
//!
//! The frames carry SocketCAN-like receive stamps on the simulated *wall* clock, converted by
//! the same `Clock::mono_from_unix` the real-time shell uses. The wall clock is stepped back
//! 1 s and forward 300 ms while the machine moves: no sensor timeout may trip, and a sensor
//! that then goes silent must still trip at its 50 ms timeout (not 350 ms). The link's
//! maximum-age check must compare with the live wall clock.

mod common;

use common::*;
use drivers::CanFrame;
use drivers::link::LinkMessage;
use gateway_core::record::{LinkDrop, Mode};
use gateway_core::safety::Fault;
use gateway_core::sim::Simulation;

const PERIOD: u64 = 20 * MS;
const BOOM_SA: u8 = 0xE2;

fn source(f: &CanFrame) -> u8 {
    (f.id() & 0xFF) as u8
}

fn stepping_sim() -> (Simulation, Log) {
    let cfg = demo_cfg();
    let mut sim = Simulation::new(&cfg, pid_law(&cfg), options(&cfg, false)).unwrap();
    sim.set_realtime_kernel_stamps(true);
    sim.run_for(1.0, &mut |_| {});
    let mut log = Log::default();
    start_moving(&mut sim, 1.0, &mut log);
    (sim, log)
}

#[test]
fn a_wall_clock_step_back_of_one_second_trips_nothing() {
    let (mut sim, mut log) = stepping_sim();
    sim.sim_time().step_wall_ns(-1_000_000_000);
    sim.run_for(2.0, &mut log.sink());
    assert_eq!(first_trip(&log), None);
    assert_eq!(sim.gateway().mode(), Mode::Run);
    // And back forward again (the step corrected).
    sim.sim_time().step_wall_ns(1_000_000_000);
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(first_trip(&log), None);
}

#[test]
fn a_wall_clock_step_forward_does_not_widen_the_sensor_timeout() {
    let cfg = demo_cfg();
    let timeout = u64::from(cfg.sensors.boom_timeout_ms) * MS;
    let (mut sim, mut log) = stepping_sim();
    sim.sim_time().step_wall_ns(300_000_000);
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(first_trip(&log), None);
    // The boom inclinometer falls silent.
    let t_silent = sim.now_ns();
    sim.set_rx_filter(Some(Box::new(|_, f| source(f) != BOOM_SA)));
    sim.run_for(1.0, &mut log.sink());
    let (t, f) = first_trip(&log).expect("a trip");
    assert_eq!(f, Fault::BoomSensorTimeout);
    // Its last frame came at most one of its 10 ms periods before the filter went in.
    let late = t - t_silent;
    assert!(
        late <= timeout + PERIOD,
        "boom timeout tripped {} ms after the sensor went silent (timeout {} ms)",
        late / MS,
        timeout / MS
    );
}

#[test]
fn the_link_age_is_judged_on_the_live_wall_clock() {
    let cfg = link_cfg();
    let mut sim = Simulation::new(&cfg, pid_law(&cfg), options(&cfg, true)).unwrap();
    sim.run_for(0.5, &mut |_| {});
    let mut st = Station::new(5);
    let mut counter = 0;
    // NTP corrects the gateway's wall clock by +1 s, then by -2 s: each time the station (whose
    // clock was right) stamps with the corrected wall clock, which is all the gateway may
    // compare with.
    for step in [1_000_000_000i64, -2_000_000_000] {
        sim.sim_time().step_wall_ns(step);
        sim.run_for(0.1, &mut |_| {});
        let t = sim.now_ns();
        let wall = sim.gateway().clock().unix_now_ns();
        assert_eq!(wall, sim.sim_time().wall_now_ns());
        let mut buf = [0u8; drivers::link::MAX_PACKET_LEN];
        counter += 1;
        let n = st
            .tx
            .seal(&LinkMessage::Heartbeat { counter }, wall, &mut buf)
            .unwrap();
        let (g, out) = sim.gateway_and_outputs();
        g.handle_link(t, &mut buf[..n], out);
        let c = *g.counters();
        assert_eq!(
            c.link_accepted, counter as u64,
            "step {step}: {:?}",
            c.link_dropped
        );
        // A datagram stamped older than max_age by the live clock is stale.
        let old = wall - u64::from(cfg.link.max_age_ms) * MS - 50 * MS;
        counter += 1;
        let n = st
            .tx
            .seal(&LinkMessage::Heartbeat { counter }, old, &mut buf)
            .unwrap();
        let stale_before = g.counters().link_dropped[LinkDrop::Stale as usize];
        g.handle_link(t, &mut buf[..n], out);
        assert_eq!(
            g.counters().link_dropped[LinkDrop::Stale as usize],
            stale_before + 1,
            "step {step}"
        );
        counter -= 1; // the stale one was not accepted
    }
}
