//! The SSMP runtime: LSTM feature `F` over the history, MLP `G` on `[F, U_t..U_t+N-1]`, and
//! the vector-Jacobian product of `G` with respect to the future inputs.
//!
//! Layout (all buffers [`AlignedBuf`], dimensions padded to multiples of 16 with zeros, which
//! leaves every result unchanged: padded LSTM units stay at `c = h = 0`, padded ReLU units are
//! inactive, padded outputs are 0):
//!
//! - `wih_t` (`16 x 4jp`), `whh_t` (`jp x 4jp`): transposed LSTM weights, so a gate vector is a
//!   broadcast-FMA stream over contiguous rows ([`kernels::gemm`] with `m = 1`).
//! - G's first layer is split into the part on `F` (`g1f_t`, applied once per tick by
//!   [`Ssmp::history_term`]) and the part on `U` (`g1u_t` forward, `g1u` backward).
//! - Layers 2 and 3 are kept in both layouts, `*_t` (`in x out`) for the forward pass and
//!   `out x in` for the backward pass, so both directions touch only the rows of active ReLU
//!   units ([`kernels::spmv`]).
//!
//! Memory for `h = 20, j = 128, N = 10`: about 0.66 MB of packed weights.

use super::weights::SsmpWeights;
use super::{CELL_DIM, CELL_PAD, INPUT_DIM, JOINTS};
use crate::align::{AlignedBuf, pad16};
use crate::kernels::{self, ActiveSet, Isa, Lhs};

/// The packed offline model. Immutable after construction; all scratch lives in
/// [`SsmpWorkspace`] / [`GTape`].
#[derive(Clone, Debug)]
pub struct Ssmp {
    isa: Isa,
    /// History length `h`.
    pub history_len: usize,
    /// Horizon `N`.
    pub horizon: usize,
    /// Hidden units `j`.
    pub hidden: usize,
    /// `j` padded.
    pub jp: usize,
    /// `4N` padded.
    pub up: usize,
    /// `3N` padded.
    pub op: usize,
    in_min: [f32; CELL_DIM],
    in_scale: [f32; CELL_DIM],
    out_min: AlignedBuf,
    out_range: AlignedBuf,
    wih_t: AlignedBuf,
    b_lstm: AlignedBuf,
    whh_t: AlignedBuf,
    g1f_t: AlignedBuf,
    g1u_t: AlignedBuf,
    g1u: AlignedBuf,
    g1b: AlignedBuf,
    g2_t: AlignedBuf,
    g2: AlignedBuf,
    g2b: AlignedBuf,
    g3_t: AlignedBuf,
    g3: AlignedBuf,
    g3b: AlignedBuf,
}

/// Scratch of one forward pass of `G`, kept for the backward pass.
#[derive(Clone, Debug)]
pub struct GTape {
    z1: AlignedBuf,
    a1: ActiveSet,
    z2: AlignedBuf,
    a2: ActiveSet,
    ga: AlignedBuf,
    gb: AlignedBuf,
    bval: AlignedBuf,
    /// Normalised output (`op`, the first `3N` meaningful).
    pub out: AlignedBuf,
}

impl GTape {
    /// Scratch for `model`: `7 jp` floats, `2 jp` indices and `op` floats.
    #[must_use]
    pub fn new(model: &Ssmp) -> Self {
        let jp = model.jp;
        Self {
            z1: AlignedBuf::zeros(jp),
            a1: ActiveSet::new(jp),
            z2: AlignedBuf::zeros(jp),
            a2: ActiveSet::new(jp),
            ga: AlignedBuf::zeros(jp),
            gb: AlignedBuf::zeros(jp),
            bval: AlignedBuf::zeros(jp),
            out: AlignedBuf::zeros(model.op),
        }
    }
}

/// Scratch for a full prediction from raw history ([`Ssmp::predict`]): the projected cells
/// (`h x 4jp`), LSTM state, `F`, G's history term, normalised future inputs and a tape.
#[derive(Clone, Debug)]
pub struct SsmpWorkspace {
    /// Projected cell inputs, `h x 4jp`.
    pub proj: AlignedBuf,
    /// LSTM gate pre-activations, `4jp`.
    pub gates: AlignedBuf,
    /// LSTM cell state, `jp`.
    pub c: AlignedBuf,
    /// LSTM hidden state; after [`Ssmp::features`], the feature `F` (`jp`).
    pub h: AlignedBuf,
    /// G's first-layer term on `F` (plus bias), `jp`.
    pub cg: AlignedBuf,
    /// Normalised future inputs, `up`.
    pub u_norm: AlignedBuf,
    /// One normalised cell, 16.
    pub cell: [f32; CELL_PAD],
    /// Tape of the last G forward pass.
    pub tape: GTape,
}

impl SsmpWorkspace {
    /// Scratch for `model`.
    #[must_use]
    pub fn new(model: &Ssmp) -> Self {
        let g = 4 * model.jp;
        Self {
            proj: AlignedBuf::zeros(model.history_len * g),
            gates: AlignedBuf::zeros(g),
            c: AlignedBuf::zeros(model.jp),
            h: AlignedBuf::zeros(model.jp),
            cg: AlignedBuf::zeros(model.jp),
            u_norm: AlignedBuf::zeros(model.up),
            cell: [0.0; CELL_PAD],
            tape: GTape::new(model),
        }
    }
}

/// Copies `rows x cols` row-major `src` into `dst` (row stride `ld`), optionally transposed
/// (then `dst` is `cols x rows`, stride `ld`).
#[allow(clippy::too_many_arguments)]
fn pack(
    dst: &mut [f32],
    ld: usize,
    src: &[f32],
    rows: usize,
    cols: usize,
    transpose: bool,
    col0: usize,
    src_ld: usize,
) {
    for r in 0..rows {
        for c in 0..cols {
            let v = src[r * src_ld + col0 + c];
            if transpose {
                dst[c * ld + r] = v;
            } else {
                dst[r * ld + c] = v;
            }
        }
    }
}

impl Ssmp {
    /// Packs `w` for the kernels of `isa`.
    ///
    /// # Panics
    /// If the tensor lengths do not match `w.meta` (impossible for weights from
    /// [`SsmpWeights::load`] or [`SsmpWeights::random`]).
    #[must_use]
    pub fn new(w: &SsmpWeights, isa: Isa) -> Self {
        let m = &w.meta;
        let (h, n, j) = (m.history_len, m.horizon, m.hidden);
        let (jp, up, op) = (pad16(j), pad16(INPUT_DIM * n), pad16(JOINTS * n));
        let (nu, no) = (INPUT_DIM * n, JOINTS * n);
        let g4 = 4 * jp;
        let mut in_min = [0.0; CELL_DIM];
        let mut in_scale = [0.0; CELL_DIM];
        for i in 0..CELL_DIM {
            in_min[i] = m.input_min[i];
            in_scale[i] = 1.0 / (m.input_max[i] - m.input_min[i]);
        }
        let mut out_min = AlignedBuf::zeros(op);
        let mut out_range = AlignedBuf::zeros(op);
        for i in 0..no {
            out_min[i] = m.output_min[i];
            out_range[i] = m.output_max[i] - m.output_min[i];
        }
        // LSTM: gate q of unit u goes to column q * jp + u.
        let mut wih_t = AlignedBuf::zeros(CELL_PAD * g4);
        let mut whh_t = AlignedBuf::zeros(jp * g4);
        let mut b_lstm = AlignedBuf::zeros(g4);
        for q in 0..4 {
            for u in 0..j {
                let row = q * j + u;
                let col = q * jp + u;
                for c in 0..CELL_DIM {
                    wih_t[c * g4 + col] = w.lstm_w_ih[row * CELL_DIM + c];
                }
                for c in 0..j {
                    whh_t[c * g4 + col] = w.lstm_w_hh[row * j + c];
                }
                b_lstm[col] = w.lstm_b_ih[row] + w.lstm_b_hh[row];
            }
        }
        let ld1 = j + nu;
        let mut g1f_t = AlignedBuf::zeros(jp * jp);
        pack(&mut g1f_t, jp, &w.g1_w, j, j, true, 0, ld1);
        let mut g1u_t = AlignedBuf::zeros(up * jp);
        pack(&mut g1u_t, jp, &w.g1_w, j, nu, true, j, ld1);
        let mut g1u = AlignedBuf::zeros(jp * up);
        pack(&mut g1u, up, &w.g1_w, j, nu, false, j, ld1);
        let mut g2_t = AlignedBuf::zeros(jp * jp);
        pack(&mut g2_t, jp, &w.g2_w, j, j, true, 0, j);
        let mut g2 = AlignedBuf::zeros(jp * jp);
        pack(&mut g2, jp, &w.g2_w, j, j, false, 0, j);
        let mut g3_t = AlignedBuf::zeros(jp * op);
        pack(&mut g3_t, op, &w.g3_w, no, j, true, 0, j);
        let mut g3 = AlignedBuf::zeros(op * jp);
        pack(&mut g3, jp, &w.g3_w, no, j, false, 0, j);
        let padded = |v: &[f32], len: usize| {
            let mut b = AlignedBuf::zeros(len);
            b[..v.len()].copy_from_slice(v);
            b
        };
        Self {
            isa,
            history_len: h,
            horizon: n,
            hidden: j,
            jp,
            up,
            op,
            in_min,
            in_scale,
            out_min,
            out_range,
            wih_t,
            b_lstm,
            whh_t,
            g1f_t,
            g1u_t,
            g1u,
            g1b: padded(&w.g1_b, jp),
            g2_t,
            g2,
            g2b: padded(&w.g2_b, jp),
            g3_t,
            g3,
            g3b: padded(&w.g3_b, op),
        }
    }

    /// The kernel variant in use.
    #[must_use]
    pub const fn isa(&self) -> Isa {
        self.isa
    }

    /// `3N`.
    #[must_use]
    pub const fn n_out(&self) -> usize {
        JOINTS * self.horizon
    }

    /// `4N`.
    #[must_use]
    pub const fn n_in(&self) -> usize {
        INPUT_DIM * self.horizon
    }

    /// Min-max normalises one physical cell `[X(9), U(4)]` into `out` (16, zero padded).
    pub fn normalize_cell(&self, cell: &[f32; CELL_DIM], out: &mut [f32; CELL_PAD]) {
        for i in 0..CELL_DIM {
            out[i] = (cell[i] - self.in_min[i]) * self.in_scale[i];
        }
        out[CELL_DIM..].fill(0.0);
    }

    /// Normalises the physical future inputs (`4N`, time-major) into `out` (`up`).
    pub fn normalize_future(&self, u: &[f32], out: &mut [f32]) {
        let s = CELL_DIM - INPUT_DIM;
        for (i, (o, &x)) in out.iter_mut().zip(u).enumerate().take(self.n_in()) {
            let c = s + i % INPUT_DIM;
            *o = (x - self.in_min[c]) * self.in_scale[c];
        }
    }

    /// `d (normalised input) / d (physical input)` of input component `c` (0..4).
    #[must_use]
    pub fn input_scale(&self, c: usize) -> f32 {
        self.in_scale[CELL_DIM - INPUT_DIM + c]
    }

    /// Per-output `max - min` (`op`, zero padded): `d (physical) / d (normalised)` output.
    #[must_use]
    pub fn output_range(&self) -> &[f32] {
        &self.out_range
    }

    /// Per-output minimum (`op`, zero padded).
    #[must_use]
    pub fn output_min(&self) -> &[f32] {
        &self.out_min
    }

    /// Normalises a physical output (the N-step change, `3N`) into `out`.
    pub fn normalize_output(&self, dq: &[f32], out: &mut [f32]) {
        for i in 0..self.n_out() {
            out[i] = (dq[i] - self.out_min[i]) / self.out_range[i];
        }
    }

    /// The LSTM input term `W_ih x + b_ih + b_hh` of one normalised cell (`out`: `4jp`).
    /// Depends only on that cell, so the controller computes it once when the cell arrives.
    pub fn project_cell(&self, cell: &[f32; CELL_PAD], out: &mut [f32]) {
        let g4 = 4 * self.jp;
        out[..g4].copy_from_slice(&self.b_lstm);
        kernels::gemm(
            self.isa,
            1,
            g4,
            CELL_DIM,
            1.0,
            Lhs::rows(cell, CELL_PAD),
            &self.wih_t,
            g4,
            out,
            g4,
        );
    }

    /// Runs the LSTM over `h` projected cells, oldest first: cell `k` is row
    /// `(first + k) % cap` of `proj` (`cap x 4jp`, a ring). Leaves `F` in `h`.
    pub fn features(
        &self,
        proj: &[f32],
        cap: usize,
        first: usize,
        gates: &mut [f32],
        c: &mut [f32],
        h: &mut [f32],
    ) {
        let g4 = 4 * self.jp;
        let jp = self.jp;
        c[..jp].fill(0.0);
        h[..jp].fill(0.0);
        for k in 0..self.history_len {
            let row = (first + k) % cap;
            gates[..g4].copy_from_slice(&proj[row * g4..(row + 1) * g4]);
            if k > 0 {
                // h_0 = 0, so the first cell needs no recurrent product.
                kernels::gemm(
                    self.isa,
                    1,
                    g4,
                    jp,
                    1.0,
                    Lhs::rows(h, jp),
                    &self.whh_t,
                    g4,
                    gates,
                    g4,
                );
            }
            kernels::lstm_cell(self.isa, &gates[..g4], &mut c[..jp], &mut h[..jp]);
        }
    }

    /// G's first-layer term that depends only on the history: `cg = W1[:, F] F + b1` (`jp`).
    pub fn history_term(&self, f: &[f32], cg: &mut [f32]) {
        let jp = self.jp;
        cg[..jp].copy_from_slice(&self.g1b);
        kernels::gemm(
            self.isa,
            1,
            jp,
            self.hidden,
            1.0,
            Lhs::rows(f, jp),
            &self.g1f_t,
            jp,
            cg,
            jp,
        );
    }

    /// Forward pass of G from the history term and normalised future inputs; the normalised
    /// output is left in `tape.out`.
    pub fn g_forward(&self, cg: &[f32], u_norm: &[f32], tape: &mut GTape) {
        let (jp, op, isa) = (self.jp, self.op, self.isa);
        tape.z1.copy_from_slice(&cg[..jp]);
        let u = Lhs::rows(u_norm, self.up);
        kernels::gemm(
            isa,
            1,
            jp,
            self.n_in(),
            1.0,
            u,
            &self.g1u_t,
            jp,
            &mut tape.z1,
            jp,
        );
        kernels::relu_compact(isa, &tape.z1, &mut tape.a1);
        tape.z2.copy_from_slice(&self.g2b);
        kernels::spmv(
            isa,
            &tape.a1,
            tape.a1.values(),
            &self.g2_t,
            jp,
            jp,
            &mut tape.z2,
        );
        kernels::relu_compact(isa, &tape.z2, &mut tape.a2);
        tape.out.copy_from_slice(&self.g3b);
        kernels::spmv(
            isa,
            &tape.a2,
            tape.a2.values(),
            &self.g3_t,
            op,
            op,
            &mut tape.out,
        );
    }

    /// Number of active units in the two hidden layers at the taped point (for profiling).
    #[must_use]
    pub fn active_units(tape: &GTape) -> (usize, usize) {
        (tape.a1.len(), tape.a2.len())
    }

    /// Vector-Jacobian product of G at the taped point: `g_u = (dG/du_norm)^T g_out`, with
    /// `g_out` on the normalised outputs (`op`, padding zero). Writes `g_u` (`up`).
    pub fn g_vjp(&self, tape: &mut GTape, g_out: &[f32], g_u: &mut [f32]) {
        let (jp, op, up, isa) = (self.jp, self.op, self.up, self.isa);
        // Through layer 3 (dense: every output carries gradient).
        tape.ga.fill(0.0);
        kernels::gemm(
            isa,
            1,
            jp,
            op,
            1.0,
            Lhs::rows(g_out, op),
            &self.g3,
            jp,
            &mut tape.ga,
            jp,
        );
        // ReLU of layer 2: only active units pass gradient, through their rows of W2.
        tape.a2.gather(&tape.ga, &mut tape.bval);
        tape.gb.fill(0.0);
        kernels::spmv(isa, &tape.a2, &tape.bval, &self.g2, jp, jp, &mut tape.gb);
        tape.a1.gather(&tape.gb, &mut tape.bval);
        g_u[..up].fill(0.0);
        kernels::spmv(isa, &tape.a1, &tape.bval, &self.g1u, up, up, g_u);
    }

    /// Denormalises a normalised output into the physical N-step change (`3N`, rad).
    pub fn denormalize_output(&self, z: &[f32], dq: &mut [f32]) {
        for i in 0..self.n_out() {
            dq[i] = z[i] * self.out_range[i] + self.out_min[i];
        }
    }

    /// Full offline prediction from physical data: `cells` (`h` cells `[X, U]`, oldest first,
    /// cell `k` = `[X_{t-h+1+k}, U_{t-h+k}]`) and future inputs `u` (`4N`). Writes the
    /// predicted change of the joint angles relative to `y_{t-1}` (`3N`, rad) into `dq`.
    pub fn predict(
        &self,
        cells: &[[f32; CELL_DIM]],
        u: &[f32],
        ws: &mut SsmpWorkspace,
        dq: &mut [f32],
    ) {
        let g4 = 4 * self.jp;
        for (k, cell) in cells.iter().enumerate().take(self.history_len) {
            self.normalize_cell(cell, &mut ws.cell);
            let cell_n = ws.cell;
            self.project_cell(&cell_n, &mut ws.proj[k * g4..(k + 1) * g4]);
        }
        self.features(
            &ws.proj,
            self.history_len,
            0,
            &mut ws.gates,
            &mut ws.c,
            &mut ws.h,
        );
        self.history_term(&ws.h, &mut ws.cg);
        self.normalize_future(u, &mut ws.u_norm);
        self.g_forward(&ws.cg, &ws.u_norm, &mut ws.tape);
        self.denormalize_output(&ws.tape.out, dq);
    }
}

#[cfg(test)]
mod tests;
