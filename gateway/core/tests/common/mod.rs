//! Shared set-up of the CORE's simulated-time tests: the demo configuration with a chosen
//! control law, the lockstep simulation, record collection and link datagram helpers.
#![allow(dead_code, reason = "each test file uses a different subset")]

use std::path::{Path, PathBuf};

use drivers::link::{AuthSuite, Direction, LinkKey, LinkMessage, LinkSender};
use gateway_core::clock::SIM_EPOCH_UNIX_NS;
use gateway_core::config::GatewayConfig;
use gateway_core::control::ControlLaw;
use gateway_core::core::GatewayOptions;
use gateway_core::record::Record;
use gateway_core::sim::Simulation;
use gateway_core::task::TaskFile;

pub const S: u64 = 1_000_000_000;

pub fn configs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

/// The demo configuration (in-process bus, simulated plant).
pub fn demo_cfg() -> GatewayConfig {
    GatewayConfig::load(&configs().join("demo.toml")).unwrap()
}

/// The demo configuration with the link enabled (for link tests).
pub fn link_cfg() -> GatewayConfig {
    let mut c = demo_cfg();
    c.link.enabled = true;
    c
}

pub fn key() -> LinkKey {
    LinkKey::from_bytes([7; 32])
}

/// The PID baseline of the config as the run-mode law.
pub fn pid_law(cfg: &GatewayConfig) -> ControlLaw {
    ControlLaw::Pid(ControlLaw::pid(cfg).unwrap())
}

pub fn options(cfg: &GatewayConfig, with_key: bool) -> GatewayOptions {
    GatewayOptions {
        link_key: with_key.then(key),
        link_session: drivers::link::SessionId::from_bytes([0xC0; 16]),
        collect_pid: Some(Box::new(ControlLaw::pid(cfg).unwrap())),
        restored_faults: gateway_core::safety::FaultSet::EMPTY,
    }
}

/// A simulation with `law`, settled for `settle_s` at rest.
pub fn sim_with(cfg: &GatewayConfig, law: ControlLaw, with_key: bool, settle_s: f64) -> Simulation {
    let mut s = Simulation::new(cfg, law, options(cfg, with_key)).unwrap();
    s.run_for(settle_s, &mut |_| {});
    s
}

pub fn task() -> TaskFile {
    TaskFile::load(&configs().join("tasks/scrap-handling.toml")).unwrap()
}

/// Collects every record.
#[derive(Default)]
pub struct Log(pub Vec<Record>);

impl Log {
    pub fn sink(&mut self) -> impl FnMut(&Record) + '_ {
        |r| self.0.push(*r)
    }
}

/// The station side of the link: seals station → gateway datagrams stamped with the
/// simulation's UNIX time.
pub struct Station {
    pub tx: LinkSender,
}

impl Station {
    pub fn new(session: u32) -> Self {
        Self {
            tx: LinkSender::new(
                &key(),
                AuthSuite::ChaCha20Poly1305,
                Direction::StationToGateway,
                drivers::link::SessionId::from_bytes(u128::from(session).to_le_bytes()),
            ),
        }
    }

    pub fn seal(&mut self, msg: &LinkMessage, sim_now_ns: u64) -> Vec<u8> {
        let mut buf = [0u8; drivers::link::MAX_PACKET_LEN];
        let n = self
            .tx
            .seal(msg, SIM_EPOCH_UNIX_NS + sim_now_ns, &mut buf)
            .unwrap();
        buf[..n].to_vec()
    }
}

use drivers::busmap::BusMessage;
use drivers::engine::OverrideMode;
use drivers::valve::ValveState;
use drivers::{BusMap, CanFrame};
use gateway_core::control::{ControlError, ControlInput, ControlOutput, ControlStep};
use gateway_core::record::{Mode, SafetyEvent};
use gateway_core::safety::Fault;

/// One millisecond in ns (`drivers::units::MS`).
pub const MS: u64 = drivers::units::MS;
/// One degree in rad (`drivers::units::DEG`).
pub const DEG: f64 = drivers::units::DEG;

/// A joint goal some way from the start pose, so the machine is moving when a fault comes.
pub fn far_goal() -> drivers::link::Goal {
    drivers::link::Goal::Joints {
        goal_id: 9,
        q_rad: [
            (40.0 * DEG) as f32,
            (40.0 * DEG) as f32,
            (-85.0 * DEG) as f32,
        ],
    }
}

/// Starts `far_goal` in run mode and runs `secs` so the machine moves.
pub fn start_moving(sim: &mut Simulation, secs: f64, log: &mut Log) {
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, far_goal());
    sim.gateway_mut()
        .request_mode(t, drivers::link::ModeRequest::Run);
    sim.run_for(secs, &mut log.sink());
    assert_eq!(
        sim.gateway().mode(),
        Mode::Run,
        "{:?}",
        sim.gateway().first_trip()
    );
    let u = sim.gateway().u_sent();
    assert!(u.iter().any(|v| v.abs() > 0.05), "not moving: {u:?}");
}

/// The first latched fault in the log and its time.
pub fn first_trip(log: &Log) -> Option<(u64, Fault)> {
    log.0.iter().find_map(|r| match r {
        Record::Safety(s) => match s.event {
            SafetyEvent::Tripped { fault, .. } => Some((s.t_ns, fault)),
            _ => None,
        },
        _ => None,
    })
}

/// Every frame the gateway sent at or after `t_ns`.
pub fn tx_after(log: &Log, t_ns: u64) -> Vec<(u64, CanFrame)> {
    log.0
        .iter()
        .filter_map(|r| match r {
            Record::CanTx(c) if c.t_ns >= t_ns => Some((c.t_ns, c.frame)),
            _ => None,
        })
        .collect()
}

/// Asserts the safe state from the trip on: the first tick logged after the trip record (the
/// same tick for a trip found in the tick, the next for one found in an event) is at most one
/// period later and safe; from it on every valve frame is Block with zero flow, and TSC1 only
/// appears as release frames (override off), at most `release` of them, then never again.
/// Returns the number of release frames.
pub fn assert_safe_from(
    log: &Log,
    map: &BusMap,
    t_trip: u64,
    period_ns: u64,
    release: usize,
) -> usize {
    let i_trip = log
        .0
        .iter()
        .position(|r| matches!(r, Record::Safety(s) if s.t_ns == t_trip && matches!(s.event, SafetyEvent::Tripped { .. })))
        .expect("the trip record");
    let first_tick = log.0[i_trip..]
        .iter()
        .find_map(|r| match r {
            Record::Command(c) => Some(*c),
            _ => None,
        })
        .expect("a tick after the trip");
    assert!(
        first_tick.t_ns - t_trip <= period_ns,
        "safe state {} ns after the trip",
        first_tick.t_ns - t_trip
    );
    assert!(first_tick.safe, "{first_tick:?}");
    // Every frame logged after the trip record: the same tick's for a trip found in the tick,
    // the next tick's for one found in an event.
    let mut tsc1 = 0;
    let mut valves = 0;
    for r in &log.0[i_trip..] {
        let Record::CanTx(c) = r else { continue };
        assert!(c.t_ns >= t_trip);
        let (t, f) = (c.t_ns, c.frame);
        match map.classify(&f).unwrap() {
            BusMessage::ValveCommand { command, .. } => {
                valves += 1;
                assert_eq!(command.state, ValveState::Block, "{t}: {f:?}");
                assert_eq!(command.to_u(), 0.0, "{t}: {f:?}");
            }
            BusMessage::Tsc1(t1) => {
                tsc1 += 1;
                assert_eq!(t1.override_mode, OverrideMode::Disabled, "{t}: {f:?}");
            }
            BusMessage::Payload(_) => {}
            // Network management and diagnostics go on in the safe state: our DM1 (now
            // carrying the fault), its BAM, answers to requests.
            BusMessage::Foreign(_) if is_j1939_nm(&f) => {}
            other => panic!("unexpected frame {other:?}"),
        }
    }
    assert!(valves >= 3);
    assert!(tsc1 <= release, "{tsc1} TSC1 frames after the trip");
    tsc1
}

/// A network-management, diagnostics or transport frame (address claim, request,
/// acknowledgment, DM1, TP.CM, TP.DT, identification).
pub fn is_j1939_nm(f: &CanFrame) -> bool {
    drivers::J1939Id::from_frame(f).is_ok_and(|id| {
        matches!(
            id.pgn(),
            0xEE00 | 0xEA00 | 0xE800 | 0xFECA | 0xEC00 | 0xEB00 | 0xFEDA | 0xFEEB
        )
    })
}

/// A law that commands constant valves at a gear.
pub struct ConstLaw {
    pub u: [f64; 3],
    pub rpm: f64,
}

impl ControlStep for ConstLaw {
    fn horizon(&self) -> usize {
        1
    }
    fn start_task(&mut self) {}
    fn observe(&mut self, _: &ControlInput<'_>) -> Result<(), ControlError> {
        Ok(())
    }
    fn step(&mut self, _: &ControlInput<'_>, out: &mut ControlOutput) -> Result<(), ControlError> {
        out.u = self.u;
        out.engine_rpm = self.rpm;
        out.converged = true;
        Ok(())
    }
}

/// What [`Faulty`] does to the wrapped law's steps from `from_step` on.
#[derive(Clone)]
pub enum Inject {
    /// A NaN valve command.
    Nan,
    /// An infinite engine speed.
    InfRpm,
    /// A valve command of 3.
    OutOfRange,
    /// An error.
    Error,
    /// The step "takes" `ns` of simulated time.
    Sleep(gateway_core::clock::SimTime, u64),
    /// The step really sleeps (real-time clock tests).
    RealSleep(std::time::Duration),
}

/// Wraps a law and corrupts its steps from the `from_step`-th on, for `count` steps.
pub struct Faulty {
    pub inner: Box<dyn ControlStep>,
    pub inject: Inject,
    pub from_step: u64,
    pub count: u64,
    pub steps: u64,
}

impl ControlStep for Faulty {
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn start_task(&mut self) {
        self.inner.start_task();
    }
    fn observe(&mut self, i: &ControlInput<'_>) -> Result<(), ControlError> {
        self.inner.observe(i)
    }
    fn step(&mut self, i: &ControlInput<'_>, out: &mut ControlOutput) -> Result<(), ControlError> {
        let k = self.steps;
        self.steps += 1;
        self.inner.step(i, out)?;
        if k < self.from_step || k >= self.from_step + self.count {
            return Ok(());
        }
        match &self.inject {
            Inject::Nan => out.u[1] = f64::NAN,
            Inject::InfRpm => out.engine_rpm = f64::INFINITY,
            Inject::OutOfRange => out.u[0] = 3.0,
            Inject::Error => return Err(ControlError::Other("injected")),
            Inject::Sleep(t, ns) => t.advance_ns(*ns),
            Inject::RealSleep(d) => std::thread::sleep(*d),
        }
        Ok(())
    }
}
