//! Closed loop on the simulated machine in simulated time: the scrap-handling task with the
//! PID baseline, determinism of the lockstep shell.

mod common;

use common::*;
use gateway_core::record::Record;

#[test]
fn pid_runs_the_scrap_handling_task() {
    let mut cfg = demo_cfg();
    cfg.controller.mode = controller::config::Mode::Pid;
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    let mut log = Log::default();
    let report = sim.run_task(task().goal, 1.0, 180.0, &mut log.sink());
    eprintln!("{report:#?}");
    assert!(report.completed, "{report:#?}");
    assert_eq!(report.waypoints.len(), 5);
    for w in &report.waypoints {
        assert!(
            w.reached && w.final_error_rad <= cfg.task.reach_tolerance_rad,
            "{w:?}"
        );
    }
    // The payload went on at the grasp point and off at the truck, on the bus.
    let payload: Vec<bool> = log
        .0
        .iter()
        .filter_map(|r| match r {
            Record::Task(t) => match t.event {
                gateway_core::record::TaskEvent::Payload { attached, .. } => Some(attached),
                _ => None,
            },
            _ => None,
        })
        .collect();
    assert_eq!(payload, [true, false]);
    assert!(report.flow_efficiency > 0.0 && report.flow_efficiency <= 1.0);
    assert!(report.engine_energy_j > 0.0);
}

fn fingerprint(cfg: &gateway_core::config::GatewayConfig, seconds: f64) -> (u64, usize) {
    use std::hash::{Hash, Hasher};
    let mut sim = sim_with(cfg, pid_law(cfg), false, 1.0);
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, task().goal);
    sim.gateway_mut()
        .request_mode(t, drivers::link::ModeRequest::Run);
    let mut h = std::collections::hash_map::DefaultHasher::new();
    let mut n = 0;
    sim.run_for(seconds, &mut |r: &Record| {
        // Debug prints every float exactly (shortest round-trip form) and NaN as NaN.
        format!("{r:?}").hash(&mut h);
        n += 1;
    });
    (h.finish(), n)
}

#[test]
fn the_lockstep_shell_is_deterministic() {
    let cfg = demo_cfg();
    let a = fingerprint(&cfg, 15.0);
    let b = fingerprint(&cfg, 15.0);
    assert_eq!(a, b);
    assert!(a.1 > 15 * 50 * 10, "{} records", a.1);
    // And it can tell: another plant noise seed gives other bits.
    let mut c = cfg.clone();
    c.plant.as_mut().unwrap().sim.seed += 1;
    assert_ne!(fingerprint(&c, 15.0).0, a.0);
}

#[test]
fn a_run_request_at_start_up_waits_for_the_devices_then_expires() {
    let cfg = demo_cfg();
    // Requested before the first frame: starts once every device has been heard from.
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    sim.gateway_mut().set_goal(0, task().goal);
    sim.gateway_mut()
        .request_mode(0, drivers::link::ModeRequest::Run);
    sim.run_for(1.0, &mut |_| {});
    assert_eq!(sim.gateway().mode(), gateway_core::record::Mode::Run);
    // With the arm inclinometer silent the request expires after 2 s and is refused.
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 0.0);
    // (Its address claim still comes through: the device is there, its data is not.)
    sim.set_rx_filter(Some(Box::new(|_, f| {
        (f.id() & 0xFF) != 0xE3 || (f.id() >> 8) & 0x3FF00 == 0xEE00
    })));
    sim.gateway_mut()
        .request_mode(0, drivers::link::ModeRequest::Run);
    let mut log = Log::default();
    sim.run_for(3.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), gateway_core::record::Mode::Idle);
    let refused: Vec<u64> = log
        .0
        .iter()
        .filter_map(|r| match r {
            Record::Safety(s)
                if matches!(
                    s.event,
                    gateway_core::record::SafetyEvent::RequestRefused { .. }
                ) =>
            {
                Some(s.t_ns)
            }
            _ => None,
        })
        .collect();
    assert_eq!(refused.len(), 1);
    assert!(
        refused[0] >= gateway_core::core::REQUEST_WAIT_NS
            && refused[0] <= gateway_core::core::REQUEST_WAIT_NS + 20 * MS
    );
}
