//! The simulated machine's physics as a pure `step(&mut self, inputs, dt)`: three joints
//! (swing, boom, arm), six chamber pressures, the pump node, spools, swash plate, engine and
//! payload. No I/O, no allocation after [`Physics::new`], no panics on any input.
//!
//! # Integration (research/plant_model.md §4, options 1 + 2)
//! Per step, in this order:
//! 1. spools (exact first-order lag), dead zone, metering areas; positive-flow control sets
//!    the displacement target from the same openings, capped by the total-horsepower limit;
//! 2. **pressures by backward Euler, pump node quasi-static**: the six chamber pressures and
//!    the pump pressure are solved together by Newton on
//!    `C_j (p_j − p_jⁿ)/dt = Q_j(p, p_s) − a_j θ̇ⁿ` and `Q_pump(p_s) = Σ Q_P→j + Q_relief + Q_unload`.
//!    The Jacobian is an arrowhead (three 2×2 blocks bordered by the node), eliminated
//!    exactly, so an iteration costs a few dozen flops beyond the flow laws. The relief flow
//!    therefore comes from the node's flow balance, never from clamping a pressure;
//! 3. **mechanics by semi-implicit (symplectic) Euler** with the new pressures: friction,
//!    cushions and end-stop contact are linearised implicitly in the velocity (and the
//!    contact spring in position), so stiff stops and the Coulomb regularisation stay
//!    stable at the default step;
//! 4. engine, payload ramp, energy account.

use core::f64::consts::PI;

use crate::config::PlantConfig;
use crate::cylinder::{Cylinder, OilConsts};
use crate::energy::EnergyAccount;
use crate::engine::Engine;
use crate::error::Error;
use crate::hydraulics::{Orifice, dead_zone, metering_areas, pressure_opened, smoothstep};
use crate::kinematics::KinematicsConfig;
use crate::mechanics::Bodies;

/// Joint indices in contract order.
pub const SWING: usize = 0;
/// Boom joint index.
pub const BOOM: usize = 1;
/// Arm joint index.
pub const ARM: usize = 2;

/// Lowest gauge pressure a chamber can reach: oil cavitates (vapour/air release) before
/// absolute vacuum, so pressure cannot fall further however fast a chamber expands.
const CAVITATION_PA: f64 = -0.09e6;

/// What drives the machine during one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Valve commands `[swing, boom, arm]` in [−1, 1]; `u > 0` extends (docs/contracts.md).
    /// Non-finite values are treated as 0 and counted; others are clamped.
    pub valves: [f64; 3],
    /// Engine speed request (rpm), clamped to idle … max by the governor.
    pub engine_speed_rpm: f64,
}

/// Everything observable after a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Outputs {
    /// Simulated time (s).
    pub time_s: f64,
    /// Joint angles `[swing, boom, arm]` (rad).
    pub q: [f64; 3],
    /// Joint rates (rad/s).
    pub qd: [f64; 3],
    /// Joint accelerations over the last step (rad/s²).
    pub qdd: [f64; 3],
    /// Chamber pressures `[A, B]` per actuator, gauge (Pa). A = head side / positive swing port.
    pub chamber_pressure_pa: [[f64; 2]; 3],
    /// Net flow from the valve into each chamber `[A, B]` (m³/s).
    pub port_flow_m3_s: [[f64; 2]; 3],
    /// Pump outlet pressure (Pa).
    pub pump_pressure_pa: f64,
    /// Pump displacement (cm³/rev).
    pub pump_displacement_cc: f64,
    /// Pump delivered flow (m³/s).
    pub pump_flow_m3_s: f64,
    /// Main relief overflow (m³/s): `Q_overflow` of the paper's E.
    pub relief_flow_m3_s: f64,
    /// Flow dumped by the unloading (centre-bypass) path (m³/s).
    pub unloading_flow_m3_s: f64,
    /// Spool positions in [−1, 1].
    pub spool: [f64; 3],
    /// Effective openings after the dead zone in [−1, 1].
    pub opening: [f64; 3],
    /// Engine speed (rpm).
    pub engine_rpm: f64,
    /// Engine governor set-point after slewing (rpm).
    pub engine_setpoint_rpm: f64,
    /// Engine torque (N·m).
    pub engine_torque_n_m: f64,
    /// Pump shaft torque (N·m).
    pub pump_torque_n_m: f64,
    /// Payload currently carried (kg; ramps after attach/release).
    pub payload_kg: f64,
    /// Swing holding brake engaged.
    pub swing_brake_engaged: bool,
    /// Boom and arm cylinder strokes from full retraction (m).
    pub cylinder_stroke_m: [f64; 2],
    /// Boom and arm cylinder velocities (m/s, positive extending).
    pub cylinder_velocity_m_s: [f64; 2],
    /// Newton iterations used by the pressure solve in the last step.
    pub newton_iterations: u32,
}

/// Counters of conditions handled without failing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stats {
    /// Steps taken.
    pub steps: u64,
    /// Non-finite input values replaced (valve commands, engine request, dt).
    pub nonfinite_inputs: u64,
    /// Steps whose pressure solve hit the iteration limit before the tolerance.
    pub newton_not_converged: u64,
    /// Chamber pressures held at the cavitation floor.
    pub cavitation_clamps: u64,
}

#[derive(Debug, Clone)]
struct Valve {
    supply: f64,
    ret: f64,
    leak: f64,
    dead: f64,
    smooth: f64,
    tau: f64,
    exponent: f64,
    demand_ext: f64,
    demand_ret: f64,
    check_range: f64,
    makeup: f64,
}

#[derive(Debug, Clone)]
struct Swing {
    /// Volume per radian of house rotation, `D_m·i/(2π)` (m³/rad).
    a: f64,
    cap: f64,
    leak: f64,
    x_crack: f64,
    x_range: f64,
    x_area: f64,
    viscous: f64,
    coulomb: f64,
    inv_tanh: f64,
    brake: f64,
    brake_delay: f64,
    brake_speed: f64,
}

#[derive(Debug, Clone)]
struct Params {
    orifice: Orifice,
    oil: OilConsts,
    p_tank: f64,
    cyl: [Cylinder; 2],
    swing: Swing,
    valves: [Valve; 3],
    d_max: f64,
    d_min: f64,
    d_tau: f64,
    d_rate: f64,
    pump_leak: f64,
    eta_hm: f64,
    power_fraction: f64,
    rv_crack: f64,
    rv_range: f64,
    rv_area: f64,
    rv_leak: f64,
    unl_area: f64,
    unl_closed: f64,
    bodies: Bodies,
    payload_ramp: f64,
    max_payload: f64,
    idle_rpm: f64,
    newton_max: u32,
    newton_tol: f64,
    dt: f64,
}

/// Per-actuator quantities of one Newton evaluation.
#[derive(Debug, Clone, Copy, Default)]
struct Eval {
    /// Backward-Euler residuals of chambers A and B.
    r: [f64; 2],
    /// 2×2 Jacobian block.
    j: [[f64; 2]; 2],
    /// Supply flows P→A, P→B and their conductances `∂Q/∂p_s`.
    q_p: [f64; 2],
    g_p: [f64; 2],
    /// Return flows A→T, B→T.
    q_t: [f64; 2],
    /// Make-up flows into A, B.
    q_m: [f64; 2],
    /// Relief flows out of A, B (to tank for cylinders, to the other port for the motor).
    q_r: [f64; 2],
    /// Internal leakage A→B.
    q_l: f64,
}

/// Payload ramp state: linear from `from` to `to` over `ramp` seconds (the payload message's
/// documented semantics), so the grapple never sees a step force.
#[derive(Debug, Clone, Copy)]
struct Payload {
    from: f64,
    to: f64,
    elapsed: f64,
    ramp: f64,
}

impl Payload {
    fn held(kg: f64) -> Self {
        Self {
            from: kg,
            to: kg,
            elapsed: 0.0,
            ramp: 0.0,
        }
    }

    fn mass(&self) -> f64 {
        if self.elapsed >= self.ramp {
            self.to
        } else {
            self.from + (self.to - self.from) * (self.elapsed / self.ramp)
        }
    }
}

/// The simulated excavator's physics. See the module docs for the scheme.
#[derive(Debug, Clone)]
pub struct Physics {
    p: Params,
    t: f64,
    q: [f64; 3],
    qd: [f64; 3],
    qdd: [f64; 3],
    pr: [[f64; 2]; 3],
    ps: f64,
    spool: [f64; 3],
    disp: f64,
    engine: Engine,
    payload: Payload,
    brake: bool,
    neutral_s: f64,
    energy: EnergyAccount,
    out: Outputs,
    stats: Stats,
}

impl Physics {
    /// Builds the physics from validated configs, at rest in `plant.initial`'s pose with
    /// chamber pressures that hold the static load.
    ///
    /// # Errors
    /// [`Error::Config`] if a table fails validation or the initial pose lies outside the
    /// joint ranges the cylinder strokes allow.
    pub fn new(cfg: &PlantConfig, kin: &KinematicsConfig) -> Result<Self, Error> {
        cfg.validate()?;
        kin.validate()?;
        let o = &cfg.oil;
        let orifice = Orifice::new(
            o.discharge_coefficient,
            o.density_kg_m3,
            o.laminar_transition_pa,
        );
        let oil = OilConsts::new(o);
        let boom = Cylinder::new(&cfg.boom_cylinder, 1.0, "plant.boom_cylinder")?;
        let arm = Cylinder::new(&cfg.arm_cylinder, -1.0, "plant.arm_cylinder")?;
        let s = &cfg.swing_drive;
        let swing_a = s.motor_displacement_cc * 1e-6 * s.gear_ratio / (2.0 * PI);
        let swing = Swing {
            a: swing_a,
            cap: oil.capacitance(s.line_volume_m3, s.hose_volume_m3),
            leak: s.leakage_m3_s_pa,
            x_crack: s.crossover_relief_pa - s.crossover_relief_range_pa,
            x_range: s.crossover_relief_range_pa,
            x_area: s.crossover_relief_area_mm2 * 1e-6,
            viscous: s.viscous_n_m_s_rad,
            coulomb: s.coulomb_n_m,
            inv_tanh: 1.0 / s.coulomb_tanh_rad_s,
            brake: s.brake_torque_n_m,
            brake_delay: s.brake_engage_delay_s,
            brake_speed: s.brake_speed_threshold_rad_s,
        };
        let valve = |v: &crate::config::ValveSectionConfig| Valve {
            supply: v.supply_area_mm2 * 1e-6,
            ret: v.return_area_mm2 * 1e-6,
            leak: v.leak_area_mm2 * 1e-6,
            dead: v.dead_zone,
            smooth: v.dead_zone_smoothing,
            tau: v.spool_time_constant_s,
            exponent: v.opening_exponent,
            demand_ext: v.pump_demand_extend,
            demand_ret: v.pump_demand_retract,
            check_range: v.check_opening_pa,
            makeup: v.makeup_area_mm2 * 1e-6,
        };
        let pu = &cfg.pump;
        let params = Params {
            orifice,
            oil,
            p_tank: o.tank_pressure_pa,
            cyl: [boom, arm],
            swing,
            valves: [
                valve(&cfg.valves.swing),
                valve(&cfg.valves.boom),
                valve(&cfg.valves.arm),
            ],
            d_max: pu.max_displacement_cc * 1e-6,
            d_min: pu.min_displacement_cc * 1e-6,
            d_tau: pu.time_constant_s,
            d_rate: pu.max_rate_cc_s * 1e-6,
            pump_leak: pu.leakage_m3_s_pa,
            eta_hm: pu.hydromechanical_efficiency,
            power_fraction: pu.power_fraction,
            rv_crack: cfg.relief.set_pressure_pa - cfg.relief.regulation_range_pa,
            rv_range: cfg.relief.regulation_range_pa,
            rv_area: cfg.relief.max_area_mm2 * 1e-6,
            rv_leak: cfg.relief.leak_area_mm2 * 1e-6,
            unl_area: cfg.unloading.neutral_area_mm2 * 1e-6,
            unl_closed: cfg.unloading.closed_at_opening,
            bodies: Bodies::new(&cfg.bodies, kin, cfg.sim.gravity_m_s2),
            payload_ramp: cfg.bodies.payload_ramp_s,
            max_payload: cfg.bodies.max_payload_kg,
            idle_rpm: cfg.engine.idle_rpm,
            newton_max: cfg.sim.newton_max_iterations,
            newton_tol: cfg.sim.newton_tolerance_m3_s,
            dt: cfg.sim.dt_s,
        };
        let i = &cfg.initial;
        let pose = [
            i.swing_deg.to_radians(),
            i.boom_deg.to_radians(),
            i.arm_deg.to_radians(),
        ];
        for (j, name) in [(BOOM, "boom_deg"), (ARM, "arm_deg")] {
            let [lo, hi] = params.cyl[j - 1].joint_range;
            if !(lo..=hi).contains(&pose[j]) {
                return Err(Error::rule(
                    &format!("plant.initial.{name}"),
                    pose[j].to_degrees(),
                    &format!(
                        "must lie in the joint range the cylinder stroke allows, [{:.2}, {:.2}] deg",
                        lo.to_degrees(),
                        hi.to_degrees()
                    ),
                ));
            }
        }
        let engine = Engine::new(&cfg.engine, i.engine_rpm);
        let mut me = Self {
            t: 0.0,
            q: pose,
            qd: [0.0; 3],
            qdd: [0.0; 3],
            pr: [[params.p_tank; 2]; 3],
            ps: params.p_tank,
            spool: [0.0; 3],
            disp: params.d_min,
            engine,
            payload: Payload::held(i.payload_kg),
            brake: true,
            neutral_s: 0.0,
            energy: EnergyAccount::default(),
            out: Outputs::default(),
            stats: Stats::default(),
            p: params,
        };
        me.reset(pose, i.payload_kg);
        Ok(me)
    }

    /// Puts the machine at rest at `pose` (clamped into the joint ranges) carrying
    /// `payload_kg` (no ramp), with chamber pressures that hold the static load, spools
    /// centred, the swing brake on and the energy account cleared. The engine keeps its speed.
    pub fn reset(&mut self, pose: [f64; 3], payload_kg: f64) {
        let payload = if payload_kg.is_finite() {
            payload_kg.clamp(0.0, self.p.max_payload)
        } else {
            0.0
        };
        let mut q = pose;
        q[SWING] = if q[SWING].is_finite() { q[SWING] } else { 0.0 };
        for j in [BOOM, ARM] {
            let [lo, hi] = self.p.cyl[j - 1].joint_range;
            q[j] = if q[j].is_finite() {
                q[j].clamp(lo, hi)
            } else {
                0.5 * (lo + hi)
            };
        }
        self.q = q;
        self.qd = [0.0; 3];
        self.qdd = [0.0; 3];
        self.payload = Payload::held(payload);
        let d = self.p.bodies.dynamics(payload, &self.q, &self.qd);
        let pt = self.p.p_tank;
        for j in [BOOM, ARM] {
            let c = &self.p.cyl[j - 1];
            let k = c.kinematics(self.q[j]);
            // τ = r·(p_A A_A − p_B A_B) must equal the gravity torque G.
            let force = d.bias[j - 1] / k.r;
            self.pr[j] = if force >= 0.0 {
                [(force + pt * c.area_rod) / c.area_head, pt]
            } else {
                [pt, (pt * c.area_head - force) / c.area_rod]
            };
        }
        self.pr[SWING] = [pt, pt];
        self.ps = pt;
        self.spool = [0.0; 3];
        self.disp = self.p.d_min;
        self.brake = true;
        self.neutral_s = self.p.swing.brake_delay;
        self.energy = EnergyAccount::default();
        self.update_outputs([[0.0; 2]; 3], 0.0, 0.0, 0.0, 0);
    }

    /// Attaches (`kg > 0`) or releases (`kg = 0`) the payload at the grapple pin, ramped over
    /// `plant.bodies.payload_ramp_s` from the current mass. Clamped to `0 … max_payload_kg`;
    /// a non-finite value releases.
    pub fn set_payload(&mut self, kg: f64) {
        self.set_payload_ramped(kg, self.p.payload_ramp);
    }

    /// As [`Physics::set_payload`] with an explicit ramp time (s; the payload message carries
    /// one). A ramp shorter than one step, or non-finite, is one step long.
    pub fn set_payload_ramped(&mut self, kg: f64, ramp_s: f64) {
        let target = if kg.is_finite() {
            kg.clamp(0.0, self.p.max_payload)
        } else {
            0.0
        };
        let ramp = if ramp_s.is_finite() {
            ramp_s.clamp(self.p.dt, 60.0)
        } else {
            self.p.dt
        };
        self.payload = Payload {
            from: self.payload.mass(),
            to: target,
            elapsed: 0.0,
            ramp,
        };
    }

    /// The configured fixed step (s).
    #[must_use]
    pub fn dt(&self) -> f64 {
        self.p.dt
    }

    /// Observables after the last step.
    #[must_use]
    pub fn outputs(&self) -> &Outputs {
        &self.out
    }

    /// The running energy account and the paper's E.
    #[must_use]
    pub fn energy(&self) -> &EnergyAccount {
        &self.energy
    }

    /// Clears the energy account (E restarts at 1).
    pub fn reset_energy(&mut self) {
        self.energy = EnergyAccount::default();
    }

    /// Handled-not-failed counters.
    #[must_use]
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Boom and arm joint ranges allowed by the cylinder strokes, `[[min, max]; 2]` (rad).
    #[must_use]
    pub fn joint_ranges(&self) -> [[f64; 2]; 2] {
        [self.p.cyl[0].joint_range, self.p.cyl[1].joint_range]
    }

    /// Boom (`0`) or arm (`1`) cylinder stroke at joint angle `theta` (m).
    #[must_use]
    pub fn stroke_at(&self, cylinder: usize, theta: f64) -> f64 {
        self.p.cyl[cylinder.min(1)].kinematics(theta).x
    }

    /// Joint angle at which the boom (`0`) or arm (`1`) cylinder has stroke `x` (rad).
    #[must_use]
    pub fn angle_at_stroke(&self, cylinder: usize, x: f64) -> f64 {
        self.p.cyl[cylinder.min(1)].angle_at(x)
    }

    /// Stroke length of the boom (`0`) or arm (`1`) cylinder (m).
    #[must_use]
    pub fn stroke_length(&self, cylinder: usize) -> f64 {
        self.p.cyl[cylinder.min(1)].stroke
    }

    /// Kinetic plus potential energy of the moving bodies (J), potential relative to the
    /// boom foot pin.
    #[must_use]
    pub fn mechanical_energy(&self) -> f64 {
        let m = self.payload.mass();
        self.p.bodies.kinetic_energy(m, &self.q, &self.qd)
            + self.p.bodies.potential_energy(m, &self.q)
    }

    /// Engine idle speed (rpm).
    #[must_use]
    pub fn idle_rpm(&self) -> f64 {
        self.p.idle_rpm
    }

    /// Advances the physics by `dt` seconds (normally [`Physics::dt`]). Allocates nothing.
    /// A non-finite or non-positive `dt` is ignored and counted.
    pub fn step(&mut self, inputs: &Inputs, dt: f64) {
        if !(dt > 0.0 && dt.is_finite()) {
            self.stats.nonfinite_inputs += 1;
            return;
        }
        self.stats.steps += 1;
        let p = &self.p;
        let mut u = [0.0; 3];
        for (i, v) in inputs.valves.iter().enumerate() {
            u[i] = if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                self.stats.nonfinite_inputs += 1;
                0.0
            };
        }
        let rpm_req = if inputs.engine_speed_rpm.is_finite() {
            inputs.engine_speed_rpm
        } else {
            self.stats.nonfinite_inputs += 1;
            p.idle_rpm
        };

        // 1. Spools, openings, areas, pump demand.
        let mut e = [0.0; 3];
        let mut areas = [[0.0; 4]; 3];
        let mut demand = 0.0;
        let mut open_max: f64 = 0.0;
        for i in 0..3 {
            let v = &p.valves[i];
            self.spool[i] += (u[i] - self.spool[i]) * (1.0 - (-dt / v.tau).exp());
            e[i] = dead_zone(self.spool[i], v.dead, v.smooth);
            areas[i] = metering_areas(e[i], v.supply, v.ret, v.leak, v.exponent);
            demand += e[i].abs()
                * if e[i] > 0.0 {
                    v.demand_ext
                } else {
                    v.demand_ret
                };
            open_max = open_max.max(e[i].abs());
        }
        let d_cmd = (p.d_max * demand.min(1.0)).max(p.d_min);
        let omega = self.engine.omega;
        let t_limit = p.power_fraction * self.engine.max_torque(omega);
        let d_power = 2.0 * PI * p.eta_hm * t_limit / self.ps.max(1e6);
        let d_target = d_cmd.min(d_power).clamp(p.d_min, p.d_max);
        let max_dd = p.d_rate * dt;
        self.disp +=
            ((d_target - self.disp) * (1.0 - (-dt / p.d_tau).exp())).clamp(-max_dd, max_dd);
        let rev_s = omega / (2.0 * PI);
        let q_geo = self.disp * rev_s;
        let (unl_s, _) = smoothstep(open_max / p.unl_closed);
        let unl_area = p.unl_area * (1.0 - unl_s);

        // 2. Pressures and pump node, backward Euler + Newton.
        let mut a = [[0.0; 2]; 3]; // volume per radian, chambers A and B
        let mut cap = [[0.0; 2]; 3]; // V/β over dt
        let mut kin = [(0.0, 0.0); 2]; // (stroke, moment arm)
        a[SWING] = [p.swing.a, p.swing.a];
        cap[SWING] = [p.swing.cap / dt, p.swing.cap / dt];
        for j in [BOOM, ARM] {
            let c = &p.cyl[j - 1];
            let k = c.kinematics(self.q[j]);
            kin[j - 1] = (k.x, k.r);
            a[j] = [c.area_head * k.r, c.area_rod * k.r];
            let (ch, cr) = c.capacitances(k.x, &p.oil);
            cap[j] = [ch / dt, cr / dt];
        }
        let p_old = self.pr;
        let mut pr = self.pr;
        let mut ps = self.ps.max(p.p_tank);
        let mut ev = [Eval::default(); 3];
        let mut node; // (Q_pump, Q_relief, Q_unloading, residual)
        let mut iterations = 0;
        let mut converged = false;
        // Bracket of the pump pressure: below `lo` the node takes in more than it gives
        // (residual > 0), above `hi` less. The reduced node residual is monotonic in p_s, so a
        // Newton step that leaves the bracket is replaced by bisection; the relief's steep
        // opening and the checks' onset otherwise make plain Newton overshoot.
        let hi0 = p.rv_crack + p.rv_range + 5e6;
        let (mut lo, mut hi) = (CAVITATION_PA, hi0);
        loop {
            for k in 0..3 {
                ev[k] = self.evaluate(k, &areas[k], ps, pr[k], p_old[k], a[k], cap[k]);
            }
            let (q_rv, g_rv) = pressure_opened(
                &p.orifice,
                p.rv_area,
                p.rv_leak,
                p.rv_crack,
                p.rv_range,
                ps - p.p_tank,
            );
            let (q_unl, g_unl) = p.orifice.flow(unl_area, ps - p.p_tank);
            let q_pump = q_geo - p.pump_leak * ps;
            let mut rs = q_pump - q_rv - q_unl;
            let mut jss = -p.pump_leak - g_rv - g_unl;
            for x in &ev {
                rs -= x.q_p[0] + x.q_p[1];
                jss -= x.g_p[0] + x.g_p[1];
            }
            node = (q_pump, q_rv, q_unl, rs);
            // Residuals are flow-balance errors (m³/s): what the step would create or
            // destroy in oil. Below the tolerance the flows just computed are final.
            let mut worst = rs.abs();
            for x in &ev {
                worst = worst.max(x.r[0].abs()).max(x.r[1].abs());
            }
            if worst < p.newton_tol {
                converged = true;
                break;
            }
            if iterations >= p.newton_max {
                break;
            }
            iterations += 1;
            // Eliminate each 2×2 block: Δ_k = J_k⁻¹(−R_k − J_ks Δs), J_ks = −g_p, J_sk = +g_p.
            let mut num = -rs;
            let mut den = jss;
            let mut inv = [[[0.0; 2]; 2]; 3];
            for (k, x) in ev.iter().enumerate() {
                let det = x.j[0][0] * x.j[1][1] - x.j[0][1] * x.j[1][0];
                let id = 1.0 / det;
                inv[k] = [
                    [x.j[1][1] * id, -x.j[0][1] * id],
                    [-x.j[1][0] * id, x.j[0][0] * id],
                ];
                let m = &inv[k];
                // J_sk · J_k⁻¹ (row vector)
                let w = [
                    x.g_p[0] * m[0][0] + x.g_p[1] * m[1][0],
                    x.g_p[0] * m[0][1] + x.g_p[1] * m[1][1],
                ];
                num += w[0] * x.r[0] + w[1] * x.r[1];
                den += w[0] * x.g_p[0] + w[1] * x.g_p[1];
            }
            // `−num` is the node residual after the chambers relax to this p_s (the reduced,
            // monotonic residual): its sign says on which side of p_s the root lies.
            if num < 0.0 {
                lo = lo.max(ps);
            } else {
                hi = hi.min(ps);
            }
            if lo >= hi {
                // The chambers moved the root out of the bracket; start it afresh.
                lo = CAVITATION_PA;
                hi = hi0;
            }
            let mut dps = num / den;
            let candidate = ps + dps;
            if !(candidate > lo && candidate < hi) {
                dps = 0.5 * (lo + hi) - ps;
            }
            ps += dps;
            for (k, x) in ev.iter().enumerate() {
                let m = &inv[k];
                let rhs = [-x.r[0] + x.g_p[0] * dps, -x.r[1] + x.g_p[1] * dps];
                let d = [
                    m[0][0] * rhs[0] + m[0][1] * rhs[1],
                    m[1][0] * rhs[0] + m[1][1] * rhs[1],
                ];
                pr[k][0] += d[0];
                pr[k][1] += d[1];
            }
        }
        if !converged {
            self.stats.newton_not_converged += 1;
        }
        for chamber in pr.iter_mut().flatten() {
            if *chamber < CAVITATION_PA {
                *chamber = CAVITATION_PA;
                self.stats.cavitation_clamps += 1;
            }
        }
        let (q_pump, q_rv, q_unl, _): (f64, f64, f64, f64) = node;

        // 3. Mechanics with the new pressures.
        let payload = self.payload.mass();
        let dynm = p.bodies.dynamics(payload, &self.q, &self.qd);
        let mut tau_hyd = [0.0; 3];
        for k in 0..3 {
            tau_hyd[k] = a[k][0] * pr[k][0] - a[k][1] * pr[k][1];
        }
        let mut rhs = [0.0; 2];
        let mut damp = [0.0; 2];
        let mut stiff = [0.0; 2];
        let mut tau_fric = [0.0; 3];
        let mut tau_stop = [0.0; 2];
        for j in [BOOM, ARM] {
            let c = &p.cyl[j - 1];
            let (x, r) = kin[j - 1];
            let v = r * self.qd[j];
            let (f_fr, df_fr) = c.friction(v, pr[j][0] + pr[j][1]);
            let (f_st, dv_st, dx_st) = c.end_stop(x, v);
            tau_fric[j] = r * f_fr;
            tau_stop[j - 1] = r * f_st;
            rhs[j - 1] = tau_hyd[j] - tau_fric[j] + tau_stop[j - 1] - dynm.bias[j - 1];
            damp[j - 1] = r * r * (df_fr - dv_st);
            stiff[j - 1] = -r * r * dx_st;
        }
        let v_old = self.qd;
        let m = &dynm.m;
        let a11 = m[0][0] + dt * damp[0] + dt * dt * stiff[0];
        let a22 = m[1][1] + dt * damp[1] + dt * dt * stiff[1];
        let a12 = m[0][1];
        let b1 = dt * (rhs[0] - dt * stiff[0] * v_old[BOOM]);
        let b2 = dt * (rhs[1] - dt * stiff[1] * v_old[ARM]);
        let det = a11 * a22 - a12 * a12;
        let dv1 = (a22 * b1 - a12 * b2) / det;
        let dv2 = (a11 * b2 - a12 * b1) / det;
        let mut v_new = [0.0, v_old[BOOM] + dv1, v_old[ARM] + dv2];

        // Swing, with the holding brake as exact implicit stick-slip friction.
        let sw = &p.swing;
        let w = v_old[SWING];
        let th = (w * sw.inv_tanh).tanh();
        let f_sw = sw.coulomb * th + sw.viscous * w;
        let d_sw = sw.coulomb * (1.0 - th * th) * sw.inv_tanh + sw.viscous;
        tau_fric[SWING] = f_sw;
        let rhs_sw = tau_hyd[SWING] - f_sw - dynm.j_swing_rate * w;
        let jm = dynm.j_swing;
        if e[SWING] == 0.0 {
            self.neutral_s += dt;
        } else {
            self.neutral_s = 0.0;
            self.brake = false;
        }
        if !self.brake && self.neutral_s >= sw.brake_delay && w.abs() < sw.brake_speed {
            self.brake = true;
        }
        let mut tau_brake = 0.0;
        let w_new = if self.brake {
            // Torque that would stop the house within this step.
            let hold = rhs_sw + jm * w / dt;
            if hold.abs() <= sw.brake {
                tau_brake = hold;
                0.0
            } else {
                tau_brake = sw.brake.copysign(hold);
                w + dt * (rhs_sw - tau_brake) / (jm + dt * d_sw)
            }
        } else {
            w + dt * rhs_sw / (jm + dt * d_sw)
        };
        v_new[SWING] = w_new;

        // 4. Engine, payload, bookkeeping.
        let pump_torque = self.disp * ps.max(0.0) / (2.0 * PI * p.eta_hm);
        let nominal_flow = p.d_max * rev_s;
        self.energy.add_step(
            dt,
            &crate::energy::StepFlows {
                ps,
                pr: &pr,
                q_pump,
                q_relief: q_rv,
                q_unloading: q_unl,
                nominal_flow,
                pump_shaft_power: pump_torque * omega,
                evals_q_p: [ev[0].q_p, ev[1].q_p, ev[2].q_p],
                evals_q_t: [ev[0].q_t, ev[1].q_t, ev[2].q_t],
                evals_q_m: [ev[0].q_m, ev[1].q_m, ev[2].q_m],
                evals_q_r: [ev[0].q_r, ev[1].q_r, ev[2].q_r],
                evals_q_l: [ev[0].q_l, ev[1].q_l, ev[2].q_l],
                swing_relief_internal: true,
                cap: &cap,
                p_old: &p_old,
                a: &a,
                v_old: &v_old,
                v_new: &v_new,
                tau_hyd: &tau_hyd,
                tau_fric: &tau_fric,
                tau_stop: &[0.0, tau_stop[0], tau_stop[1]],
                tau_brake,
            },
        );
        self.engine.step(rpm_req, pump_torque, dt);
        for j in 0..3 {
            self.qdd[j] = (v_new[j] - v_old[j]) / dt;
            self.q[j] += dt * v_new[j];
        }
        self.qd = v_new;
        self.pr = pr;
        self.ps = ps;
        if self.payload.elapsed < self.payload.ramp {
            self.payload.elapsed = (self.payload.elapsed + dt).min(self.payload.ramp);
        }
        self.t += dt;
        let mut port = [[0.0; 2]; 3];
        for k in 0..3 {
            port[k] = [ev[k].q_p[0] - ev[k].q_t[0], ev[k].q_p[1] - ev[k].q_t[1]];
        }
        self.update_outputs(port, q_pump, q_rv, q_unl, iterations);
        self.out.opening = e;
        self.out.pump_torque_n_m = pump_torque;
    }

    /// Flows, residuals and the Jacobian block of actuator `k` at pressures `pk`, pump `ps`.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn evaluate(
        &self,
        k: usize,
        areas: &[f64; 4],
        ps: f64,
        pk: [f64; 2],
        p_old: [f64; 2],
        a: [f64; 2],
        cap: [f64; 2],
    ) -> Eval {
        let p = &self.p;
        let o = &p.orifice;
        let v = &p.valves[k];
        let pt = p.p_tank;
        let [pa, pb] = pk;
        // Supply through the load-holding check (no back-flow into the pump line).
        let (qpa, gpa) = pressure_opened(o, areas[0], 0.0, 0.0, v.check_range, ps - pa);
        let (qpb, gpb) = pressure_opened(o, areas[2], 0.0, 0.0, v.check_range, ps - pb);
        let (qat, gat) = o.flow(areas[1], pa - pt);
        let (qbt, gbt) = o.flow(areas[3], pb - pt);
        let (qma, gma) = pressure_opened(o, v.makeup, 0.0, 0.0, v.check_range, pt - pa);
        let (qmb, gmb) = pressure_opened(o, v.makeup, 0.0, 0.0, v.check_range, pt - pb);
        let (ca, gca) = cavitation(pa);
        let (cb, gcb) = cavitation(pb);
        let (qma, gma, qmb, gmb) = (qma + ca, gma + gca, qmb + cb, gmb + gcb);
        let (leak, ql) = if k == SWING {
            (p.swing.leak, p.swing.leak * (pa - pb))
        } else {
            let c = &p.cyl[k - 1];
            (c.leakage, c.leakage * (pa - pb))
        };
        // dfA/dpA, dfA/dpB, dfB/dpA, dfB/dpB of the inflows f.
        let mut fa = qpa - qat + qma - ql;
        let mut fb = qpb - qbt + qmb + ql;
        let mut daa = -gpa - gat - gma - leak;
        let mut dab = leak;
        let mut dba = leak;
        let mut dbb = -gpb - gbt - gmb - leak;
        let (qra, qrb);
        if k == SWING {
            // Crossover reliefs: each port relieves into the other when it exceeds the setting.
            let sw = &p.swing;
            let (xa, dxa_a, dxa_b) = crossover(o, sw, pa, pb, pt);
            let (xb, dxb_b, dxb_a) = crossover(o, sw, pb, pa, pt);
            fa += -xa + xb;
            fb += xa - xb;
            daa += -dxa_a + dxb_a;
            dab += -dxa_b + dxb_b;
            dba += dxa_a - dxb_a;
            dbb += dxa_b - dxb_b;
            qra = xa;
            qrb = xb;
        } else {
            let c = &p.cyl[k - 1];
            let (ra, gra) = pressure_opened(
                o,
                c.port_relief_area,
                0.0,
                c.port_relief_crack,
                c.port_relief_range,
                pa - pt,
            );
            let (rb, grb) = pressure_opened(
                o,
                c.port_relief_area,
                0.0,
                c.port_relief_crack,
                c.port_relief_range,
                pb - pt,
            );
            fa -= ra;
            fb -= rb;
            daa -= gra;
            dbb -= grb;
            qra = ra;
            qrb = rb;
        }
        let w = self.qd[k];
        fa -= a[0] * w;
        fb += a[1] * w;
        Eval {
            r: [cap[0] * (pa - p_old[0]) - fa, cap[1] * (pb - p_old[1]) - fb],
            j: [[cap[0] - daa, -dab], [-dba, cap[1] - dbb]],
            q_p: [qpa, qpb],
            g_p: [gpa, gpb],
            q_t: [qat, qbt],
            q_m: [qma, qmb],
            q_r: [qra, qrb],
            q_l: ql,
        }
    }

    fn update_outputs(
        &mut self,
        port: [[f64; 2]; 3],
        q_pump: f64,
        q_rv: f64,
        q_unl: f64,
        iterations: u32,
    ) {
        let payload = self.payload.mass();
        let mut stroke = [0.0; 2];
        let mut vel = [0.0; 2];
        for j in [BOOM, ARM] {
            let k = self.p.cyl[j - 1].kinematics(self.q[j]);
            stroke[j - 1] = k.x;
            vel[j - 1] = k.r * self.qd[j];
        }
        self.out = Outputs {
            time_s: self.t,
            q: self.q,
            qd: self.qd,
            qdd: self.qdd,
            chamber_pressure_pa: self.pr,
            port_flow_m3_s: port,
            pump_pressure_pa: self.ps,
            pump_displacement_cc: self.disp * 1e6,
            pump_flow_m3_s: q_pump,
            relief_flow_m3_s: q_rv,
            unloading_flow_m3_s: q_unl,
            spool: self.spool,
            opening: self.out.opening,
            engine_rpm: self.engine.rpm(),
            engine_setpoint_rpm: self.engine.setpoint_rpm(),
            engine_torque_n_m: self.engine.torque,
            pump_torque_n_m: self.out.pump_torque_n_m,
            payload_kg: payload,
            swing_brake_engaged: self.brake,
            cylinder_stroke_m: stroke,
            cylinder_velocity_m_s: vel,
            newton_iterations: iterations,
        };
    }
}

/// Vapour release below the cavitation pressure, as a stiff source that keeps a chamber
/// from falling further below it: flow into the chamber (m³/s) and `−∂Q/∂p`. C¹ at onset.
/// The volume it creates is what a real chamber fills with vapour and released air.
#[inline]
fn cavitation(p: f64) -> (f64, f64) {
    const ONSET: f64 = 2e4;
    const CONDUCTANCE: f64 = 1e-6;
    let y = CAVITATION_PA + ONSET - p;
    if y <= 0.0 {
        (0.0, 0.0)
    } else if y < ONSET {
        (CONDUCTANCE * y * y / (2.0 * ONSET), CONDUCTANCE * y / ONSET)
    } else {
        (CONDUCTANCE * (y - 0.5 * ONSET), CONDUCTANCE)
    }
}

/// Crossover relief from port `p_from` into `p_to`, opening on `p_from`'s gauge pressure:
/// flow, `∂Q/∂p_from`, `∂Q/∂p_to`.
#[inline]
fn crossover(o: &Orifice, sw: &Swing, p_from: f64, p_to: f64, pt: f64) -> (f64, f64, f64) {
    let (s, ds) = smoothstep((p_from - pt - sw.x_crack) / sw.x_range);
    if s == 0.0 && ds == 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let area = sw.x_area * s;
    let dp = p_from - p_to;
    let (q, dq) = o.flow(area, dp);
    let dq_area = o.k() * sw.x_area * ds / sw.x_range * o.shape(dp);
    (q, dq + dq_area, -dq)
}
