//! Rigid-body dynamics of the upper structure: the planar boom–arm chain (with the grapple
//! and payload as a point mass at the grapple pin) and the swing axis, whose inertia depends
//! on the front's configuration.
//!
//! From the Lagrangian `T = ½ J_sw(q) θ̇0² + ½ q̇ᵀ M(q) q̇`, `V = Σ m g z`, with `q = [θ1, θ2]`:
//! ```text
//! d/dt(J_sw θ̇0) = τ0                         (swing; J̇ θ̇0 is the Coriolis coupling)
//! M q̈ + C(q, q̇) q̇ + G(q) − ½ ∂J_sw/∂q θ̇0² = τ  (boom, arm; the last term is centrifugal)
//! ```
//! Keeping both coupling terms makes the model conserve energy exactly in the continuous
//! limit, which the energy-account test relies on.

use crate::config::BodiesConfig;
use crate::kinematics::KinematicsConfig;

/// Mass properties in SI units.
#[derive(Debug, Clone)]
pub(crate) struct Bodies {
    m1: f64,
    c1: [f64; 2],
    i1: f64,
    m2: f64,
    c2: [f64; 2],
    i2: f64,
    m_grapple: f64,
    l1: f64,
    l2: f64,
    foot_x: f64,
    j_house: f64,
    g: f64,
}

/// Everything the integrator needs at one configuration.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dynamics {
    /// Boom–arm mass matrix.
    pub(crate) m: [[f64; 2]; 2],
    /// `C q̇ + G − ½ ∂J_sw/∂q θ̇0²`: everything on the left that is not `M q̈`.
    pub(crate) bias: [f64; 2],
    /// Swing inertia about the swing axis.
    pub(crate) j_swing: f64,
    /// `J̇_sw = ∂J_sw/∂q · q̇`.
    pub(crate) j_swing_rate: f64,
}

/// The arm link merged with the point mass at its tip.
#[derive(Debug, Clone, Copy)]
struct Link2 {
    m: f64,
    lc: f64,
    delta: f64,
    i: f64,
}

impl Bodies {
    pub(crate) fn new(b: &BodiesConfig, k: &KinematicsConfig, gravity: f64) -> Self {
        Self {
            m1: b.boom_mass_kg,
            c1: [b.boom_com_along_m, b.boom_com_normal_m],
            i1: b.boom_inertia_kg_m2,
            m2: b.arm_mass_kg,
            c2: [b.arm_com_along_m, b.arm_com_normal_m],
            i2: b.arm_inertia_kg_m2,
            m_grapple: b.grapple_mass_kg,
            l1: k.boom_length_m,
            l2: k.arm_length_m,
            foot_x: k.boom_foot_x_m,
            j_house: b.house_inertia_kg_m2,
            g: gravity,
        }
    }

    fn link2(&self, payload_kg: f64) -> Link2 {
        let mt = self.m_grapple + payload_kg;
        let m = self.m2 + mt;
        let c = [
            (self.m2 * self.c2[0] + mt * self.l2) / m,
            (self.m2 * self.c2[1]) / m,
        ];
        let d_arm = [self.c2[0] - c[0], self.c2[1] - c[1]];
        let d_tip = [self.l2 - c[0], -c[1]];
        let i = self.i2
            + self.m2 * (d_arm[0] * d_arm[0] + d_arm[1] * d_arm[1])
            + mt * (d_tip[0] * d_tip[0] + d_tip[1] * d_tip[1]);
        Link2 {
            m,
            lc: (c[0] * c[0] + c[1] * c[1]).sqrt(),
            delta: c[1].atan2(c[0]),
            i,
        }
    }

    /// Mass matrix, bias forces and swing inertia at `q = [θ0, θ1, θ2]`, `qd` likewise.
    pub(crate) fn dynamics(&self, payload_kg: f64, q: &[f64; 3], qd: &[f64; 3]) -> Dynamics {
        let l2 = self.link2(payload_kg);
        let lc1 = (self.c1[0] * self.c1[0] + self.c1[1] * self.c1[1]).sqrt();
        let d1 = self.c1[1].atan2(self.c1[0]);
        let (t1, t2) = (q[1], q[2]);
        let (w0, w1, w2) = (qd[0], qd[1], qd[2]);
        let (s2d, c2d) = (t2 + l2.delta).sin_cos();
        let (s1, c1) = t1.sin_cos();
        let (s1d, c1d) = (t1 + d1).sin_cos();
        let (s12d, c12d) = (t1 + t2 + l2.delta).sin_cos();
        let (s2p1, c2p1) = (2.0 * t1).sin_cos();
        let (s2p12, c2p12) = (2.0 * (t1 + t2)).sin_cos();

        let m11 = self.i1
            + self.m1 * lc1 * lc1
            + l2.i
            + l2.m * (self.l1 * self.l1 + l2.lc * l2.lc + 2.0 * self.l1 * l2.lc * c2d);
        let m12 = l2.i + l2.m * (l2.lc * l2.lc + self.l1 * l2.lc * c2d);
        let m22 = l2.i + l2.m * l2.lc * l2.lc;
        let h = l2.m * self.l1 * l2.lc * s2d;
        let cor = [-h * (2.0 * w1 * w2 + w2 * w2), h * w1 * w1];
        let g2 = self.g * l2.m * l2.lc * c12d;
        let g1 = self.g * (self.m1 * lc1 * c1d + l2.m * self.l1 * c1) + g2;

        // Swing inertia: house + Σ m x² of the two COMs + each link's own inertia about the
        // vertical (I cos²ψ for a link whose chord is at ψ).
        let x1 = self.foot_x + lc1 * c1d;
        let x2 = self.foot_x + self.l1 * c1 + l2.lc * c12d;
        let cos2_1 = 0.5 * (1.0 + c2p1);
        let cos2_12 = 0.5 * (1.0 + c2p12);
        let j =
            self.j_house + self.m1 * x1 * x1 + l2.m * x2 * x2 + self.i1 * cos2_1 + l2.i * cos2_12;
        let dx1_d1 = -lc1 * s1d;
        let dx2_d1 = -self.l1 * s1 - l2.lc * s12d;
        let dx2_d2 = -l2.lc * s12d;
        let dj_d1 =
            2.0 * self.m1 * x1 * dx1_d1 + 2.0 * l2.m * x2 * dx2_d1 - self.i1 * s2p1 - l2.i * s2p12;
        let dj_d2 = 2.0 * l2.m * x2 * dx2_d2 - l2.i * s2p12;
        let half_w0_2 = 0.5 * w0 * w0;
        Dynamics {
            m: [[m11, m12], [m12, m22]],
            bias: [
                cor[0] + g1 - dj_d1 * half_w0_2,
                cor[1] + g2 - dj_d2 * half_w0_2,
            ],
            j_swing: j,
            j_swing_rate: dj_d1 * w1 + dj_d2 * w2,
        }
    }

    /// Kinetic energy (J).
    pub(crate) fn kinetic_energy(&self, payload_kg: f64, q: &[f64; 3], qd: &[f64; 3]) -> f64 {
        let d = self.dynamics(payload_kg, q, qd);
        let (w1, w2) = (qd[1], qd[2]);
        0.5 * d.j_swing * qd[0] * qd[0]
            + 0.5 * (d.m[0][0] * w1 * w1 + 2.0 * d.m[0][1] * w1 * w2 + d.m[1][1] * w2 * w2)
    }

    /// Potential energy relative to the boom foot pin's height (J).
    pub(crate) fn potential_energy(&self, payload_kg: f64, q: &[f64; 3]) -> f64 {
        let l2 = self.link2(payload_kg);
        let lc1 = (self.c1[0] * self.c1[0] + self.c1[1] * self.c1[1]).sqrt();
        let d1 = self.c1[1].atan2(self.c1[0]);
        let z1 = lc1 * (q[1] + d1).sin();
        let z2 = self.l1 * q[1].sin() + l2.lc * (q[1] + q[2] + l2.delta).sin();
        self.g * (self.m1 * z1 + l2.m * z2)
    }

    /// Height of the merged arm COM relative to the foot pin, for tests.
    #[cfg(test)]
    fn arm_com_height(&self, payload_kg: f64, q: &[f64; 3]) -> f64 {
        let l2 = self.link2(payload_kg);
        self.l1 * q[1].sin() + l2.lc * (q[1] + q[2] + l2.delta).sin()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bodies() -> Bodies {
        let b = BodiesConfig {
            boom_mass_kg: 1500.0,
            boom_com_along_m: 2.85,
            boom_com_normal_m: 0.4,
            boom_inertia_kg_m2: 7000.0,
            arm_mass_kg: 750.0,
            arm_com_along_m: 1.1,
            arm_com_normal_m: 0.1,
            arm_inertia_kg_m2: 1200.0,
            grapple_mass_kg: 1100.0,
            house_inertia_kg_m2: 1.1e5,
            payload_ramp_s: 0.3,
            max_payload_kg: 3000.0,
        };
        let k = KinematicsConfig {
            boom_foot_x_m: 0.15,
            boom_foot_z_m: 1.9,
            boom_length_m: 5.7,
            arm_length_m: 2.9,
            tool_offset_m: 1.45,
        };
        Bodies::new(&b, &k, 9.81)
    }

    #[test]
    fn gravity_is_the_gradient_of_the_potential() {
        let b = bodies();
        for q in [[0.0, 0.3, -1.2], [1.0, -0.5, -2.5], [0.0, 0.8, -1.0]] {
            for payload in [0.0, 1500.0] {
                let d = b.dynamics(payload, &q, &[0.0; 3]);
                let h = 1e-6;
                for i in 0..2 {
                    let mut qp = q;
                    let mut qm = q;
                    qp[i + 1] += h;
                    qm[i + 1] -= h;
                    let fd = (b.potential_energy(payload, &qp) - b.potential_energy(payload, &qm))
                        / (2.0 * h);
                    assert!(
                        (d.bias[i] - fd).abs() < 1e-4 * fd.abs().max(1.0),
                        "{i}: {} vs {fd}",
                        d.bias[i]
                    );
                }
            }
        }
    }

    #[test]
    fn centrifugal_term_is_the_gradient_of_the_swing_kinetic_energy() {
        let b = bodies();
        let q = [0.0, 0.4, -1.4];
        let w0 = 1.1;
        let with = b.dynamics(1000.0, &q, &[w0, 0.0, 0.0]);
        let without = b.dynamics(1000.0, &q, &[0.0, 0.0, 0.0]);
        let h = 1e-6;
        for i in 0..2 {
            let mut qp = q;
            let mut qm = q;
            qp[i + 1] += h;
            qm[i + 1] -= h;
            let jp = b.dynamics(1000.0, &qp, &[0.0; 3]).j_swing;
            let jm = b.dynamics(1000.0, &qm, &[0.0; 3]).j_swing;
            let fd = -0.5 * (jp - jm) / (2.0 * h) * w0 * w0;
            let got = with.bias[i] - without.bias[i];
            assert!(
                (got - fd).abs() < 1e-5 * fd.abs().max(1.0),
                "{i}: {got} vs {fd}"
            );
        }
    }

    #[test]
    fn payload_adds_its_weight_at_the_grapple_pin() {
        let b = bodies();
        let q = [0.0, 0.2, -1.3];
        let dz = b.potential_energy(1500.0, &q) - b.potential_energy(0.0, &q);
        let pin_z = 5.7 * (0.2f64).sin() + 2.9 * (0.2f64 - 1.3).sin();
        assert!((dz - 1500.0 * 9.81 * pin_z).abs() < 1e-6 * dz.abs().max(1.0));
        assert!(b.arm_com_height(1500.0, &q) < b.arm_com_height(0.0, &q));
    }

    #[test]
    fn swing_inertia_grows_with_reach_and_is_in_the_expected_range() {
        let b = bodies();
        let near = b.dynamics(0.0, &[0.0, 0.8, -2.6], &[0.0; 3]).j_swing;
        let far = b.dynamics(0.0, &[0.0, 0.0, -0.95], &[0.0; 3]).j_swing;
        assert!(far > near);
        // Notes §2.2: house 1.1e5 plus 0.5–1.5e5 for the front.
        assert!((1.4e5..3.0e5).contains(&far), "{far}");
    }
}
