//! The diesel engine: an isochronous PI governor following a slew-limited speed set-point,
//! limited by the full-load torque curve, loaded by the pump and the accessories.
//!
//! `J ω̇ = T_e − T_pump − T_acc`, `T_e = sat(K_p e + ∫K_i e, 0, T_max(ω))`. The paper treats gear
//! changes as instantaneous; the governor here settles a gear change in a few tenths of a
//! second and lugs down when the pump asks for more torque than the curve gives, which the
//! pump's power limit then answers (anti-stall).

use core::f64::consts::PI;

use crate::config::EngineConfig;

const RPM_TO_RAD_S: f64 = 2.0 * PI / 60.0;

/// Engine parameters in SI units and its state.
#[derive(Debug, Clone)]
pub(crate) struct Engine {
    idle: f64,
    max: f64,
    inertia: f64,
    kp: f64,
    ki: f64,
    slew: f64,
    curve_w: Vec<f64>,
    curve_t: Vec<f64>,
    /// Accessories plus engine friction (N·m).
    accessory: f64,
    /// Speed (rad/s).
    pub(crate) omega: f64,
    /// Slewed set-point (rad/s).
    pub(crate) setpoint: f64,
    integral: f64,
    /// Torque delivered in the last step (N·m).
    pub(crate) torque: f64,
}

impl Engine {
    pub(crate) fn new(c: &EngineConfig, initial_rpm: f64) -> Self {
        Self {
            idle: c.idle_rpm * RPM_TO_RAD_S,
            max: c.max_rpm * RPM_TO_RAD_S,
            inertia: c.inertia_kg_m2,
            kp: c.governor_kp_n_m_s_rad,
            ki: c.governor_ki_n_m_rad,
            slew: c.setpoint_rate_rpm_s * RPM_TO_RAD_S,
            curve_w: c
                .torque_curve_rpm
                .iter()
                .map(|r| r * RPM_TO_RAD_S)
                .collect(),
            curve_t: c.torque_curve_n_m.clone(),
            accessory: c.accessory_torque_n_m + c.friction_torque_n_m,
            omega: initial_rpm * RPM_TO_RAD_S,
            setpoint: initial_rpm * RPM_TO_RAD_S,
            integral: c.accessory_torque_n_m + c.friction_torque_n_m,
            torque: c.accessory_torque_n_m + c.friction_torque_n_m,
        }
    }

    /// Full-load torque at `omega` (N·m): linear between the curve's points, flat outside.
    #[inline]
    pub(crate) fn max_torque(&self, omega: f64) -> f64 {
        let w = &self.curve_w;
        let t = &self.curve_t;
        if omega <= w[0] {
            return t[0];
        }
        for i in 1..w.len() {
            if omega <= w[i] {
                let f = (omega - w[i - 1]) / (w[i] - w[i - 1]);
                return t[i - 1] + f * (t[i] - t[i - 1]);
            }
        }
        t[t.len() - 1]
    }

    /// Advances by `dt` toward `request_rpm` (clamped to idle … max) against `load_n_m`.
    #[inline]
    pub(crate) fn step(&mut self, request_rpm: f64, load_n_m: f64, dt: f64) {
        let target = (request_rpm * RPM_TO_RAD_S).clamp(self.idle, self.max);
        let max_step = self.slew * dt;
        self.setpoint += (target - self.setpoint).clamp(-max_step, max_step);
        let err = self.setpoint - self.omega;
        let t_max = self.max_torque(self.omega);
        // Conditional integration: the integrator only moves while the output is not
        // saturated in the direction it would push (no wind-up during a lug-down).
        let unsat = self.kp * err + self.integral;
        if (unsat < t_max || err < 0.0) && (unsat > 0.0 || err > 0.0) {
            self.integral += self.ki * err * dt;
        }
        self.integral = self.integral.clamp(0.0, t_max);
        self.torque = (self.kp * err + self.integral).clamp(0.0, t_max);
        let accel = (self.torque - load_n_m - self.accessory) / self.inertia;
        self.omega = (self.omega + accel * dt).max(0.0);
    }

    /// Speed (rpm).
    pub(crate) fn rpm(&self) -> f64 {
        self.omega / RPM_TO_RAD_S
    }

    /// Set-point after slewing (rpm).
    pub(crate) fn setpoint_rpm(&self) -> f64 {
        self.setpoint / RPM_TO_RAD_S
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> EngineConfig {
        EngineConfig {
            gears_rpm: [1150.0, 1450.0, 1750.0],
            idle_rpm: 800.0,
            max_rpm: 2150.0,
            inertia_kg_m2: 2.5,
            governor_kp_n_m_s_rad: 60.0,
            governor_ki_n_m_rad: 500.0,
            setpoint_rate_rpm_s: 1500.0,
            torque_curve_rpm: vec![700.0, 1400.0, 2200.0],
            torque_curve_n_m: vec![450.0, 770.0, 200.0],
            accessory_torque_n_m: 40.0,
            friction_torque_n_m: 80.0,
        }
    }

    #[test]
    fn follows_a_gear_change_and_holds_it_under_load() {
        let mut e = Engine::new(&cfg(), 800.0);
        for _ in 0..3000 {
            e.step(1750.0, 300.0, 1e-3);
        }
        assert!((e.rpm() - 1750.0).abs() < 2.0, "{}", e.rpm());
    }

    #[test]
    fn lugs_down_when_the_load_exceeds_the_curve() {
        let mut e = Engine::new(&cfg(), 1750.0);
        for _ in 0..2000 {
            e.step(1750.0, 900.0, 1e-3);
        }
        assert!(e.rpm() < 1700.0, "{}", e.rpm());
    }

    #[test]
    fn torque_curve_interpolates_and_clamps() {
        let e = Engine::new(&cfg(), 800.0);
        assert_eq!(e.max_torque(0.0), 450.0);
        assert!((e.max_torque(1050.0 * RPM_TO_RAD_S) - 610.0).abs() < 1e-9);
        assert_eq!(e.max_torque(9999.0), 200.0);
        assert!((e.setpoint_rpm() - 800.0).abs() < 1e-9);
    }
}
