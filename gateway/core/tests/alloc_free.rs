//! No heap allocation after construction on the core's hot path: `handle_can`,
//! `handle_link`, `handle_bus_event`, `tick`, `after_send` — through the lockstep shell, with
//! the simulated machine, in run, collect (open and closed loop), faulted and reset-to-start.
//! A counting global allocator counts every allocation of the process while the simulation
//! steps; the sink does nothing.

mod common;

use common::*;
use drivers::link::{LinkMessage, ModeRequest};
use gateway_core::record::{BusEvent, Mode, Record};

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

fn counted(f: impl FnOnce()) -> u64 {
    testkit::counted(f).1
}

#[test]
fn the_counter_counts() {
    let n = counted(|| drop(std::hint::black_box(vec![1u8; 16])));
    assert_eq!(n, 1);
}

#[test]
fn the_core_allocates_nothing_per_tick_in_any_mode() {
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut st = Station::new(3);
    // Datagrams sealed up front (sealing is the station's business, not measured).
    // (In sequence order: the receiver's replay window only looks 64 back.)
    let mut goal = st.seal(&LinkMessage::Goal(far_goal()), 1_000_000_000);
    let mut run = st.seal(&LinkMessage::Mode(ModeRequest::Run), 1_000_000_000);
    let mut beats: Vec<Vec<u8>> = (0..2200u64)
        .map(|i| {
            st.seal(
                &LinkMessage::Heartbeat { counter: i as u32 },
                1_000_000_000 + i * 20 * MS,
            )
        })
        .collect();
    let mut sink = |_: &Record| {};
    let mut garbage = vec![0u8; 60];

    // Warm-up outside the count: every code path once.
    let t = sim.now_ns();
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut goal, out);
    g.handle_link(t, &mut run, out);
    g.handle_link(t, &mut garbage, out);
    for b in beats.iter_mut().take(200).step_by(5) {
        let t = sim.now_ns();
        let (g, out) = sim.gateway_and_outputs();
        g.handle_link(t, b, out);
        for _ in 0..5 {
            sim.step(&mut sink);
        }
    }
    let n = counted(|| {
        for (i, b) in beats.iter_mut().enumerate().skip(200).take(1300) {
            if i % 5 == 0 {
                let t = sim.now_ns();
                let (g, out) = sim.gateway_and_outputs();
                g.handle_link(t, b, out);
                // A dropped datagram now and then (not often enough to trip LinkRejects).
                if i % 100 == 0 {
                    g.handle_link(t, &mut garbage, out);
                }
            }
            sim.step(&mut sink);
        }
    });
    assert_eq!(
        sim.gateway().mode(),
        Mode::Run,
        "{:?}",
        sim.gateway().first_trip()
    );
    assert!(sim.gateway().counters().link_accepted > 100);
    assert_eq!(
        n, 0,
        "run mode with the link: {n} allocations over 1300 ticks"
    );
    assert!(sim.gateway().counters().link_drops() > 5);

    // Collect mode (alternating open and closed loop is 120 s per phase: run open loop here,
    // the closed-loop phase is measured below with the PID as the collect tracker).
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Collect);
    let n = counted(|| {
        for (i, b) in beats.iter_mut().enumerate().skip(1500).take(400) {
            if i % 5 == 0 {
                let t = sim.now_ns();
                let (g, out) = sim.gateway_and_outputs();
                g.handle_link(t, b, out);
            }
            sim.step(&mut sink);
        }
    });
    assert_eq!(
        sim.gateway().mode(),
        Mode::Collect,
        "{:?}",
        sim.gateway().first_trip()
    );
    assert_eq!(n, 0, "collect mode: {n} allocations");

    // A fault, then faulted ticks, then reset-to-start (supervised by the station's
    // heartbeat, as every motion with the link enabled).
    let n = counted(|| {
        let t = sim.now_ns();
        let (g, out) = sim.gateway_and_outputs();
        g.handle_bus_event(t, 0, BusEvent::BusOff, out);
        g.handle_bus_event(t, 0, BusEvent::Restarted, out);
        for (i, b) in beats.iter_mut().enumerate().skip(1900).take(250) {
            if i % 5 == 0 {
                let t = sim.now_ns();
                let (g, out) = sim.gateway_and_outputs();
                g.handle_link(t, b, out);
            }
            if i == 1950 {
                let t = sim.now_ns();
                sim.gateway_mut().request_mode(t, ModeRequest::Reset);
            }
            sim.step(&mut sink);
        }
    });
    assert!(
        matches!(sim.gateway().mode(), Mode::ResetToStart | Mode::Idle),
        "{:?}",
        sim.gateway().mode()
    );
    assert_eq!(n, 0, "faulted and reset-to-start: {n} allocations");
}

#[test]
fn closed_loop_collect_allocates_nothing() {
    let mut cfg = demo_cfg();
    cfg.collect.schedule = gateway_core::config::CollectSchedule::ClosedLoop;
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Collect);
    let mut sink = |_: &Record| {};
    for _ in 0..100 {
        sim.step(&mut sink);
    }
    let n = counted(|| {
        for _ in 0..1000 {
            sim.step(&mut sink);
        }
    });
    assert_eq!(
        sim.gateway().mode(),
        Mode::Collect,
        "{:?}",
        sim.gateway().first_trip()
    );
    assert_eq!(n, 0, "{n} allocations");
}
