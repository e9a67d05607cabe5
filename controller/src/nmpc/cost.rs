//! The cost of eq. 10 and its gradient with respect to the predicted joint angles.
//!
//! `J = sum_i sum_j a_j (R_ij - Y_ij)^2 + b_j (Rv_ij - V_ij)^2 + c sum_i (w_i / 1000 rpm)^2`,
//! `i = 1..N` steps, `j` joints, `V_i = (Y_i - Y_{i-1}) / dt` with `Y_0 = y_t` (measured).

use crate::model::JOINTS;

/// The weights of eq. 10 and the period of the finite difference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostWeights {
    /// `a`, per joint.
    pub position: [f32; JOINTS],
    /// `b`, per joint.
    pub velocity: [f32; JOINTS],
    /// `c`, on `(rpm / 1000)^2`.
    pub engine_per_krpm2: f32,
    /// Control period (s).
    pub dt_s: f32,
}

/// Evaluates `J`. `y` is the predicted trajectory (`3N`, time-major, rad), `y_now` the measured
/// angles at `t`, `r_pos`/`r_vel` the references (`3N`), `rpm` the engine speed of each step
/// (`N`, read with stride `rpm_stride`). If `grad` is given, writes `dJ/dY` (`3N`) into it.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    w: &CostWeights,
    y: &[f32],
    y_now: &[f32; JOINTS],
    r_pos: &[f32],
    r_vel: &[f32],
    rpm: &[f32],
    rpm_stride: usize,
    grad: Option<&mut [f32]>,
) -> f32 {
    let n = y.len() / JOINTS;
    let inv_dt = 1.0 / w.dt_s;
    let mut j_pos = 0.0f32;
    let mut j_vel = 0.0f32;
    let mut j_eng = 0.0f32;
    let mut grad = grad;
    for i in 0..n {
        for k in 0..JOINTS {
            let idx = i * JOINTS + k;
            let prev = if i == 0 { y_now[k] } else { y[idx - JOINTS] };
            let e = r_pos[idx] - y[idx];
            let ev = r_vel[idx] - (y[idx] - prev) * inv_dt;
            j_pos += w.position[k] * e * e;
            j_vel += w.velocity[k] * ev * ev;
            if let Some(g) = grad.as_deref_mut() {
                // dJ/dY_i from its own error terms; Y_i also enters V_{i+1}, added below.
                g[idx] = -2.0 * w.position[k] * e - 2.0 * w.velocity[k] * ev * inv_dt;
                if i > 0 {
                    g[idx - JOINTS] += 2.0 * w.velocity[k] * ev * inv_dt;
                }
            }
        }
        let krpm = rpm[i * rpm_stride] * 1e-3;
        j_eng += w.engine_per_krpm2 * krpm * krpm;
    }
    j_pos + j_vel + j_eng
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    #[test]
    fn gradient_matches_central_differences() {
        let mut rng = SplitMix64::new(3);
        let n = 10;
        let w = CostWeights {
            position: [1.0, 2.0, 0.5],
            velocity: [0.01, 0.03, 0.02],
            engine_per_krpm2: 0.1,
            dt_s: 0.02,
        };
        let r: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(1.0)).collect();
        let rv: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(0.5)).collect();
        let y: Vec<f64> = (0..3 * n).map(|_| f64::from(rng.symmetric(1.0))).collect();
        let y_now = [0.1, -0.2, 0.3];
        let rpm = vec![1450.0f32; 4 * n];
        let y32: Vec<f32> = y.iter().map(|&v| v as f32).collect();
        let mut g = vec![0.0f32; 3 * n];
        let j = evaluate(&w, &y32, &y_now, &r, &rv, &rpm, 4, Some(&mut g));
        // f64 version of the same sum for the differences.
        let j64 = |y: &[f64]| -> f64 {
            let mut s = 0.0;
            for i in 0..n {
                for k in 0..3 {
                    let idx = i * 3 + k;
                    let prev = if i == 0 {
                        f64::from(y_now[k])
                    } else {
                        y[idx - 3]
                    };
                    s += f64::from(w.position[k]) * (f64::from(r[idx]) - y[idx]).powi(2);
                    s += f64::from(w.velocity[k])
                        * (f64::from(rv[idx]) - (y[idx] - prev) / 0.02).powi(2);
                }
                s += 0.1 * 1.45f64.powi(2);
            }
            s
        };
        assert!((f64::from(j) - j64(&y)).abs() < 1e-4 * j64(&y));
        for idx in 0..3 * n {
            let mut p = y.clone();
            p[idx] += 1e-6;
            let jp = j64(&p);
            p[idx] -= 2e-6;
            let fd = (jp - j64(&p)) / 2e-6;
            assert!(
                (f64::from(g[idx]) - fd).abs() < 1e-3 * fd.abs().max(1.0),
                "[{idx}] {} vs {fd}",
                g[idx]
            );
        }
    }
}
