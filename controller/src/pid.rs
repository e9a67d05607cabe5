//! The paper's baseline: a PID per joint with valve dead-zone compensation, at a fixed gear.
//!
//! Per joint, with `e = r - q` and `e_dot = r_dot - q_dot` (the measured rate, so a step in
//! the reference does not kick the derivative):
//!
//! - `u = kp e + ki I + kd e_dot`, `I` the integral of `e`;
//! - anti-windup by conditional integration: `I` does not grow while the output is saturated
//!   in the direction the error pushes, and `|ki I|` is bounded by `integral_limit`;
//! - dead-zone compensation: `u + dead_zone * sign(u) * min(1, |e| / dead_band_rad)`, so the
//!   valve opens past its dead zone as soon as it is commanded, but fades the offset out at
//!   the target instead of chattering between `+-dead_zone`;
//! - the result is clamped to `[valve_min, valve_max]`.

use crate::config::{ControllerConfig, GearConfig, PidConfig};
use crate::error::{Error, StepError};
use crate::model::JOINTS;
use crate::nmpc::Command;

/// The PID baseline. Allocation-free; `Copy`-sized state.
#[derive(Clone, Debug)]
pub struct Pid {
    cfg: PidConfig,
    rpm: f32,
    integral: [f32; JOINTS],
}

impl Pid {
    /// From the `[controller]` table (its `pid` table must be present).
    ///
    /// # Errors
    /// Invalid configuration or a missing `[controller.pid]`.
    pub fn new(cfg: &ControllerConfig) -> Result<Self, Error> {
        cfg.validate()?;
        let pid = cfg
            .pid
            .as_ref()
            .ok_or_else(|| Error::config("controller.pid", "missing", "required for the PID"))?;
        Ok(Self::from_parts(pid, &cfg.gears))
    }

    /// From already validated parts.
    #[must_use]
    pub fn from_parts(pid: &PidConfig, gears: &GearConfig) -> Self {
        Self {
            cfg: pid.clone(),
            rpm: gears.rpm[pid.gear.index()],
            integral: [0.0; JOINTS],
        }
    }

    /// Clears the integrators.
    pub fn reset(&mut self) {
        self.integral = [0.0; JOINTS];
    }

    /// The integral term `ki I` per joint (valve fraction).
    #[must_use]
    pub fn integral_term(&self) -> [f32; JOINTS] {
        core::array::from_fn(|k| self.cfg.ki[k] * self.integral[k])
    }

    /// One control step: measured angles `q` and rates `q_dot`, reference `r`, `r_dot`, period
    /// `dt_s`.
    ///
    /// # Errors
    /// [`StepError::NonFiniteInput`] for a non-finite input or a non-positive period.
    pub fn step(
        &mut self,
        q: [f32; JOINTS],
        q_dot: [f32; JOINTS],
        r: [f32; JOINTS],
        r_dot: [f32; JOINTS],
        dt_s: f32,
    ) -> Result<Command, StepError> {
        for (field, v) in [("q", &q), ("q_dot", &q_dot), ("r", &r), ("r_dot", &r_dot)] {
            if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                return Err(StepError::NonFiniteInput { field, index });
            }
        }
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return Err(StepError::NonFiniteInput {
                field: "dt_s",
                index: 0,
            });
        }
        let c = &self.cfg;
        let mut valves = [0.0f32; JOINTS];
        for k in 0..JOINTS {
            let e = r[k] - q[k];
            let e_dot = r_dot[k] - q_dot[k];
            let pd = c.kp[k] * e + c.kd[k] * e_dot;
            let (lo, hi) = (c.valve_min[k], c.valve_max[k]);
            // Conditional integration: integrate unless the unintegrated output already
            // saturates in the direction the error pushes.
            let u_now = pd + c.ki[k] * self.integral[k];
            let pushing_out = (u_now >= hi && e > 0.0) || (u_now <= lo && e < 0.0);
            if !pushing_out {
                self.integral[k] += e * dt_s;
            }
            if c.ki[k] > 0.0 {
                let bound = c.integral_limit[k] / c.ki[k];
                self.integral[k] = self.integral[k].clamp(-bound, bound);
            }
            let u = pd + c.ki[k] * self.integral[k];
            let fade = if c.dead_band_rad[k] > 0.0 {
                (e.abs() / c.dead_band_rad[k]).min(1.0)
            } else {
                1.0
            };
            let comp = if u > 0.0 {
                c.dead_zone[k] * fade
            } else if u < 0.0 {
                -c.dead_zone[k] * fade
            } else {
                0.0
            };
            valves[k] = (u + comp).clamp(lo, hi);
        }
        Ok(Command {
            valves,
            engine_rpm: self.rpm,
            gear: c.gear,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Gear;

    fn cfg(dead_zone: f32) -> PidConfig {
        PidConfig {
            kp: [2.0; JOINTS],
            ki: [0.5; JOINTS],
            kd: [0.05; JOINTS],
            dead_zone: [dead_zone; JOINTS],
            dead_band_rad: [0.002; JOINTS],
            integral_limit: [0.3; JOINTS],
            gear: Gear::Medium,
            valve_min: [-1.0; JOINTS],
            valve_max: [1.0; JOINTS],
        }
    }

    /// A joint that moves at `gain * (|u| - dz)` rad/s once the valve passes its dead zone.
    fn simulate(pid: &mut Pid, target: f32, seconds: f32) -> (f32, f32) {
        let (dz, gain, dt) = (0.15f32, 0.5f32, 0.02f32);
        let mut q = [0.0f32; JOINTS];
        let mut peak_integral = 0.0f32;
        for _ in 0..(seconds / dt) as usize {
            let qd: [f32; JOINTS] = [0.0; JOINTS];
            let cmd = pid
                .step(q, qd, [target; JOINTS], [0.0; JOINTS], dt)
                .unwrap();
            for k in 0..JOINTS {
                let u = cmd.valves[k];
                assert!((-1.0..=1.0).contains(&u));
                let flow = (u.abs() - dz).max(0.0) * u.signum();
                q[k] += gain * flow * dt;
            }
            peak_integral = peak_integral.max(pid.integral_term()[0].abs());
        }
        ((target - q[0]).abs(), peak_integral)
    }

    #[test]
    fn compensation_removes_the_dead_zone_error() {
        let gears = GearConfig::default();
        let mut plain = Pid::from_parts(
            &PidConfig {
                ki: [0.0; JOINTS],
                ..cfg(0.0)
            },
            &gears,
        );
        let mut comp = Pid::from_parts(
            &PidConfig {
                ki: [0.0; JOINTS],
                ..cfg(0.15)
            },
            &gears,
        );
        let (e_plain, _) = simulate(&mut plain, 0.5, 10.0);
        let (e_comp, _) = simulate(&mut comp, 0.5, 10.0);
        // P only: the joint stops where kp e = dead zone, e = 0.075 rad.
        assert!(e_plain > 0.05, "plain error {e_plain}");
        assert!(e_comp < 0.01, "compensated error {e_comp}");
    }

    #[test]
    fn integral_is_bounded_and_does_not_wind_up_in_saturation() {
        let gears = GearConfig::default();
        let mut pid = Pid::from_parts(&cfg(0.15), &gears);
        // A 3 rad step saturates the valve for seconds.
        let (_, peak) = simulate(&mut pid, 3.0, 4.0);
        assert!(peak <= 0.3 + 1e-6, "integral term {peak}");
        // While saturated and pushing out, the integrator stayed put.
        assert!(
            pid.integral_term()[0].abs() < 0.05,
            "wound up to {:?}",
            pid.integral_term()
        );
        let cmd = pid
            .step([0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3], 0.02)
            .unwrap();
        assert_eq!(cmd.engine_rpm, 1450.0);
        assert_eq!(cmd.gear, Gear::Medium);
        assert!(
            pid.step([f32::NAN, 0.0, 0.0], [0.0; 3], [0.0; 3], [0.0; 3], 0.02)
                .is_err()
        );
        assert!(
            pid.step([0.0; 3], [0.0; 3], [0.0; 3], [0.0; 3], 0.0)
                .is_err()
        );
    }
}
