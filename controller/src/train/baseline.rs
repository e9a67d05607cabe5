//! The comparison baseline of the paper's "ARMSE of Prediction" table: the usual iterative
//! predictor, a single-step MLP rolled over the horizon.
//!
//! `M([cells_{t-h+1..t}, U_t]) = X_{t+1} - X_t`: the same `h` history cells as the SSMP model
//! (flattened, `13h`) and the next input (4) in, the one-step change of the full state (9) out,
//! two hidden ReLU layers of `hidden` units, min-max normalisation of inputs and outputs fitted
//! on the training split, L2 loss, Adam, the same loop and data as the SSMP model. To predict
//! `N` steps it is rolled: the predicted state and the known input form the next cell, the
//! window shifts, and errors feed back, which is what the multi-step model avoids.
//!
//! Files: `baseline.safetensors` (tensors `fc1`, `fc2`, `out`, candle names) and
//! `baseline.json` ([`BaselineMeta`]).

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{AdamW, Linear, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::data::{Trajectory, Window, windows};
use super::fit::{EvalPoint, FitConfig, FitReport, Fittable, Observer, chunked_mean, fit};
use crate::error::Error;
use crate::model::meta::Provenance;
use crate::model::{CELL_DIM, INPUT_DIM, JOINTS, STATE_DIM};

/// Value of [`BaselineMeta::format`].
pub const BASELINE_FORMAT: &str = "excavator-nmpc.step-mlp";

/// Metadata of the baseline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineMeta {
    /// Always [`BASELINE_FORMAT`].
    pub format: String,
    /// `h`: history cells in the input.
    pub history_len: usize,
    /// Width of both hidden layers.
    pub hidden: usize,
    /// Sampling period (ms).
    pub period_ms: u32,
    /// Per-feature minimum of the 13 cell inputs (the next input uses indices 9..13).
    pub input_min: [f32; CELL_DIM],
    /// Per-feature maximum of the 13 cell inputs.
    pub input_max: [f32; CELL_DIM],
    /// Per-component minimum of the one-step state change (9).
    pub delta_min: [f32; STATE_DIM],
    /// Per-component maximum of the one-step state change (9).
    pub delta_max: [f32; STATE_DIM],
    /// Where the weights came from.
    pub provenance: Provenance,
}

impl BaselineMeta {
    fn validate(&self) -> Result<(), String> {
        if self.format != BASELINE_FORMAT {
            return Err(format!(
                "format: {:?}, expected {BASELINE_FORMAT:?}",
                self.format
            ));
        }
        if !(1..=4096).contains(&self.history_len) || !(1..=4096).contains(&self.hidden) {
            return Err(format!(
                "history_len {} / hidden {}: must be in 1..=4096",
                self.history_len, self.hidden
            ));
        }
        let ok = |lo: &[f32], hi: &[f32]| {
            lo.iter()
                .zip(hi)
                .all(|(l, h)| l.is_finite() && h.is_finite() && h - l > 0.0)
        };
        if !ok(&self.input_min, &self.input_max) || !ok(&self.delta_min, &self.delta_max) {
            return Err("input/delta ranges: need finite min < max everywhere".into());
        }
        Ok(())
    }

    fn inputs(&self) -> usize {
        CELL_DIM * self.history_len + INPUT_DIM
    }
}

/// The single-step MLP with its optimiser.
pub struct StepMlp {
    /// Parameters.
    pub varmap: VarMap,
    /// Dimensions and normalisation.
    pub meta: BaselineMeta,
    fc1: Linear,
    fc2: Linear,
    out: Linear,
    opt: AdamW,
    in_scale: [f32; CELL_DIM],
}

impl core::fmt::Debug for StepMlp {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("StepMlp")
            .field("meta", &self.meta)
            .finish_non_exhaustive()
    }
}

/// Seeded uniform initialisation `U(+-1/sqrt(fan_in))` (PyTorch's default for `Linear`).
fn init(vm: &mut VarMap, meta: &BaselineMeta, seed: u64) -> Result<(), Error> {
    let mut rng = crate::rng::SplitMix64::new(seed ^ 0xBA5E_0000_0000_0000);
    let dev = Device::Cpu;
    let (i, j) = (meta.inputs(), meta.hidden);
    for (name, rows, cols) in [("fc1", j, i), ("fc2", j, j), ("out", STATE_DIM, j)] {
        let a = 1.0 / (cols as f32).sqrt();
        let w: Vec<f32> = (0..rows * cols).map(|_| rng.symmetric(a)).collect();
        let b: Vec<f32> = (0..rows).map(|_| rng.symmetric(a)).collect();
        vm.set_one(
            format!("{name}.weight"),
            Tensor::from_vec(w, (rows, cols), &dev)?,
        )?;
        vm.set_one(format!("{name}.bias"), Tensor::from_vec(b, rows, &dev)?)?;
    }
    Ok(())
}

impl StepMlp {
    fn build(meta: BaselineMeta, lr: f64, seed: Option<u64>) -> Result<Self, Error> {
        meta.validate()
            .map_err(|m| Error::config("baseline.meta", m, "invalid baseline metadata"))?;
        let dev = Device::Cpu;
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let (i, j) = (meta.inputs(), meta.hidden);
        let fc1 = candle_nn::linear(i, j, vb.pp("fc1"))?;
        let fc2 = candle_nn::linear(j, j, vb.pp("fc2"))?;
        let out = candle_nn::linear(j, STATE_DIM, vb.pp("out"))?;
        if let Some(s) = seed {
            init(&mut varmap, &meta, s)?;
        }
        let opt = AdamW::new(
            varmap.all_vars(),
            ParamsAdamW {
                lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )?;
        let mut in_scale = [0.0; CELL_DIM];
        for k in 0..CELL_DIM {
            in_scale[k] = 1.0 / (meta.input_max[k] - meta.input_min[k]);
        }
        Ok(Self {
            varmap,
            meta,
            fc1,
            fc2,
            out,
            opt,
            in_scale,
        })
    }

    /// Fresh weights from `seed`; the normalisation of `meta` must be fitted.
    ///
    /// # Errors
    /// Invalid metadata or a candle error.
    pub fn new(meta: BaselineMeta, seed: u64, learning_rate: f64) -> Result<Self, Error> {
        Self::build(meta, learning_rate, Some(seed))
    }

    /// Loads `baseline.safetensors` and `baseline.json` from `dir`.
    ///
    /// # Errors
    /// [`Error::Io`] / [`Error::Model`] naming the file.
    pub fn load(dir: &Path) -> Result<Self, Error> {
        let mp = dir.join("baseline.json");
        let wp = dir.join("baseline.safetensors");
        let text = std::fs::read_to_string(&mp).map_err(|source| Error::Io {
            path: mp.clone(),
            source,
        })?;
        let meta: BaselineMeta = serde_json::from_str(&text).map_err(|e| Error::Model {
            path: mp.clone(),
            message: e.to_string(),
        })?;
        meta.validate().map_err(|message| Error::Model {
            path: mp.clone(),
            message,
        })?;
        let mut m = Self::build(meta, 1e-3, None)?;
        if !wp.exists() {
            return Err(Error::Io {
                path: wp,
                source: std::io::Error::from(std::io::ErrorKind::NotFound),
            });
        }
        m.varmap.load(&wp).map_err(|e| Error::Model {
            path: wp.clone(),
            message: e.to_string(),
        })?;
        Ok(m)
    }

    /// Writes `baseline.safetensors` and `baseline.json` into `dir`.
    ///
    /// # Errors
    /// [`Error::Io`] or a candle error.
    pub fn save(&self, dir: &Path) -> Result<(), Error> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        self.varmap.save(dir.join("baseline.safetensors"))?;
        let mp = dir.join("baseline.json");
        let json = serde_json::to_string_pretty(&self.meta).map_err(|e| Error::Model {
            path: mp.clone(),
            message: e.to_string(),
        })?;
        std::fs::write(&mp, json).map_err(|source| Error::Io { path: mp, source })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let a1 = self.fc1.forward(x)?.relu()?;
        let a2 = self.fc2.forward(&a1)?.relu()?;
        self.out.forward(&a2)
    }

    fn norm_cell(&self, c: &[f32; CELL_DIM], out: &mut Vec<f32>) {
        for k in 0..CELL_DIM {
            out.push((c[k] - self.meta.input_min[k]) * self.in_scale[k]);
        }
    }

    fn norm_input(&self, u: &[f32], out: &mut Vec<f32>) {
        for k in 0..INPUT_DIM {
            let i = STATE_DIM + k;
            out.push((u[k] - self.meta.input_min[i]) * self.in_scale[i]);
        }
    }

    /// `(inputs (B, 13h + 4), targets (B, 9))`, normalised, for windows `idx`.
    fn batch(&self, trajs: &[Trajectory], idx: &[Window]) -> Result<(Tensor, Tensor), Error> {
        let h = self.meta.history_len;
        let mut x = Vec::with_capacity(idx.len() * self.meta.inputs());
        let mut y = Vec::with_capacity(idx.len() * STATE_DIM);
        for w in idx {
            let tr = &trajs[w.traj as usize];
            let t = w.t as usize;
            for k in 0..h {
                self.norm_cell(&tr.cells[t + 1 - h + k], &mut x);
            }
            self.norm_input(&tr.cells[t + 1][STATE_DIM..], &mut x);
            for k in 0..STATE_DIM {
                let d = tr.cells[t + 1][k] - tr.cells[t][k];
                y.push(
                    (d - self.meta.delta_min[k])
                        / (self.meta.delta_max[k] - self.meta.delta_min[k]),
                );
            }
        }
        let dev = Device::Cpu;
        Ok((
            Tensor::from_vec(x, (idx.len(), self.meta.inputs()), &dev)?,
            Tensor::from_vec(y, (idx.len(), STATE_DIM), &dev)?,
        ))
    }

    /// Rolled `n`-step predictions of the joint angles at every window tick in `ticks` of
    /// `traj`: row `r` holds `q_hat_{t+1..t+n}` (time-major, `3n`) for `t = ticks[r]`, with the
    /// inputs actually applied.
    ///
    /// # Errors
    /// A candle error.
    pub fn predict_rolled(
        &self,
        traj: &Trajectory,
        ticks: &[usize],
        n: usize,
    ) -> Result<Vec<Vec<f32>>, Error> {
        let h = self.meta.history_len;
        let rows = ticks.len();
        // Physical windows, one per row, oldest first.
        let mut win: Vec<Vec<[f32; CELL_DIM]>> = ticks
            .iter()
            .map(|&t| traj.cells[t + 1 - h..=t].to_vec())
            .collect();
        let mut out = vec![Vec::with_capacity(JOINTS * n); rows];
        let dev = Device::Cpu;
        for i in 0..n {
            let mut x = Vec::with_capacity(rows * self.meta.inputs());
            for (r, &t) in ticks.iter().enumerate() {
                for c in &win[r] {
                    self.norm_cell(c, &mut x);
                }
                self.norm_input(&traj.cells[t + 1 + i][STATE_DIM..], &mut x);
            }
            let z: Vec<Vec<f32>> = self
                .forward(&Tensor::from_vec(x, (rows, self.meta.inputs()), &dev)?)?
                .to_vec2()?;
            for (r, &t) in ticks.iter().enumerate() {
                let last = *win[r].last().unwrap_or(&[0.0; CELL_DIM]);
                let mut next = [0.0; CELL_DIM];
                for k in 0..STATE_DIM {
                    let d = z[r][k] * (self.meta.delta_max[k] - self.meta.delta_min[k])
                        + self.meta.delta_min[k];
                    next[k] = last[k] + d;
                }
                next[STATE_DIM..].copy_from_slice(&traj.cells[t + 1 + i][STATE_DIM..]);
                out[r].extend_from_slice(&next[..JOINTS]);
                win[r].remove(0);
                win[r].push(next);
            }
        }
        Ok(out)
    }
}

impl Fittable for StepMlp {
    fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.opt.set_learning_rate(lr);
    }

    fn train_step(&mut self, trajs: &[Trajectory], idx: &[Window]) -> Result<f32, Error> {
        let (x, y) = self.batch(trajs, idx)?;
        let l = candle_nn::loss::mse(&self.forward(&x)?, &y)?;
        self.opt.backward_step(&l)?;
        Ok(l.to_scalar::<f32>()?)
    }

    fn loss(&self, trajs: &[Trajectory], idx: &[Window]) -> Result<f64, Error> {
        chunked_mean(idx, 4096, |c| {
            let (x, y) = self.batch(trajs, c)?;
            Ok(f64::from(
                candle_nn::loss::mse(&self.forward(&x)?, &y)?.to_scalar::<f32>()?,
            ))
        })
    }

    fn save_checkpoint(&mut self, dir: &Path, point: &EvalPoint) -> Result<(), Error> {
        self.meta.provenance.steps = Some(point.step);
        self.meta.provenance.train_loss = Some(point.train_loss);
        self.meta.provenance.validation_loss = point
            .validation_loss
            .is_finite()
            .then_some(point.validation_loss);
        self.save(&dir.join("baseline-checkpoint"))
    }
}

/// Dimensions of a baseline run.
#[derive(Clone, Debug, PartialEq)]
pub struct BaselineSpec {
    /// `h`: history cells in the input.
    pub history_len: usize,
    /// Width of both hidden layers.
    pub hidden: usize,
    /// Sampling period (ms).
    pub period_ms: u32,
    /// Normalisation of the 13 cell inputs (the SSMP model's, fitted on the same split).
    pub input_min: [f32; CELL_DIM],
    /// See `input_min`.
    pub input_max: [f32; CELL_DIM],
}

/// Fits the baseline's output normalisation on `train` (the one-step changes of the training
/// windows), trains it with `cfg` and returns it with its report.
///
/// # Errors
/// No usable window, invalid settings, or a candle error.
pub fn train_baseline(
    spec: &BaselineSpec,
    train: &[Trajectory],
    val: &[Trajectory],
    cfg: &FitConfig,
    obs: &mut dyn Observer,
) -> Result<(StepMlp, FitReport), Error> {
    let history_len = spec.history_len;
    // One-step windows: t + 1 must exist (N = 1).
    let (ti, vi) = (windows(train, history_len, 1), windows(val, history_len, 1));
    let mut lo = [f32::INFINITY; STATE_DIM];
    let mut hi = [f32::NEG_INFINITY; STATE_DIM];
    for w in &ti {
        let tr = &train[w.traj as usize];
        let t = w.t as usize;
        for k in 0..STATE_DIM {
            let d = tr.cells[t + 1][k] - tr.cells[t][k];
            lo[k] = lo[k].min(d);
            hi[k] = hi[k].max(d);
        }
    }
    for k in 0..STATE_DIM {
        let wide_enough = hi[k] - lo[k] >= 1e-6;
        if !wide_enough {
            let mid = if lo[k].is_finite() {
                0.5 * (lo[k] + hi[k])
            } else {
                0.0
            };
            (lo[k], hi[k]) = (mid - 5e-7, mid + 5e-7);
        }
    }
    let meta = BaselineMeta {
        format: BASELINE_FORMAT.to_owned(),
        history_len,
        hidden: spec.hidden,
        period_ms: spec.period_ms,
        input_min: spec.input_min,
        input_max: spec.input_max,
        delta_min: lo,
        delta_max: hi,
        provenance: Provenance {
            tool: Some(format!(
                "controller::train::baseline {}",
                env!("CARGO_PKG_VERSION")
            )),
            seed: Some(cfg.seed),
            batch: Some(cfg.batch),
            ..Provenance::default()
        },
    };
    let mut m = StepMlp::new(meta, cfg.seed, cfg.learning_rate)?;
    let report = fit(&mut m, train, &ti, val, &vi, cfg, obs)?;
    report.record(&mut m.meta.provenance);
    Ok((m, report))
}
