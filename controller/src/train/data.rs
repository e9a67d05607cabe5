//! Training data: trajectories of history cells, the windows of `docs/contracts.md` cut from
//! them, the train / validation split by trajectory, the min-max normalisation fitted on the
//! training split, and batches in the layout [`super::SsmpNet`] takes.
//!
//! A [`Trajectory`] is a run of consecutive control periods without a gap: `cells[k] =
//! [X_k, U_{k-1}]` (the state measured at tick `k` with the input applied before it, the
//! gateway's `/state` record). The window at tick `t` needs `t - h + 1 >= 0` (history),
//! `t - 1 >= 0` (the reference angles `y_{t-1}`) and `t + N` inside (the inputs `U_t ..
//! U_{t+N-1}` sit in the cells of ticks `t + 1 .. t + N`, the targets `Δq_{t+i} = q_{t+i} -
//! q_{t-1}` for `i = 1..N`).

use crate::model::meta::ModelMeta;
use crate::model::{CELL_DIM, INPUT_DIM, JOINTS, STATE_DIM};
use crate::rng::SplitMix64;

/// A gap-free run of control periods.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Where it came from (file and segment), for error messages and reports.
    pub label: String,
    /// `cells[k] = [X_k (9), U_{k-1} (4)]`.
    pub cells: Vec<[f32; CELL_DIM]>,
}

impl Trajectory {
    /// Joint angles at tick `k`.
    #[must_use]
    pub fn q(&self, k: usize) -> [f32; JOINTS] {
        let c = &self.cells[k];
        [c[0], c[1], c[2]]
    }

    /// The input applied at tick `k` (`U_k`, found in cell `k + 1`).
    #[must_use]
    pub fn input(&self, k: usize) -> [f32; INPUT_DIM] {
        let c = &self.cells[k + 1];
        [c[9], c[10], c[11], c[12]]
    }

    /// Ticks `t` that have a full window for history `h` and horizon `n`.
    #[must_use]
    pub fn window_ticks(&self, h: usize, n: usize) -> core::ops::Range<usize> {
        let first = h.saturating_sub(1).max(1);
        let end = self.cells.len().saturating_sub(n);
        first..end.max(first)
    }

    /// Cuts the trajectory into pieces of at most `len` ticks (the last piece may be shorter;
    /// pieces shorter than `min_len` are dropped).
    #[must_use]
    pub fn split_every(&self, len: usize, min_len: usize) -> Vec<Self> {
        let len = len.max(1);
        self.cells
            .chunks(len)
            .enumerate()
            .filter(|(_, c)| c.len() >= min_len)
            .map(|(i, c)| Self {
                label: format!("{}#{i}", self.label),
                cells: c.to_vec(),
            })
            .collect()
    }
}

/// A window: trajectory index and tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// Index into the trajectory list.
    pub traj: u32,
    /// The tick `t`.
    pub t: u32,
}

/// Every window of `trajs` for `(h, n)`, in order.
#[must_use]
pub fn windows(trajs: &[Trajectory], h: usize, n: usize) -> Vec<Window> {
    let mut out = Vec::new();
    for (i, tr) in trajs.iter().enumerate() {
        for t in tr.window_ticks(h, n) {
            out.push(Window {
                traj: i as u32,
                t: t as u32,
            });
        }
    }
    out
}

/// Splits trajectories into `(train, validation)` by trajectory: a seeded shuffle, then the
/// first `validation_fraction` of the ticks (at least one trajectory when there are two or
/// more) go to validation. Deterministic for a seed.
#[must_use]
pub fn split_by_trajectory(
    trajs: Vec<Trajectory>,
    validation_fraction: f64,
    seed: u64,
) -> (Vec<Trajectory>, Vec<Trajectory>) {
    let mut order: Vec<usize> = (0..trajs.len()).collect();
    let mut rng = SplitMix64::new(seed ^ 0x5711_7000_0000_0000);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let total: usize = trajs.iter().map(|t| t.cells.len()).sum();
    let want = (validation_fraction.clamp(0.0, 1.0) * total as f64).round() as usize;
    let mut is_val = vec![false; trajs.len()];
    let mut got = 0usize;
    for (taken, &i) in order.iter().enumerate() {
        // Stop when enough ticks are held out, and always keep one trajectory for training.
        if got >= want || taken + 1 >= trajs.len() {
            break;
        }
        is_val[i] = true;
        got += trajs[i].cells.len();
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (t, v) in trajs.into_iter().zip(is_val) {
        if v { val.push(t) } else { train.push(t) }
    }
    (train, val)
}

/// The smallest range a normalised feature may have: a constant feature (one gear only, a
/// joint that never moved) would otherwise divide by zero.
fn widen(lo: &mut f32, hi: &mut f32, min_span: f32) {
    let wide_enough = *hi - *lo >= min_span;
    if !wide_enough {
        let mid = 0.5 * (*lo + *hi);
        *lo = mid - 0.5 * min_span;
        *hi = mid + 0.5 * min_span;
    }
}

/// Fits the min-max normalisation of `meta` (13 cell inputs, 3N outputs) on the windows of
/// `trajs` (the training split). `rpm_must_cover` (the configured gears) is included in the
/// engine-speed range so the controller accepts the model at every gear even if the data
/// missed one.
///
/// # Errors
/// A description if there is no window or a value is not finite.
pub fn fit_normalization(
    meta: &mut ModelMeta,
    trajs: &[Trajectory],
    rpm_must_cover: &[f32],
) -> Result<(), String> {
    let (h, n) = (meta.history_len, meta.horizon);
    let mut in_lo = [f32::INFINITY; CELL_DIM];
    let mut in_hi = [f32::NEG_INFINITY; CELL_DIM];
    let mut out_lo = vec![f32::INFINITY; JOINTS * n];
    let mut out_hi = vec![f32::NEG_INFINITY; JOINTS * n];
    let mut count = 0usize;
    for tr in trajs {
        let ticks = tr.window_ticks(h, n);
        if ticks.is_empty() {
            continue;
        }
        // Cells that appear in some window: history of the first .. future of the last.
        let first = ticks.start + 1 - h.min(ticks.start + 1);
        for (k, c) in tr.cells[first..ticks.end + n].iter().enumerate() {
            for i in 0..CELL_DIM {
                if !c[i].is_finite() {
                    return Err(format!(
                        "{}: cell {} feature {i} is {}",
                        tr.label,
                        first + k,
                        c[i]
                    ));
                }
                in_lo[i] = in_lo[i].min(c[i]);
                in_hi[i] = in_hi[i].max(c[i]);
            }
        }
        for t in ticks {
            count += 1;
            let q0 = tr.q(t - 1);
            for s in 0..n {
                let q = tr.q(t + 1 + s);
                for j in 0..JOINTS {
                    let d = q[j] - q0[j];
                    let o = s * JOINTS + j;
                    out_lo[o] = out_lo[o].min(d);
                    out_hi[o] = out_hi[o].max(d);
                }
            }
        }
    }
    if count == 0 {
        return Err(format!(
            "no training window: every trajectory is shorter than h + N + 1 = {}",
            h + n + 1
        ));
    }
    for &rpm in rpm_must_cover {
        in_lo[CELL_DIM - 1] = in_lo[CELL_DIM - 1].min(rpm);
        in_hi[CELL_DIM - 1] = in_hi[CELL_DIM - 1].max(rpm);
    }
    for i in 0..CELL_DIM {
        // Valves and angles: 1e-3; engine speed: 10 rpm.
        let span = if i == CELL_DIM - 1 { 10.0 } else { 1e-3 };
        widen(&mut in_lo[i], &mut in_hi[i], span);
    }
    for o in 0..JOINTS * n {
        widen(&mut out_lo[o], &mut out_hi[o], 1e-4);
    }
    meta.input_min = in_lo;
    meta.input_max = in_hi;
    meta.output_min = out_lo;
    meta.output_max = out_hi;
    meta.validate()
}

/// Normalisation constants of a metadata, as the runtime computes them.
#[derive(Clone, Debug)]
pub struct Scaling {
    in_min: [f32; CELL_DIM],
    in_scale: [f32; CELL_DIM],
    out_min: Vec<f32>,
    out_range: Vec<f32>,
}

impl Scaling {
    /// From the metadata's ranges.
    #[must_use]
    pub fn new(meta: &ModelMeta) -> Self {
        let mut in_scale = [0.0; CELL_DIM];
        for i in 0..CELL_DIM {
            in_scale[i] = 1.0 / (meta.input_max[i] - meta.input_min[i]);
        }
        Self {
            in_min: meta.input_min,
            in_scale,
            out_min: meta.output_min.clone(),
            out_range: meta
                .output_max
                .iter()
                .zip(&meta.output_min)
                .map(|(hi, lo)| hi - lo)
                .collect(),
        }
    }

    /// Normalised feature `i` of a cell.
    #[must_use]
    pub fn cell(&self, i: usize, v: f32) -> f32 {
        (v - self.in_min[i]) * self.in_scale[i]
    }

    /// Normalised output `o`.
    #[must_use]
    pub fn output(&self, o: usize, v: f32) -> f32 {
        (v - self.out_min[o]) / self.out_range[o]
    }

    /// Physical output `o` from its normalised value.
    #[must_use]
    pub fn denormalize_output(&self, o: usize, z: f32) -> f32 {
        z * self.out_range[o] + self.out_min[o]
    }
}

/// A batch in [`super::SsmpNet`]'s layout, normalised, row-major.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Windows in the batch.
    pub len: usize,
    /// `(B, h, 13)`.
    pub cells: Vec<f32>,
    /// `(B, 4N)`.
    pub future: Vec<f32>,
    /// `(B, 3N)`.
    pub target: Vec<f32>,
}

/// Fills `b` with the normalised windows `idx` of `trajs` for `(h, n)`.
pub fn gather(
    trajs: &[Trajectory],
    idx: &[Window],
    h: usize,
    n: usize,
    s: &Scaling,
    b: &mut Batch,
) {
    b.len = idx.len();
    b.cells.clear();
    b.future.clear();
    b.target.clear();
    for w in idx {
        let tr = &trajs[w.traj as usize];
        let t = w.t as usize;
        for k in 0..h {
            let c = &tr.cells[t + 1 - h + k];
            b.cells.extend((0..CELL_DIM).map(|i| s.cell(i, c[i])));
        }
        for i in 0..n {
            let c = &tr.cells[t + 1 + i];
            b.future
                .extend((0..INPUT_DIM).map(|k| s.cell(STATE_DIM + k, c[STATE_DIM + k])));
        }
        let q0 = tr.q(t - 1);
        for i in 0..n {
            let q = tr.q(t + 1 + i);
            for j in 0..JOINTS {
                b.target.push(s.output(i * JOINTS + j, q[j] - q0[j]));
            }
        }
    }
}

/// Rewrites the valve inputs of every cell (indices 9..12) from the logged commands to the
/// dead-zone-compensated openings a model with `valve_dead_zone = dead_zone` sees
/// ([`crate::model::meta::valve_to_opening`]). Logs keep the commands as sent; this runs on
/// the trajectories read from them, before the normalisation is fitted, and again on any data
/// the model is evaluated on.
pub fn compensate_dead_zone(trajs: &mut [Trajectory], dead_zone: [f32; JOINTS]) {
    if dead_zone.iter().all(|d| *d <= 0.0) {
        return;
    }
    for tr in trajs {
        for c in &mut tr.cells {
            for k in 0..JOINTS {
                c[STATE_DIM + k] =
                    crate::model::meta::valve_to_opening(c[STATE_DIM + k], dead_zone[k]);
            }
        }
    }
}

/// A seeded in-place shuffle (Fisher-Yates).
pub fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i + 1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(len: usize, label: &str) -> Trajectory {
        Trajectory {
            label: label.into(),
            cells: (0..len)
                .map(|k| {
                    let mut c = [0.0; CELL_DIM];
                    for j in 0..3 {
                        c[j] = 0.01 * k as f32 * (j + 1) as f32;
                    }
                    c[9] = (k as f32 * 0.1).sin();
                    c[12] = 1150.0 + 300.0 * (k % 3) as f32;
                    c
                })
                .collect(),
        }
    }

    #[test]
    fn window_ranges_follow_the_contract() {
        let tr = ramp(40, "a");
        // h = 20, N = 10: t from 19 (cells 0..=19) to 29 (future cells 30..=39).
        assert_eq!(tr.window_ticks(20, 10), 19..30);
        // h = 1 still needs y_{t-1}.
        assert_eq!(tr.window_ticks(1, 1), 1..39);
        // 30 cells hold exactly one window (t = 19, future cells 20..=29); 29 hold none.
        assert_eq!(ramp(30, "b").window_ticks(20, 10), 19..20);
        assert!(ramp(29, "b").window_ticks(20, 10).is_empty());
        assert_eq!(windows(&[tr.clone(), ramp(5, "c")], 20, 10).len(), 11);
    }

    #[test]
    fn gather_layout_and_targets() {
        let tr = ramp(40, "a");
        let mut meta = ModelMeta::new(20, 10, 8, 20);
        fit_normalization(&mut meta, std::slice::from_ref(&tr), &[1150.0, 1750.0]).unwrap();
        let s = Scaling::new(&meta);
        let mut b = Batch::default();
        gather(
            std::slice::from_ref(&tr),
            &[Window { traj: 0, t: 25 }],
            20,
            10,
            &s,
            &mut b,
        );
        assert_eq!(
            (b.cells.len(), b.future.len(), b.target.len()),
            (260, 40, 30)
        );
        // Newest cell is cell t = 25; its swing angle 0.25.
        let newest = s.cell(0, 0.25);
        assert!((b.cells[19 * 13] - newest).abs() < 1e-6);
        // First future input is U_25 = cell 26's valve 0.
        assert!((b.future[0] - s.cell(9, (26.0f32 * 0.1).sin())).abs() < 1e-6);
        // Target i = 0, joint 2: q_26 - q_24 = 0.01 * 2 * 3.
        let d = s.denormalize_output(2, b.target[2]);
        assert!((d - 0.06).abs() < 1e-5, "{d}");
        // Every normalised value of the training data lies in [0, 1].
        assert!(
            b.cells
                .iter()
                .chain(&b.target)
                .all(|v| (-1e-5..=1.0 + 1e-5).contains(v))
        );
    }

    #[test]
    fn constant_features_are_widened_and_gears_covered() {
        let mut tr = ramp(40, "a");
        for c in &mut tr.cells {
            c[12] = 1450.0;
        }
        let mut meta = ModelMeta::new(5, 3, 8, 20);
        fit_normalization(&mut meta, &[tr], &[1150.0, 1750.0]).unwrap();
        assert_eq!((meta.input_min[12], meta.input_max[12]), (1150.0, 1750.0));
        assert!(meta.input_max[5] - meta.input_min[5] >= 1e-3);
        let e = fit_normalization(&mut meta, &[ramp(4, "short")], &[]).unwrap_err();
        assert!(e.contains("no training window"), "{e}");
        let mut bad = ramp(40, "nan");
        bad.cells[7][4] = f32::NAN;
        let e = fit_normalization(&mut meta, &[bad], &[]).unwrap_err();
        assert!(e.contains("nan") && e.contains("cell 7"), "{e}");
    }

    #[test]
    fn split_is_by_trajectory_and_seeded() {
        let trajs: Vec<_> = (0..10).map(|i| ramp(100, &format!("t{i}"))).collect();
        let (tr, va) = split_by_trajectory(trajs.clone(), 0.2, 7);
        assert_eq!((tr.len(), va.len()), (8, 2));
        let (tr2, va2) = split_by_trajectory(trajs.clone(), 0.2, 7);
        assert_eq!(va, va2);
        assert_eq!(tr, tr2);
        for v in &va {
            assert!(!tr.iter().any(|t| t.label == v.label));
        }
        let (tr, va) = split_by_trajectory(trajs[..2].to_vec(), 0.9, 7);
        assert_eq!((tr.len(), va.len()), (1, 1));
    }
}
