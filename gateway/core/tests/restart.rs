//! Issue 13, finding 4 (core side): faults latched when the previous run ended, and an
//! unclean end, come back at start. The core starts `Faulted` with them latched, sends only
//! the safe state, refuses run requests, and only an operator reset (reset-to-start) clears
//! them. The shell's file I/O (`gateway_core::persist`, `gateway run`) is tested in
//! `gateway/tests/restart.rs` and the module's unit tests.

mod common;

use common::*;
use drivers::link::ModeRequest;
use gateway_core::record::{Mode, Record, SafetyEvent};
use gateway_core::safety::{Fault, FaultSet};
use gateway_core::sim::Simulation;

fn restored(fs: &[Fault]) -> FaultSet {
    let mut s = FaultSet::EMPTY;
    for f in fs {
        s.insert(*f);
    }
    s
}

fn sim_restored(faults: FaultSet) -> Simulation {
    let cfg = demo_cfg();
    let mut opts = options(&cfg, false);
    opts.restored_faults = faults;
    Simulation::new(&cfg, pid_law(&cfg), opts).unwrap()
}

#[test]
fn restored_faults_come_up_faulted_and_only_a_reset_clears_them() {
    let faults = restored(&[Fault::Workspace, Fault::UncleanShutdown]);
    let mut sim = sim_restored(faults);
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert_eq!(sim.gateway().faults(), faults);
    let mut log = Log::default();
    // A run request (a task file, the link) at start: refused; nothing but the safe state.
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(3.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert_eq!(sim.gateway().faults(), faults);
    assert!(sim.gateway().u_sent().iter().all(|u| *u == 0.0));
    assert!(
        log.0
            .iter()
            .all(|r| !matches!(r, Record::Command(c) if c.u[..3].iter().any(|u| *u != 0.0)))
    );
    // The restored faults are in the log as trips at the first tick.
    for f in faults.iter() {
        assert!(
            log.0.iter().any(|r| matches!(r, Record::Safety(s) if matches!(s.event, SafetyEvent::Tripped { fault, .. } if fault == f))),
            "{f} not logged"
        );
    }
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s) if matches!(s.event, SafetyEvent::RequestRefused { requested: Mode::Run, .. }))));
    // Operator reset: reset-to-start, then idle with nothing latched.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    assert!(sim.run_until(60.0, &mut log.sink(), |s| s.gateway().mode()
        != Mode::ResetToStart
        && s.gateway().mode() != Mode::Faulted));
    assert_eq!(
        sim.gateway().mode(),
        Mode::Idle,
        "{:?}",
        sim.gateway().first_trip()
    );
    assert!(sim.gateway().faults().is_empty());
    // Re-armed: a run request is accepted again.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Run);
}

#[test]
fn a_corrupt_state_file_comes_up_faulted() {
    let mut sim = sim_restored(restored(&[Fault::StateFile]));
    sim.run_for(1.0, &mut |_| {});
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(sim.gateway().faults().contains(Fault::StateFile));
}

#[test]
fn nothing_restored_comes_up_idle() {
    let mut sim = sim_restored(FaultSet::EMPTY);
    sim.run_for(1.0, &mut |_| {});
    assert_eq!(sim.gateway().mode(), Mode::Idle);
}

#[test]
fn faults_cleared_by_a_reset_stay_owed_until_reset_to_start_completes() {
    let faults = restored(&[Fault::BusOff]);
    let mut sim = sim_restored(faults);
    sim.run_for(1.0, &mut |_| {});
    assert_eq!(sim.gateway().persistent_faults(), faults);
    // Move away from the start pose first (reset-to-start then has work to do): not possible
    // while faulted, so check right after the reset is applied.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(0.02, &mut |_| {});
    assert_eq!(sim.gateway().mode(), Mode::ResetToStart);
    assert!(sim.gateway().faults().is_empty());
    // A restart now (clean exit or crash) must not come up armed.
    assert_eq!(sim.gateway().persistent_faults(), faults);
    assert!(sim.run_until(60.0, &mut |_| {}, |s| s.gateway().mode() == Mode::Idle));
    assert!(sim.gateway().persistent_faults().is_empty());
}
