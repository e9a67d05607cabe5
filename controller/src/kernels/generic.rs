//! ISA-generic kernel bodies. They are `#[inline(always)]` and only ever instantiated inside
//! the `#[target_feature]` entry points of `kernels/mod.rs`, which is what turns the [`Simd`]
//! calls into single instructions. Raw pointers keep bounds checks out of the inner loops; the
//! safe wrappers in `mod.rs` check every extent once per call.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

use super::simd::Simd;

/// One `MR x (NR * LANES)` register tile of `C += alpha * L * R`.
///
/// # Safety
/// `l` must be readable at `i * lrs + kk * lcs` for `i < MR`, `kk < k`; `r` at
/// `kk * ldr + q * LANES + lane` for `kk < k`, `q < NR`; `c` readable and writable at
/// `i * ldc + q * LANES + lane`.
#[inline(always)]
unsafe fn tile<S: Simd, const MR: usize, const NR: usize>(
    k: usize,
    alpha: S::V,
    l: *const f32,
    lrs: usize,
    lcs: usize,
    r: *const f32,
    ldr: usize,
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY: extents are the caller's contract (see above).
    unsafe {
        let mut acc = [[S::zero(); NR]; MR];
        let mut lp = l;
        let mut rp = r;
        for _ in 0..k {
            let mut lv = [S::zero(); MR];
            for i in 0..MR {
                lv[i] = S::splat(*lp.add(i * lrs));
            }
            for q in 0..NR {
                let rv = S::load(rp.add(q * S::LANES));
                for i in 0..MR {
                    acc[i][q] = S::fma(lv[i], rv, acc[i][q]);
                }
            }
            lp = lp.add(lcs);
            rp = rp.add(ldr);
        }
        // Scaling once at the end keeps the inner loop a pure broadcast-FMA stream.
        for i in 0..MR {
            for q in 0..NR {
                let p = c.add(i * ldc + q * S::LANES);
                S::store(p, S::fma(alpha, acc[i][q], S::load(p)));
            }
        }
    }
}

/// A `1 x W` tile with the `k` loop split over `U` interleaved accumulator sets, so a narrow
/// matrix-vector product still has `U * W` independent FMA chains.
///
/// # Safety
/// As [`tile`] with `MR = 1`, `NR = W`.
#[inline(always)]
unsafe fn tile_ksplit<S: Simd, const W: usize, const U: usize>(
    k: usize,
    alpha: S::V,
    l: *const f32,
    lcs: usize,
    r: *const f32,
    ldr: usize,
    c: *mut f32,
) {
    // SAFETY: extents are the caller's contract.
    unsafe {
        let mut acc = [[S::zero(); W]; U];
        let mut kk = 0;
        while kk + U <= k {
            for u in 0..U {
                let lv = S::splat(*l.add((kk + u) * lcs));
                let rp = r.add((kk + u) * ldr);
                for q in 0..W {
                    acc[u][q] = S::fma(lv, S::load(rp.add(q * S::LANES)), acc[u][q]);
                }
            }
            kk += U;
        }
        while kk < k {
            let lv = S::splat(*l.add(kk * lcs));
            let rp = r.add(kk * ldr);
            for q in 0..W {
                acc[0][q] = S::fma(lv, S::load(rp.add(q * S::LANES)), acc[0][q]);
            }
            kk += 1;
        }
        for q in 0..W {
            let mut s = acc[0][q];
            for a in acc.iter().skip(1) {
                s = S::add(s, a[q]);
            }
            let p = c.add(q * S::LANES);
            S::store(p, S::fma(alpha, s, S::load(p)));
        }
    }
}

/// One row block of `MR` rows: full `NR`-wide tiles, then the remaining column vectors in
/// tiles of 4, 2 and 1 (a 1-wide tail would be one FMA chain, latency-bound; with a single
/// row the narrow tails split `k` instead).
///
/// # Safety
/// As [`gemm`], for rows `0..MR` of the block.
#[inline(always)]
unsafe fn row_block<S: Simd, const MR: usize, const NR: usize>(
    nv: usize,
    k: usize,
    av: S::V,
    l: *const f32,
    lrs: usize,
    lcs: usize,
    r: *const f32,
    ldr: usize,
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY: every tile addresses a sub-rectangle of the caller's extents.
    unsafe {
        let mut q = 0;
        while q + NR <= nv {
            let col = q * S::LANES;
            tile::<S, MR, NR>(k, av, l, lrs, lcs, r.add(col), ldr, c.add(col), ldc);
            q += NR;
        }
        if NR > 4 && q + 4 <= nv {
            let col = q * S::LANES;
            if MR == 1 {
                tile_ksplit::<S, 4, 2>(k, av, l, lcs, r.add(col), ldr, c.add(col));
            } else {
                tile::<S, MR, 4>(k, av, l, lrs, lcs, r.add(col), ldr, c.add(col), ldc);
            }
            q += 4;
        }
        if NR > 2 && q + 2 <= nv {
            let col = q * S::LANES;
            if MR == 1 {
                tile_ksplit::<S, 2, 4>(k, av, l, lcs, r.add(col), ldr, c.add(col));
            } else {
                tile::<S, MR, 2>(k, av, l, lrs, lcs, r.add(col), ldr, c.add(col), ldc);
            }
            q += 2;
        }
        if q < nv {
            let col = q * S::LANES;
            if MR == 1 {
                tile_ksplit::<S, 1, 8>(k, av, l, lcs, r.add(col), ldr, c.add(col));
            } else {
                tile::<S, MR, 1>(k, av, l, lrs, lcs, r.add(col), ldr, c.add(col), ldc);
            }
        }
    }
}

/// `C[m x n] += alpha * L[m x k] * R[k x n]` with `L(i, kk) = l[i * lrs + kk * lcs]`,
/// row-major `R` (stride `ldr`) and `C` (stride `ldc`), tiled `MR x NR` registers.
///
/// # Safety
/// `n` is a multiple of `S::LANES` and every addressed element exists.
#[inline(always)]
pub(crate) unsafe fn gemm<S: Simd, const MR: usize, const NR: usize>(
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    l: *const f32,
    lrs: usize,
    lcs: usize,
    r: *const f32,
    ldr: usize,
    c: *mut f32,
    ldc: usize,
) {
    // SAFETY: every row block addresses a sub-rectangle of the caller's extents.
    unsafe {
        let nv = n / S::LANES;
        let av = S::splat(alpha);
        let mut i = 0;
        while i + MR <= m {
            row_block::<S, MR, NR>(
                nv,
                k,
                av,
                l.add(i * lrs),
                lrs,
                lcs,
                r,
                ldr,
                c.add(i * ldc),
                ldc,
            );
            i += MR;
        }
        while i < m {
            row_block::<S, 1, NR>(
                nv,
                k,
                av,
                l.add(i * lrs),
                lrs,
                lcs,
                r,
                ldr,
                c.add(i * ldc),
                ldc,
            );
            i += 1;
        }
    }
}

/// `W` column vectors of [`spmv`] with the `t` loop split over `U` accumulator sets.
///
/// # Safety
/// As [`spmv`], for columns `col .. col + W * LANES`.
#[inline(always)]
unsafe fn spmv_block<S: Simd, const W: usize, const U: usize>(
    nnz: usize,
    idx: *const u32,
    val: *const f32,
    r: *const f32,
    ldr: usize,
    alpha: Option<S::V>,
    y: *mut f32,
) {
    // SAFETY: the caller's contract.
    unsafe {
        let mut acc = [[S::zero(); W]; U];
        if alpha.is_none() {
            for v in 0..W {
                acc[0][v] = S::load(y.add(v * S::LANES));
            }
        }
        let mut t = 0;
        while t + U <= nnz {
            for u in 0..U {
                let lv = S::splat(*val.add(t + u));
                let rp = r.add(*idx.add(t + u) as usize * ldr);
                for v in 0..W {
                    acc[u][v] = S::fma(lv, S::load(rp.add(v * S::LANES)), acc[u][v]);
                }
            }
            t += U;
        }
        while t < nnz {
            let lv = S::splat(*val.add(t));
            let rp = r.add(*idx.add(t) as usize * ldr);
            for v in 0..W {
                acc[0][v] = S::fma(lv, S::load(rp.add(v * S::LANES)), acc[0][v]);
            }
            t += 1;
        }
        for v in 0..W {
            let mut s = acc[0][v];
            for a in acc.iter().skip(1) {
                s = S::add(s, a[v]);
            }
            let p = y.add(v * S::LANES);
            match alpha {
                None => S::store(p, s),
                Some(al) => S::store(p, S::fma(al, s, S::load(p))),
            }
        }
    }
}

/// `y[0..n] += sum_t val[t] * R[idx[t], 0..n]`: a vector-matrix product over the non-zero
/// entries of a ReLU activation only. Column blocks of `NR` vectors, then narrower blocks
/// whose `t` loop is split so there are always about eight independent FMA chains. With
/// `alpha`, `y += alpha * sum_t ...`, the sum accumulated from zero and scaled once (the
/// rounding of [`gemm`]'s `C += alpha L R`).
///
/// # Safety
/// `n` is a multiple of `S::LANES`; `idx`, `val` hold `nnz` entries; every row `idx[t]` of `R`
/// holds `n` readable floats at `idx[t] * ldr`; `y` holds `n` floats.
#[inline(always)]
pub(crate) unsafe fn spmv<S: Simd, const NR: usize>(
    nnz: usize,
    idx: *const u32,
    val: *const f32,
    r: *const f32,
    ldr: usize,
    n: usize,
    alpha: Option<f32>,
    y: *mut f32,
) {
    // SAFETY: every block addresses columns inside `0..n`.
    unsafe {
        let alpha = alpha.map(|a| S::splat(a));
        let nv = n / S::LANES;
        let mut q = 0;
        while q + NR <= nv {
            let col = q * S::LANES;
            spmv_block::<S, NR, 1>(nnz, idx, val, r.add(col), ldr, alpha, y.add(col));
            q += NR;
        }
        if NR > 4 && q + 4 <= nv {
            let col = q * S::LANES;
            spmv_block::<S, 4, 2>(nnz, idx, val, r.add(col), ldr, alpha, y.add(col));
            q += 4;
        }
        if NR > 2 && q + 2 <= nv {
            let col = q * S::LANES;
            spmv_block::<S, 2, 4>(nnz, idx, val, r.add(col), ldr, alpha, y.add(col));
            q += 2;
        }
        if q < nv {
            let col = q * S::LANES;
            spmv_block::<S, 1, 8>(nnz, idx, val, r.add(col), ldr, alpha, y.add(col));
        }
    }
}

/// `y[o] += sum_c A[o * lda + c] * x[c]` for `o < m`, `c < k`: row dot products, four rows at
/// a time so each load of `x` feeds four FMAs.
///
/// # Safety
/// `k` is a multiple of `S::LANES`; all addressed elements exist.
#[inline(always)]
pub(crate) unsafe fn dot_rows<S: Simd>(
    m: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    x: *const f32,
    y: *mut f32,
) {
    // SAFETY: the caller's contract above.
    unsafe {
        let mut o = 0;
        while o + 4 <= m {
            let mut acc = [S::zero(); 4];
            let mut c = 0;
            while c < k {
                let xv = S::load(x.add(c));
                for r in 0..4 {
                    acc[r] = S::fma(S::load(a.add((o + r) * lda + c)), xv, acc[r]);
                }
                c += S::LANES;
            }
            for r in 0..4 {
                *y.add(o + r) += S::hsum(acc[r]);
            }
            o += 4;
        }
        while o < m {
            let mut acc = S::zero();
            let mut c = 0;
            while c < k {
                acc = S::fma(S::load(a.add(o * lda + c)), S::load(x.add(c)), acc);
                c += S::LANES;
            }
            *y.add(o) += S::hsum(acc);
            o += 1;
        }
    }
}

/// `iters` rounds of `acc[i] = acc[i] * a + b` on `A` independent vector accumulators (the
/// FMA peak probe); returns the sum of all lanes of all accumulators.
///
/// # Safety
/// None beyond the ISA's features (register arithmetic only).
#[inline(always)]
pub(crate) unsafe fn fma_peak<S: Simd, const A: usize>(iters: usize) -> f32 {
    // SAFETY: register arithmetic only.
    unsafe {
        let a = S::splat(core::hint::black_box(0.999_9));
        let b = S::splat(core::hint::black_box(1e-4));
        let mut acc = [S::zero(); A];
        for (i, v) in acc.iter_mut().enumerate() {
            *v = S::splat(i as f32 * 1e-3);
        }
        for _ in 0..iters {
            for v in &mut acc {
                *v = S::fma(*v, a, b);
            }
        }
        let mut s = S::zero();
        for v in acc {
            s = S::add(s, v);
        }
        S::hsum(s)
    }
}

const LOG2E: f32 = core::f32::consts::LOG2_E;
// Cody-Waite split of ln 2 (Cephes expf).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `exp(x)` to about 2 ulp on the clamped range; branch-free so loops over it vectorise.
/// NaN in, NaN out.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let p = p * (r * r) + r + 1.0;
    // 2^n from the integer sitting in the mantissa of n + 2^23 + 127 (valid for |n| <= 127,
    // which the clamp guarantees); avoids a float-to-int conversion.
    let two_n = f32::from_bits((n + 8_388_735.0).to_bits().wrapping_shl(23));
    p * two_n
}

/// Logistic function.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// Hyperbolic tangent via `2 sigmoid(2x) - 1` (absolute error below 1e-7).
#[inline(always)]
pub(crate) fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x)) - 1.0
}

/// Vector `exp` (the scalar [`exp`] with fused steps): clamp, Cody-Waite reduction, degree-6
/// polynomial, `2^n` by exponent arithmetic. NaN in, NaN out.
#[inline(always)]
unsafe fn exp_v<S: Simd>(x: S::V) -> S::V {
    // SAFETY: plain arithmetic on registers; the caller has the ISA's features.
    unsafe {
        // max(c, x)/min(c, x) return x when x is NaN.
        let x = S::min(S::splat(88.0), S::max(S::splat(-87.0), x));
        let n = S::floor(S::fma(x, S::splat(LOG2E), S::splat(0.5)));
        let r = S::fma(n, S::splat(-LN2_HI), x);
        let r = S::fma(n, S::splat(-LN2_LO), r);
        let mut p = S::splat(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            1.666_666_5e-1,
            0.5,
        ] {
            p = S::fma(p, r, S::splat(c));
        }
        let p = S::fma(p, S::mul(r, r), S::add(r, S::splat(1.0)));
        S::mul(p, S::pow2n(n))
    }
}

#[inline(always)]
unsafe fn sigmoid_v<S: Simd>(x: S::V) -> S::V {
    // SAFETY: as `exp_v`.
    unsafe { S::recip(S::add(S::splat(1.0), exp_v::<S>(S::sub(S::zero(), x)))) }
}

#[inline(always)]
unsafe fn tanh_v<S: Simd>(x: S::V) -> S::V {
    // SAFETY: as `exp_v`.
    unsafe {
        let e = exp_v::<S>(S::mul(S::splat(-2.0), x));
        S::fma(
            S::splat(2.0),
            S::recip(S::add(S::splat(1.0), e)),
            S::splat(-1.0),
        )
    }
}

/// One LSTM cell update from pre-activations `gates = [i | f | g | o]` (each `c.len()` long):
/// `c = sigmoid(f) c + sigmoid(i) tanh(g)`, `h = sigmoid(o) tanh(c)`, in registers.
///
/// # Safety
/// `c.len()` is a multiple of `S::LANES`; `gates` holds `4 c.len()` and `h` `c.len()` floats.
#[inline(always)]
pub(crate) unsafe fn lstm_cell_v<S: Simd>(gates: &[f32], c: &mut [f32], h: &mut [f32]) {
    let jp = c.len();
    let g = gates.as_ptr();
    let (cp, hp) = (c.as_mut_ptr(), h.as_mut_ptr());
    let mut u = 0;
    // SAFETY: u + LANES <= jp, and the gate blocks are jp apart inside `gates`.
    unsafe {
        while u < jp {
            let i = sigmoid_v::<S>(S::load(g.add(u)));
            let f = sigmoid_v::<S>(S::load(g.add(jp + u)));
            let gg = tanh_v::<S>(S::load(g.add(2 * jp + u)));
            let o = sigmoid_v::<S>(S::load(g.add(3 * jp + u)));
            let cn = S::fma(f, S::load(cp.add(u)), S::mul(i, gg));
            S::store(cp.add(u), cn);
            S::store(hp.add(u), S::mul(o, tanh_v::<S>(cn)));
            u += S::LANES;
        }
    }
}

/// One LSTM cell update, scalar (any length).
#[inline(always)]
pub(crate) fn lstm_cell(gates: &[f32], c: &mut [f32], h: &mut [f32]) {
    let jp = c.len();
    let h = &mut h[..jp];
    let gi = &gates[..jp];
    let gf = &gates[jp..2 * jp];
    let gg = &gates[2 * jp..3 * jp];
    let go = &gates[3 * jp..4 * jp];
    for u in 0..jp {
        let cn = sigmoid(gf[u]) * c[u] + sigmoid(gi[u]) * tanh(gg[u]);
        c[u] = cn;
        h[u] = sigmoid(go[u]) * tanh(cn);
    }
}

/// Writes `max(z, 0)` compacted: the indices and values of the positive (or NaN, so that a NaN
/// is never silently dropped) entries of `z`. Returns their number.
#[inline(always)]
pub(crate) fn relu_compact(z: &[f32], idx: &mut [u32], val: &mut [f32]) -> usize {
    relu_compact_from(z, 0, idx, val)
}

/// [`relu_compact`] of a tail of a layer whose first unit has index `first`.
#[inline(always)]
pub(crate) fn relu_compact_from(
    z: &[f32],
    first: usize,
    idx: &mut [u32],
    val: &mut [f32],
) -> usize {
    let idx = &mut idx[..z.len()];
    let val = &mut val[..z.len()];
    let mut n = 0;
    for (i, &v) in z.iter().enumerate() {
        // Branch-free: always write, advance only on an active unit. n <= i < len.
        idx[n.min(i)] = (first + i) as u32;
        val[n.min(i)] = v;
        n += usize::from(v > 0.0 || v.is_nan());
    }
    n
}

/// In-place ReLU that keeps NaN.
#[inline(always)]
pub(crate) fn relu(z: &mut [f32]) {
    for v in z.iter_mut() {
        if *v <= 0.0 {
            *v = 0.0;
        }
    }
}

/// `d = pre > 0 ? d : 0` element-wise (NaN in `pre` keeps `d`): the ReLU derivative.
#[inline(always)]
pub(crate) fn relu_mask(d: &mut [f32], pre: &[f32]) {
    let pre = &pre[..d.len()];
    for (x, &p) in d.iter_mut().zip(pre) {
        *x = if p <= 0.0 { 0.0 } else { *x };
    }
}

/// `out[i] = sum_{c < cols} a[i * ld + c]` for `i < out.len()`.
///
/// # Safety
/// `cols` is a multiple of `S::LANES`; rows `i < out.len()` of `a` hold `cols` floats.
#[inline(always)]
pub(crate) unsafe fn row_sums<S: Simd>(a: *const f32, ld: usize, cols: usize, out: &mut [f32]) {
    // SAFETY: the caller's contract above.
    unsafe {
        for (i, o) in out.iter_mut().enumerate() {
            let mut acc = S::zero();
            let mut c = 0;
            while c < cols {
                acc = S::add(acc, S::load(a.add(i * ld + c)));
                c += S::LANES;
            }
            *o = S::hsum(acc);
        }
    }
}

/// `e = (z - t) * mask; d = scale * e`, returns `sum e^2`, over `n` floats.
///
/// # Safety
/// `n` is a multiple of `S::LANES`; all four pointers address `n` floats.
#[inline(always)]
pub(crate) unsafe fn masked_error<S: Simd>(
    n: usize,
    z: *const f32,
    t: *const f32,
    mask: *const f32,
    scale: f32,
    d: *mut f32,
) -> f32 {
    // SAFETY: the caller's contract above.
    unsafe {
        let sv = S::splat(scale);
        let mut acc = S::zero();
        let mut i = 0;
        while i < n {
            let e = S::mul(
                S::sub(S::load(z.add(i)), S::load(t.add(i))),
                S::load(mask.add(i)),
            );
            acc = S::fma(e, e, acc);
            S::store(d.add(i), S::mul(sv, e));
            i += S::LANES;
        }
        S::hsum(acc)
    }
}

/// `dst[c * ld_dst + r] = src[r * ld_src + c]` for `r < rows`, `c < cols`.
#[inline(always)]
pub(crate) fn transpose(
    src: &[f32],
    ld_src: usize,
    rows: usize,
    cols: usize,
    dst: &mut [f32],
    ld_dst: usize,
) {
    for r in 0..rows {
        let s = &src[r * ld_src..r * ld_src + cols];
        for (c, &v) in s.iter().enumerate() {
            dst[c * ld_dst + r] = v;
        }
    }
}
