//! Flow laws of the hydraulic components, each returning the flow and its derivative so the
//! implicit pressure solve can use an exact Jacobian: the smooth turbulent/laminar orifice,
//! check valves, pressure reliefs, the proportional valve's dead zone and metering areas.
//!
//! All of them are C¹ in the pressures (no kinks for Newton to trip over) and monotonic in
//! the pressure drop, which is what makes the pump-node solve have a single root.

/// The orifice law `Q = Cd·A·√(2/ρ)·Δp / (Δp² + p_cr²)^¼` (Simscape's smooth form): turbulent
/// `∝ √Δp` for `|Δp| ≫ p_cr`, laminar `∝ Δp` near zero, odd in `Δp`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Orifice {
    /// `Cd·√(2/ρ)` (m^1.5/kg^0.5).
    k: f64,
    /// `p_cr²` (Pa²).
    p_cr2: f64,
}

impl Orifice {
    pub(crate) fn new(discharge_coefficient: f64, density_kg_m3: f64, p_cr_pa: f64) -> Self {
        Self {
            k: discharge_coefficient * (2.0 / density_kg_m3).sqrt(),
            p_cr2: p_cr_pa * p_cr_pa,
        }
    }

    /// Flow (m³/s) through `area_m2` under `dp` (Pa), and `dQ/dΔp`.
    #[inline]
    pub(crate) fn flow(&self, area_m2: f64, dp: f64) -> (f64, f64) {
        let s = dp * dp + self.p_cr2;
        let r = 1.0 / s.sqrt().sqrt();
        let ka = self.k * area_m2;
        let q = ka * dp * r;
        let dq = ka * r * (0.5 * dp * dp + self.p_cr2) / s;
        (q, dq)
    }

    /// `Cd·√(2/ρ)`, for callers that need `∂Q/∂A`.
    #[inline]
    pub(crate) fn k(&self) -> f64 {
        self.k
    }

    /// `(Δp² + p_cr²)^(−¼)·Δp`: the flow per unit of `k·A`.
    #[inline]
    pub(crate) fn shape(&self, dp: f64) -> f64 {
        dp / (dp * dp + self.p_cr2).sqrt().sqrt()
    }
}

/// C¹ smoothstep on [0, 1]: 0 below, 1 above, `x²(3−2x)` between; and its derivative.
#[inline]
pub(crate) fn smoothstep(x: f64) -> (f64, f64) {
    if x <= 0.0 {
        (0.0, 0.0)
    } else if x >= 1.0 {
        (1.0, 0.0)
    } else {
        (x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x))
    }
}

/// A valve whose area opens with the pressure drop across it, from 0 at `dp = crack` to
/// `area_max` at `dp = crack + range`, plus a constant leak: a check valve (`crack = 0`) or a
/// pressure relief (`dp` measured against tank, `crack = set − range`). Returns the flow
/// and `dQ/d(dp)`. No flow goes backwards through the opening part; the leak is a plain
/// orifice.
#[inline]
pub(crate) fn pressure_opened(
    orifice: &Orifice,
    area_max: f64,
    leak_area: f64,
    crack_pa: f64,
    range_pa: f64,
    dp: f64,
) -> (f64, f64) {
    let (s, ds) = smoothstep((dp - crack_pa) / range_pa);
    if s == 0.0 && leak_area == 0.0 {
        // Closed and leak-free: the common case for reliefs and make-up checks.
        return (0.0, 0.0);
    }
    let area = area_max * s + leak_area;
    let (q, dq) = orifice.flow(area, dp);
    if ds == 0.0 {
        (q, dq)
    } else {
        (
            q,
            dq + orifice.k() * area_max * ds / range_pa * orifice.shape(dp),
        )
    }
}

/// Spool dead zone (overlap) with a quadratic blend at the corner: the effective signed
/// opening in [−1, 1] for a spool position `z` in [−1, 1]. Exactly 0 inside the dead zone.
#[inline]
pub(crate) fn dead_zone(z: f64, dead: f64, smoothing: f64) -> f64 {
    let w = z.abs() - dead;
    let s = if w <= -smoothing {
        return 0.0;
    } else if w >= smoothing {
        w
    } else {
        (w + smoothing) * (w + smoothing) / (4.0 * smoothing)
    };
    (s / (1.0 - dead)).min(1.0).copysign(z)
}

/// Metering areas of a closed-centre 4/3 section for an effective opening `e`:
/// `[P→A, A→T, P→B, B→T]` (m²). `e > 0` connects P→A and B→T (extend).
#[inline]
pub(crate) fn metering_areas(
    e: f64,
    supply_m2: f64,
    return_m2: f64,
    leak_m2: f64,
    exponent: f64,
) -> [f64; 4] {
    let m = e.abs();
    let g = if m == 0.0 {
        0.0
    } else if exponent == 1.5 {
        m * m.sqrt()
    } else {
        m.powf(exponent)
    };
    let inlet = supply_m2 * g + leak_m2;
    let outlet = return_m2 * g + leak_m2;
    if e > 0.0 {
        [inlet, leak_m2, leak_m2, outlet]
    } else if e < 0.0 {
        [leak_m2, outlet, inlet, leak_m2]
    } else {
        [leak_m2; 4]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orifice() -> Orifice {
        Orifice::new(0.67, 860.0, 2e5)
    }

    #[test]
    fn orifice_is_turbulent_far_from_zero_and_odd() {
        let o = orifice();
        let a = 100e-6;
        let (q, _) = o.flow(a, 10e6);
        let turbulent = 0.67 * a * (2.0 * 10e6 / 860.0_f64).sqrt();
        assert!(
            (q - turbulent).abs() / turbulent < 1e-3,
            "{q} vs {turbulent}"
        );
        let (qn, _) = o.flow(a, -10e6);
        assert_eq!(qn, -q);
    }

    #[test]
    fn orifice_derivative_matches_finite_difference() {
        let o = orifice();
        for dp in [-3e6_f64, -2e5, -1e3, 0.0, 5e4, 2e5, 1e6, 3e7] {
            let h = 1.0 + dp.abs() * 1e-7;
            let (_, d) = o.flow(1e-4, dp);
            let fd = (o.flow(1e-4, dp + h).0 - o.flow(1e-4, dp - h).0) / (2.0 * h);
            assert!(
                (d - fd).abs() <= 1e-6 * fd.abs() + 1e-18,
                "dp {dp}: {d} vs {fd}"
            );
        }
    }

    #[test]
    fn relief_derivative_matches_finite_difference_inside_the_regulation_range() {
        let o = orifice();
        for dp in [33.9e6, 34.0e6, 34.2e6, 34.29e6, 35e6] {
            let f = |x: f64| pressure_opened(&o, 1200e-6, 1e-8, 33.8e6, 0.5e6, x);
            let h = 10.0;
            let (_, d) = f(dp);
            let fd = (f(dp + h).0 - f(dp - h).0) / (2.0 * h);
            assert!(
                (d - fd).abs() <= 1e-5 * fd.abs() + 1e-15,
                "dp {dp}: {d} vs {fd}"
            );
        }
    }

    #[test]
    fn check_valve_blocks_reverse_flow_except_leak() {
        let o = orifice();
        let (q, _) = pressure_opened(&o, 100e-6, 0.0, 0.0, 5e4, -1e6);
        assert_eq!(q, 0.0);
        let (q, _) = pressure_opened(&o, 100e-6, 0.0, 0.0, 5e4, 1e6);
        assert!(q > 0.0);
    }

    #[test]
    fn dead_zone_is_zero_inside_and_reaches_one() {
        assert_eq!(dead_zone(0.15, 0.2, 0.02), 0.0);
        assert_eq!(dead_zone(-0.17, 0.2, 0.02), 0.0);
        assert!((dead_zone(1.0, 0.2, 0.02) - 1.0).abs() < 1e-12);
        assert!((dead_zone(-0.6, 0.2, 0.02) + 0.5).abs() < 1e-12);
        // Continuous across the blend.
        let a = dead_zone(0.22 - 1e-9, 0.2, 0.02);
        let b = dead_zone(0.22 + 1e-9, 0.2, 0.02);
        assert!((a - b).abs() < 1e-8);
    }

    #[test]
    fn metering_connects_the_right_ports() {
        let a = metering_areas(0.5, 100.0, 150.0, 0.0, 1.5);
        assert!(a[0] > 0.0 && a[3] > 0.0 && a[1] == 0.0 && a[2] == 0.0);
        let b = metering_areas(-0.5, 100.0, 150.0, 0.0, 1.5);
        assert!(b[2] > 0.0 && b[1] > 0.0 && b[0] == 0.0 && b[3] == 0.0);
        assert_eq!(metering_areas(0.0, 100.0, 150.0, 0.01, 1.5), [0.01; 4]);
    }
}
