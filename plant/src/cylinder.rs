//! Hydraulic cylinders as the joints see them: the pin triangle that turns a joint angle
//! into a stroke and a moment arm, seal friction (Stribeck), and cushioned end stops.
//!
//! `count` identical cylinders in parallel are lumped: areas, volumes, leakage and forces
//! are multiplied by `count` here, once, so the solver sees one equivalent cylinder.

use core::f64::consts::PI;

use crate::config::{CylinderConfig, OilConfig};
use crate::error::Error;

/// One (lumped) cylinder with its triangle, in SI units.
#[derive(Debug, Clone)]
pub(crate) struct Cylinder {
    /// +1 if extending increases the joint angle (boom), −1 if it decreases it (arm).
    sign: f64,
    a2b2: f64,
    two_ab: f64,
    ab: f64,
    alpha: f64,
    l_min: f64,
    pub(crate) stroke: f64,
    pub(crate) area_head: f64,
    pub(crate) area_rod: f64,
    v0_head: f64,
    v0_rod: f64,
    v_hose_head: f64,
    v_hose_rod: f64,
    pub(crate) leakage: f64,
    fr_preload: f64,
    fr_per_pa: f64,
    fr_brk: f64,
    inv_v_brk2: f64,
    inv_v_tanh: f64,
    fr_viscous: f64,
    cush_len: f64,
    cush_c: f64,
    stop_k: f64,
    stop_c: f64,
    pub(crate) port_relief_crack: f64,
    pub(crate) port_relief_range: f64,
    pub(crate) port_relief_area: f64,
    /// Joint angle range covered by the stroke (rad), `[min, max]`.
    pub(crate) joint_range: [f64; 2],
}

/// Stroke position and moment arm at one joint angle.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CylinderKinematics {
    /// Stroke from full retraction (m); outside `[0, stroke]` only while on an end stop.
    pub(crate) x: f64,
    /// `dx/dθ` (m/rad); negative for the arm.
    pub(crate) r: f64,
}

impl Cylinder {
    pub(crate) fn new(c: &CylinderConfig, sign: f64, path: &str) -> Result<Self, Error> {
        let n = f64::from(c.count);
        let (a, b) = (c.base_distance_m, c.rod_eye_distance_m);
        let a2b2 = a * a + b * b;
        let two_ab = 2.0 * a * b;
        let phi_at = |l: f64| ((a2b2 - l * l) / two_ab).acos();
        let l_min = c.retracted_length_m;
        let l_max = l_min + c.stroke_m;
        let phi_min = phi_at(l_min);
        let phi_max = phi_at(l_max);
        let theta_retracted = c.retracted_joint_angle_deg.to_radians();
        // φ = sign·θ + α, so at full retraction α = φ_min − sign·θ_retracted.
        let alpha = phi_min - sign * theta_retracted;
        let theta_extended = (phi_max - alpha) / sign;
        if !(phi_min.is_finite() && phi_max.is_finite()) {
            return Err(Error::rule(
                &format!("{path}.retracted_length_m"),
                l_min,
                "the pin triangle does not close over the stroke",
            ));
        }
        let joint_range = if theta_retracted < theta_extended {
            [theta_retracted, theta_extended]
        } else {
            [theta_extended, theta_retracted]
        };
        let area_head = n * PI * c.bore_m * c.bore_m / 4.0;
        let area_rod = area_head - n * PI * c.rod_m * c.rod_m / 4.0;
        Ok(Self {
            sign,
            a2b2,
            two_ab,
            ab: a * b,
            alpha,
            l_min,
            stroke: c.stroke_m,
            area_head,
            area_rod,
            v0_head: n * c.dead_volume_head_m3,
            v0_rod: n * c.dead_volume_rod_m3,
            v_hose_head: n * c.hose_volume_m3,
            v_hose_rod: n * c.hose_volume_m3,
            leakage: n * c.leakage_m3_s_pa,
            fr_preload: n * c.friction_preload_n,
            fr_per_pa: n * c.friction_per_pa_n,
            fr_brk: c.friction_breakaway_ratio - 1.0,
            inv_v_brk2: 1.0
                / (c.friction_breakaway_velocity_m_s * c.friction_breakaway_velocity_m_s),
            inv_v_tanh: 1.0 / c.friction_tanh_velocity_m_s,
            fr_viscous: n * c.friction_viscous_n_s_m,
            cush_len: c.cushion_length_m,
            cush_c: n * c.cushion_damping_n_s_m,
            stop_k: n * c.stop_stiffness_n_m,
            stop_c: n * c.stop_damping_n_s_m,
            port_relief_crack: c.port_relief_pa - c.port_relief_range_pa,
            port_relief_range: c.port_relief_range_pa,
            port_relief_area: c.port_relief_area_mm2 * 1e-6,
            joint_range,
        })
    }

    /// Stroke and moment arm at joint angle `theta`.
    #[inline]
    pub(crate) fn kinematics(&self, theta: f64) -> CylinderKinematics {
        let phi = self.sign * theta + self.alpha;
        let (s, c) = phi.sin_cos();
        let l = (self.a2b2 - self.two_ab * c).sqrt();
        CylinderKinematics {
            x: l - self.l_min,
            r: self.sign * self.ab * s / l,
        }
    }

    /// Joint angle at stroke `x` (inverse of [`Cylinder::kinematics`]).
    pub(crate) fn angle_at(&self, x: f64) -> f64 {
        let l = self.l_min + x;
        let phi = ((self.a2b2 - l * l) / self.two_ab).clamp(-1.0, 1.0).acos();
        (phi - self.alpha) / self.sign
    }

    /// Chamber capacitances `V/β_e` (m³/Pa) of head and rod side at stroke `x`, with the
    /// series bulk modulus of oil, hose and steel wall (Chrono's form).
    #[inline]
    pub(crate) fn capacitances(&self, x: f64, oil: &OilConsts) -> (f64, f64) {
        let xs = x.clamp(0.0, self.stroke);
        let v_head = self.v0_head + self.area_head * xs;
        let v_rod = self.v0_rod + self.area_rod * (self.stroke - xs);
        (
            oil.capacitance(v_head, self.v_hose_head),
            oil.capacitance(v_rod, self.v_hose_rod),
        )
    }

    /// Seal friction force opposing `v` (N, positive for `v > 0`) and `dF/dv`, with the
    /// pressure-dependent Coulomb level of Simscape's `boomCylFriction`.
    #[inline]
    pub(crate) fn friction(&self, v: f64, p_sum: f64) -> (f64, f64) {
        let fc = self.fr_preload + self.fr_per_pa * p_sum.max(0.0);
        let e = (-(v * v) * self.inv_v_brk2).exp();
        let stribeck = 1.0 + self.fr_brk * e;
        let t = (v * self.inv_v_tanh).tanh();
        let f = fc * stribeck * t + self.fr_viscous * v;
        let dstribeck = self.fr_brk * e * (-2.0 * v * self.inv_v_brk2);
        let df =
            fc * (dstribeck * t + stribeck * (1.0 - t * t) * self.inv_v_tanh) + self.fr_viscous;
        (f, df)
    }

    /// End-stop force along the extension direction (N) at stroke `x` and stroke velocity
    /// `v`, with `dF/dv` and `dF/dx`: a cushion whose damping grows linearly over the last
    /// `cushion_length` of each end while moving into it, then a stiff damped contact past
    /// the end. Both push away from the stop only (a contact never pulls).
    #[inline]
    pub(crate) fn end_stop(&self, x: f64, v: f64) -> (f64, f64, f64) {
        let mut f = 0.0;
        let mut dv = 0.0;
        let mut dx = 0.0;
        if self.cush_len > 0.0 {
            if x < self.cush_len && v < 0.0 {
                let depth = ((self.cush_len - x) / self.cush_len).min(1.0);
                let c = self.cush_c * depth;
                f -= c * v;
                dv -= c;
                if depth < 1.0 {
                    dx += self.cush_c / self.cush_len * v;
                }
            } else if x > self.stroke - self.cush_len && v > 0.0 {
                let depth = ((x - (self.stroke - self.cush_len)) / self.cush_len).min(1.0);
                let c = self.cush_c * depth;
                f -= c * v;
                dv -= c;
                if depth < 1.0 {
                    dx -= self.cush_c / self.cush_len * v;
                }
            }
        }
        if x < 0.0 {
            let fc = -self.stop_k * x - self.stop_c * v;
            if fc > 0.0 {
                f += fc;
                dv -= self.stop_c;
                dx -= self.stop_k;
            }
        } else if x > self.stroke {
            let fc = -self.stop_k * (x - self.stroke) - self.stop_c * v;
            if fc < 0.0 {
                f += fc;
                dv -= self.stop_c;
                dx -= self.stop_k;
            }
        }
        (f, dv, dx)
    }
}

/// Oil constants used for chamber capacitances.
#[derive(Debug, Clone, Copy)]
pub(crate) struct OilConsts {
    inv_beta_oil: f64,
    inv_beta_hose: f64,
    inv_beta_wall: f64,
}

impl OilConsts {
    pub(crate) fn new(o: &OilConfig) -> Self {
        Self {
            inv_beta_oil: 1.0 / o.oil_bulk_modulus_pa,
            inv_beta_hose: 1.0 / o.hose_bulk_modulus_pa,
            inv_beta_wall: 1.0 / o.wall_bulk_modulus_pa,
        }
    }

    /// `V/β_e` for a chamber of volume `v` of which `v_hose` is hose:
    /// `1/β_e = 1/β_oil + (V_hose/V)/β_hose + (V_wall/V)/β_wall`.
    #[inline]
    pub(crate) fn capacitance(&self, v: f64, v_hose: f64) -> f64 {
        v * self.inv_beta_oil + v_hose * self.inv_beta_hose + (v - v_hose) * self.inv_beta_wall
    }
}
