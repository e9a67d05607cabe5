//! Every supervisor requirement in simulated time, on the simulated machine: the fault trips,
//! the safe state is on the bus within one tick, the fault stays latched with the condition
//! gone, and an operator reset brings the machine back to the start pose before re-arming.

mod common;

use common::*;
use drivers::busmap::BusMessage;
use drivers::encoder::EncoderStatus;
use drivers::inclinometer::{FigureOfMerit, SlopeAxis};
use drivers::j1939::Param;
use drivers::link::{LinkMessage, ModeRequest};
use drivers::valve::EstimatedFlow;
use drivers::{BusMap, CanFrame, Inclinometer, Joint};
use gateway_core::config::GatewayConfig;
use gateway_core::config::limits::Limits;
use gateway_core::control::ControlLaw;
use gateway_core::core::LinkOutcome;
use gateway_core::record::{BusEvent, LinkDrop, Mode, Record, SafetyEvent};
use gateway_core::safety::Fault;
use gateway_core::sim::{RxFilter, Simulation};

const PERIOD: u64 = 20 * MS;

fn map(cfg: &GatewayConfig) -> BusMap {
    BusMap::new(cfg.bus).unwrap()
}

fn source(f: &CanFrame) -> u8 {
    (f.id() & 0xFF) as u8
}

/// Drops every frame from source address `sa`.
fn drop_source(sa: u8) -> RxFilter {
    Box::new(move |_, f| source(f) != sa)
}

/// Rewrites one inclinometer's readings.
fn edit_slope(
    m: BusMap,
    which: Inclinometer,
    edit: impl Fn(&mut drivers::inclinometer::SlopeReading) + 'static,
) -> RxFilter {
    Box::new(move |_, f| {
        if let Ok(BusMessage::Slope {
            sensor,
            mut reading,
        }) = m.classify(f)
            && sensor == which
        {
            edit(&mut reading);
            *f = m.encode_slope(sensor, &reading);
        }
        true
    })
}

/// Rewrites the swing encoder's frames: `edit(angle, speed, status) -> (angle, speed, status)`.
fn edit_swing(
    m: BusMap,
    cfg: &GatewayConfig,
    edit: impl Fn(f64, f64, EncoderStatus) -> (f64, f64, EncoderStatus) + 'static,
) -> RxFilter {
    let mut unwrap = drivers::encoder::SwingUnwrapper::new(cfg.bus.swing_encoder);
    Box::new(move |_, f| {
        if let Ok(BusMessage::Swing(r)) = m.classify(f) {
            let angle = unwrap.update(r.raw.position_counts);
            let (a, s, st) = edit(angle, r.speed_rad_s, r.raw.status);
            *f = m.encode_swing(a, s, st);
        }
        true
    })
}

struct Case {
    cfg: GatewayConfig,
    law: ControlLaw,
    /// Seconds of run mode before the fault.
    lead_s: f64,
    expect: Fault,
    /// Longest time from the injection to the trip (ms).
    within_ms: u64,
}

impl Case {
    fn pid(expect: Fault, within_ms: u64) -> Self {
        let cfg = demo_cfg();
        let law = pid_law(&cfg);
        Self {
            cfg,
            law,
            lead_s: 1.5,
            expect,
            within_ms,
        }
    }

    fn law(mut self, law: ControlLaw) -> Self {
        self.law = law;
        self
    }
}

/// Runs a case: moving, inject, trip within `within_ms`, safe state within a tick, latched
/// for 2 s after `restore`, then an operator reset drives back to the start pose and re-arms.
/// Returns the simulation and the log for further checks.
fn run_case(
    case: Case,
    inject: impl FnOnce(&mut Simulation, &mut Log),
    restore: impl FnOnce(&mut Simulation),
) -> (Simulation, Log) {
    let Case {
        cfg,
        law,
        lead_s,
        expect,
        within_ms,
    } = case;
    let m = map(&cfg);
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, lead_s, &mut log);
    assert_eq!(first_trip(&log), None);
    let t_inject = sim.now_ns();
    inject(&mut sim, &mut log);
    sim.run_until(within_ms as f64 * 1e-3 + 0.1, &mut log.sink(), |s| {
        s.gateway().mode() == Mode::Faulted
    });
    let (t_trip, fault) = first_trip(&log).unwrap_or_else(|| panic!("{expect:?} did not trip"));
    assert_eq!(fault, expect, "first trip");
    assert!(
        t_trip >= t_inject && t_trip - t_inject <= within_ms * MS,
        "trip after {} ms",
        (t_trip - t_inject) / MS
    );
    // The measured reaction, for the closing notes and the validation report (`--nocapture`).
    println!(
        "{{\"fault\":\"{}\",\"reaction_ms\":{},\"bound_ms\":{within_ms}}}",
        expect.name(),
        (t_trip - t_inject) / MS
    );
    sim.run_for(0.2, &mut log.sink());
    assert_safe_from(
        &log,
        &m,
        t_trip,
        PERIOD,
        cfg.safety.tsc1_release_frames as usize,
    );

    // The condition goes away; the fault stays latched and the outputs safe.
    restore(&mut sim);
    sim.run_for(2.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(sim.gateway().faults().contains(expect));
    // The engine was under TSC1 speed control while moving: exactly the configured number of
    // release frames (override off), then no TSC1 at all.
    let releases = assert_safe_from(
        &log,
        &m,
        t_trip,
        PERIOD,
        cfg.safety.tsc1_release_frames as usize,
    );
    assert_eq!(releases, cfg.safety.tsc1_release_frames as usize);
    // Asking to run is refused while faulted.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(0.1, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);

    // Operator reset: reset-to-start, back inside the limits, re-armed (idle), never running.
    let t_reset = sim.now_ns();
    sim.gateway_mut().request_mode(t_reset, ModeRequest::Reset);
    let limits = Limits::new(&cfg.machine, &cfg.workspace, &cfg.kinematics);
    let armed = sim.run_until(120.0, &mut log.sink(), |s| {
        s.gateway().mode() != Mode::ResetToStart
    });
    assert!(armed);
    assert_eq!(
        sim.gateway().mode(),
        Mode::Idle,
        "after reset: {:?}",
        sim.gateway().first_trip()
    );
    assert!(
        log.0
            .iter()
            .any(|r| matches!(r, Record::Safety(s) if s.event == SafetyEvent::ReArmed))
    );
    let q = sim.gateway().estimate().q;
    assert!(limits.excess(q).is_zero(), "{q:?}");
    let start = cfg.machine.start_pose_rad();
    for j in 0..3 {
        assert!(
            (q[j] - start[j]).abs() <= cfg.safety.reset.tolerance_deg * DEG + 1e-9,
            "{j}: {q:?}"
        );
    }
    // During reset-to-start the valves never exceeded the reset limit.
    for r in &log.0 {
        if let Record::Command(c) = r
            && c.t_ns > t_reset
        {
            assert!(
                c.u[..3]
                    .iter()
                    .all(|u| u.abs() <= cfg.safety.reset.u_max + 1e-9),
                "{c:?}"
            );
        }
    }
    // Idle after re-arming: outputs safe, no motion until asked.
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Idle);
    assert!(sim.gateway().u_sent().iter().all(|u| *u == 0.0));
    (sim, log)
}

#[test]
fn sensor_liveness_per_device() {
    for (sa, fault, within) in [
        (0xE2, Fault::BoomSensorTimeout, 50 + 20),
        (0xE3, Fault::ArmSensorTimeout, 50 + 20),
        (0xE4, Fault::SwingSensorTimeout, 50 + 20),
        (0x00, Fault::EngineTimeout, 250 + 40),
        (0x80, Fault::ValveFeedbackTimeout, 500 + 120),
    ] {
        run_case(
            Case::pid(fault, within),
            |s, _| s.set_rx_filter(Some(drop_source(sa))),
            |s| s.set_rx_filter(None),
        );
    }
}

#[test]
fn figure_of_merit_and_not_available_and_encoder_status() {
    let cfg = demo_cfg();
    let m = map(&cfg);
    run_case(
        Case::pid(Fault::BoomSensorInvalid, 20),
        move |s, _| {
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Boom, |r| {
                r.pitch.fom = FigureOfMerit::Error
            })));
        },
        |s| s.set_rx_filter(None),
    );
    run_case(
        Case::pid(Fault::ArmSensorInvalid, 20),
        move |s, _| {
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Arm, |r| {
                r.pitch = SlopeAxis {
                    value: Param::NotAvailable,
                    fom: FigureOfMerit::NotAvailable,
                };
            })));
        },
        |s| s.set_rx_filter(None),
    );
    let c2 = cfg.clone();
    run_case(
        Case::pid(Fault::SwingSensorInvalid, 20),
        move |s, _| {
            s.set_rx_filter(Some(edit_swing(m, &c2, |a, v, _| {
                (a, v, EncoderStatus::GeneralError)
            })))
        },
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn range_plausibility() {
    let m = map(&demo_cfg());
    run_case(
        Case::pid(Fault::BoomSensorRange, 20),
        move |s, _| {
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Boom, |r| {
                r.pitch = SlopeAxis::ok(80.0 * DEG)
            })))
        },
        |s| s.set_rx_filter(None),
    );
    run_case(
        Case::pid(Fault::ArmSensorRange, 20),
        move |s, _| {
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Arm, |r| {
                r.pitch = SlopeAxis::ok(-230.0 * DEG)
            })))
        },
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn rate_plausibility_against_the_actuator_speed() {
    let cfg = demo_cfg();
    let m = map(&cfg);
    // A 5° jump that then stays: the first jumped frame trips.
    for (which, fault) in [
        (Inclinometer::Boom, Fault::BoomSensorRate),
        (Inclinometer::Arm, Fault::ArmSensorRate),
    ] {
        run_case(
            Case::pid(fault, 20),
            move |s, _| {
                s.set_rx_filter(Some(edit_slope(m, which, |r| {
                    if let Param::Valid(p) = r.pitch.value {
                        r.pitch.value = Param::Valid(p + 5.0 * DEG);
                    }
                })));
            },
            |s| s.set_rx_filter(None),
        );
    }
    let c2 = cfg.clone();
    run_case(
        Case::pid(Fault::SwingSensorRate, 20),
        move |s, _| s.set_rx_filter(Some(edit_swing(m, &c2, |a, v, st| (a + 10.0 * DEG, v, st)))),
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn inter_sensor_consistency() {
    let cfg = demo_cfg();
    let m = map(&cfg);
    run_case(
        Case::pid(Fault::RollMismatch, 40),
        move |s, _| {
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Arm, |r| {
                r.roll = SlopeAxis::ok(10.0 * DEG)
            })))
        },
        |s| s.set_rx_filter(None),
    );
    let c2 = cfg.clone();
    run_case(
        Case::pid(Fault::SwingSpeedMismatch, 40),
        move |s, _| s.set_rx_filter(Some(edit_swing(m, &c2, |a, v, st| (a, v + 20.0 * DEG, st)))),
        |s| s.set_rx_filter(None),
    );
}

/// A law holding one valve at `u` (the rest closed) at medium gear.
fn hold_valve(cfg: &GatewayConfig, joint: usize, u: f64) -> ControlLaw {
    let mut cmd = [0.0; 3];
    cmd[joint] = u;
    ControlLaw::Custom(Box::new(ConstLaw {
        u: cmd,
        rpm: cfg.machine.gears_rpm[1],
    }))
}

#[test]
fn a_frozen_sensor_is_caught_between_the_dead_zone_and_half_opening() {
    // Issue 13 finding 1: the boom valve at 0.35 (dead zone 0.2; the old check armed at 0.5
    // only, after 3 s), the boom moving; its inclinometer then repeats its last frame
    // bit for bit: `frozen_reading` after `identical_samples` samples (10 at 100 Hz).
    let cfg = demo_cfg();
    let m = map(&cfg);
    let within = u64::from(cfg.safety.response.identical_samples) * 10 + 40;
    assert!(within <= 300);
    let mut case = Case::pid(Fault::FrozenReading, within).law(hold_valve(&cfg, 1, 0.35));
    case.lead_s = 1.5;
    run_case(
        case,
        move |s, _| {
            let frozen = std::cell::Cell::new(None);
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Boom, move |r| {
                let f = frozen.get().unwrap_or(r.pitch);
                frozen.set(Some(f));
                r.pitch = f;
            })));
        },
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn a_frozen_swing_encoder_is_caught_while_the_house_accelerates() {
    let cfg = demo_cfg();
    let m = map(&cfg);
    let within = u64::from(cfg.safety.response.identical_samples) * 10 + 40;
    // Slow enough (< swing_speed_mismatch_deg_s) that the frozen speed field does not give
    // it away first.
    let mut case = Case::pid(Fault::FrozenReading, within).law(hold_valve(&cfg, 0, 0.3));
    case.lead_s = 1.5;
    let c2 = cfg.clone();
    run_case(
        case,
        move |s, _| {
            let frozen = std::cell::Cell::new(None);
            // The whole frame repeats (position and speed field), as a hung encoder sends it.
            s.set_rx_filter(Some(edit_swing(m, &c2, move |a, v, st| {
                let f = frozen.get().unwrap_or((a, v));
                frozen.set(Some(f));
                (f.0, f.1, st)
            })));
        },
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn a_stuck_sensor_that_still_shows_noise_is_caught_by_the_motion_check() {
    // The boom inclinometer stuck (a loose mount, a seized pendulum) but still noisy, so no two
    // readings are identical: the estimate's range must keep up with the slowest plausible
    // boom motion for the open valve. Reaction: the estimator's 100 ms fit window to forget
    // the live samples, then at most `timeout_ms`.
    let cfg = demo_cfg();
    let m = map(&cfg);
    let within =
        u64::from(cfg.safety.response.timeout_ms) + u64::from(cfg.sensors.velocity_window_ms) + 40;
    let mut case = Case::pid(Fault::NoResponse, within).law(hold_valve(&cfg, 1, 0.35));
    case.lead_s = 1.5;
    run_case(
        case,
        move |s, _| {
            let frozen = std::cell::Cell::new(None);
            let n = std::cell::Cell::new(0u32);
            s.set_rx_filter(Some(edit_slope(m, Inclinometer::Boom, move |r| {
                let f = frozen.get().unwrap_or(r.pitch);
                frozen.set(Some(f));
                n.set(n.get() + 1);
                // ±0.02°: the inclinometer's noise, above its 0.01° resolution.
                let jitter_deg = [0.0, 0.02, -0.01, 0.01, -0.02][n.get() as usize % 5];
                if let Param::Valid(v) = f.value {
                    r.pitch.value = Param::Valid(v + jitter_deg * DEG);
                }
            })));
        },
        |s| s.set_rx_filter(None),
    );
}

/// Holds `first` for `switch_after` steps, then `then` (valves), at medium gear.
struct SwitchLaw {
    first: [f64; 3],
    then: [f64; 3],
    switch_after: u32,
    steps: u32,
    rpm: f64,
}

impl gateway_core::control::ControlStep for SwitchLaw {
    fn horizon(&self) -> usize {
        1
    }
    fn start_task(&mut self) {}
    fn observe(
        &mut self,
        _: &gateway_core::control::ControlInput<'_>,
    ) -> Result<(), gateway_core::control::ControlError> {
        Ok(())
    }
    fn step(
        &mut self,
        _: &gateway_core::control::ControlInput<'_>,
        out: &mut gateway_core::control::ControlOutput,
    ) -> Result<(), gateway_core::control::ControlError> {
        self.steps += 1;
        out.u = if self.steps > self.switch_after {
            self.then
        } else {
            self.first
        };
        out.engine_rpm = self.rpm;
        out.converged = true;
        Ok(())
    }
}

#[test]
fn a_house_braked_by_a_reversed_valve_is_not_a_frozen_sensor() {
    // The NMPC's way of stopping the house (issue 12): the swing valve reversed while the
    // house still turns the other way at speed. The house needs most of a second to stop, and
    // around the turning point the encoder's range over a window is small: the motion check
    // must start its lower bound from the house's speed against the command, not from rest.
    let cfg = demo_cfg();
    let law = ControlLaw::Custom(Box::new(SwitchLaw {
        first: [0.6, 0.0, 0.0],
        then: [-0.35, 0.0, 0.0],
        switch_after: 100,
        steps: 0,
        rpm: cfg.machine.gears_rpm[0],
    }));
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 1.9, &mut log);
    let qd_before = sim.gateway().estimate().qd[0];
    assert!(
        qd_before > 0.2,
        "house at {qd_before} rad/s before the reversal"
    );
    let mut min_qd = f64::MAX;
    for _ in 0..200 {
        sim.run_for(0.02, &mut log.sink());
        min_qd = min_qd.min(sim.gateway().estimate().qd[0]);
    }
    assert_eq!(first_trip(&log), None, "{:?}", sim.gateway().first_trip());
    assert_eq!(sim.gateway().mode(), Mode::Run);
    // It did brake through zero and swing back.
    assert!(min_qd < -0.05, "slowest {min_qd} rad/s");
}

#[test]
fn a_swing_encoder_that_freezes_while_the_house_is_braked_is_still_caught() {
    // The other side of the test above: the encoder hangs at the reversal, repeating its last
    // frame. Its speed field then contradicts its position at once (above
    // `swing_speed_mismatch_deg_s`); the motion check's own bound is the delay, the time the
    // lower bound needs to stop the house (at most `speed_fraction · v_max / accel`) and
    // the judging timeout.
    let cfg = demo_cfg();
    let m = map(&cfg);
    let r = &cfg.safety.response;
    let v_bound = r.speed_fraction * cfg.machine.max_speed_deg_s[0];
    let bound_ms = u64::from(r.delay_ms)
        + (1e3 * v_bound / r.accel_deg_s2[0]).ceil() as u64
        + u64::from(r.timeout_ms)
        + u64::from(cfg.sensors.velocity_window_ms)
        + 40;
    let law = ControlLaw::Custom(Box::new(SwitchLaw {
        first: [0.6, 0.0, 0.0],
        then: [-0.35, 0.0, 0.0],
        switch_after: 96,
        steps: 0,
        rpm: cfg.machine.gears_rpm[0],
    }));
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 1.9, &mut log);
    let t_inject = sim.now_ns();
    let c2 = cfg.clone();
    let frozen = std::cell::Cell::new(None);
    sim.set_rx_filter(Some(edit_swing(m, &c2, move |a, v, st| {
        let f = frozen.get().unwrap_or((a, v));
        frozen.set(Some(f));
        (f.0, f.1, st)
    })));
    sim.run_until(bound_ms as f64 * 1e-3 + 0.1, &mut log.sink(), |s| {
        s.gateway().mode() == Mode::Faulted
    });
    let (t_trip, fault) = first_trip(&log).expect("the frozen encoder was not caught");
    assert!(
        matches!(
            fault,
            Fault::SwingSpeedMismatch | Fault::NoResponse | Fault::FrozenReading
        ),
        "{fault:?}"
    );
    let ms = (t_trip - t_inject) / MS;
    assert!(ms <= bound_ms, "{fault:?} after {ms} ms (bound {bound_ms})");
    println!(
        "{{\"fault\":\"{}\",\"reaction_ms\":{ms},\"bound_ms\":{bound_ms}}}",
        fault.name()
    );
}

#[test]
fn valve_feedback_contradicting_the_command() {
    // Boom commanded still; its driver reports 50 % extend flow.
    let cfg = demo_cfg();
    let m = map(&cfg);
    let rpm = cfg.machine.gears_rpm[1];
    let law = ControlLaw::Custom(Box::new(ConstLaw {
        u: [0.5, 0.0, 0.0],
        rpm,
    }));
    let fs = cfg.bus.valves.fail_safe;
    let within = u64::from(cfg.safety.valve_mismatch_ms) + 120;
    run_case(
        Case::pid(Fault::ValveMismatch, within).law(law),
        move |s, _| {
            s.set_rx_filter(Some(Box::new(move |_, f: &mut CanFrame| {
                if let Ok(BusMessage::EstimatedFlow {
                    joint: Joint::Boom, ..
                }) = m.classify(f)
                {
                    *f = m.encode_estimated_flow(Joint::Boom, &EstimatedFlow::from_u(0.5, fs));
                }
                true
            })));
        },
        |s| s.set_rx_filter(None),
    );
}

#[test]
fn joint_limit_and_workspace() {
    let cfg = demo_cfg();
    let rpm = cfg.machine.gears_rpm[1];
    // Boom up at 0.6 until the 48° limit.
    let up = ControlLaw::Custom(Box::new(ConstLaw {
        u: [0.0, 0.6, 0.0],
        rpm,
    }));
    let mut c = Case::pid(Fault::JointLimit, 10_000).law(up);
    c.lead_s = 0.2;
    run_case(c, |_, _| {}, |_| {});
    // Boom down until the jaw tips reach the ground margin.
    let down = ControlLaw::Custom(Box::new(ConstLaw {
        u: [0.0, -0.6, 0.0],
        rpm,
    }));
    let mut c = Case::pid(Fault::Workspace, 10_000).law(down);
    c.lead_s = 0.2;
    let (_, log) = run_case(c, |_, _| {}, |_| {});
    // Reset-to-start from below the ground margin: the excess never grew on the way back.
    let limits = Limits::new(&cfg.machine, &cfg.workspace, &cfg.kinematics);
    let t_reset = log
        .0
        .iter()
        .find_map(|r| match r {
            Record::Safety(s) if s.event == SafetyEvent::ResetRequested => Some(s.t_ns),
            _ => None,
        })
        .unwrap();
    let mut prev = f64::INFINITY;
    for r in &log.0 {
        if let Record::State(s) = r
            && s.t_ns >= t_reset
            && s.mode == Mode::ResetToStart
        {
            let x = limits.excess([s.x[0], s.x[1], s.x[2]]).workspace_m;
            assert!(
                x <= prev + cfg.safety.reset.max_violation_growth_m,
                "excess grew from {prev} to {x}"
            );
            prev = prev.min(x);
        }
    }
    assert_eq!(prev, 0.0);
}

#[test]
fn command_freshness() {
    // A law that fails three ticks in a row, with failures tolerated up to 5: the held
    // command is 20, 40, then 60 ms old, and 60 > command_max_age_ms = 40.
    let mut cfg = demo_cfg();
    cfg.safety.max_controller_failures = 5;
    let inner = Box::new(ControlLaw::pid(&cfg).unwrap());
    let law = ControlLaw::Custom(Box::new(Faulty {
        inner,
        inject: Inject::Error,
        from_step: 75,
        count: 1000,
        steps: 0,
    }));
    let case = Case {
        cfg,
        law,
        lead_s: 1.0,
        expect: Fault::CommandStale,
        within_ms: 1000,
    };
    let (_, log) = run_case(case, |_, _| {}, |_| {});
    // The two held ticks carried the last good command; the third was safe.
    let cmds: Vec<_> = log
        .0
        .iter()
        .filter_map(|r| {
            if let Record::Command(c) = r {
                Some(*c)
            } else {
                None
            }
        })
        .collect();
    let first_bad = cmds
        .iter()
        .position(|c| {
            c.source == gateway_core::record::CommandSource::Controller
                && c.u_raw.iter().all(|u| u.is_nan())
        })
        .unwrap();
    assert!(
        !cmds[first_bad].safe && !cmds[first_bad + 1].safe && cmds[first_bad + 2].safe,
        "{:?}",
        &cmds[first_bad..first_bad + 3]
    );
}

#[test]
fn controller_nan_out_of_range_error_and_overrun_never_reach_a_valve() {
    for inject in ["nan", "inf", "range", "error", "sleep"] {
        let mut cfg = demo_cfg();
        cfg.safety.max_controller_failures = 1;
        let time = gateway_core::clock::SimTime::new();
        let inj = match inject {
            "nan" => Inject::Nan,
            "inf" => Inject::InfRpm,
            "range" => Inject::OutOfRange,
            "error" => Inject::Error,
            // 15 ms of simulated compute against a 10 ms budget.
            _ => Inject::Sleep(time.clone(), 15 * MS),
        };
        let law = ControlLaw::Custom(Box::new(Faulty {
            inner: Box::new(ControlLaw::pid(&cfg).unwrap()),
            inject: inj,
            from_step: 40,
            count: 1,
            steps: 0,
        }));
        let mut sim = Simulation::with_time(&cfg, law, options(&cfg, false), time).unwrap();
        let mut log = Log::default();
        sim.run_for(1.0, &mut log.sink());
        start_moving(&mut sim, 0.5, &mut log);
        sim.run_for(1.0, &mut log.sink());
        let (t, f) = first_trip(&log).unwrap_or_else(|| panic!("{inject}: no trip"));
        assert_eq!(f, Fault::ControllerFault, "{inject}");
        // The tick of the bad step is itself safe: the bad command never reached a frame.
        let bad = log
            .0
            .iter()
            .find_map(|r| match r {
                Record::Nmpc(n) if n.outcome != gateway_core::record::StepOutcome::Converged => {
                    Some(*n)
                }
                _ => None,
            })
            .unwrap();
        assert_eq!(bad.t_ns, t, "{inject}");
        // Logged under its own reason (a NaN also fails the range check: the finite check
        // must come first, or the log would blame the range).
        use gateway_core::record::StepOutcome as O;
        let want = match inject {
            "nan" | "inf" => O::NonFinite,
            "range" => O::OutOfRange,
            "error" => O::Error,
            _ => O::OverBudget,
        };
        assert_eq!(bad.outcome, want, "{inject}");
        assert_safe_from(
            &log,
            &map(&cfg),
            t,
            0,
            cfg.safety.tsc1_release_frames as usize,
        );
        for r in &log.0 {
            if let Record::Command(c) = r {
                assert!(
                    c.u[..3].iter().all(|u| u.is_finite() && u.abs() <= 1.0),
                    "{inject}: {c:?}"
                );
            }
        }
    }
}

#[test]
fn loop_overrun() {
    // The shell stalls three times for 30 ms within the 50-tick window.
    run_case(
        Case::pid(Fault::LoopOverrun, 1000),
        |s, log| {
            for _ in 0..3 {
                s.stall(30 * MS, &mut log.sink());
                s.step(&mut log.sink());
                s.step(&mut log.sink());
            }
        },
        |_| {},
    );
}

#[test]
fn bus_off_latches_and_a_restart_does_not_resume_motion() {
    let (sim, log) = run_case(
        Case::pid(Fault::BusOff, 20),
        |s, _| {
            let t = s.now_ns();
            let (g, out) = s.gateway_and_outputs();
            g.handle_bus_event(t, 0, BusEvent::BusOff, out);
        },
        |s| {
            let t = s.now_ns();
            let (g, out) = s.gateway_and_outputs();
            g.handle_bus_event(t, 0, BusEvent::Restarted, out);
        },
    );
    assert!(
        log.0
            .iter()
            .any(|r| matches!(r, Record::Bus(b) if b.event == BusEvent::Restarted))
    );
    assert_eq!(sim.gateway().mode(), Mode::Idle);
}

#[test]
fn a_reset_is_refused_while_the_bus_is_off_or_a_sensor_is_dead() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 0.5, &mut log);
    let t = sim.now_ns();
    let (g, out) = sim.gateway_and_outputs();
    g.handle_bus_event(t, 0, BusEvent::BusOff, out);
    sim.run_for(0.1, &mut log.sink());
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(0.5, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s) if s.event == SafetyEvent::ResetRejected { blocking: Fault::BusOff })));
    let t = sim.now_ns();
    let (g, out) = sim.gateway_and_outputs();
    g.handle_bus_event(t, 0, BusEvent::Restarted, out);
    sim.set_rx_filter(Some(drop_source(0xE3)));
    sim.run_for(0.2, &mut log.sink());
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(0.5, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s) if matches!(s.event, SafetyEvent::ResetRejected { blocking: Fault::ArmSensorTimeout }))));
}

#[test]
fn reset_timeout() {
    // Swing away at 0.5 for 3 s, stop, then a reset with only 1 s to get back.
    let mut cfg = demo_cfg();
    cfg.safety.reset.timeout_s = 1.0;
    let rpm = cfg.machine.gears_rpm[1];
    let law = ControlLaw::Custom(Box::new(ConstLaw {
        u: [0.5, 0.0, 0.0],
        rpm,
    }));
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(3.0, &mut log.sink());
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Stop);
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Stopped);
    assert!(sim.gateway().estimate().q[0] > 20.0 * DEG);
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(1.5, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert_eq!(first_trip(&log).map(|t| t.1), Some(Fault::ResetTimeout));
}

fn link_case(expect: Fault, within_ms: u64) -> (Simulation, Log, Station) {
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let mut st = Station::new(77);
    let send = |sim: &mut Simulation, msg: LinkMessage, st: &mut Station| {
        let t = sim.now_ns();
        let mut d = st.seal(&msg, t);
        let (g, out) = sim.gateway_and_outputs();
        g.handle_link(t, &mut d, out);
    };
    send(&mut sim, LinkMessage::Goal(far_goal()), &mut st);
    send(&mut sim, LinkMessage::Mode(ModeRequest::Run), &mut st);
    for i in 0..10 {
        sim.run_for(0.1, &mut log.sink());
        send(&mut sim, LinkMessage::Heartbeat { counter: i }, &mut st);
    }
    assert_eq!(sim.gateway().mode(), Mode::Run, "{:?}", first_trip(&log));
    assert_eq!(sim.gateway().counters().link_accepted, 12);
    let _ = (expect, within_ms);
    (sim, log, st)
}

#[test]
fn link_loss_latches_the_safe_state() {
    let cfg = link_cfg();
    let (mut sim, mut log, _) = link_case(Fault::LinkLoss, 600);
    let t_last = sim.now_ns();
    sim.run_for(1.0, &mut log.sink());
    let (t, f) = first_trip(&log).unwrap();
    assert_eq!(f, Fault::LinkLoss);
    let age = t - t_last;
    assert!(
        age > u64::from(cfg.safety.link_timeout_ms) * MS
            && age <= u64::from(cfg.safety.link_timeout_ms) * MS + PERIOD,
        "{age}"
    );
    assert_safe_from(&log, &map(&cfg), t, PERIOD, 3);
    assert!(log.0.iter().any(
        |r| matches!(r, Record::Link(l) if l.event == gateway_core::record::LinkEvent::Timeout)
    ));
}

#[test]
fn a_goal_delivered_after_a_newer_command_is_dropped_as_out_of_order() {
    let (mut sim, _log, mut st) = link_case(Fault::LinkRejects, 0);
    // A second station sealed a goal 50 ms before the first one's stop; the network delivers
    // the stop first.
    let mut other = Station::new(78);
    let t = sim.now_ns();
    let mut late_goal = other.seal(&LinkMessage::Goal(far_goal()), t - 50 * MS);
    let mut stop = st.seal(&LinkMessage::Mode(ModeRequest::Stop), t);
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut stop, out);
    g.handle_link(t, &mut late_goal, out);
    let c = *g.counters();
    assert_eq!(
        c.link_dropped[gateway_core::record::LinkDrop::OutOfOrder as usize],
        1
    );
    assert_eq!(c.link_drops(), 1, "{:?}", c.link_dropped);
    assert_eq!(c.link_accepted, 13);
}

#[test]
fn forged_and_replayed_datagrams_are_dropped_counted_and_trip() {
    let cfg = link_cfg();
    let (mut sim, mut log, mut st) = link_case(Fault::LinkRejects, 0);
    // Three replays of an accepted datagram (authenticated anomalies) and a forged one (one
    // bit flipped in the body), garbage: junk, counted and dropped, never tripped on by count.
    let t = sim.now_ns();
    let good = st.seal(&LinkMessage::Heartbeat { counter: 99 }, t);
    let (g, out) = sim.gateway_and_outputs();
    // The shell learns the telemetry peer from what `handle_link` returns.
    assert!(matches!(
        g.handle_link(t, &mut good.clone(), out),
        LinkOutcome::Accepted { kind: 3, .. }
    ));
    for _ in 0..3 {
        assert_eq!(
            g.handle_link(t, &mut good.clone(), out),
            LinkOutcome::Dropped(LinkDrop::Replayed)
        );
    }
    let mut forged = st.seal(&LinkMessage::Mode(ModeRequest::Stop), t);
    forged[30] ^= 1;
    assert_eq!(
        g.handle_link(t, &mut forged, out),
        LinkOutcome::Dropped(LinkDrop::Tag)
    );
    // Garbage and a stale datagram (sent 1 s ago).
    assert_eq!(
        g.handle_link(t, &mut [1u8, 2, 3], out),
        LinkOutcome::Dropped(LinkDrop::Malformed)
    );
    let c = *g.counters();
    assert_eq!(
        c.link_dropped[gateway_core::record::LinkDrop::Replayed as usize],
        3
    );
    assert_eq!(
        c.link_dropped[gateway_core::record::LinkDrop::Tag as usize],
        1
    );
    assert_eq!(
        c.link_dropped[gateway_core::record::LinkDrop::Malformed as usize],
        1
    );
    sim.run_for(0.1, &mut log.sink());
    // Three authenticated replays within a second: LinkRejects.
    let (t_trip, f) = first_trip(&log).unwrap();
    assert_eq!(f, Fault::LinkRejects);
    assert_safe_from(&log, &map(&cfg), t_trip, PERIOD, 3);
    // The forged stop did not act (mode is Faulted by the rejects, not Stopped).
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    let stale_t = sim.now_ns();
    let mut stale = st.seal(
        &LinkMessage::Heartbeat { counter: 100 },
        stale_t.saturating_sub(1_000 * MS),
    );
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(stale_t, &mut stale, out);
    assert_eq!(
        g.counters().link_dropped[gateway_core::record::LinkDrop::Stale as usize],
        1
    );
    // Telemetry went out all along, sealed for the station.
    assert!(sim.gateway().counters().telemetry_sent > 10);
}

#[test]
fn output_saturation_and_rate_limit() {
    let mut cfg = demo_cfg();
    cfg.safety.u_max = [0.5, 1.0, 1.0];
    let rpm = cfg.machine.gears_rpm[1];
    let law = ControlLaw::Custom(Box::new(ConstLaw {
        u: [1.0, 0.0, 0.0],
        rpm,
    }));
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(0.5, &mut log.sink());
    let u: Vec<f64> = log
        .0
        .iter()
        .filter_map(|r| {
            if let Record::Command(c) = r {
                (!c.safe).then_some(c.u[0])
            } else {
                None
            }
        })
        .collect();
    // 5 strokes/s at 20 ms: +0.1 per tick up to the 0.5 saturation.
    for (k, v) in u.iter().take(8).enumerate() {
        let want = (0.1 * (k + 1) as f64).min(0.5);
        assert!((v - want).abs() < 1e-9, "{k}: {v} vs {want}");
    }
    assert!(
        log.0
            .iter()
            .any(|r| matches!(r, Record::Command(c) if c.limited))
    );
    let m = map(&cfg);
    for (_, f) in tx_after(&log, 0) {
        if let Ok(BusMessage::ValveCommand { command, .. }) = m.classify(&f) {
            assert!(command.to_u().abs() <= 0.5 + 1e-3);
        }
    }
}

#[test]
fn goals_outside_the_limits_are_refused_not_driven_into_a_trip() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    // Boom target 60° is past the 48° limit; a straight path through the cab is refused too.
    let t = sim.now_ns();
    let goal = drivers::link::Goal::Joints {
        goal_id: 4,
        q_rad: [0.0, (60.0 * DEG) as f32, (-100.0 * DEG) as f32],
    };
    sim.gateway_mut().set_goal(t, goal);
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(2.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Run);
    assert!(first_trip(&log).is_none());
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s) if matches!(s.event, SafetyEvent::RequestRefused { requested: Mode::Run, .. }))));
    assert!(!sim.gateway().task_done() && sim.gateway().waypoint_results().is_empty());
    // The machine holds where it was.
    let q = sim.gateway().estimate().q;
    let start = cfg.machine.start_pose_rad();
    assert!((0..3).all(|j| (q[j] - start[j]).abs() < 2.0 * DEG), "{q:?}");
    // The shipped task is inside.
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, task().goal);
    sim.run_for(0.1, &mut log.sink());
    assert_eq!(sim.gateway().waypoint_results().len(), 0);
    assert!(!sim.gateway().task_done());
}

// Issue 13, finding 11: a second node on the bus commanding the valves or the engine with
// the gateway's own source address. SocketCAN does not hand a socket its own frames, so any
// such frame that arrives is someone else's: it trips `foreign_commander` and the safe state
// goes out in the same tick.

/// A valve command for the boom from "us" (our source address), as a second master sends it.
fn foreign_valve_command(cfg: &GatewayConfig) -> CanFrame {
    map(cfg).encode_valve_command(
        Joint::Boom,
        &drivers::valve::ValveCommand::from_u(0.8, drivers::valve::FailSafeMode::Block),
    )
}

fn inject_frame(f: CanFrame) -> impl FnOnce(&mut Simulation, &mut Log) {
    move |s, _| {
        assert_eq!(
            s.gateway().counters().can_rx_own_address,
            0,
            "own frames echoed"
        );
        let t = s.now_ns();
        let (g, out) = s.gateway_and_outputs();
        g.handle_can(t, 0, &f, Some(t), out);
    }
}

#[test]
fn a_valve_command_with_our_source_address_trips_foreign_commander() {
    let cfg = demo_cfg();
    let f = foreign_valve_command(&cfg);
    assert_eq!(source(&f), cfg.bus.gateway_address);
    let (sim, _) = run_case(
        Case::pid(Fault::ForeignCommander, 20),
        inject_frame(f),
        |_| {},
    );
    assert_eq!(sim.gateway().counters().can_rx_own_address, 1);
}

#[test]
fn a_tsc1_with_our_source_address_trips_foreign_commander() {
    let cfg = demo_cfg();
    let f = map(&cfg).encode_tsc1(&drivers::engine::Tsc1::speed(1800.0, 3, 0));
    assert_eq!(source(&f), cfg.bus.gateway_address);
    run_case(
        Case::pid(Fault::ForeignCommander, 20),
        inject_frame(f),
        |_| {},
    );
}

#[test]
fn a_malformed_or_unmapped_command_with_our_source_address_also_trips() {
    let cfg = demo_cfg();
    let good = foreign_valve_command(&cfg);
    // Wrong DLC: does not decode, still someone commanding in our name.
    let short = CanFrame::new(good.id(), true, &good.data()[..3]).unwrap();
    // A valve section none of our joints uses (PGN 0xFE30 + 9).
    let unmapped = CanFrame::new(
        (good.id() & !0x0000_FF00) | ((0x39) << 8),
        true,
        good.data(),
    )
    .unwrap();
    for f in [short, unmapped] {
        let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
        assert!(sim.gateway().faults().is_empty());
        let t = sim.now_ns();
        let (g, out) = sim.gateway_and_outputs();
        g.handle_can(t, 0, &f, Some(t), out);
        sim.run_for(0.1, &mut |_| {});
        assert_eq!(sim.gateway().mode(), Mode::Faulted, "{f:?}");
        assert!(
            sim.gateway().faults().contains(Fault::ForeignCommander),
            "{f:?}"
        );
    }
}
