//! The candle side of the SSMP model (feature `train`): the same network as the runtime
//! (candle-nn `LSTM` with gates `i, f, g, o` + three `Linear` layers), its normalisation, the
//! training loss, one Adam step, and export in exactly the format [`crate::model`] loads.
//!
//! The training pipeline builds on it:
//! - [`data`]: trajectories, windows, the split by trajectory, min-max normalisation, batches.
//! - [`fit`]: the loop (seeded batches, Adam, validation, early stopping, checkpoints).
//! - [`offline`]: [`offline::train_ssmp`], the SSMP model from trajectories to weights.
//! - [`baseline`]: the rolled single-step MLP the paper compares against.
//! - [`eval`]: per-joint ARMSE (eq. 13) of the SSMP runtime, the baseline, and offline + online.
//!
//! Typical use of the pieces here:
//!
//! ```no_run
//! # fn main() -> Result<(), controller::Error> {
//! use controller::model::ModelMeta;
//! use controller::train::Trainer;
//! let mut meta = ModelMeta::new(20, 10, 128, 20);
//! // ... set meta.input_min/max and output_min/max from the training data ...
//! let mut t = Trainer::new(meta, 42, 1e-3)?;
//! # let (cells, future, target) = (
//! #     candle_core::Tensor::zeros((256, 20, 13), candle_core::DType::F32, &candle_core::Device::Cpu)?,
//! #     candle_core::Tensor::zeros((256, 40), candle_core::DType::F32, &candle_core::Device::Cpu)?,
//! #     candle_core::Tensor::zeros((256, 30), candle_core::DType::F32, &candle_core::Device::Cpu)?);
//! // Physical batch: cells (B, h, 13), future inputs (B, 4N), N-step change (B, 3N).
//! let (c, u, y) = (t.norm.cells(&cells)?, t.norm.future(&future)?, t.norm.output(&target)?);
//! let loss = t.step(&c, &u, &y)?;
//! t.save("ssmp.safetensors".as_ref(), "ssmp.json".as_ref())?;
//! # let _ = loss; Ok(()) }
//! ```

pub mod baseline;
pub mod data;
pub mod eval;
pub mod fit;
pub mod offline;

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::rnn::{LSTMConfig, RNN};
use candle_nn::{AdamW, Init, LSTM, Linear, Optimizer, ParamsAdamW, VarBuilder, VarMap};

use crate::error::Error;
use crate::model::meta::ModelMeta;
use crate::model::weights::{SsmpWeights, names};
use crate::model::{CELL_DIM, INPUT_DIM, JOINTS};

/// The SSMP network in candle: `F = LSTM(cells)`, `G = out(relu(fc2(relu(fc1([F, U])))))`.
/// Works on normalised data (see [`Normalizer`]).
#[derive(Clone, Debug)]
pub struct SsmpNet {
    lstm: LSTM,
    fc1: Linear,
    fc2: Linear,
    out: Linear,
}

impl SsmpNet {
    /// Creates (or loads, depending on `vb`) the parameters under the runtime's tensor names.
    /// Initialisation is PyTorch's default: every LSTM parameter `U(+-1/sqrt(j))`, linear
    /// layers candle's default (Kaiming-normal weights, `U(+-1/sqrt(fan_in))` biases).
    ///
    /// # Errors
    /// A candle error (shape mismatch when loading).
    pub fn new(meta: &ModelMeta, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        let (j, n) = (meta.hidden, meta.horizon);
        let a = 1.0 / (j as f64).sqrt();
        let u = Init::Uniform { lo: -a, up: a };
        let cfg = LSTMConfig {
            w_ih_init: u,
            w_hh_init: u,
            b_ih_init: Some(u),
            b_hh_init: Some(u),
            ..LSTMConfig::default()
        };
        let lstm = candle_nn::lstm(CELL_DIM, j, cfg, vb.pp("lstm"))?;
        let g = vb.pp("g");
        let fc1 = candle_nn::linear(j + INPUT_DIM * n, j, g.pp("fc1"))?;
        let fc2 = candle_nn::linear(j, j, g.pp("fc2"))?;
        let out = candle_nn::linear(j, JOINTS * n, g.pp("out"))?;
        Ok(Self {
            lstm,
            fc1,
            fc2,
            out,
        })
    }

    /// The normalised N-step change `(B, 3N)` from normalised cells `(B, h, 13)` (oldest
    /// first, cell `k` = `[X_{t-h+1+k}, U_{t-h+k}]`) and normalised future inputs `(B, 4N)`.
    ///
    /// # Errors
    /// A candle error (wrong shapes).
    pub fn forward(&self, cells: &Tensor, future: &Tensor) -> candle_core::Result<Tensor> {
        let states = self.lstm.seq(cells)?;
        let f = states
            .last()
            .ok_or_else(|| candle_core::Error::Msg("empty history".into()))?
            .h();
        let x = Tensor::cat(&[f, future], 1)?;
        let a1 = self.fc1.forward(&x)?.relu()?;
        let a2 = self.fc2.forward(&a1)?.relu()?;
        self.out.forward(&a2)
    }
}

/// Min-max normalisation of the metadata as tensors (see [`crate::model::meta`]).
#[derive(Clone, Debug)]
pub struct Normalizer {
    in_min: Tensor,
    in_scale: Tensor,
    u_min: Tensor,
    u_scale: Tensor,
    out_min: Tensor,
    out_range: Tensor,
}

impl Normalizer {
    /// From the metadata's ranges.
    ///
    /// # Errors
    /// A candle error.
    pub fn new(meta: &ModelMeta, dev: &Device) -> candle_core::Result<Self> {
        let n = meta.horizon;
        let in_min: Vec<f32> = meta.input_min.to_vec();
        let in_scale: Vec<f32> = (0..CELL_DIM)
            .map(|i| 1.0 / (meta.input_max[i] - meta.input_min[i]))
            .collect();
        let s = CELL_DIM - INPUT_DIM;
        let u_min: Vec<f32> = (0..INPUT_DIM * n)
            .map(|i| in_min[s + i % INPUT_DIM])
            .collect();
        let u_scale: Vec<f32> = (0..INPUT_DIM * n)
            .map(|i| in_scale[s + i % INPUT_DIM])
            .collect();
        let out_range: Vec<f32> = meta
            .output_max
            .iter()
            .zip(&meta.output_min)
            .map(|(hi, lo)| hi - lo)
            .collect();
        Ok(Self {
            in_min: Tensor::from_vec(in_min, (1, 1, CELL_DIM), dev)?,
            in_scale: Tensor::from_vec(in_scale, (1, 1, CELL_DIM), dev)?,
            u_min: Tensor::from_vec(u_min, (1, INPUT_DIM * n), dev)?,
            u_scale: Tensor::from_vec(u_scale, (1, INPUT_DIM * n), dev)?,
            out_min: Tensor::from_vec(meta.output_min.clone(), (1, JOINTS * n), dev)?,
            out_range: Tensor::from_vec(out_range, (1, JOINTS * n), dev)?,
        })
    }

    /// Physical cells `(B, h, 13)` to normalised.
    ///
    /// # Errors
    /// A candle error (wrong shape).
    pub fn cells(&self, raw: &Tensor) -> candle_core::Result<Tensor> {
        raw.broadcast_sub(&self.in_min)?
            .broadcast_mul(&self.in_scale)
    }

    /// Physical future inputs `(B, 4N)` to normalised.
    ///
    /// # Errors
    /// A candle error (wrong shape).
    pub fn future(&self, raw: &Tensor) -> candle_core::Result<Tensor> {
        raw.broadcast_sub(&self.u_min)?.broadcast_mul(&self.u_scale)
    }

    /// Physical N-step change `(B, 3N)` to normalised.
    ///
    /// # Errors
    /// A candle error (wrong shape).
    pub fn output(&self, dq: &Tensor) -> candle_core::Result<Tensor> {
        dq.broadcast_sub(&self.out_min)?
            .broadcast_div(&self.out_range)
    }

    /// Normalised output `(B, 3N)` back to the physical change (rad).
    ///
    /// # Errors
    /// A candle error (wrong shape).
    pub fn denormalize_output(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        z.broadcast_mul(&self.out_range)?
            .broadcast_add(&self.out_min)
    }
}

/// The training loss: mean squared error on the normalised N-step change (the paper's
/// `||X - X_hat||^2`, averaged over batch and outputs so the learning rate does not depend
/// on them).
///
/// # Errors
/// A candle error (shape mismatch).
pub fn loss(pred: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::loss::mse(pred, target)
}

/// Parameters, network, normalisation and an Adam optimiser (AdamW with zero decay).
pub struct Trainer {
    /// The parameters, named as in [`crate::model::weights::names`].
    pub varmap: VarMap,
    /// The network over `varmap`.
    pub net: SsmpNet,
    /// Normalisation of the metadata.
    pub norm: Normalizer,
    /// Dimensions, normalisation, provenance; written next to the weights.
    pub meta: ModelMeta,
    opt: AdamW,
    steps: u64,
}

impl core::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Trainer")
            .field("meta", &self.meta)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// Fresh parameters from `seed` and Adam at `lr` (paper: 1e-3). The initial values are
    /// [`SsmpWeights::random`] (PyTorch's default distributions from this crate's seeded
    /// generator: candle's CPU generator cannot be seeded), so a seed always gives the same
    /// model.
    ///
    /// # Errors
    /// Invalid metadata or a candle error.
    pub fn new(mut meta: ModelMeta, seed: u64, lr: f64) -> Result<Self, Error> {
        meta.validate()
            .map_err(|m| Error::config("meta", m, "invalid model metadata"))?;
        meta.provenance.tool = Some(format!("controller::train {}", env!("CARGO_PKG_VERSION")));
        Self::from_weights(&SsmpWeights::random(meta, seed), lr)
    }

    /// Continues from existing weights (e.g. loaded with [`SsmpWeights::load`]).
    ///
    /// # Errors
    /// Invalid metadata or a candle error.
    pub fn from_weights(w: &SsmpWeights, lr: f64) -> Result<Self, Error> {
        w.meta
            .validate()
            .map_err(|m| Error::config("meta", m, "invalid model metadata"))?;
        let mut meta = w.meta.clone();
        meta.gate_order = "ifgo".to_owned();
        let dev = Device::Cpu;
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let net = SsmpNet::new(&meta, vb)?;
        for (name, shape) in SsmpWeights::shapes(&meta) {
            let data = w
                .tensor(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}")))?;
            varmap.set_one(name, Tensor::from_slice(data, shape.as_slice(), &dev)?)?;
        }
        let norm = Normalizer::new(&meta, &dev)?;
        let opt = AdamW::new(
            varmap.all_vars(),
            ParamsAdamW {
                lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )?;
        let steps = meta.provenance.steps.unwrap_or(0);
        Ok(Self {
            varmap,
            net,
            norm,
            meta,
            opt,
            steps,
        })
    }

    /// One Adam step on a normalised batch; returns the loss before the step.
    ///
    /// # Errors
    /// A candle error (shapes).
    pub fn step(&mut self, cells: &Tensor, future: &Tensor, target: &Tensor) -> Result<f32, Error> {
        let l = loss(&self.net.forward(cells, future)?, target)?;
        self.opt.backward_step(&l)?;
        self.steps += 1;
        Ok(l.to_scalar::<f32>()?)
    }

    /// The loss on a normalised batch without a step.
    ///
    /// # Errors
    /// A candle error (shapes).
    pub fn evaluate(&self, cells: &Tensor, future: &Tensor, target: &Tensor) -> Result<f32, Error> {
        Ok(loss(&self.net.forward(cells, future)?, target)?.to_scalar::<f32>()?)
    }

    /// Changes the Adam learning rate (for a schedule); the moments are kept.
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.opt.set_learning_rate(lr);
    }

    /// Adam steps taken.
    #[must_use]
    pub const fn steps(&self) -> u64 {
        self.steps
    }

    /// The parameters as runtime weights (what [`crate::model::Ssmp::new`] packs).
    ///
    /// # Errors
    /// A missing parameter or a candle error.
    pub fn export(&self) -> Result<SsmpWeights, Error> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap poisoned".into()))?;
        let get = |name: &str| -> Result<Vec<f32>, Error> {
            let v = data
                .get(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no parameter {name}")))?;
            Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?)
        };
        let mut meta = self.meta.clone();
        meta.provenance.steps = Some(self.steps);
        Ok(SsmpWeights {
            lstm_w_ih: get(names::LSTM_W_IH)?,
            lstm_w_hh: get(names::LSTM_W_HH)?,
            lstm_b_ih: get(names::LSTM_B_IH)?,
            lstm_b_hh: get(names::LSTM_B_HH)?,
            g1_w: get(names::G1_W)?,
            g1_b: get(names::G1_B)?,
            g2_w: get(names::G2_W)?,
            g2_b: get(names::G2_B)?,
            g3_w: get(names::G3_W)?,
            g3_b: get(names::G3_B)?,
            meta,
        })
    }

    /// Writes the parameters with candle's own safetensors writer (so the file is also a
    /// candle `VarMap` checkpoint) and the metadata as JSON. The runtime loads the pair with
    /// [`SsmpWeights::load`].
    ///
    /// # Errors
    /// [`Error::Io`] or a candle error.
    pub fn save(&self, weights_path: &Path, meta_path: &Path) -> Result<(), Error> {
        self.varmap.save(weights_path)?;
        let mut meta = self.meta.clone();
        meta.provenance.steps = Some(self.steps);
        let json = serde_json::to_string_pretty(&meta).map_err(|e| Error::Model {
            path: meta_path.to_path_buf(),
            message: e.to_string(),
        })?;
        std::fs::write(meta_path, json).map_err(|source| Error::Io {
            path: meta_path.to_path_buf(),
            source,
        })
    }
}
