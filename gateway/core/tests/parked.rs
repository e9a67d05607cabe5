//! Issue 14, item 3: a parked machine (boom 10°, arm −90°: the grapple below the workspace's
//! floor, as a machine parked with its tool down is) is shown as "not armed: reset-to-start
//! needed" (`/safety` `not_armed`, [`Gateway::parked`]) while the safety behaviour stays what
//! it was: the workspace fault latches, every valve frame is Block from the first tick, a run
//! request is refused, the machine does not move until an operator reset, and reset-to-start
//! drives it back to the start pose and re-arms it.

mod common;

use common::*;
use drivers::BusMap;
use drivers::link::ModeRequest;
use gateway_core::record::{Mode, Record, SafetyEvent};
use gateway_core::safety::Fault;
use gateway_core::sim::Simulation;

const PARKED_DEG: [f64; 3] = [0.0, 10.0, -90.0];

#[test]
fn a_parked_machine_is_not_armed_and_does_not_move_until_reset_to_start() {
    let cfg = demo_cfg();
    let mut sim = Simulation::new(&cfg, pid_law(&cfg), options(&cfg, false)).unwrap();
    sim.machine_mut()
        .physics_mut()
        .reset(PARKED_DEG.map(f64::to_radians), 0.0);
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());

    // Latched as before (the workspace), shown as not armed.
    let gw = sim.gateway();
    assert_eq!(gw.mode(), Mode::Faulted);
    assert!(gw.faults().contains(Fault::Workspace), "{:?}", gw.faults());
    assert!(gw.parked());
    let events: Vec<(u64, SafetyEvent)> = log
        .0
        .iter()
        .filter_map(|r| match r {
            Record::Safety(s) => Some((s.t_ns, s.event)),
            _ => None,
        })
        .collect();
    let i_not_armed = events
        .iter()
        .position(|(_, e)| {
            matches!(
                e,
                SafetyEvent::NotArmed {
                    fault: Fault::Workspace
                }
            )
        })
        .unwrap_or_else(|| panic!("no not_armed record: {events:?}"));
    assert!(
        matches!(
            events[i_not_armed + 1].1,
            SafetyEvent::Tripped {
                fault: Fault::Workspace,
                ..
            }
        ),
        "the trip follows: {events:?}"
    );
    let (t_trip, _) = first_trip(&log).unwrap();
    let map = BusMap::new(cfg.bus).unwrap();
    assert_safe_from(&log, &map, t_trip, cfg.period_ns(), 16);

    // No motion without the reset: a run request is refused, the valves stay blocked.
    let q0 = sim.gateway().estimate().q;
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    let mut after = Log::default();
    sim.run_for(2.0, &mut after.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(after.0.iter().any(|r| matches!(
        r,
        Record::Safety(s) if matches!(s.event, SafetyEvent::RequestRefused { requested: Mode::Run, .. })
    )));
    for r in &after.0 {
        if let Record::Command(c) = r {
            assert!(c.safe, "a command while not armed: {c:?}");
        }
    }
    let q1 = sim.gateway().estimate().q;
    for j in 0..3 {
        assert!(
            (q1[j] - q0[j]).abs() < 0.2 * DEG,
            "joint {j} moved {:.3}° while not armed",
            (q1[j] - q0[j]).to_degrees()
        );
    }

    // The reset drives it back to the start pose and re-arms it.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(0.1, &mut |_| {});
    assert_eq!(sim.gateway().mode(), Mode::ResetToStart);
    assert!(!sim.gateway().parked());
    let armed = sim.run_until(60.0, &mut |_| {}, |s| s.gateway().mode() == Mode::Idle);
    assert!(
        armed,
        "reset-to-start did not arrive: {:?}",
        sim.gateway().first_trip()
    );
    assert!(sim.gateway().faults().is_empty());
    let q = sim.gateway().estimate().q;
    for (j, (q, start)) in q.iter().zip(cfg.machine.start_pose_rad()).enumerate() {
        assert!(
            (q - start).abs() < 1.0 * DEG,
            "joint {j} at {:.2}° after the reset",
            q.to_degrees()
        );
    }
    // Armed: now a run starts.
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(0.5, &mut |_| {});
    assert_eq!(sim.gateway().mode(), Mode::Run);
}

/// A machine that drove out of the workspace under the gateway is a trip, not "parked".
#[test]
fn leaving_the_workspace_while_moving_is_a_trip_not_parked() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 1.0, &mut log);
    // Teleport the machine below the floor while it runs.
    sim.machine_mut()
        .physics_mut()
        .reset(PARKED_DEG.map(f64::to_radians), 0.0);
    sim.run_for(0.5, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(!sim.gateway().parked());
    assert!(!log.0.iter().any(|r| matches!(
        r,
        Record::Safety(s) if matches!(s.event, SafetyEvent::NotArmed { .. })
    )));
}
