//! Straightforward f64 implementations of the models, written from the paper's equations and
//! the file layout, for testing the packed f32 runtime against. Test-only.
#![allow(clippy::needless_range_loop)]

use crate::model::{CELL_DIM, INPUT_DIM, SsmpWeights};

fn sig(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `y = W x + b` for row-major `W` (`out x in`).
pub(crate) fn affine(w: &[f32], b: &[f32], x: &[f64]) -> Vec<f64> {
    let n_in = x.len();
    b.iter()
        .enumerate()
        .map(|(o, &bo)| f64::from(bo) + (0..n_in).map(|c| f64::from(w[o * n_in + c]) * x[c]).sum::<f64>())
        .collect()
}

pub(crate) fn relu(v: Vec<f64>) -> Vec<f64> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

/// Min-max normalisation of a physical cell.
pub(crate) fn norm_cell(w: &SsmpWeights, cell: &[f32; CELL_DIM]) -> Vec<f64> {
    (0..CELL_DIM)
        .map(|i| {
            let (lo, hi) = (f64::from(w.meta.input_min[i]), f64::from(w.meta.input_max[i]));
            (f64::from(cell[i]) - lo) / (hi - lo)
        })
        .collect()
}

/// Min-max normalisation of physical future inputs (`4N`).
pub(crate) fn norm_future(w: &SsmpWeights, u: &[f32]) -> Vec<f64> {
    u.iter()
        .enumerate()
        .map(|(i, &x)| {
            let c = CELL_DIM - INPUT_DIM + i % INPUT_DIM;
            let (lo, hi) = (f64::from(w.meta.input_min[c]), f64::from(w.meta.input_max[c]));
            (f64::from(x) - lo) / (hi - lo)
        })
        .collect()
}

/// LSTM feature from normalised cells, gates `i, f, g, o`.
pub(crate) fn features(w: &SsmpWeights, cells: &[Vec<f64>]) -> Vec<f64> {
    let j = w.meta.hidden;
    let mut h = vec![0.0; j];
    let mut c = vec![0.0; j];
    for x in cells {
        let a = affine(&w.lstm_w_ih, &w.lstm_b_ih, x);
        let r = affine(&w.lstm_w_hh, &w.lstm_b_hh, &h);
        for u in 0..j {
            let g = |q: usize| a[q * j + u] + r[q * j + u];
            c[u] = sig(g(1)) * c[u] + sig(g(0)) * g(2).tanh();
            h[u] = sig(g(3)) * c[u].tanh();
        }
    }
    h
}

/// G on `[F, u_norm]`: the normalised output.
pub(crate) fn g(w: &SsmpWeights, f: &[f64], u_norm: &[f64]) -> Vec<f64> {
    let x: Vec<f64> = f.iter().chain(u_norm).copied().collect();
    let a1 = relu(affine(&w.g1_w, &w.g1_b, &x));
    let a2 = relu(affine(&w.g2_w, &w.g2_b, &a1));
    affine(&w.g3_w, &w.g3_b, &a2)
}

/// Physical N-step change from physical cells and future inputs.
pub(crate) fn predict(w: &SsmpWeights, cells: &[[f32; CELL_DIM]], u: &[f32]) -> Vec<f64> {
    let cells_n: Vec<Vec<f64>> = cells.iter().map(|c| norm_cell(w, c)).collect();
    let f = features(w, &cells_n);
    let z = g(w, &f, &norm_future(w, u));
    z.iter()
        .enumerate()
        .map(|(i, &zi)| {
            let (lo, hi) = (f64::from(w.meta.output_min[i]), f64::from(w.meta.output_max[i]));
            zi * (hi - lo) + lo
        })
        .collect()
}
