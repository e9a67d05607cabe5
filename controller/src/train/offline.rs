//! Offline training of the SSMP model (paper §III-A, §IV-B) from trajectories: normalisation
//! fitted on the training split, L2 loss on the normalised N-step change, Adam, the loop of
//! [`super::fit`], and weights + metadata with provenance in the format the controller loads.

use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::Trainer;
use super::data::{Batch, Scaling, Trajectory, Window, fit_normalization, gather, windows};
use super::fit::{EvalPoint, FitConfig, FitReport, Fittable, Observer, chunked_mean, fit};
use crate::error::Error;
use crate::model::meta::ModelMeta;
use crate::model::weights::SsmpWeights;
use crate::model::{CELL_DIM, INPUT_DIM, JOINTS};

/// Windows per forward pass when computing a loss without gradients.
const EVAL_CHUNK: usize = 1024;

/// A [`Trainer`] that draws its batches from trajectories.
pub struct SsmpLearner {
    /// The candle model, normalisation and optimiser.
    pub trainer: Trainer,
    scaling: Scaling,
    batch: Batch,
}

impl core::fmt::Debug for SsmpLearner {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SsmpLearner")
            .field("trainer", &self.trainer)
            .finish_non_exhaustive()
    }
}

impl SsmpLearner {
    /// Fresh weights from `seed` for `meta` (whose normalisation must already be fitted).
    ///
    /// # Errors
    /// Invalid metadata or a candle error.
    pub fn new(meta: ModelMeta, seed: u64, learning_rate: f64) -> Result<Self, Error> {
        let scaling = Scaling::new(&meta);
        Ok(Self {
            trainer: Trainer::new(meta, seed, learning_rate)?,
            scaling,
            batch: Batch::default(),
        })
    }

    /// Continues from trained weights (their normalisation is kept).
    ///
    /// # Errors
    /// Invalid metadata or a candle error.
    pub fn from_weights(w: &SsmpWeights, learning_rate: f64) -> Result<Self, Error> {
        Ok(Self {
            scaling: Scaling::new(&w.meta),
            trainer: Trainer::from_weights(w, learning_rate)?,
            batch: Batch::default(),
        })
    }

    fn tensors(&self, b: &Batch) -> Result<(Tensor, Tensor, Tensor), Error> {
        let m = &self.trainer.meta;
        let (h, n) = (m.history_len, m.horizon);
        let dev = Device::Cpu;
        Ok((
            Tensor::from_slice(&b.cells, (b.len, h, CELL_DIM), &dev)?,
            Tensor::from_slice(&b.future, (b.len, INPUT_DIM * n), &dev)?,
            Tensor::from_slice(&b.target, (b.len, JOINTS * n), &dev)?,
        ))
    }
}

impl Fittable for SsmpLearner {
    fn varmap(&self) -> &VarMap {
        &self.trainer.varmap
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.trainer.set_learning_rate(lr);
    }

    fn train_step(&mut self, trajs: &[Trajectory], idx: &[Window]) -> Result<f32, Error> {
        let (h, n) = (self.trainer.meta.history_len, self.trainer.meta.horizon);
        let mut b = core::mem::take(&mut self.batch);
        gather(trajs, idx, h, n, &self.scaling, &mut b);
        let (c, u, y) = self.tensors(&b)?;
        self.batch = b;
        self.trainer.step(&c, &u, &y)
    }

    fn loss(&self, trajs: &[Trajectory], idx: &[Window]) -> Result<f64, Error> {
        let (h, n) = (self.trainer.meta.history_len, self.trainer.meta.horizon);
        let mut b = Batch::default();
        chunked_mean(idx, EVAL_CHUNK, |chunk| {
            gather(trajs, chunk, h, n, &self.scaling, &mut b);
            let (c, u, y) = self.tensors(&b)?;
            Ok(f64::from(self.trainer.evaluate(&c, &u, &y)?))
        })
    }

    fn save_checkpoint(&mut self, dir: &Path, point: &EvalPoint) -> Result<(), Error> {
        let p = &mut self.trainer.meta.provenance;
        p.train_loss = Some(point.train_loss);
        p.validation_loss = point
            .validation_loss
            .is_finite()
            .then_some(point.validation_loss);
        p.notes = Some(format!("checkpoint at step {}", point.step));
        let w = self.trainer.export()?;
        save_atomic(&w, dir, "checkpoint")
    }
}

/// Writes `<stem>.safetensors` and `<stem>.json` in `dir` through temporary files and renames,
/// so a reader never sees half a model.
///
/// # Errors
/// [`Error::Io`] naming the file.
pub fn save_atomic(w: &SsmpWeights, dir: &Path, stem: &str) -> Result<(), Error> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let (wt, mt) = (
        dir.join(format!(".{stem}.safetensors.tmp")),
        dir.join(format!(".{stem}.json.tmp")),
    );
    w.save(&wt, &mt)?;
    let (wp, mp) = (
        dir.join(format!("{stem}.safetensors")),
        dir.join(format!("{stem}.json")),
    );
    std::fs::rename(&wt, &wp).map_err(io(&wp))?;
    std::fs::rename(&mt, &mp).map_err(io(&mp))
}

/// Dimensions and provenance of a training run (normalisation is fitted from the data).
#[derive(Clone, Debug, PartialEq)]
pub struct OfflineSpec {
    /// `h`.
    pub history_len: usize,
    /// `N`.
    pub horizon: usize,
    /// `j`.
    pub hidden: usize,
    /// Control period of the data (ms).
    pub period_ms: u32,
    /// Engine speeds the normalisation must cover (the configured gears).
    pub gears_rpm: Vec<f32>,
    /// Provenance: the training data (files, their hash, collection seed).
    pub dataset: String,
    /// Provenance: free text (commit, command line).
    pub notes: String,
    /// Continue from these weights (their dimensions and normalisation are kept) instead of
    /// a fresh initialisation.
    pub init: Option<SsmpWeights>,
    /// Recorded as the model's `valve_dead_zone`: the trajectories' valve inputs must already
    /// be openings ([`super::data::compensate_dead_zone`]).
    pub valve_dead_zone: [f32; crate::model::JOINTS],
}

/// Fits the normalisation on `train`, trains with `cfg` and returns the best weights (with
/// provenance: dataset, seed, steps, batch, losses, time) and the report.
///
/// # Errors
/// No usable window, invalid settings, a candle error, or checkpoint I/O.
pub fn train_ssmp(
    spec: &OfflineSpec,
    train: &[Trajectory],
    val: &[Trajectory],
    cfg: &FitConfig,
    obs: &mut dyn Observer,
) -> Result<(SsmpWeights, FitReport), Error> {
    let mut learner = match &spec.init {
        Some(w) => {
            let m = &w.meta;
            if (m.history_len, m.horizon, m.hidden, m.period_ms)
                != (spec.history_len, spec.horizon, spec.hidden, spec.period_ms)
            {
                return Err(Error::config(
                    "train.init",
                    (m.history_len, m.horizon, m.hidden, m.period_ms),
                    format!(
                        "the initial model's (h, N, j, period_ms) differ from the run's {:?}",
                        (spec.history_len, spec.horizon, spec.hidden, spec.period_ms)
                    ),
                ));
            }
            SsmpLearner::from_weights(w, cfg.learning_rate)?
        }
        None => {
            let mut meta =
                ModelMeta::new(spec.history_len, spec.horizon, spec.hidden, spec.period_ms);
            fit_normalization(&mut meta, train, &spec.gears_rpm)
                .map_err(|m| Error::config("train.data", m, "cannot fit the normalisation"))?;
            meta.provenance.batch = Some(cfg.batch);
            meta.provenance.seed = Some(cfg.seed);
            SsmpLearner::new(meta, cfg.seed, cfg.learning_rate)?
        }
    };
    learner.trainer.meta.provenance.dataset = Some(spec.dataset.clone());
    learner.trainer.meta.valve_dead_zone = spec.valve_dead_zone;
    let (h, n) = (spec.history_len, spec.horizon);
    let (ti, vi) = (windows(train, h, n), windows(val, h, n));
    let report = fit(&mut learner, train, &ti, val, &vi, cfg, obs)?;
    let mut w = learner.trainer.export()?;
    let p = &mut w.meta.provenance;
    // The initialisation marks its weights "random"; these came from the data.
    p.dataset = Some(spec.dataset.clone());
    report.record(p);
    p.batch = Some(cfg.batch);
    p.seed = Some(cfg.seed);
    p.created_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .ok()
        .map(|d| d.as_secs());
    p.notes = Some(format!(
        "{}; lr {}{}, {} steps run ({}), weights of step {}, {} train / {} validation windows, {:.0} samples/s",
        spec.notes,
        cfg.learning_rate,
        cfg.final_learning_rate
            .map_or_else(String::new, |f| format!(" cosine to {f}")),
        report.steps,
        report.stopped.name(),
        report.best_step,
        report.train_windows,
        report.validation_windows,
        report.samples_per_s
    ));
    Ok((w, report))
}
