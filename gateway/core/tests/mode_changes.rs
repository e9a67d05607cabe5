//! What crosses a mode change and who supervises a motion (issue 13 findings 3, 10 and the
//! first half of 12), in simulated time on the simulated machine:
//! - a goal sent before a stop, an idle or a reset does not run on the next `run`;
//! - a held command is never resent in another mode, and a mode's first tick without a
//!   command blocks the valves instead of tripping;
//! - reset-to-start is refused when its path would leave the workspace;
//! - with the link enabled every motion is supervised by a station, and only that station's
//!   datagrams keep it alive.

mod common;

use common::*;
use drivers::link::{LinkMessage, ModeRequest};
use gateway_core::config::GatewayConfig;
use gateway_core::config::limits::Limits;
use gateway_core::control::ControlLaw;
use gateway_core::record::{CommandRecord, CommandSource, Mode, Record, SafetyEvent};
use gateway_core::safety::Fault;
use gateway_core::sim::Simulation;

const PERIOD: u64 = 20 * MS;

/// The command records from `t_ns` on.
fn commands_from(log: &Log, t_ns: u64) -> Vec<CommandRecord> {
    log.0
        .iter()
        .filter_map(|r| match r {
            Record::Command(c) if c.t_ns >= t_ns => Some(*c),
            _ => None,
        })
        .collect()
}

/// When the gateway entered `mode` (first time at or after `t_ns`).
fn entered(log: &Log, mode: Mode, t_ns: u64) -> Option<u64> {
    log.0.iter().find_map(|r| match r {
        Record::Safety(s)
            if s.t_ns >= t_ns
                && matches!(s.event, SafetyEvent::ModeChanged { to, .. } if to == mode) =>
        {
            Some(s.t_ns)
        }
        _ => None,
    })
}

fn max_move_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max) / DEG
}

/// A law whose first `count` steps fail.
fn failing_first(cfg: &GatewayConfig, count: u64) -> ControlLaw {
    ControlLaw::Custom(Box::new(Faulty {
        inner: Box::new(ControlLaw::pid(cfg).unwrap()),
        inject: Inject::Error,
        from_step: 0,
        count,
        steps: 0,
    }))
}

#[test]
fn a_goal_sent_before_a_stop_an_idle_or_a_reset_does_not_run_on_the_next_run() {
    for interrupt in [ModeRequest::Stop, ModeRequest::Idle, ModeRequest::Reset] {
        let cfg = demo_cfg();
        let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
        let mut log = Log::default();
        let t = sim.now_ns();
        sim.gateway_mut().set_goal(t, far_goal());
        sim.run_for(0.1, &mut log.sink());
        let t = sim.now_ns();
        sim.gateway_mut().request_mode(t, interrupt);
        sim.run_for(0.1, &mut log.sink());
        sim.run_until(30.0, &mut log.sink(), |s| {
            s.gateway().mode() != Mode::ResetToStart
        });
        let q0 = sim.gateway().estimate().q;
        let t = sim.now_ns();
        sim.gateway_mut().request_mode(t, ModeRequest::Run);
        sim.run_for(2.0, &mut log.sink());
        assert_eq!(sim.gateway().mode(), Mode::Run, "{interrupt:?}");
        assert_eq!(first_trip(&log), None, "{interrupt:?}");
        let moved = max_move_deg(q0, sim.gateway().estimate().q);
        assert!(
            moved < 1.0,
            "after {interrupt:?} the old goal ran: moved {moved:.1} deg"
        );
    }
}

#[test]
fn a_goal_sent_while_idle_still_runs_on_run() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    let q0 = sim.gateway().estimate().q;
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.run_for(0.2, &mut log.sink());
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(2.0, &mut log.sink());
    assert!(max_move_deg(q0, sim.gateway().estimate().q) > 5.0);
}

#[test]
fn the_first_run_tick_blocks_the_valves_when_the_law_has_no_command_yet() {
    let mut cfg = demo_cfg();
    cfg.safety.max_controller_failures = 10;
    let law = failing_first(&cfg, 1);
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 1.0, &mut log);
    assert_eq!(first_trip(&log), None, "{:?}", sim.gateway().first_trip());
    let t_run = entered(&log, Mode::Run, 0).unwrap();
    let cmds = commands_from(&log, t_run);
    assert!(cmds[0].safe, "{:?}", cmds[0]);
    assert!(!cmds[1].safe, "{:?}", cmds[1]);
}

#[test]
fn a_mode_without_a_command_for_longer_than_the_command_age_trips() {
    // Three failed first steps: 0, 20 and 40 ms blocked, then 60 ms > command_max_age_ms.
    let mut cfg = demo_cfg();
    cfg.safety.max_controller_failures = 10;
    assert_eq!(cfg.safety.command_max_age_ms, 40);
    let law = failing_first(&cfg, 10);
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(0.5, &mut log.sink());
    let t_run = entered(&log, Mode::Run, 0).unwrap();
    let (t_trip, f) = first_trip(&log).unwrap();
    assert_eq!(f, Fault::CommandStale);
    assert_eq!(t_trip - t_run, 3 * PERIOD);
    assert!(commands_from(&log, t_run).iter().all(|c| c.safe));
}

#[test]
fn a_held_command_is_never_resent_in_another_mode() {
    // Collect's excitation is moving the valves; `run` starts with a law whose first step
    // fails: the first run tick must block, not hold collect's command.
    let mut cfg = demo_cfg();
    cfg.safety.max_controller_failures = 10;
    let law = failing_first(&cfg, 1);
    let mut sim = sim_with(&cfg, law, false, 1.0);
    let mut log = Log::default();
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Collect);
    sim.run_for(3.0, &mut log.sink());
    assert_eq!(
        sim.gateway().mode(),
        Mode::Collect,
        "{:?}",
        first_trip(&log)
    );
    let u = sim.gateway().u_sent();
    assert!(
        u.iter().any(|v| v.abs() > 0.05),
        "collect not moving: {u:?}"
    );
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(0.5, &mut log.sink());
    let t_run = entered(&log, Mode::Run, t).unwrap();
    let first = commands_from(&log, t_run)[0];
    assert!(first.safe, "collect's command crossed into run: {first:?}");
    assert_ne!(first.source, CommandSource::CollectOpenLoop);
}

/// `true` when reset-to-start's nominal path from `from` to `start` (every joint on its position
/// loop `q̇ = clamp(k_p · (q_start − q), ±v_max)`, integrated here independently of the
/// gateway's own check) leaves `limits` after being inside them.
fn path_leaves(cfg: &GatewayConfig, limits: &Limits, from: [f64; 3], start: [f64; 3]) -> bool {
    let r = &cfg.safety.reset;
    let v = r.max_speed_deg_s.map(|v| v * DEG);
    let mut q = from;
    let mut inside = limits.excess(q).is_zero();
    for _ in 0..(120.0 / 0.005) as usize {
        for j in 0..3 {
            let dq = (r.position_gain_per_s * (start[j] - q[j])).clamp(-v[j], v[j]) * 0.005;
            q[j] += dq;
        }
        let ok = limits.excess(q).is_zero();
        if inside && !ok {
            return true;
        }
        inside |= ok;
    }
    false
}

/// A start pose and a pose inside the limits whose reset path leaves the workspace, in the
/// demo machine's geometry (searched, so the test does not depend on one hand-picked angle).
fn blocked_reset(cfg: &GatewayConfig) -> ([f64; 3], [f64; 3]) {
    let limits = Limits::new(&cfg.machine, &cfg.workspace, &cfg.kinematics);
    let [b_lo, b_hi] = cfg.machine.boom_limits_deg;
    let [a_lo, a_hi] = cfg.machine.arm_limits_deg;
    let grid =
        |lo: f64, hi: f64| (0..=10).map(move |k| lo + 1.0 + (hi - lo - 2.0) * f64::from(k) / 10.0);
    for sb in grid(b_lo, b_hi) {
        for sa in grid(a_lo, a_hi) {
            let start = [0.0, sb * DEG, sa * DEG];
            if !limits.excess(start).is_zero() {
                continue;
            }
            for fb in grid(b_lo, b_hi) {
                for fa in grid(a_lo, a_hi) {
                    let q = [0.0, fb * DEG, fa * DEG];
                    if limits.excess(q).is_zero() && path_leaves(cfg, &limits, q, start) {
                        return ([0.0, sb, sa], [0.0, fb, fa]);
                    }
                }
            }
        }
    }
    panic!("no reset path in the demo geometry leaves the workspace");
}

#[test]
fn reset_to_start_is_refused_when_its_path_would_leave_the_workspace() {
    let mut cfg = demo_cfg();
    let (start, from) = blocked_reset(&cfg);
    cfg.machine.start_pose_deg = start;
    let mut sim = Simulation::new(&cfg, pid_law(&cfg), options(&cfg, false)).unwrap();
    sim.machine_mut()
        .physics_mut()
        .reset(from.map(|d| d * DEG), 0.0);
    let mut log = Log::default();
    sim.run_for(1.0, &mut log.sink());
    let q0 = sim.gateway().estimate().q;
    assert!(max_move_deg(q0, from.map(|d| d * DEG)) < 0.5, "{q0:?}");
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(2.0, &mut log.sink());
    assert!(
        log.0.iter().any(|r| matches!(r, Record::Safety(s)
            if s.event == SafetyEvent::ResetRejected { blocking: Fault::Workspace })),
        "start {start:?}, from {from:?}: not rejected"
    );
    assert_eq!(entered(&log, Mode::ResetToStart, 0), None);
    assert!(commands_from(&log, t).iter().all(|c| c.safe));
    assert!(max_move_deg(q0, sim.gateway().estimate().q) < 0.5);
}

// ----- link supervision -----

fn send(sim: &mut Simulation, st: &mut Station, msg: LinkMessage) {
    let t = sim.now_ns();
    let mut d = st.seal(&msg, t);
    let (g, out) = sim.gateway_and_outputs();
    g.handle_link(t, &mut d, out);
}

/// Runs `secs` with every station in `beating` sending a heartbeat each 100 ms.
fn beat(sim: &mut Simulation, log: &mut Log, beating: &mut [&mut Station], secs: f64) {
    let n = (secs / 0.1).round() as u32;
    for i in 0..n {
        for st in beating.iter_mut() {
            send(sim, st, LinkMessage::Heartbeat { counter: i });
        }
        sim.run_for(0.1, &mut log.sink());
    }
}

/// The link-loss trip came within one period after the timeout from `t_last`.
fn assert_link_loss_after(cfg: &GatewayConfig, log: &Log, t_last: u64) {
    let (t, f) = first_trip(log).expect("no trip");
    assert_eq!(f, Fault::LinkLoss);
    let to = u64::from(cfg.safety.link_timeout_ms) * MS;
    let age = t - t_last;
    assert!(
        age > to && age <= to + PERIOD,
        "tripped {} ms after",
        age / MS
    );
}

#[test]
fn a_local_run_with_the_link_enabled_is_supervised_by_the_station() {
    // What a `[task] file` run does: the request is local, the station only heartbeats.
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let mut st = Station::new(40);
    beat(&mut sim, &mut log, &mut [&mut st], 0.3);
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    beat(&mut sim, &mut log, &mut [&mut st], 1.0);
    assert_eq!(sim.gateway().mode(), Mode::Run, "{:?}", first_trip(&log));
    let t_last = sim.now_ns() - 100 * MS;
    sim.run_for(1.0, &mut log.sink());
    assert_link_loss_after(&cfg, &log, t_last);
}

#[test]
fn with_the_link_enabled_and_no_station_a_local_run_is_refused() {
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let q0 = sim.gateway().estimate().q;
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.run_for(3.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Idle);
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s)
        if matches!(s.event, SafetyEvent::RequestRefused { requested: Mode::Run, .. }))));
    assert!(max_move_deg(q0, sim.gateway().estimate().q) < 0.2);
    // A local reset is a motion too.
    let t = sim.now_ns();
    sim.gateway_mut().request_mode(t, ModeRequest::Reset);
    sim.run_for(0.2, &mut log.sink());
    assert!(log.0.iter().any(|r| matches!(r, Record::Safety(s)
        if s.event == SafetyEvent::ResetRejected { blocking: Fault::LinkLoss })));
}

#[test]
fn only_the_commanding_stations_heartbeat_keeps_a_motion_alive() {
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let mut a = Station::new(41);
    let mut b = Station::new(42);
    beat(&mut sim, &mut log, &mut [&mut b, &mut a], 0.3);
    send(&mut sim, &mut a, LinkMessage::Goal(far_goal()));
    send(&mut sim, &mut a, LinkMessage::Mode(ModeRequest::Run));
    beat(&mut sim, &mut log, &mut [&mut b, &mut a], 1.0);
    assert_eq!(sim.gateway().mode(), Mode::Run, "{:?}", first_trip(&log));
    // The commanding station A goes silent; B keeps beating.
    let t_last = sim.now_ns() - 100 * MS;
    beat(&mut sim, &mut log, &mut [&mut b], 1.0);
    assert_link_loss_after(&cfg, &log, t_last);
}

#[test]
fn a_heartbeat_process_supervises_one_shot_commands() {
    // The README's flow: `gateway remote heartbeat` in one process, one-shot `remote goal` and
    // `remote mode run` (each a session of its own) from another.
    let cfg = link_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), true, 1.0);
    let mut log = Log::default();
    let mut hb = Station::new(43);
    beat(&mut sim, &mut log, &mut [&mut hb], 0.3);
    send(
        &mut sim,
        &mut Station::new(44),
        LinkMessage::Goal(far_goal()),
    );
    send(
        &mut sim,
        &mut Station::new(45),
        LinkMessage::Mode(ModeRequest::Run),
    );
    beat(&mut sim, &mut log, &mut [&mut hb], 2.0);
    assert_eq!(sim.gateway().mode(), Mode::Run, "{:?}", first_trip(&log));
    let t_last = sim.now_ns() - 100 * MS;
    sim.run_for(1.0, &mut log.sink());
    assert_link_loss_after(&cfg, &log, t_last);
}
