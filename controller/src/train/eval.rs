//! Prediction accuracy on held-out trajectories (paper §IV-A, §IV-B, eq. 13): per-joint ARMSE
//! of the SSMP runtime, of the rolled single-step baseline, and of the hybrid offline + online
//! model, which learns its residual tick by tick exactly as [`crate::nmpc::Nmpc`] does.
//!
//! At every window tick `t` of a trajectory the model predicts `y_{t+1..t+N}` from the history
//! up to `t` and the inputs actually applied at `t .. t+N-1`; the per-joint RMSE of that
//! horizon is averaged over all ticks (ARMSE).

use crate::config::OnlineConfig;
use crate::kernels::Isa;
use crate::metrics::{Armse, rmse};
use crate::model::{CELL_DIM, CELL_PAD, INPUT_DIM, JOINTS, Ssmp, SsmpWorkspace};
use crate::online::OnlineModel;

use super::baseline::StepMlp;
use super::data::Trajectory;
use crate::error::Error;

/// ARMSE per joint and the per-tick RMSE series.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointArmse {
    /// ARMSE of swing, boom, arm (rad).
    pub armse: [f64; JOINTS],
    /// `(t, RMSE per joint)` for every evaluated tick.
    pub series: Vec<(usize, [f64; JOINTS])>,
}

impl JointArmse {
    fn from_series(series: Vec<(usize, [f64; JOINTS])>) -> Self {
        let mut a = [Armse::default(); JOINTS];
        for (_, r) in &series {
            for j in 0..JOINTS {
                a[j].push(r[j]);
            }
        }
        Self {
            armse: a.map(|x| x.value().unwrap_or(f64::NAN)),
            series,
        }
    }
}

/// Per-joint RMSE of a predicted horizon `pred` (`3N`, time-major) against the trajectory's
/// angles at `t + 1 .. t + N`.
#[must_use]
pub fn horizon_rmse(traj: &Trajectory, t: usize, pred: &[f32], n: usize) -> [f64; JOINTS] {
    let mut out = [0.0; JOINTS];
    let mut y = vec![0.0f32; n];
    let mut p = vec![0.0f32; n];
    for j in 0..JOINTS {
        for i in 0..n {
            y[i] = traj.q(t + 1 + i)[j];
            p[i] = pred[i * JOINTS + j];
        }
        out[j] = rmse(&y, &p, n);
    }
    out
}

/// Gathers the `h` physical cells ending at `t`.
fn cells_at(traj: &Trajectory, t: usize, h: usize) -> &[[f32; CELL_DIM]] {
    &traj.cells[t + 1 - h..=t]
}

/// The physical future inputs `U_t .. U_{t+N-1}` (`4N`).
fn future_at(traj: &Trajectory, t: usize, n: usize, u: &mut [f32]) {
    for i in 0..n {
        u[i * INPUT_DIM..(i + 1) * INPUT_DIM].copy_from_slice(&traj.input(t + i));
    }
}

/// H's input at `t` after `model.predict` filled `ws.u_norm`: the normalised openings, then
/// the normalised history cells from `hist_offset` on.
fn h_input(
    model: &Ssmp,
    traj: &Trajectory,
    t: usize,
    ws: &SsmpWorkspace,
    hist_offset: usize,
    x: &mut [f32],
) {
    let mut cell = [0.0f32; CELL_PAD];
    x[..model.up].copy_from_slice(&ws.u_norm[..model.up]);
    for (c, src) in cells_at(traj, t, model.history_len).iter().enumerate() {
        model.normalize_cell(src, &mut cell);
        let at = hist_offset + c * CELL_DIM;
        x[at..at + CELL_DIM].copy_from_slice(&cell[..CELL_DIM]);
    }
}

/// The actual change `q(t + 1 + i) - q(t - 1)` over the horizon of tick `t` (`3N`).
fn actual_change(traj: &Trajectory, t: usize, n: usize, out: &mut [f32]) {
    let q0 = traj.q(t - 1);
    for i in 0..n {
        let q = traj.q(t + 1 + i);
        for j in 0..JOINTS {
            out[i * JOINTS + j] = q[j] - q0[j];
        }
    }
}

/// Offline SSMP predictions (absolute angles, `3N`) at every window tick of `traj`; also
/// returns the ticks.
#[must_use]
pub fn ssmp_predictions(model: &Ssmp, traj: &Trajectory) -> Vec<(usize, Vec<f32>)> {
    let (h, n) = (model.history_len, model.horizon);
    let mut ws = SsmpWorkspace::new(model);
    let mut u = vec![0.0; INPUT_DIM * n];
    let mut dq = vec![0.0; JOINTS * n];
    traj.window_ticks(h, n)
        .map(|t| {
            future_at(traj, t, n, &mut u);
            model.predict(cells_at(traj, t, h), &u, &mut ws, &mut dq);
            let q0 = traj.q(t - 1);
            let pred = (0..JOINTS * n).map(|i| dq[i] + q0[i % JOINTS]).collect();
            (t, pred)
        })
        .collect()
}

/// ARMSE of the offline SSMP model on `traj`.
#[must_use]
pub fn ssmp_armse(model: &Ssmp, traj: &Trajectory) -> JointArmse {
    let n = model.horizon;
    JointArmse::from_series(
        ssmp_predictions(model, traj)
            .into_iter()
            .map(|(t, p)| (t, horizon_rmse(traj, t, &p, n)))
            .collect(),
    )
}

/// Rolled baseline predictions over the ticks where the SSMP model `(h_model, n)` also
/// predicts (so both are scored on the same ticks).
///
/// # Errors
/// A candle error.
pub fn baseline_predictions(
    b: &StepMlp,
    traj: &Trajectory,
    h_model: usize,
    n: usize,
) -> Result<Vec<(usize, Vec<f32>)>, Error> {
    let h = b.meta.history_len.max(h_model);
    let ticks: Vec<usize> = traj.window_ticks(h, n).collect();
    let mut out = Vec::with_capacity(ticks.len());
    for chunk in ticks.chunks(2048) {
        let p = b.predict_rolled(traj, chunk, n)?;
        out.extend(chunk.iter().copied().zip(p));
    }
    Ok(out)
}

/// ARMSE of the rolled baseline on `traj` over the SSMP model's ticks.
///
/// # Errors
/// A candle error.
pub fn baseline_armse(
    b: &StepMlp,
    traj: &Trajectory,
    h_model: usize,
    n: usize,
) -> Result<JointArmse, Error> {
    Ok(JointArmse::from_series(
        baseline_predictions(b, traj, h_model, n)?
            .into_iter()
            .map(|(t, p)| (t, horizon_rmse(traj, t, &p, n)))
            .collect(),
    ))
}

/// Offline against hybrid on one trajectory.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HybridResult {
    /// The offline model alone.
    pub offline: JointArmse,
    /// Offline + online model.
    pub hybrid: JointArmse,
    /// Offline + online model + the NMPC's disturbance estimate (`nmpc.disturbance_gain`
    /// [`DRIFT_GAIN`], bound [`DRIFT_MAX_RAD_S`]): the drift of `G + H` on the last completed
    /// horizon, fitted as a constant rate, filtered, added as `d (i + 2)` at step `i`.
    pub drift: JointArmse,
    /// Online training calls that diverged (and reset H).
    pub diverged: u32,
}

/// The disturbance estimate's gain in [`HybridResult::drift`] (the experiment's ablation).
pub const DRIFT_GAIN: f32 = 0.05;
/// Its bound (rad/s).
pub const DRIFT_MAX_RAD_S: f32 = 0.02;

/// Runs the offline model and the hybrid `G + H` over `traj` as the NMPC would: H starts from
/// its initial weights at the first tick (task start), and after each tick `t` the horizon of
/// tick `t - N` is complete, becomes a residual sample (actual change minus the offline
/// prediction, in normalised units) and H takes `loops_per_tick` SGD steps. The prediction at
/// `t` uses H as trained up to tick `t - 1`.
#[must_use]
pub fn hybrid_armse(
    model: &Ssmp,
    online: &OnlineConfig,
    traj: &Trajectory,
    isa: Isa,
) -> HybridResult {
    let (h, n) = (model.history_len, model.horizon);
    let n3 = JOINTS * n;
    let mut h_model = OnlineModel::new(INPUT_DIM * n, CELL_DIM * h, n3, online, isa);
    h_model.reset();
    let mut ws = SsmpWorkspace::new(model);
    let mut tape = h_model.tape();
    let mut ch = vec![0.0f32; h_model.hidden_len()];
    let mut u = vec![0.0f32; INPUT_DIM * n];
    let mut dq = vec![0.0f32; n3];
    let inp = h_model.input_len();
    let up = h_model.history_offset();
    // Per tick: H's input x(t) and G's normalised output, kept until the horizon is known.
    let ticks: Vec<usize> = traj.window_ticks(h, n).collect();
    let mut xs: Vec<Vec<f32>> = Vec::with_capacity(ticks.len());
    let mut zg: Vec<Vec<f32>> = Vec::with_capacity(ticks.len());
    let mut off = Vec::with_capacity(ticks.len());
    let mut hyb = Vec::with_capacity(ticks.len());
    let mut dri = Vec::with_capacity(ticks.len());
    // rad per period (the trajectories are at the control period of the shipped model, 20 ms).
    let drift_max = DRIFT_MAX_RAD_S * 0.02;
    let mut drift = [0.0f32; JOINTS];
    let mut target = vec![0.0f32; model.op];
    let mut actual = vec![0.0f32; n3];
    let mut diverged = 0;
    for (k, &t) in ticks.iter().enumerate() {
        // Offline prediction and H's input at t.
        future_at(traj, t, n, &mut u);
        model.predict(cells_at(traj, t, h), &u, &mut ws, &mut dq);
        let mut x = vec![0.0f32; inp];
        h_input(model, traj, t, &ws, up, &mut x);
        zg.push(ws.tape.out[..n3].to_vec());
        xs.push(x);
        // The horizon of tick t - N is complete: its residual becomes a sample.
        if k >= n && ticks[k - n] + n == t {
            actual_change(traj, ticks[k - n], n, &mut actual);
            model.normalize_output(&actual, &mut target);
            for i in 0..n3 {
                target[i] -= zg[k - n][i];
            }
            if target[..n3].iter().all(|v| v.is_finite()) {
                h_model.push_sample(&xs[k - n], &target);
                // The drift of G + H (H as it is now, as the NMPC computes it) on that window.
                h_model.predict(&xs[k - n], &mut ch, &mut tape);
                let mut z = zg[k - n].clone();
                for i in 0..n3 {
                    z[i] += tape.out[i];
                }
                let mut dq_w = vec![0.0f32; n3];
                model.denormalize_output(&z, &mut dq_w);
                let (mut num, mut den) = ([0.0f32; JOINTS], 0.0f32);
                for i in 0..n {
                    let w = (i + 2) as f32;
                    den += w * w;
                    for j in 0..JOINTS {
                        num[j] += w * (actual[i * JOINTS + j] - dq_w[i * JOINTS + j]);
                    }
                }
                for j in 0..JOINTS {
                    let d = (num[j] / den).clamp(-drift_max, drift_max);
                    if d.is_finite() {
                        drift[j] += DRIFT_GAIN * (d - drift[j]);
                    }
                }
            }
        }
        // Predictions at t: offline, and offline + H.
        let q0 = traj.q(t - 1);
        let p_off: Vec<f32> = (0..n3).map(|i| dq[i] + q0[i % JOINTS]).collect();
        h_model.predict(&xs[k], &mut ch, &mut tape);
        let mut z = zg[k].clone();
        for i in 0..n3 {
            z[i] += tape.out[i];
        }
        let mut dq_h = vec![0.0f32; n3];
        model.denormalize_output(&z, &mut dq_h);
        let p_hyb: Vec<f32> = (0..n3).map(|i| dq_h[i] + q0[i % JOINTS]).collect();
        let p_drift: Vec<f32> = (0..n3)
            .map(|i| p_hyb[i] + (i / JOINTS + 2) as f32 * drift[i % JOINTS])
            .collect();
        off.push((t, horizon_rmse(traj, t, &p_off, n)));
        hyb.push((t, horizon_rmse(traj, t, &p_hyb, n)));
        dri.push((t, horizon_rmse(traj, t, &p_drift, n)));
        // After the command: the online update.
        if h_model.train().outcome == crate::online::TrainOutcome::Diverged {
            diverged += 1;
        }
    }
    HybridResult {
        offline: JointArmse::from_series(off),
        hybrid: JointArmse::from_series(hyb),
        drift: JointArmse::from_series(dri),
        diverged,
    }
}

/// What a linear correction of G could give under the payload: `G + W x`, with `x` H's own
/// input (the normalised openings over the horizon and the normalised history, plus a bias) and
/// `W` fitted by ridge regression on the residuals of the whole run, with hindsight. If this
/// ceiling is low the residual does not depend (linearly) on what H sees, and no online model
/// of that size learns much in one run; if it is high and H is far below it, H is the problem.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HindsightLinear {
    /// G alone, every window tick.
    pub offline: JointArmse,
    /// `G + W x`, `W` fitted on every window tick and scored on the same ticks.
    pub in_sample: JointArmse,
    /// G alone on the second half of the run.
    pub second_half_offline: JointArmse,
    /// `G + W x`, `W` fitted on the first half, scored on the second.
    pub second_half: JointArmse,
}

/// [`HindsightLinear`] on `traj`, ridge `lambda` (on the normalised features).
#[must_use]
pub fn hindsight_linear(model: &Ssmp, traj: &Trajectory, lambda: f64) -> HindsightLinear {
    use nalgebra::DMatrix;
    let (h, n) = (model.history_len, model.horizon);
    let n3 = JOINTS * n;
    let feat = model.up + CELL_DIM * h + 1;
    let ticks: Vec<usize> = traj.window_ticks(h, n).collect();
    let m = ticks.len();
    if m < 2 * feat.min(64) {
        return HindsightLinear::default();
    }
    let mut ws = SsmpWorkspace::new(model);
    let mut u = vec![0.0f32; INPUT_DIM * n];
    let mut dq = vec![0.0f32; n3];
    let mut xk = vec![0.0f32; feat - 1];
    let mut actual = vec![0.0f32; n3];
    let mut target = vec![0.0f32; model.op];
    let mut x = DMatrix::<f64>::zeros(m, feat);
    let mut r = DMatrix::<f64>::zeros(m, n3);
    let mut zg = DMatrix::<f64>::zeros(m, n3);
    for (k, &t) in ticks.iter().enumerate() {
        future_at(traj, t, n, &mut u);
        model.predict(cells_at(traj, t, h), &u, &mut ws, &mut dq);
        h_input(model, traj, t, &ws, model.up, &mut xk);
        for (i, v) in xk.iter().enumerate() {
            x[(k, i)] = f64::from(*v);
        }
        x[(k, feat - 1)] = 1.0;
        actual_change(traj, t, n, &mut actual);
        model.normalize_output(&actual, &mut target);
        for i in 0..n3 {
            zg[(k, i)] = f64::from(ws.tape.out[i]);
            r[(k, i)] = f64::from(target[i]) - zg[(k, i)];
        }
    }
    let fit = |rows: core::ops::Range<usize>| -> Option<DMatrix<f64>> {
        let xa = x.rows(rows.start, rows.len());
        let ra = r.rows(rows.start, rows.len());
        let mut a = xa.transpose() * xa;
        for i in 0..feat - 1 {
            a[(i, i)] += lambda;
        }
        a.cholesky().map(|c| c.solve(&(xa.transpose() * ra)))
    };
    let score = |rows: core::ops::Range<usize>, w: Option<&DMatrix<f64>>| -> JointArmse {
        let mut z = vec![0.0f32; n3];
        let mut d = vec![0.0f32; n3];
        let series = rows
            .map(|k| {
                let corr = w.map(|w| x.row(k) * w);
                for i in 0..n3 {
                    let c = corr.as_ref().map_or(0.0, |c| c[(0, i)]);
                    z[i] = (zg[(k, i)] + c) as f32;
                }
                model.denormalize_output(&z, &mut d);
                let q0 = traj.q(ticks[k] - 1);
                let p: Vec<f32> = (0..n3).map(|i| d[i] + q0[i % JOINTS]).collect();
                (ticks[k], horizon_rmse(traj, ticks[k], &p, n))
            })
            .collect();
        JointArmse::from_series(series)
    };
    let half = m / 2;
    let w_all = fit(0..m);
    let w_first = fit(0..half);
    HindsightLinear {
        offline: score(0..m, None),
        in_sample: score(0..m, w_all.as_ref()),
        second_half_offline: score(half..m, None),
        second_half: score(half..m, w_first.as_ref()),
    }
}
