//! A hand-built SSMP model with known behaviour, for tests, benchmarks and bring-up before a
//! trained model exists. It is not trained on anything and ignores the history.
//!
//! Per period, joint `k` moves by `step_rad[k] * (relu(u + w) - relu(w - u))`, with `u` its
//! valve command in `[-1, 1]` and `w` the normalised engine speed in `[0, 1]`: twice the
//! opening inside `|u| <= w`, `u +- w` outside, so a higher gear gives more motion at a large
//! opening and no gear moves anything at `u = 0`. G writes it exactly with two ReLU units per
//! joint and step (`j = 6N`); the output is the running sum over the horizon, i.e. the change
//! relative to `y_{t-1}` if the machine stood still at `t`. Give the arm a negative step to
//! follow the contract that extending the arm cylinder folds it (`q_arm` decreases).

use super::meta::ModelMeta;
use super::weights::SsmpWeights;
use super::{INPUT_DIM, JOINTS};

/// The model for horizon `n` (`h = 1`, `j = 6n`, period 20 ms, engine range 1000..1900 rpm).
#[must_use]
pub fn flow_model(n: usize, step_rad: [f32; JOINTS]) -> SsmpWeights {
    let (h, j) = (1, 2 * JOINTS * n);
    let mut meta = ModelMeta::new(h, n, j, 20);
    // Largest |change| over the horizon is 2 n |step|; leave a margin.
    for i in 0..n {
        for k in 0..JOINTS {
            let r = 2.2 * n as f32 * step_rad[k].abs().max(1e-6);
            meta.output_min[i * JOINTS + k] = -r;
            meta.output_max[i * JOINTS + k] = r;
        }
    }
    meta.provenance.dataset = Some("synthetic flow model (not trained)".to_owned());
    let mut w = SsmpWeights::random(meta, 0);
    for t in [
        &mut w.lstm_w_ih,
        &mut w.lstm_w_hh,
        &mut w.lstm_b_ih,
        &mut w.lstm_b_hh,
        &mut w.g1_w,
        &mut w.g1_b,
        &mut w.g2_w,
        &mut w.g2_b,
        &mut w.g3_w,
        &mut w.g3_b,
    ] {
        t.fill(0.0);
    }
    let ld = j + INPUT_DIM * n;
    for i in 0..n {
        for k in 0..JOINTS {
            let a = 2 * (i * JOINTS + k);
            let (cu, cw) = (j + i * INPUT_DIM + k, j + i * INPUT_DIM + 3);
            // Normalised inputs: u = 2 u_n - 1 (valves over [-1, 1]), w = w_n.
            // Unit a: u + w = 2 u_n + w_n - 1; unit a + 1: w - u = -2 u_n + w_n + 1.
            w.g1_w[a * ld + cu] = 2.0;
            w.g1_w[a * ld + cw] = 1.0;
            w.g1_b[a] = -1.0;
            w.g1_w[(a + 1) * ld + cu] = -2.0;
            w.g1_w[(a + 1) * ld + cw] = 1.0;
            w.g1_b[a + 1] = 1.0;
            // Layer 2 passes both through (inputs are already >= 0).
            w.g2_w[a * j + a] = 1.0;
            w.g2_w[(a + 1) * j + a + 1] = 1.0;
            // Output: z = (dq - min) / (max - min) = 0.5 + dq / (2 r).
            for later in i..n {
                let o = later * JOINTS + k;
                let c = step_rad[k] / (w.meta.output_max[o] - w.meta.output_min[o]);
                w.g3_w[o * j + a] = c;
                w.g3_w[o * j + a + 1] = -c;
            }
        }
    }
    w.g3_b.fill(0.5);
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::Isa;
    use crate::model::{CELL_DIM, Ssmp, SsmpWorkspace};

    #[test]
    fn moves_as_documented() {
        let n = 4;
        let step = [0.01, 0.02, -0.015];
        let model = Ssmp::new(&flow_model(n, step), Isa::detect());
        let mut ws = SsmpWorkspace::new(&model);
        let cells = [[0.0f32; CELL_DIM]];
        let mut dq = vec![0.0; 3 * n];
        let f = |u: f32, w: f32| (u + w).max(0.0) - (w - u).max(0.0);
        for (u, rpm) in [
            (1.0f32, 1750.0f32),
            (0.3, 1150.0),
            (-0.6, 1450.0),
            (0.0, 1750.0),
        ] {
            let w_n = (rpm - 1000.0) / 900.0;
            let mut fu = vec![0.0; 4 * n];
            for i in 0..n {
                fu[i * 4..i * 4 + 4].copy_from_slice(&[u, u, u, rpm]);
            }
            model.predict(&cells, &fu, &mut ws, &mut dq);
            for i in 0..n {
                for k in 0..3 {
                    let want = (i + 1) as f32 * step[k] * f(u, w_n);
                    assert!(
                        (dq[i * 3 + k] - want).abs() < 1e-6,
                        "u {u} rpm {rpm} [{i}][{k}]: {} vs {want}",
                        dq[i * 3 + k]
                    );
                }
            }
        }
    }
}
