//! The lockstep simulation shell: the simulated excavator (`plant::SimulatedMachine`, its
//! virtual ECUs speaking the drivers' codecs) and the [`Gateway`] core in one thread, joined by
//! an [`InProcessBus`], stepped as fast as the CPU allows.
//!
//! One control period: the plant advances at its own fixed dt, and every frame its devices
//! send is queued with the time it was sent; the gateway receives them in order with that
//! time as both host and kernel timestamp; the simulated clock is set to the tick time and
//! the gateway ticks; its frames go to the plant at the tick time; then the control law's
//! learning phase runs and the records go to the caller's sink.
//!
//! Nothing here reads the wall clock except to measure how long each tick took (reported, never
//! fed back), and the controller's budget check runs on simulated time, so a run is a
//! deterministic function of the configuration: two runs give the same bits.

use std::collections::VecDeque;
use std::time::Instant;

use drivers::CanFrame;
use drivers::link::{Goal, ModeRequest};
use plant::{MachineTables, SimulatedMachine};

use crate::clock::{Clock, SimTime};
use crate::config::GatewayConfig;
use crate::control::ControlLaw;
use crate::core::{Gateway, GatewayOptions};
use crate::error::GatewayError;
use crate::outputs::Outputs;
use crate::record::{Mode, Record};
use crate::task::WaypointResult;

/// Frames each direction of the bus holds between two ticks (a period carries about 10).
pub const BUS_CAPACITY: usize = 256;

/// The in-process bus: two bounded FIFOs of timestamped frames. Allocation-free after
/// construction; a frame beyond capacity is dropped and counted, like a full socket queue.
#[derive(Debug)]
pub struct InProcessBus {
    to_gateway: VecDeque<(u64, CanFrame)>,
    to_plant: VecDeque<(u64, CanFrame)>,
    dropped: u64,
}

impl Default for InProcessBus {
    fn default() -> Self {
        Self::new()
    }
}

impl InProcessBus {
    /// An empty bus.
    #[must_use]
    pub fn new() -> Self {
        Self {
            to_gateway: VecDeque::with_capacity(BUS_CAPACITY),
            to_plant: VecDeque::with_capacity(BUS_CAPACITY),
            dropped: 0,
        }
    }

    fn push(q: &mut VecDeque<(u64, CanFrame)>, dropped: &mut u64, t: u64, f: CanFrame) {
        if q.len() < BUS_CAPACITY {
            q.push_back((t, f));
        } else {
            *dropped += 1;
        }
    }

    /// A frame from the machine's devices, sent at `t_ns`.
    pub fn send_to_gateway(&mut self, t_ns: u64, f: CanFrame) {
        Self::push(&mut self.to_gateway, &mut self.dropped, t_ns, f);
    }

    /// A frame from the gateway, sent at `t_ns`.
    pub fn send_to_plant(&mut self, t_ns: u64, f: CanFrame) {
        Self::push(&mut self.to_plant, &mut self.dropped, t_ns, f);
    }

    /// Next frame for the gateway.
    pub fn recv_gateway(&mut self) -> Option<(u64, CanFrame)> {
        self.to_gateway.pop_front()
    }

    /// Next frame for the plant.
    pub fn recv_plant(&mut self) -> Option<(u64, CanFrame)> {
        self.to_plant.pop_front()
    }

    /// Frames dropped on a full queue.
    #[must_use]
    pub const fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// A test's hand on the frames from the machine to the gateway: return `false` to drop the
/// frame, or change it in place (fault injection: dead sensors, stuck values, bad FOM).
pub type RxFilter = Box<dyn FnMut(u64, &mut CanFrame) -> bool>;

/// How a task run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskReport {
    /// Every waypoint reached, the task finished, no fault.
    pub completed: bool,
    /// One result per finished waypoint.
    pub waypoints: Vec<WaypointResult>,
    /// Latched fault bits at the end.
    pub faults: u64,
    /// Names of the latched faults.
    pub fault_names: Vec<&'static str>,
    /// The paper's flow efficiency E (eq. 14) over the task.
    pub flow_efficiency: f64,
    /// Energy the engine delivered to the pump over the task (J).
    pub engine_energy_j: f64,
    /// Simulated duration of the task (s), settling excluded.
    pub duration_s: f64,
    /// Median wall time of a gateway tick (ms).
    pub tick_ms_p50: f64,
    /// 99th percentile of the tick's wall time (ms).
    pub tick_ms_p99: f64,
    /// Simulated seconds per wall-clock second of the whole lockstep loop (plant, gateway,
    /// the caller's sink).
    pub realtime_factor: f64,
}

/// The plant, the gateway and the bus, in lockstep.
pub struct Simulation {
    machine: SimulatedMachine,
    gateway: Gateway,
    time: SimTime,
    out: Outputs,
    bus: InProcessBus,
    now_ns: u64,
    period_ns: u64,
    dt_ns: u64,
    rx_filter: Option<RxFilter>,
    realtime_stamps: bool,
    tick_wall_ns: Vec<u64>,
    wall_ns: u64,
}

impl core::fmt::Debug for Simulation {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Simulation")
            .field("now_ns", &self.now_ns)
            .field("gateway", &self.gateway)
            .finish_non_exhaustive()
    }
}

/// Ticks whose wall time is kept for the percentiles (one hour of simulated time).
const TIMING_CAPACITY: usize = 180_000;

impl Simulation {
    /// Builds the machine from `[plant]`, `[kinematics]` and `[bus]` of `cfg`, at rest in the
    /// gateway's start pose, and the gateway with `law` on simulated time.
    ///
    /// # Errors
    /// [`GatewayError::Plant`] without a `[plant]` table or if the plant rejects it; the
    /// gateway's construction errors.
    pub fn new(
        cfg: &GatewayConfig,
        law: ControlLaw,
        opts: GatewayOptions,
    ) -> Result<Self, GatewayError> {
        Self::with_time(cfg, law, opts, SimTime::new())
    }

    /// As [`Simulation::new`], on a simulated clock the caller holds too (a test's law can
    /// then make its step "take" simulated time).
    ///
    /// # Errors
    /// As [`Simulation::new`].
    pub fn with_time(
        cfg: &GatewayConfig,
        law: ControlLaw,
        opts: GatewayOptions,
        time: SimTime,
    ) -> Result<Self, GatewayError> {
        let clock = Clock::simulated(time.clone());
        Self::with_clock(cfg, law, opts, time, clock)
    }

    /// As [`Simulation::with_time`], with the gateway on `clock` (e.g. [`Clock::monotonic`],
    /// so a real sleep inside a controller step counts against its budget). Only the budget
    /// check and the link's UNIX time read the gateway's clock; the lockstep itself runs on
    /// `time`.
    ///
    /// # Errors
    /// As [`Simulation::new`].
    pub fn with_clock(
        cfg: &GatewayConfig,
        law: ControlLaw,
        opts: GatewayOptions,
        time: SimTime,
        clock: Clock,
    ) -> Result<Self, GatewayError> {
        let plant = cfg.plant.clone().ok_or_else(|| {
            GatewayError::Plant("the lockstep simulation needs a [plant] table".into())
        })?;
        let tables = MachineTables {
            plant,
            kinematics: cfg.kinematics,
            bus: cfg.bus,
        };
        let dt_ns = (tables.plant.sim.dt_s * 1e9).round() as u64;
        let mut machine =
            SimulatedMachine::new(&tables).map_err(|e| GatewayError::Plant(e.to_string()))?;
        machine
            .physics_mut()
            .reset(cfg.machine.start_pose_rad(), 0.0);
        let gateway = Gateway::new(cfg, law, clock, opts)?;
        Ok(Self {
            machine,
            gateway,
            time,
            out: Outputs::new(4096),
            bus: InProcessBus::new(),
            now_ns: 0,
            period_ns: cfg.period_ns(),
            dt_ns: dt_ns.max(1),
            rx_filter: None,
            realtime_stamps: false,
            tick_wall_ns: Vec::with_capacity(TIMING_CAPACITY),
            wall_ns: 0,
        })
    }

    /// The gateway.
    #[must_use]
    pub const fn gateway(&self) -> &Gateway {
        &self.gateway
    }

    /// The gateway, to inject events (link datagrams, bus events, operator requests).
    pub fn gateway_mut(&mut self) -> &mut Gateway {
        &mut self.gateway
    }

    /// The simulated machine.
    #[must_use]
    pub const fn machine(&self) -> &SimulatedMachine {
        &self.machine
    }

    /// The simulated machine, for scenario set-up.
    pub fn machine_mut(&mut self) -> &mut SimulatedMachine {
        &mut self.machine
    }

    /// Simulated time (ns).
    #[must_use]
    pub const fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// The simulated clock (tests advance it inside a controller step to fake a slow one).
    #[must_use]
    pub const fn sim_time(&self) -> &SimTime {
        &self.time
    }

    /// The outputs buffer, for events injected between steps
    /// (`sim.gateway_mut().handle_link(t, d, sim.outputs_mut())`); drained at the next step.
    pub fn outputs_mut(&mut self) -> &mut Outputs {
        &mut self.out
    }

    /// Both at once, for injecting events.
    pub fn gateway_and_outputs(&mut self) -> (&mut Gateway, &mut Outputs) {
        (&mut self.gateway, &mut self.out)
    }

    /// Installs a filter on the frames from the machine to the gateway.
    pub fn set_rx_filter(&mut self, f: Option<RxFilter>) {
        self.rx_filter = f;
    }

    /// The bus.
    #[must_use]
    pub const fn bus(&self) -> &InProcessBus {
        &self.bus
    }

    /// Wall time of each tick so far (ns), up to an hour of simulated time.
    #[must_use]
    pub fn tick_wall_ns(&self) -> &[u64] {
        &self.tick_wall_ns
    }

    /// Receive timestamps like SocketCAN's: on the simulated *wall* clock (which a test can
    /// step with [`SimTime::step_wall_ns`]), converted to the gateway's monotonic scale by
    /// [`Clock::mono_from_unix`], the conversion the real-time shell uses. Off by default
    /// (frames then carry their monotonic send time). Meant for a gateway on the simulation's
    /// own clock ([`Simulation::new`], [`Simulation::with_time`]).
    pub fn set_realtime_kernel_stamps(&mut self, on: bool) {
        self.realtime_stamps = on;
    }

    fn kernel_stamp(&self, ts: u64) -> u64 {
        if !self.realtime_stamps {
            return ts;
        }
        // The frame is handled at its arrival time.
        self.time.set_ns(ts);
        self.gateway.clock().mono_from_unix(self.time.wall_now_ns())
    }

    /// One control period. Records of that period go to `sink`, in order.
    pub fn step(&mut self, sink: &mut dyn FnMut(&Record)) {
        let step_start = Instant::now();
        let next = self.now_ns + self.period_ns;
        let mut t = self.now_ns;
        while t < next {
            t = (t + self.dt_ns).min(next);
            let bus = &mut self.bus;
            self.machine
                .advance_to(t, &mut |f| bus.send_to_gateway(t, f));
        }
        while let Some((ts, mut f)) = self.bus.recv_gateway() {
            let pass = self.rx_filter.as_mut().is_none_or(|flt| flt(ts, &mut f));
            if pass {
                let k = self.kernel_stamp(ts);
                self.gateway.handle_can(ts, 0, &f, Some(k), &mut self.out);
            }
        }
        self.time.set_ns(next);
        let w0 = Instant::now();
        self.gateway.tick(next, &mut self.out);
        let wall = u64::try_from(w0.elapsed().as_nanos()).unwrap_or(u64::MAX);
        if self.tick_wall_ns.len() < self.tick_wall_ns.capacity() {
            self.tick_wall_ns.push(wall);
        }
        for f in &self.out.frames {
            self.bus.send_to_plant(next, f.frame);
        }
        while let Some((ts, f)) = self.bus.recv_plant() {
            let _ = self.machine.handle_frame(ts, &f);
        }
        self.gateway.after_send();
        for r in &self.out.records {
            sink(r);
        }
        self.out.clear();
        self.now_ns = next;
        self.wall_ns += u64::try_from(step_start.elapsed().as_nanos()).unwrap_or(u64::MAX);
    }

    /// The shell stalls for `ns`: the machine runs on and its frames reach the gateway, but
    /// no tick happens, so the next [`Simulation::step`]'s tick comes `ns` late (an overrun).
    pub fn stall(&mut self, ns: u64, sink: &mut dyn FnMut(&Record)) {
        let end = self.now_ns + ns;
        let mut t = self.now_ns;
        while t < end {
            t = (t + self.dt_ns).min(end);
            let bus = &mut self.bus;
            self.machine
                .advance_to(t, &mut |f| bus.send_to_gateway(t, f));
        }
        while let Some((ts, mut f)) = self.bus.recv_gateway() {
            if self.rx_filter.as_mut().is_none_or(|flt| flt(ts, &mut f)) {
                let k = self.kernel_stamp(ts);
                self.gateway.handle_can(ts, 0, &f, Some(k), &mut self.out);
            }
        }
        for r in &self.out.records {
            sink(r);
        }
        self.out.clear();
        self.now_ns = end;
    }

    /// Steps for `seconds` of simulated time.
    pub fn run_for(&mut self, seconds: f64, sink: &mut dyn FnMut(&Record)) {
        let end = self.now_ns + (seconds * 1e9) as u64;
        while self.now_ns < end {
            self.step(sink);
        }
    }

    /// Steps until `done` holds or `max_s` of simulated time passed; `true` if `done` held.
    pub fn run_until(
        &mut self,
        max_s: f64,
        sink: &mut dyn FnMut(&Record),
        mut done: impl FnMut(&Self) -> bool,
    ) -> bool {
        let end = self.now_ns + (max_s * 1e9) as u64;
        while self.now_ns < end {
            self.step(sink);
            if done(self) {
                return true;
            }
        }
        false
    }

    /// Settles `settle_s` at rest, then runs `goal` in run mode until it is done, a fault
    /// latches, or `max_s` passed.
    pub fn run_task(
        &mut self,
        goal: Goal,
        settle_s: f64,
        max_s: f64,
        sink: &mut dyn FnMut(&Record),
    ) -> TaskReport {
        self.run_for(settle_s, sink);
        let t = self.now_ns;
        self.gateway.set_goal(t, goal);
        self.gateway.request_mode(t, ModeRequest::Run);
        self.machine.physics_mut().reset_energy();
        let t0 = self.now_ns;
        let w0 = self.wall_ns;
        let ticks0 = self.tick_wall_ns.len();
        self.run_until(max_s, sink, |s| {
            s.gateway.task_done() || s.gateway.mode() == Mode::Faulted
        });
        let g = &self.gateway;
        let waypoints = g.waypoint_results().to_vec();
        let faults = g.faults();
        let e = *self.machine.physics().energy();
        let mut ticks: Vec<u64> = self.tick_wall_ns[ticks0..].to_vec();
        ticks.sort_unstable();
        let pct = |p: f64| {
            if ticks.is_empty() {
                return f64::NAN;
            }
            let i = ((ticks.len() - 1) as f64 * p).round() as usize;
            ticks[i] as f64 * 1e-6
        };
        let duration_s = (self.now_ns - t0) as f64 * 1e-9;
        let wall_s = (self.wall_ns - w0) as f64 * 1e-9;
        TaskReport {
            completed: g.task_done() && faults.is_empty() && waypoints.iter().all(|w| w.reached),
            waypoints,
            faults: faults.bits(),
            fault_names: faults.iter().map(crate::safety::Fault::name).collect(),
            flow_efficiency: e.efficiency(),
            engine_energy_j: e.pump_shaft_j,
            duration_s,
            tick_ms_p50: pct(0.5),
            tick_ms_p99: pct(0.99),
            realtime_factor: if wall_s > 0.0 {
                duration_s / wall_s
            } else {
                f64::INFINITY
            },
        }
    }
}

/// The machine tables for the simulated machine of an in-process `run`, at the configured
/// start pose.
///
/// # Errors
/// [`GatewayError::Plant`] when the config has no `[plant]`.
pub fn sim_tables(cfg: &GatewayConfig) -> Result<plant::MachineTables, GatewayError> {
    let mut p = cfg.plant.clone().ok_or_else(|| {
        GatewayError::Plant(
            "transport.kind = \"in_process\" needs a [plant] table for the simulated machine"
                .into(),
        )
    })?;
    p.initial.swing_deg = cfg.machine.start_pose_deg[0];
    p.initial.boom_deg = cfg.machine.start_pose_deg[1];
    p.initial.arm_deg = cfg.machine.start_pose_deg[2];
    Ok(plant::MachineTables {
        plant: p,
        kinematics: cfg.kinematics,
        bus: cfg.bus,
    })
}
