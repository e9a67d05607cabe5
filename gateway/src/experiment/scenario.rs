//! One experiment run: a configuration (the demo's, with overrides), a controller, a
//! reference (the paper's direction reversal, or the scrap-handling task) and an optional
//! payload step, run in lockstep simulated time; the time series it leaves behind.
//!
//! The reversal runs in run mode on a hold goal at the start pose, with the control law
//! wrapped in [`TimedReference`], which hands it the experiment's time-based reference
//! instead of the hold: the supervisor, the estimator and the output filter are the ones of
//! every other run, only the reference differs.

use std::path::Path;

use drivers::link::{Goal, ModeRequest};
use gateway_core::GatewayError;
use gateway_core::config::GatewayConfig;
use gateway_core::control::{ControlInput, ControlLaw, ControlOutput, ControlStep};
use gateway_core::core::GatewayOptions;
use gateway_core::record::{Mode, Record, StepOutcome};
use gateway_core::sim::{Simulation, TaskReport};
use gateway_core::trajectory::Segment;

/// Which controller a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Law {
    /// The NMPC (choosing its gear).
    Nmpc,
    /// The PID baseline at a fixed gear: `"low"`, `"medium"`, `"high"`.
    Pid(&'static str),
}

impl Law {
    /// Short name for tables and JSON keys.
    #[must_use]
    pub fn key(self) -> String {
        match self {
            Self::Nmpc => "nmpc".into(),
            Self::Pid(g) => format!("pid_{g}"),
        }
    }
}

/// The reference of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// The paper's "noload"/"load" reference: every joint moves away from the start pose by
    /// `delta_rad` in `reverse_s`, then all reverse together and come back in the same time,
    /// then hold for `hold_s`. A payload of `payload_kg` is attached at `payload_at_s`.
    Reversal {
        /// Excursion per joint (rad).
        delta_rad: [f64; 3],
        /// Time of the reversal (s).
        reverse_s: f64,
        /// Hold at the end (s).
        hold_s: f64,
        /// Payload (kg), 0 for none.
        payload_kg: f64,
        /// When it is attached (s).
        payload_at_s: f64,
    },
    /// The scrap-handling task of the demo config (payload at the grasp point).
    Task,
}

/// A run's definition.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// Controller.
    pub law: Law,
    /// Reference.
    pub reference: Reference,
    /// Extra `table.key = value` TOML overrides on top of the demo config.
    pub overrides: Vec<(String, String)>,
}

/// The time series of a run, one entry per control tick in run mode (t = 0 at the start).
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Time (s).
    pub t: Vec<f64>,
    /// Estimated joint angles (rad).
    pub q: Vec<[f64; 3]>,
    /// Reference position (rad) and velocity (rad/s).
    pub r: Vec<[f64; 3]>,
    /// Reference velocity (rad/s).
    pub rd: Vec<[f64; 3]>,
    /// Valve commands as sent, and the engine request (rpm).
    pub u: Vec<[f64; 4]>,
    /// The controller's prediction made at this tick (rad, `3N`), if it made one.
    pub prediction: Vec<Option<Vec<f32>>>,
    /// Payload attached (kg).
    pub payload_kg: Vec<f64>,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// What was run.
    pub spec: RunSpec,
    /// The series.
    pub series: Series,
    /// The paper's E (eq. 14) over the run.
    pub flow_efficiency: f64,
    /// Pump shaft energy from the engine (J).
    pub engine_energy_j: f64,
    /// The plant's whole energy account over the run (where the pump's energy went).
    pub energy: plant::EnergyAccount,
    /// The house's top speed (rad/s): its kinetic energy ends on the reliefs or the valve.
    pub peak_swing_rate_rad_s: f64,
    /// Latched faults at the end.
    pub faults: Vec<&'static str>,
    /// The lockstep shell's task report (task runs only).
    pub task: Option<TaskReport>,
    /// Controller steps that produced no command.
    pub controller_failures: u64,
}

/// The demo config with `overrides`, from the configs directory `dir`.
///
/// # Errors
/// Parse or validation errors naming the field.
pub fn config(
    dir: &Path,
    law: Law,
    overrides: &[(String, String)],
) -> Result<GatewayConfig, GatewayError> {
    let mut tables: Vec<(String, Vec<String>)> = Vec::new();
    let mut put = |k: &str, v: &str| {
        let (t, key) = k.rsplit_once('.').unwrap_or(("", k));
        let line = format!("{key} = {v}");
        match tables.iter_mut().find(|(n, _)| n == t) {
            Some((_, l)) => l.push(line),
            None => tables.push((t.to_string(), vec![line])),
        }
    };
    match law {
        Law::Nmpc => put("controller.mode", "\"nmpc\""),
        Law::Pid(g) => {
            put("controller.mode", "\"pid\"");
            put("controller.pid.gear", &format!("\"{g}\""));
        }
    }
    for (k, v) in overrides {
        put(k, v);
    }
    let mut text = String::from("include = \"demo.toml\"\n");
    for (t, lines) in &tables {
        text.push_str(&format!("[{t}]\n{}\n", lines.join("\n")));
    }
    Ok(GatewayConfig::from_toml_str(&text, dir)?)
}

/// The reversal reference at `t` (s after the start) from `q0`.
fn reversal_at(
    q0: [f64; 3],
    delta: [f64; 3],
    reverse_s: f64,
    accel: f64,
    t_s: f64,
) -> ([f64; 3], [f64; 3]) {
    let target = [q0[0] + delta[0], q0[1] + delta[1], q0[2] + delta[2]];
    // The speed that covers the largest excursion in `reverse_s` with the acceleration limit.
    let d = delta.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let a = accel;
    let disc = (a * reverse_s).powi(2) - 4.0 * a * d;
    let v = if disc > 0.0 {
        0.5 * (a * reverse_s - disc.sqrt())
    } else {
        0.5 * a * reverse_s
    };
    let ns = |s: f64| (s * 1e9) as u64;
    let (seg, t) = if t_s < reverse_s {
        (Segment::new(0, q0, target, v, a), t_s)
    } else {
        (Segment::new(0, target, q0, v, a), t_s - reverse_s)
    };
    seg.sample(ns(t.max(0.0)))
}

/// A control law that tracks a time-based reference instead of the gateway's.
pub struct TimedReference {
    inner: ControlLaw,
    q0: [f64; 3],
    delta: [f64; 3],
    reverse_s: f64,
    accel: f64,
    t0_ns: Option<u64>,
    period_ns: u64,
    r_y: Vec<f32>,
    r_yd: Vec<f32>,
}

impl ControlStep for TimedReference {
    fn horizon(&self) -> usize {
        self.inner_ref().horizon()
    }
    fn start_task(&mut self) {
        self.inner.as_step().start_task();
    }
    fn observe(
        &mut self,
        input: &ControlInput<'_>,
    ) -> Result<(), gateway_core::control::ControlError> {
        self.inner.as_step().observe(input)
    }
    fn step(
        &mut self,
        input: &ControlInput<'_>,
        out: &mut ControlOutput,
    ) -> Result<(), gateway_core::control::ControlError> {
        let t0 = *self.t0_ns.get_or_insert(input.now_ns);
        let n = self.r_y.len() / 3;
        for k in 0..n {
            let t = (input.now_ns - t0 + (k as u64 + 1) * self.period_ns) as f64 * 1e-9;
            let (p, v) = reversal_at(self.q0, self.delta, self.reverse_s, self.accel, t);
            for j in 0..3 {
                self.r_y[3 * k + j] = p[j] as f32;
                self.r_yd[3 * k + j] = v[j] as f32;
            }
        }
        let inp = ControlInput {
            r_y: &self.r_y,
            r_yd: &self.r_yd,
            ..*input
        };
        self.inner.as_step().step(&inp, out)
    }
    fn learn(&mut self) {
        self.inner.as_step().learn();
    }
}

impl TimedReference {
    fn inner_ref(&self) -> &dyn ControlStep {
        match &self.inner {
            ControlLaw::Nmpc(n) => n.as_ref(),
            ControlLaw::Pid(p) => p,
            ControlLaw::Custom(c) => c.as_ref(),
        }
    }
}

/// Runs `spec` with the configs in `dir`.
///
/// # Errors
/// Config, controller or plant construction.
pub fn run(dir: &Path, spec: &RunSpec) -> Result<RunResult, GatewayError> {
    let cfg = config(dir, spec.law, &spec.overrides)?;
    let law = ControlLaw::from_config(&cfg)?;
    let sim_cfg = cfg
        .sim
        .clone()
        .ok_or_else(|| GatewayError::Plant("no [sim] table".into()))?;
    let q0 = cfg.machine.start_pose_rad();
    let period_ns = cfg.period_ns();
    let accel = cfg.task.accel_rad_s2;
    let payload_ramp_s = f64::from(cfg.task.payload_ramp_ms) * 1e-3;
    let (law, reversal) = match spec.reference {
        Reference::Reversal {
            delta_rad,
            reverse_s,
            hold_s,
            payload_kg,
            payload_at_s,
        } => {
            let n = match &law {
                ControlLaw::Nmpc(_) => cfg.controller.model.horizon,
                _ => 1,
            };
            let wrapped = TimedReference {
                inner: law,
                q0,
                delta: delta_rad,
                reverse_s,
                accel,
                t0_ns: None,
                period_ns,
                r_y: vec![0.0; 3 * n],
                r_yd: vec![0.0; 3 * n],
            };
            (
                ControlLaw::Custom(Box::new(wrapped)),
                Some((delta_rad, reverse_s, hold_s, payload_kg, payload_at_s)),
            )
        }
        Reference::Task => (law, None),
    };
    let mut sim = Simulation::new(&cfg, law, GatewayOptions::default())?;
    let mut collector = Collector::new(q0, reversal.map(|r| (r.0, r.1, accel)));
    let mut report = None;
    if let Some((_, reverse_s, hold_s, payload_kg, payload_at_s)) = reversal {
        sim.run_for(sim_cfg.settle_s, &mut |_| {});
        let t = sim.now_ns();
        sim.gateway_mut().set_goal(
            t,
            Goal::Joints {
                goal_id: 1,
                q_rad: q0.map(|v| v as f32),
            },
        );
        sim.gateway_mut().request_mode(t, ModeRequest::Run);
        sim.machine_mut().physics_mut().reset_energy();
        let total = 2.0 * reverse_s + hold_s;
        let ticks = (total / (period_ns as f64 * 1e-9)).round() as usize;
        let mut attached = false;
        for _ in 0..ticks {
            let t_s = collector.elapsed_s(sim.now_ns());
            if payload_kg > 0.0 && !attached && t_s >= payload_at_s {
                sim.machine_mut()
                    .physics_mut()
                    .set_payload_ramped(payload_kg, payload_ramp_s);
                attached = true;
            }
            collector.payload_kg = if attached { payload_kg } else { 0.0 };
            sim.step(&mut |r| collector.record(r));
            if sim.gateway().mode() == Mode::Faulted {
                break;
            }
        }
    } else {
        let task_file = cfg
            .task
            .file
            .as_ref()
            .ok_or_else(|| GatewayError::Plant("the task run needs [task] file".into()))?;
        let task = gateway_core::task::TaskFile::load(&cfg.resolve_path(task_file))?;
        let rep = sim.run_task(
            task.goal,
            sim_cfg.settle_s,
            sim_cfg.max_duration_s,
            &mut |r| {
                collector.record(r);
            },
        );
        report = Some(rep);
    }
    let e = *sim.machine().physics().energy();
    let peak_swing = collector.peak_swing_rate_rad_s;
    let faults = sim
        .gateway()
        .faults()
        .iter()
        .map(gateway_core::safety::Fault::name)
        .collect();
    let controller_failures = sim.gateway().counters().controller_failures;
    Ok(RunResult {
        spec: spec.clone(),
        series: collector.series,
        flow_efficiency: e.efficiency(),
        engine_energy_j: e.pump_shaft_j,
        energy: e,
        peak_swing_rate_rad_s: peak_swing,
        faults,
        task: report,
        controller_failures,
    })
}

/// Turns the record stream into a [`Series`].
struct Collector {
    q0: [f64; 3],
    timed: Option<([f64; 3], f64, f64)>,
    t0_ns: Option<u64>,
    running: bool,
    r: [f64; 3],
    rd: [f64; 3],
    u: [f64; 4],
    prediction: Option<Vec<f32>>,
    payload_kg: f64,
    peak_swing_rate_rad_s: f64,
    series: Series,
}

impl Collector {
    fn new(q0: [f64; 3], timed: Option<([f64; 3], f64, f64)>) -> Self {
        Self {
            q0,
            timed,
            t0_ns: None,
            running: false,
            r: q0,
            rd: [0.0; 3],
            u: [0.0, 0.0, 0.0, f64::NAN],
            prediction: None,
            payload_kg: 0.0,
            peak_swing_rate_rad_s: 0.0,
            series: Series::default(),
        }
    }

    fn elapsed_s(&self, now_ns: u64) -> f64 {
        self.t0_ns
            .map_or(0.0, |t0| now_ns.saturating_sub(t0) as f64 * 1e-9)
    }

    fn record(&mut self, rec: &Record) {
        match rec {
            Record::Reference(x) => {
                self.r = x.r_y;
                self.rd = x.r_yd;
            }
            Record::Command(c) => self.u = c.u,
            Record::Nmpc(n) => {
                let h = usize::from(n.horizon);
                self.prediction = (h > 0
                    && matches!(
                        n.outcome,
                        StepOutcome::Converged | StepOutcome::IterationLimit
                    ))
                .then(|| n.prediction[..3 * h].to_vec());
            }
            Record::State(s) => {
                if s.mode == Mode::Run && !self.running {
                    self.running = true;
                    // The law's reference starts at this tick (its first step is at t0).
                    self.t0_ns = Some(s.t_ns);
                }
                if !self.running {
                    return;
                }
                let t = self.elapsed_s(s.t_ns);
                if s.x[3].is_finite() {
                    self.peak_swing_rate_rad_s = self.peak_swing_rate_rad_s.max(s.x[3].abs());
                }
                let (r, rd) = match self.timed {
                    // The reference of this tick (the law saw r at t + period for step 1).
                    Some((delta, reverse_s, accel)) => {
                        reversal_at(self.q0, delta, reverse_s, accel, t)
                    }
                    None => (self.r, self.rd),
                };
                let ser = &mut self.series;
                ser.t.push(t);
                ser.q.push([s.x[0], s.x[1], s.x[2]]);
                ser.r.push(r);
                ser.rd.push(rd);
                ser.u.push(self.u);
                ser.prediction.push(self.prediction.take());
                ser.payload_kg.push(self.payload_kg);
            }
            _ => {}
        }
    }
}
