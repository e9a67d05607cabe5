//! The online residual model H (paper eq. 5 and 6): an MLP `13h + 4N -> hid -> hid -> 3N` with
//! ReLU, trained during the task by mini-batch SGD on the offline model's residual.
//!
//! This module owns H's sample ring, its initialisation and its training; the network itself
//! is an [`Mlp`] with [`HistoryWeights::Trained`] ([`OnlineModel::mlp`]), the same packed
//! layout, history term, forward pass and VJP that G uses. Training updates the `out x in`
//! parameters in place and refreshes the MLP's `in x out` copies once per tick.
//!
//! # Data
//! Input (`inp` floats): `[u_norm (4N, padded to up), history cells (13h, padded)]`, the same
//! normalised numbers G and the LSTM see. Target: the residual in G's normalised output units,
//! `(actual change - offline prediction) / (output max - output min)`, so `G + H` is the
//! corrected normalised prediction. Samples live in a ring of `buffer_len`.
//!
//! # Training
//! Each call to [`OnlineModel::train`] runs `loops_per_tick` SGD steps on
//! `L = (1/B) sum_b ||H(x_b) - r_b||^2` with `W -= eta_w dL/dW`, `b -= eta_b dL/db`, once the
//! ring holds at least `batch` samples. Activations are feature-major (`features x B`, `B`
//! padded to 16 with masked columns) so every product is one [`kernels::gemm`].
//!
//! With [`BatchSelection::Latest`] the batch is the same for all loops of a tick, and the
//! first layer (`hid x 320` at `h = 20, N = 10`, two thirds of the arithmetic) does not have to
//! be multiplied again in every loop: with `Z1 = W1 X + b1` and `W1' = W1 - eta D1^T X`,
//! `Z1' = Z1 - eta D1 (X^T X)`, where the Gram matrix `X^T X` is `B x B`. The loops update `Z1`
//! through it and the accumulated `sum D1` is applied to `W1` once at the end: exact algebra,
//! 7.7 instead of 18 MFLOP per tick at the paper's sizes. [`BatchSelection::Random`] redraws
//! the batch every loop and takes the direct route. Two savings on the first layer (which is
//! 12 of its 18 MFLOP), exact up to rounding order, are built and tested but off by default
//! ([`OnlineModel::set_dense_reference`]`(false)`, `nmpc-bench --sparse-w1 on`): they change
//! the order of the sums, and the closed loop amplifies rounding: the demo task's boom
//! oscillation while held went from 0.179 to 0.202 deg (AVX-512) and from 0.156 to 0.213 deg
//! (AVX2), over the 0.2 deg the control issue allows, for 3 % of the online phase. With them
//! off every kernel variant computes what it did before them, bit for bit (the AVX2 transpose
//! below moves data only). The savings: the forward product skips the zero padding of the
//! input (300 of 320 columns at h = 20, N = 10), and the update
//! `W1 -= eta D1 X^T` skips the zeros of `D1` (`D1 = 0` wherever `Z1 <= 0`): one
//! [`kernels::spmv_scaled`] per row of `W1` over the samples where that unit was active. The
//! sparse update streams each active sample's input row once per unit, one FMA per load,
//! where the dense product reuses every load over a register tile of `W1` rows (4 x 4 vectors
//! with AVX-512), so it only pays where the tile is narrow. Measured with `nmpc-bench
//! --baseline` (the dense route beside, interleaved, same inputs) on an AMD EPYC (Zen 5,
//! family 26) shared with other builds, online phase at h20 j128 N10: AVX2 0.160 against
//! 0.165 ms (1.03x; h10 j64 N5 1.06x), AVX-512 with the sparse update 0.118 against 0.112 ms
//! (0.95x), hence dense there. Both routes are tested against each other on every variant.
//! Against the build before these changes (commit 9f69aad, whose AVX2 transpose was scalar),
//! same machine, alternating runs: online phase AVX2 0.158 against 0.182 to 0.187 ms at h20
//! j128 N10 and 0.098 against 0.120 to 0.125 ms at h10 j64 N5; AVX-512 1.01x and 1.04x.
//!
//! Not done (an idea, not measured): a Gram route for random batches. The draws do not depend
//! on the weights, so all batches of a tick could be drawn first and every `Z1_k` computed from
//! one product `W1_0 [X_0 .. X_9]` plus Gram corrections `X_l^T X_k`; that does not cut the
//! FLOPs (the forward and the update stay `hid x inp x 160`), it only widens the products.
//!
//! # Why random batches from a long ring (measured)
//! With the shipped model (h 20, N 10, j 128) on the held-out 1.5 t trajectories of `gateway
//! eval`, G's error under load is not an offset: a constant correction fitted in hindsight on
//! the whole trajectory lowers the ARMSE by 0 to 2 % (arm mean signed error at step N
//! +2.5e-3 rad against an RMS of 6.4e-3 at medium gear); it depends on the motion (direction
//! and size of the openings). Adding the residual of tick `t - N` to G is 9 to 59 % worse than
//! G, the mean of the newest 16 residuals 4 to 29 % worse: recent residuals do not predict
//! the next horizon. [`BatchSelection::Latest`] fits H to exactly those 16 samples and was 1
//! to 18 % worse than offline; [`BatchSelection::Random`] from a 1024-sample ring (20 s) makes
//! H learn the input dependence over many motions instead.
//!
//! # Safety net
//! After training, every weight must be finite and below `1e6` in magnitude; otherwise the
//! model is reset to its initial weights (the NMPC falls back to the offline model) and the
//! status says [`TrainOutcome::Diverged`].
#![allow(clippy::too_many_arguments)]

use crate::align::{AlignedBuf, pad16};
use crate::config::{BatchSelection, OnlineConfig};
use crate::kernels::{self, ActiveSet, Isa, Lhs};
use crate::mlp::{HistoryWeights, LayersMut, Mlp, MlpShape, MlpTape};
use crate::rng::SplitMix64;

/// A weight beyond this magnitude means SGD diverged.
const WEIGHT_LIMIT: f32 = 1e6;

/// What one [`OnlineModel::train`] call did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrainOutcome {
    /// Online learning is disabled.
    Disabled,
    /// Fewer than `batch` samples so far.
    Waiting,
    /// `loops` SGD steps taken.
    Trained,
    /// The weights blew up; the model was reset to its initial weights.
    Diverged,
}

/// Status of one training call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainStatus {
    /// What happened.
    pub outcome: TrainOutcome,
    /// SGD steps taken.
    pub loops: u32,
    /// Batch loss before the first step (normalised units squared, summed over outputs).
    pub loss_first: f32,
    /// Batch loss before the last step.
    pub loss_last: f32,
    /// Samples in the ring.
    pub samples: usize,
}

/// The online MLP, its sample ring and its training scratch.
#[derive(Clone, Debug)]
pub struct OnlineModel {
    isa: Isa,
    up: usize,
    inp: usize,
    hidp: usize,
    n_out: usize,
    op: usize,
    lr_w: f32,
    lr_b: f32,
    loops: u32,
    batch: usize,
    bp: usize,
    selection: BatchSelection,
    enabled: bool,
    init_scale: f32,
    seed: u64,
    rng: SplitMix64,
    mlp: Mlp,
    cap: usize,
    ring_x: AlignedBuf,
    ring_t: AlignedBuf,
    head: usize,
    count: usize,
    slots: Vec<usize>,
    xs: AlignedBuf,
    xt: AlignedBuf,
    ts: AlignedBuf,
    tt: AlignedBuf,
    mask: AlignedBuf,
    gram: AlignedBuf,
    z1t: AlignedBuf,
    a1t: AlignedBuf,
    a1s: AlignedBuf,
    z2t: AlignedBuf,
    a2t: AlignedBuf,
    a2s: AlignedBuf,
    z3t: AlignedBuf,
    d3t: AlignedBuf,
    d2t: AlignedBuf,
    d1t: AlignedBuf,
    d1sum: AlignedBuf,
    rowsum: AlignedBuf,
    /// The samples of one row of `Z1` with a positive pre-activation (those whose `D1` entry
    /// can be non-zero) and `D1` at them: the sparse `W1` update.
    active: ActiveSet,
    active_d: AlignedBuf,
    /// Random batches take the dense route of before issue 15 (see
    /// [`OnlineModel::set_dense_reference`]).
    dense_reference: bool,
    /// Random batches update `W1` by [`OnlineModel::sparse_w1_update`] (else one dense
    /// product): on by default except with AVX-512 (see module docs).
    sparse_update: bool,
}

/// Each row `i < rows` of `z` (stride `ld`, `n` columns) set to `b[i]`.
fn broadcast_rows(z: &mut [f32], b: &[f32], rows: usize, ld: usize) {
    for (row, &bi) in z.chunks_exact_mut(ld).zip(b).take(rows) {
        row.fill(bi);
    }
}

impl OnlineModel {
    /// A model for `n_u = 4N` future inputs, `n_hist = 13h` history features and `n_out = 3N`
    /// outputs, initialised from `cfg.seed`. Memory: the weights, a ring of `buffer_len`
    /// samples (`(inp + op)` floats each) and about `(inp + 6 hid + 3 op + B) * B` floats of
    /// training scratch, all allocated here.
    #[must_use]
    pub fn new(n_u: usize, n_hist: usize, n_out: usize, cfg: &OnlineConfig, isa: Isa) -> Self {
        let shape = MlpShape {
            n_u,
            n_hist,
            hidden: cfg.hidden,
            n_out,
        };
        let mlp = Mlp::zeros(shape, HistoryWeights::Trained, isa);
        // A packed input [u, history] is one row of W1.
        let (up, inp) = (mlp.u_len(), mlp.w1_stride());
        let (hidp, op) = (mlp.hidden_len(), mlp.output_len());
        let bp = pad16(cfg.batch);
        let cap = cfg.buffer_len;
        let z = AlignedBuf::zeros;
        let mut m = Self {
            isa,
            up,
            inp,
            hidp,
            n_out,
            op,
            lr_w: cfg.learning_rate,
            lr_b: cfg.bias_rate(),
            loops: cfg.loops_per_tick,
            batch: cfg.batch,
            bp,
            selection: cfg.batch_selection,
            enabled: cfg.enabled,
            init_scale: cfg.init_scale,
            seed: cfg.seed,
            rng: SplitMix64::new(cfg.seed),
            mlp,
            cap,
            ring_x: z(cap * inp),
            ring_t: z(cap * op),
            head: 0,
            count: 0,
            slots: vec![0; cfg.batch],
            xs: z(bp * inp),
            xt: z(inp * bp),
            ts: z(bp * op),
            tt: z(op * bp),
            mask: {
                // 1 on the real (output, sample) entries of an op x bp matrix, 0 on padding.
                let mut m = z(op * bp);
                for o in 0..n_out {
                    m[o * bp..o * bp + cfg.batch].fill(1.0);
                }
                m
            },
            gram: z(bp * bp),
            z1t: z(hidp * bp),
            a1t: z(hidp * bp),
            a1s: z(bp * hidp),
            z2t: z(hidp * bp),
            a2t: z(hidp * bp),
            a2s: z(bp * hidp),
            z3t: z(op * bp),
            d3t: z(op * bp),
            d2t: z(hidp * bp),
            d1t: z(hidp * bp),
            d1sum: z(hidp * bp),
            rowsum: z(hidp.max(op)),
            active: ActiveSet::new(bp),
            active_d: z(bp),
            // The dense route whole (padding included) by default: see the module docs.
            dense_reference: true,
            sparse_update: !matches!(isa.kind(), kernels::IsaKind::Avx512),
        };
        m.reset();
        m
    }

    /// Input length `inp` (padded).
    #[must_use]
    pub const fn input_len(&self) -> usize {
        self.inp
    }

    /// Offset of the history part in an input vector (`up`).
    #[must_use]
    pub const fn history_offset(&self) -> usize {
        self.up
    }

    /// Padded output length.
    #[must_use]
    pub const fn output_len(&self) -> usize {
        self.op
    }

    /// Padded hidden width.
    #[must_use]
    pub const fn hidden_len(&self) -> usize {
        self.hidp
    }

    /// The network: [`Mlp::history_term`] on the history part of an input (`inp - up`
    /// floats), then [`Mlp::forward`] and [`Mlp::vjp`] on the future-input part (`up`).
    #[must_use]
    pub const fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// Samples in the ring.
    #[must_use]
    pub const fn samples(&self) -> usize {
        self.count
    }

    /// The stored sample `age` ticks old (0 = newest): `(input, target)`, `inp` and `op`
    /// floats.
    #[must_use]
    pub fn sample(&self, age: usize) -> Option<(&[f32], &[f32])> {
        (age < self.count).then(|| {
            let s = (self.head + self.cap - 1 - age) % self.cap;
            (
                &self.ring_x[s * self.inp..(s + 1) * self.inp],
                &self.ring_t[s * self.op..(s + 1) * self.op],
            )
        })
    }

    /// With `on`, random batches take the dense route this crate used before issue 15: the
    /// first layer over the whole padded input and `W1 -= eta_w D1 X^T` as one dense product.
    /// The same arithmetic up to rounding order as the default (padding skipped, sparse `W1`
    /// update); kept as the baseline of `nmpc-bench --online dense` and of the equivalence
    /// test. On by default (see module docs).
    #[doc(hidden)]
    pub fn set_dense_reference(&mut self, on: bool) {
        self.dense_reference = on;
    }

    /// Whether random batches update `W1` sparsely ([`kernels::spmv_scaled`] over the active
    /// samples of each row) rather than by one dense product; the default depends on the
    /// kernel variant (module docs). For tests and benchmarks.
    #[doc(hidden)]
    pub fn set_sparse_w1_update(&mut self, on: bool) {
        self.sparse_update = on;
    }

    /// Whether online learning is enabled.
    #[must_use]
    pub const fn enabled(&self) -> bool {
        self.enabled
    }

    /// Back to the initial weights (same seed, same weights) and an empty ring: the start of a
    /// task. Hidden layers use PyTorch's default `U(+-1/sqrt(fan_in))`, the output layer that
    /// times `init_scale`; biases are zero, padding stays zero.
    pub fn reset(&mut self) {
        let mut rng = SplitMix64::new(self.seed);
        self.rng = SplitMix64::new(self.seed ^ 0x5EED_0000_0000_0001);
        let (inp, hidp, up) = (self.inp, self.hidp, self.up);
        let MlpShape {
            n_u,
            n_hist,
            hidden: hid,
            n_out,
        } = self.mlp.shape();
        let LayersMut {
            w1,
            b1,
            w2,
            b2,
            w3,
            b3,
        } = self.mlp.layers_mut();
        w1.fill(0.0);
        w2.fill(0.0);
        w3.fill(0.0);
        let a1 = 1.0 / ((n_u + n_hist) as f32).sqrt();
        for o in 0..hid {
            let row = &mut w1[o * inp..(o + 1) * inp];
            for v in &mut row[..n_u] {
                *v = rng.symmetric(a1);
            }
            for v in &mut row[up..up + n_hist] {
                *v = rng.symmetric(a1);
            }
        }
        let a2 = 1.0 / (hid as f32).sqrt();
        for o in 0..hid {
            for v in &mut w2[o * hidp..o * hidp + hid] {
                *v = rng.symmetric(a2);
            }
        }
        let a3 = self.init_scale * a2;
        for o in 0..n_out {
            for v in &mut w3[o * hidp..o * hidp + hid] {
                *v = rng.symmetric(a3);
            }
        }
        b1.fill(0.0);
        b2.fill(0.0);
        b3.fill(0.0);
        self.head = 0;
        self.count = 0;
        self.mlp.refresh_transposed();
    }

    /// Scratch for [`Mlp::forward`] / [`Mlp::vjp`] of [`Self::mlp`].
    #[must_use]
    pub fn tape(&self) -> MlpTape {
        MlpTape::new(&self.mlp)
    }

    /// Stores one training sample: `x` (`inp`, see module docs; its padding entries are
    /// stored as zero) and the normalised residual `target` (`3N`). The oldest sample is
    /// overwritten when the ring is full.
    pub fn push_sample(&mut self, x: &[f32], target: &[f32]) {
        let (inp, op) = (self.inp, self.op);
        let s = self.head;
        let row = &mut self.ring_x[s * inp..(s + 1) * inp];
        row.copy_from_slice(&x[..inp]);
        // The padding stays zero whatever the caller left there: the first layer skips it.
        let MlpShape { n_u, n_hist, .. } = self.mlp.shape();
        row[n_u..self.up].fill(0.0);
        row[self.up + n_hist..].fill(0.0);
        let t = &mut self.ring_t[s * op..(s + 1) * op];
        t[..self.n_out].copy_from_slice(&target[..self.n_out]);
        self.head = (s + 1) % self.cap;
        self.count = (self.count + 1).min(self.cap);
    }

    /// Ring slots of the next batch.
    fn draw_batch(&mut self) {
        let newest = self.head + self.cap - 1;
        for b in 0..self.batch {
            let age = match self.selection {
                BatchSelection::Latest => b,
                BatchSelection::Random => self.rng.below(self.count),
            };
            self.slots[b] = (newest - age) % self.cap;
        }
    }

    /// Gathers the drawn samples into `xs` (sample-major), `xt` (feature-major) and `tt`.
    fn gather(&mut self) {
        let (inp, op, bp) = (self.inp, self.op, self.bp);
        for (b, &s) in self.slots.iter().enumerate() {
            self.xs[b * inp..(b + 1) * inp].copy_from_slice(&self.ring_x[s * inp..(s + 1) * inp]);
            self.ts[b * op..(b + 1) * op].copy_from_slice(&self.ring_t[s * op..(s + 1) * op]);
        }
        // Rows past `batch` stay zero: padding samples.
        kernels::transpose(self.isa, &self.xs, inp, bp, inp, &mut self.xt, bp);
        kernels::transpose(self.isa, &self.ts, op, bp, op, &mut self.tt, bp);
    }

    /// One forward and backward pass of the batch from `z1t`; applies the updates of layers 2
    /// and 3 and the biases, leaves `d1t` for the caller. Returns the batch loss.
    fn step_upper(&mut self) -> f32 {
        let (isa, hidp, op, bp, nb) = (self.isa, self.hidp, self.op, self.bp, self.batch);
        let LayersMut {
            b1, w2, b2, w3, b3, ..
        } = self.mlp.layers_mut();
        self.a1t.copy_from_slice(&self.z1t);
        kernels::relu(isa, &mut self.a1t);
        broadcast_rows(&mut self.z2t, b2, hidp, bp);
        kernels::gemm(
            isa,
            hidp,
            bp,
            hidp,
            1.0,
            Lhs::rows(w2, hidp),
            &self.a1t,
            bp,
            &mut self.z2t,
            bp,
        );
        self.a2t.copy_from_slice(&self.z2t);
        kernels::relu(isa, &mut self.a2t);
        broadcast_rows(&mut self.z3t, b3, op, bp);
        kernels::gemm(
            isa,
            op,
            bp,
            hidp,
            1.0,
            Lhs::rows(w3, hidp),
            &self.a2t,
            bp,
            &mut self.z3t,
            bp,
        );
        // dL/dZ3 = (2/B)(Z3 - T) on the real samples, zero on the padding.
        let scale = 2.0 / nb as f32;
        let loss =
            kernels::masked_error(isa, &self.z3t, &self.tt, &self.mask, scale, &mut self.d3t)
                / nb as f32;
        // Backward through the current W3 and W2, before they change.
        self.d2t.fill(0.0);
        kernels::gemm(
            isa,
            hidp,
            bp,
            op,
            1.0,
            Lhs::transposed(w3, hidp),
            &self.d3t,
            bp,
            &mut self.d2t,
            bp,
        );
        kernels::relu_mask(isa, &mut self.d2t, &self.z2t);
        self.d1t.fill(0.0);
        kernels::gemm(
            isa,
            hidp,
            bp,
            hidp,
            1.0,
            Lhs::transposed(w2, hidp),
            &self.d2t,
            bp,
            &mut self.d1t,
            bp,
        );
        kernels::relu_mask(isa, &mut self.d1t, &self.z1t);
        // Updates of layers 3 and 2: W -= eta_w D A^T, b -= eta_b D 1.
        kernels::transpose(isa, &self.a2t, bp, hidp, bp, &mut self.a2s, hidp);
        kernels::transpose(isa, &self.a1t, bp, hidp, bp, &mut self.a1s, hidp);
        kernels::gemm(
            isa,
            op,
            hidp,
            bp,
            -self.lr_w,
            Lhs::rows(&self.d3t, bp),
            &self.a2s,
            hidp,
            w3,
            hidp,
        );
        kernels::gemm(
            isa,
            hidp,
            hidp,
            bp,
            -self.lr_w,
            Lhs::rows(&self.d2t, bp),
            &self.a1s,
            hidp,
            w2,
            hidp,
        );
        kernels::row_sums(isa, &self.d3t, bp, bp, &mut self.rowsum[..op]);
        for (b, &g) in b3.iter_mut().zip(self.rowsum.iter()) {
            *b -= self.lr_b * g;
        }
        kernels::row_sums(isa, &self.d2t, bp, bp, &mut self.rowsum[..hidp]);
        for (b, &g) in b2.iter_mut().zip(self.rowsum.iter()) {
            *b -= self.lr_b * g;
        }
        kernels::row_sums(isa, &self.d1t, bp, bp, &mut self.rowsum[..hidp]);
        for (b, &g) in b1.iter_mut().zip(self.rowsum.iter()) {
            *b -= self.lr_b * g;
        }
        loss
    }

    /// `Z1 = W1 X + b1` for the gathered batch, over the real input features only: the
    /// padding columns of `W1` and rows of `X` are zero, so two products (future inputs,
    /// history) skip them.
    fn first_layer(&mut self) {
        let (hidp, bp, inp, up) = (self.hidp, self.bp, self.inp, self.up);
        let MlpShape { n_u, n_hist, .. } = self.mlp.shape();
        let [w1, b1, ..] = self.mlp.parameters();
        broadcast_rows(&mut self.z1t, b1, hidp, bp);
        if self.dense_reference {
            kernels::gemm(
                self.isa,
                hidp,
                bp,
                inp,
                1.0,
                Lhs::rows(w1, inp),
                &self.xt,
                bp,
                &mut self.z1t,
                bp,
            );
            return;
        }
        for (col, len) in [(0, n_u), (up, n_hist)] {
            kernels::gemm(
                self.isa,
                hidp,
                bp,
                len,
                1.0,
                Lhs::rows(&w1[col..], inp),
                &self.xt[col * bp..],
                bp,
                &mut self.z1t,
                bp,
            );
        }
    }

    /// `W1 -= eta_w D1 X^T` for the gathered batch, row by row over the samples whose entry of
    /// `D1` can be non-zero: `D1 = relu'(Z1) * (W2^T D2)` is zero wherever `Z1 <= 0`, and skipping exact zeros changes nothing but the rounding order.
    /// Each row is one [`kernels::spmv_scaled`] over the rows of `X` (sample-major).
    fn sparse_w1_update(&mut self) {
        let (isa, bp, inp, nb) = (self.isa, self.bp, self.inp, self.batch);
        let hid = self.mlp.shape().hidden;
        let w1 = self.mlp.layers_mut().w1;
        for u in 0..hid {
            let row = u * bp;
            kernels::relu_compact(isa, &self.z1t[row..row + nb], &mut self.active);
            let n = self.active.len();
            if n == 0 {
                continue;
            }
            self.active
                .gather(&self.d1t[row..row + nb], &mut self.active_d);
            kernels::spmv_scaled(
                isa,
                &self.active,
                &self.active_d,
                &self.xs,
                inp,
                inp,
                -self.lr_w,
                &mut w1[u * inp..(u + 1) * inp],
            );
        }
    }

    /// `loops_per_tick` SGD steps (see module docs). Allocation-free.
    pub fn train(&mut self) -> TrainStatus {
        let mut status = TrainStatus {
            outcome: TrainOutcome::Trained,
            loops: 0,
            loss_first: f32::NAN,
            loss_last: f32::NAN,
            samples: self.count,
        };
        if !self.enabled {
            status.outcome = TrainOutcome::Disabled;
            return status;
        }
        if self.count < self.batch || self.loops == 0 {
            status.outcome = TrainOutcome::Waiting;
            return status;
        }
        let (isa, hidp, bp, inp) = (self.isa, self.hidp, self.bp, self.inp);
        match self.selection {
            BatchSelection::Latest => {
                self.draw_batch();
                self.gather();
                self.gram.fill(0.0);
                kernels::gemm(
                    isa,
                    bp,
                    bp,
                    inp,
                    1.0,
                    Lhs::rows(&self.xs, inp),
                    &self.xt,
                    bp,
                    &mut self.gram,
                    bp,
                );
                self.first_layer();
                self.d1sum.fill(0.0);
                for l in 0..self.loops {
                    let loss = self.step_upper();
                    if l == 0 {
                        status.loss_first = loss;
                    }
                    status.loss_last = loss;
                    // Z1 follows W1 through the Gram matrix; the bias step moves every column.
                    for (s, &d) in self.d1sum.iter_mut().zip(self.d1t.iter()) {
                        *s += d;
                    }
                    kernels::gemm(
                        isa,
                        hidp,
                        bp,
                        bp,
                        -self.lr_w,
                        Lhs::rows(&self.d1t, bp),
                        &self.gram,
                        bp,
                        &mut self.z1t,
                        bp,
                    );
                    for (row, &g) in self.z1t.chunks_exact_mut(bp).zip(self.rowsum.iter()) {
                        for z in row {
                            *z -= self.lr_b * g;
                        }
                    }
                }
                kernels::gemm(
                    isa,
                    hidp,
                    inp,
                    bp,
                    -self.lr_w,
                    Lhs::rows(&self.d1sum, bp),
                    &self.xs,
                    inp,
                    self.mlp.layers_mut().w1,
                    inp,
                );
            }
            BatchSelection::Random => {
                for l in 0..self.loops {
                    self.draw_batch();
                    self.gather();
                    self.first_layer();
                    let loss = self.step_upper();
                    if l == 0 {
                        status.loss_first = loss;
                    }
                    status.loss_last = loss;
                    if self.dense_reference || !self.sparse_update {
                        kernels::gemm(
                            isa,
                            hidp,
                            inp,
                            bp,
                            -self.lr_w,
                            Lhs::rows(&self.d1t, bp),
                            &self.xs,
                            inp,
                            self.mlp.layers_mut().w1,
                            inp,
                        );
                    } else {
                        self.sparse_w1_update();
                    }
                }
            }
        }
        status.loops = self.loops;
        self.mlp.refresh_transposed();
        if !self.weights_healthy() {
            self.reset();
            status.outcome = TrainOutcome::Diverged;
            status.samples = 0;
        }
        status
    }

    /// Every weight and bias finite and within [`WEIGHT_LIMIT`].
    fn weights_healthy(&self) -> bool {
        self.mlp
            .parameters()
            .iter()
            .all(|w| w.iter().fold(true, |ok, &x| ok & (x.abs() <= WEIGHT_LIMIT)))
    }

    /// Forward pass on a full input `x` (`inp`): history term plus [`Mlp::forward`]. For tests
    /// and diagnostics (allocates nothing but needs a tape and an `hidp` buffer).
    pub fn predict(&self, x: &[f32], ch: &mut [f32], tape: &mut MlpTape) {
        self.mlp.history_term(&x[self.up..], ch);
        self.mlp.forward(ch, &x[..self.up], tape);
    }

    /// Read access to the parameters `(w1, b1, w2, b2, w3, b3)` in padded row-major layout.
    #[must_use]
    pub fn parameters(&self) -> [&[f32]; 6] {
        self.mlp.parameters()
    }

    /// `(inp, hidp, op)`: row strides of the parameters.
    #[must_use]
    pub const fn strides(&self) -> (usize, usize, usize) {
        (self.inp, self.hidp, self.op)
    }
}

#[cfg(test)]
mod tests;
