//! The training loop shared by the SSMP model and the rolled single-step baseline: seeded
//! shuffling into mini-batches, Adam steps, a validation pass every `eval_every` steps, the
//! best weights kept in memory, early stopping after `patience` passes without improvement,
//! an optional time limit, and a checkpoint after every validation pass.
//!
//! The loop does no terminal I/O: progress goes to an [`Observer`] (the gateway's CLI draws an
//! indicatif bar with it).

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Tensor;
use candle_nn::VarMap;

use super::data::{Trajectory, Window, shuffle};
use crate::error::Error;
use crate::rng::SplitMix64;

/// Settings of one training run.
#[derive(Clone, Debug, PartialEq)]
pub struct FitConfig {
    /// Largest number of Adam steps.
    pub steps: u64,
    /// Mini-batch size (paper: 256).
    pub batch: usize,
    /// Adam learning rate (paper: 1e-3).
    pub learning_rate: f64,
    /// With a value, the rate follows a cosine from `learning_rate` down to this over `steps`
    /// (`None`: constant, as the paper).
    pub final_learning_rate: Option<f64>,
    /// Seed of the initialisation and of the batch order.
    pub seed: u64,
    /// Steps between two validation passes.
    pub eval_every: u64,
    /// Validation passes without a relative improvement of `min_improvement` before
    /// stopping (0: never stop early).
    pub patience: u32,
    /// Relative decrease of the validation loss that counts as an improvement.
    pub min_improvement: f64,
    /// Validation windows used per pass (an evenly spaced subset when there are more).
    pub max_validation_windows: usize,
    /// Stop after this much wall time (seconds).
    pub time_limit_s: Option<f64>,
    /// Directory for `checkpoint.safetensors` / `checkpoint.json` after every pass.
    pub checkpoint_dir: Option<PathBuf>,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch: 256,
            learning_rate: 1e-3,
            final_learning_rate: None,
            seed: 1,
            eval_every: 250,
            patience: 8,
            min_improvement: 0.002,
            max_validation_windows: 8192,
            time_limit_s: None,
            checkpoint_dir: None,
        }
    }
}

impl FitConfig {
    /// Checks the settings; the message names the field and the value.
    ///
    /// # Errors
    /// [`Error::Config`] for the first invalid field.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |f: &str, v: &dyn core::fmt::Debug, rule: &str| {
            Err(Error::config(format!("train.{f}"), v, rule))
        };
        if !(1..=100_000_000).contains(&self.steps) {
            return bad("steps", &self.steps, "must be in 1..=1e8");
        }
        if !(1..=65_536).contains(&self.batch) {
            return bad("batch", &self.batch, "must be in 1..=65536");
        }
        if !(self.learning_rate > 0.0 && self.learning_rate <= 1.0) {
            return bad("learning_rate", &self.learning_rate, "must be in (0, 1]");
        }
        if let Some(f) = self.final_learning_rate {
            let ok = f > 0.0 && f <= self.learning_rate;
            if !ok {
                return bad("final_learning_rate", &f, "must be in (0, learning_rate]");
            }
        }
        if self.eval_every == 0 {
            return bad("eval_every", &self.eval_every, "must be at least 1");
        }
        if !(0.0..1.0).contains(&self.min_improvement) {
            return bad(
                "min_improvement",
                &self.min_improvement,
                "must be in [0, 1)",
            );
        }
        if self.max_validation_windows == 0 {
            return bad("max_validation_windows", &0, "must be at least 1");
        }
        if let Some(t) = self.time_limit_s
            && t.partial_cmp(&0.0) != Some(core::cmp::Ordering::Greater)
        {
            return bad("time_limit_s", &t, "must be positive");
        }
        Ok(())
    }
}

/// One validation pass.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalPoint {
    /// Steps taken.
    pub step: u64,
    /// Mean training loss over the steps since the previous pass.
    pub train_loss: f64,
    /// Validation loss (mean over the validation windows); NaN without a validation split.
    pub validation_loss: f64,
    /// This pass improved on the best so far.
    pub improved: bool,
    /// Training samples per second since the start (excluding validation passes).
    pub samples_per_s: f64,
    /// Wall time since the start (s).
    pub elapsed_s: f64,
}

/// Why the loop ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    /// All `steps` were taken.
    Steps,
    /// `patience` passes without improvement.
    EarlyStopping,
    /// The time limit.
    TimeLimit,
}

impl StopReason {
    /// Lower-case name.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Steps => "steps",
            Self::EarlyStopping => "early_stopping",
            Self::TimeLimit => "time_limit",
        }
    }
}

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct FitReport {
    /// Steps taken.
    pub steps: u64,
    /// Step of the kept (best) weights.
    pub best_step: u64,
    /// Validation loss of the kept weights (NaN without a validation split).
    pub best_validation_loss: f64,
    /// Training loss of the pass of the kept weights.
    pub best_train_loss: f64,
    /// Every pass.
    pub history: Vec<EvalPoint>,
    /// Training windows.
    pub train_windows: usize,
    /// Validation windows (all of them; a pass uses at most `max_validation_windows`).
    pub validation_windows: usize,
    /// Training samples per second (Adam steps only).
    pub samples_per_s: f64,
    /// Wall time (s).
    pub elapsed_s: f64,
    /// Why it ended.
    pub stopped: StopReason,
}

impl FitReport {
    /// Writes the step, train and validation loss of the kept weights into `p` (losses only
    /// when finite).
    pub fn record(&self, p: &mut crate::model::meta::Provenance) {
        p.steps = Some(self.best_step);
        p.train_loss = self
            .best_train_loss
            .is_finite()
            .then_some(self.best_train_loss);
        p.validation_loss = self
            .best_validation_loss
            .is_finite()
            .then_some(self.best_validation_loss);
    }
}

/// Progress callbacks.
pub trait Observer {
    /// After every step.
    fn step(&mut self, _step: u64, _total: u64, _loss: f32) {}
    /// After every validation pass.
    fn eval(&mut self, _point: &EvalPoint) {}
}

/// An observer that ignores everything.
#[derive(Clone, Copy, Debug, Default)]
pub struct Silent;

impl Observer for Silent {}

/// A model the loop can train.
pub trait Fittable {
    /// The parameters (snapshots of the best weights are taken from here).
    fn varmap(&self) -> &VarMap;
    /// Sets the optimiser's learning rate (the schedule calls it before every step).
    fn set_learning_rate(&mut self, lr: f64);
    /// One Adam step on the windows; returns the loss before the step.
    ///
    /// # Errors
    /// A candle error.
    fn train_step(&mut self, trajs: &[Trajectory], idx: &[Window]) -> Result<f32, Error>;
    /// The mean loss over the windows (no step).
    ///
    /// # Errors
    /// A candle error.
    fn loss(&self, trajs: &[Trajectory], idx: &[Window]) -> Result<f64, Error>;
    /// Writes a checkpoint (weights and metadata with provenance so far) into `dir`.
    ///
    /// # Errors
    /// [`Error::Io`] or a candle error.
    fn save_checkpoint(&mut self, dir: &Path, report: &EvalPoint) -> Result<(), Error>;
}

/// The best pass so far: validation loss, step, training loss, the weights.
type Best = (f64, u64, f64, Vec<(String, Tensor)>);

/// Copies of every parameter.
fn snapshot(vm: &VarMap) -> Result<Vec<(String, Tensor)>, Error> {
    let data = vm
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    data.iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
        .collect()
}

fn restore(vm: &VarMap, snap: &[(String, Tensor)]) -> Result<(), Error> {
    let data = vm
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
    for (k, t) in snap {
        if let Some(v) = data.get(k) {
            v.set(t)?;
        }
    }
    Ok(())
}

/// Mean loss over `idx` in chunks of `chunk` windows, weighted by chunk size.
///
/// # Errors
/// As `f`.
pub fn chunked_mean(
    idx: &[Window],
    chunk: usize,
    mut f: impl FnMut(&[Window]) -> Result<f64, Error>,
) -> Result<f64, Error> {
    let mut sum = 0.0;
    for c in idx.chunks(chunk.max(1)) {
        sum += f(c)? * c.len() as f64;
    }
    Ok(if idx.is_empty() {
        f64::NAN
    } else {
        sum / idx.len() as f64
    })
}

/// An evenly spaced subset of at most `max` windows.
#[must_use]
pub fn subsample(idx: &[Window], max: usize) -> Vec<Window> {
    if idx.len() <= max {
        return idx.to_vec();
    }
    (0..max).map(|i| idx[i * idx.len() / max]).collect()
}

/// Trains `model` on the windows `train_idx` of `train`, validating on `val_idx` of `val`.
/// On return the model holds the weights of the best validation pass (the last weights
/// without a validation split).
///
/// # Errors
/// Invalid settings, no training window, or a candle / I/O error.
pub fn fit<M: Fittable>(
    model: &mut M,
    train: &[Trajectory],
    train_idx: &[Window],
    val: &[Trajectory],
    val_idx: &[Window],
    cfg: &FitConfig,
    obs: &mut dyn Observer,
) -> Result<FitReport, Error> {
    cfg.validate()?;
    if train_idx.is_empty() {
        return Err(Error::config(
            "train.windows",
            0,
            "no training window (the logs are shorter than h + N + 1 ticks)",
        ));
    }
    let validation_windows = val_idx.len();
    let val_idx = subsample(val_idx, cfg.max_validation_windows);
    let mut rng = SplitMix64::new(cfg.seed ^ 0xBA7C_4000_0000_0000);
    let mut order = train_idx.to_vec();
    shuffle(&mut order, &mut rng);
    let mut pos = 0usize;
    let start = Instant::now();
    let mut train_s = 0.0f64;
    let mut history = Vec::new();
    let mut best: Option<Best> = None;
    let mut since_best = 0u32;
    let (mut sum, mut count) = (0.0f64, 0u64);
    let mut step = 0u64;
    let mut stopped = StopReason::Steps;
    let batch = cfg.batch.min(order.len());
    while step < cfg.steps {
        if pos + batch > order.len() {
            shuffle(&mut order, &mut rng);
            pos = 0;
        }
        if let Some(lr_end) = cfg.final_learning_rate {
            let x = step as f64 / cfg.steps as f64;
            let c = 0.5 * (1.0 + (core::f64::consts::PI * x).cos());
            model.set_learning_rate(lr_end + (cfg.learning_rate - lr_end) * c);
        }
        let t0 = Instant::now();
        let l = model.train_step(train, &order[pos..pos + batch])?;
        train_s += t0.elapsed().as_secs_f64();
        pos += batch;
        step += 1;
        if !l.is_finite() {
            return Err(Error::config(
                "train.loss",
                l,
                "the training loss is not finite (diverged): lower the learning rate or check the data",
            ));
        }
        sum += f64::from(l);
        count += 1;
        obs.step(step, cfg.steps, l);
        let out_of_time = cfg
            .time_limit_s
            .is_some_and(|t| start.elapsed().as_secs_f64() >= t);
        if step.is_multiple_of(cfg.eval_every) || step == cfg.steps || out_of_time {
            let v = if val_idx.is_empty() {
                f64::NAN
            } else {
                model.loss(val, &val_idx)?
            };
            let train_loss = sum / count.max(1) as f64;
            (sum, count) = (0.0, 0);
            // Without validation data the last weights are kept.
            let improved = match &best {
                _ if v.is_nan() => true,
                None => true,
                Some((b, ..)) => v < b * (1.0 - cfg.min_improvement),
            };
            let better_at_all = match &best {
                Some((b, ..)) if !v.is_nan() => v < *b,
                _ => true,
            };
            if better_at_all {
                best = Some((v, step, train_loss, snapshot(model.varmap())?));
            }
            since_best = if improved { 0 } else { since_best + 1 };
            let point = EvalPoint {
                step,
                train_loss,
                validation_loss: v,
                improved: better_at_all,
                samples_per_s: (step as f64 * batch as f64) / train_s.max(1e-9),
                elapsed_s: start.elapsed().as_secs_f64(),
            };
            history.push(point);
            obs.eval(&point);
            if let Some(dir) = &cfg.checkpoint_dir {
                model.save_checkpoint(dir, &point)?;
            }
            if out_of_time {
                stopped = StopReason::TimeLimit;
                break;
            }
            if cfg.patience > 0 && since_best >= cfg.patience {
                stopped = StopReason::EarlyStopping;
                break;
            }
        }
    }
    let (best_v, best_step, best_train) = match best {
        Some((v, s, t, snap)) => {
            restore(model.varmap(), &snap)?;
            (v, s, t)
        }
        None => (f64::NAN, step, f64::NAN),
    };
    Ok(FitReport {
        steps: step,
        best_step,
        best_validation_loss: best_v,
        best_train_loss: best_train,
        history,
        train_windows: train_idx.len(),
        validation_windows,
        samples_per_s: (step as f64 * batch as f64) / train_s.max(1e-9),
        elapsed_s: start.elapsed().as_secs_f64(),
        stopped,
    })
}
