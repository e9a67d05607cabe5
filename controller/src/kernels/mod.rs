//! Allocation-free `f32` kernels with runtime CPU-feature dispatch.
//!
//! Everything the models compute goes through five operations:
//!
//! - [`gemm`]: `C += alpha * L * R`, `L` with arbitrary strides (so transposed operands cost
//!   nothing), `R` and `C` row-major with a multiple of 16 columns. Register-tiled broadcast-FMA.
//! - [`spmv`]: `y += sum_t val[t] * R[idx[t], :]`, the vector-matrix product restricted to the
//!   active units of a ReLU layer (see [`relu_compact`]); about half the work of a dense one.
//! - [`dot_rows`]: `y[o] += A[o, :] . x`, for layers stored only in `out x in` layout.
//! - [`lstm_cell`], [`relu_compact`], [`relu`]: the element-wise parts.
//!
//! An [`Isa`] value is proof that the CPU has the features of its variant: it can only be
//! obtained from [`Isa::detect`] or [`Isa::new`], which check with `is_x86_feature_detected!`.
//! Each operation has three instantiations of one generic body (AVX-512F, AVX2 + FMA, portable),
//! tested equal in this module.
#![allow(clippy::too_many_arguments)]

mod generic;
mod simd;

/// The instruction-set variants of the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum IsaKind {
    /// 512-bit vectors, `avx512f`.
    Avx512,
    /// 256-bit vectors, `avx2` + `fma`.
    Avx2,
    /// Plain Rust arrays; whatever the compiler makes of them on the build target.
    Portable,
}

/// A kernel variant the running CPU supports (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Isa(IsaKind);

impl Isa {
    /// The fastest variant this CPU supports.
    #[must_use]
    pub fn detect() -> Self {
        [IsaKind::Avx512, IsaKind::Avx2]
            .into_iter()
            .find_map(Self::new)
            .unwrap_or(Self(IsaKind::Portable))
    }

    /// `kind` if this CPU supports it.
    #[must_use]
    pub fn new(kind: IsaKind) -> Option<Self> {
        let ok = match kind {
            IsaKind::Portable => true,
            #[cfg(target_arch = "x86_64")]
            IsaKind::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            IsaKind::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        };
        ok.then_some(Self(kind))
    }

    /// The portable variant (always available).
    #[must_use]
    pub const fn portable() -> Self {
        Self(IsaKind::Portable)
    }

    /// Which variant this is.
    #[must_use]
    pub const fn kind(self) -> IsaKind {
        self.0
    }

    /// Every variant this CPU supports, fastest first (for tests and benchmarks).
    pub fn available() -> impl Iterator<Item = Self> {
        [IsaKind::Avx512, IsaKind::Avx2, IsaKind::Portable]
            .into_iter()
            .filter_map(Self::new)
    }
}

/// A strided read-only matrix operand: element `(i, k)` is `data[i * rs + k * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct Lhs<'a> {
    /// Backing storage.
    pub data: &'a [f32],
    /// Distance between consecutive rows.
    pub rs: usize,
    /// Distance between consecutive columns.
    pub cs: usize,
}

impl<'a> Lhs<'a> {
    /// A row-major matrix with row stride `ld`.
    #[must_use]
    pub const fn rows(data: &'a [f32], ld: usize) -> Self {
        Self {
            data,
            rs: ld,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix with row stride `ld`.
    #[must_use]
    pub const fn transposed(data: &'a [f32], ld: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: ld,
        }
    }
}

macro_rules! isa_entries {
    (
        $name:ident, $S:ty, [$(#[$attr:meta])*],
        m1 = $m1r:literal x $m1c:literal,
        wide = $wr:literal x $wc:literal if nv >= $wv:literal,
        narrow = $nr:literal x $nc:literal,
        spmv = $snr:literal,
        peak = $peak:literal
    ) => {
        mod $name {
            use super::generic as g;
            type S = $S;
            const LANES: usize = <S as super::simd::Simd>::LANES;

            $(#[$attr])*
            pub(super) unsafe fn gemm(
                m: usize, n: usize, k: usize, alpha: f32,
                l: *const f32, lrs: usize, lcs: usize,
                r: *const f32, ldr: usize, c: *mut f32, ldc: usize,
            ) {
                // SAFETY: forwarded contract of `generic::gemm`.
                unsafe {
                    if m == 1 {
                        g::gemm::<S, $m1r, $m1c>(m, n, k, alpha, l, lrs, lcs, r, ldr, c, ldc)
                    } else if n / LANES >= $wv {
                        g::gemm::<S, $wr, $wc>(m, n, k, alpha, l, lrs, lcs, r, ldr, c, ldc)
                    } else {
                        g::gemm::<S, $nr, $nc>(m, n, k, alpha, l, lrs, lcs, r, ldr, c, ldc)
                    }
                }
            }

            $(#[$attr])*
            pub(super) unsafe fn spmv(
                nnz: usize, idx: *const u32, val: *const f32,
                r: *const f32, ldr: usize, n: usize, alpha: Option<f32>, y: *mut f32,
            ) {
                // SAFETY: forwarded contract of `generic::spmv`.
                unsafe { g::spmv::<S, $snr>(nnz, idx, val, r, ldr, n, alpha, y) }
            }

            $(#[$attr])*
            pub(super) unsafe fn dot_rows(
                m: usize, k: usize, a: *const f32, lda: usize, x: *const f32, y: *mut f32,
            ) {
                // SAFETY: forwarded contract of `generic::dot_rows`.
                unsafe { g::dot_rows::<S>(m, k, a, lda, x, y) }
            }

            $(#[$attr])*
            pub(super) unsafe fn lstm_cell(gates: &[f32], c: &mut [f32], h: &mut [f32]) {
                if c.len().is_multiple_of(LANES) {
                    // SAFETY: lengths checked by the safe wrapper and just above.
                    unsafe { g::lstm_cell_v::<S>(gates, c, h) }
                } else {
                    g::lstm_cell(gates, c, h)
                }
            }

            $(#[$attr])*
            pub(super) unsafe fn relu_compact(z: &[f32], idx: &mut [u32], val: &mut [f32]) -> usize {
                isa_entries!(@compact $name, z, idx, val)
            }

            $(#[$attr])*
            pub(super) unsafe fn fma_peak(iters: usize) -> f32 {
                // SAFETY: register arithmetic only.
                unsafe { g::fma_peak::<S, $peak>(iters) }
            }

            $(#[$attr])*
            pub(super) unsafe fn relu(z: &mut [f32]) {
                g::relu(z)
            }

            $(#[$attr])*
            pub(super) unsafe fn relu_mask(d: &mut [f32], pre: &[f32]) {
                g::relu_mask(d, pre)
            }

            $(#[$attr])*
            pub(super) unsafe fn row_sums(a: *const f32, ld: usize, cols: usize, out: &mut [f32]) {
                // SAFETY: forwarded contract of `generic::row_sums`.
                unsafe { g::row_sums::<S>(a, ld, cols, out) }
            }

            $(#[$attr])*
            pub(super) unsafe fn masked_error(
                n: usize, z: *const f32, t: *const f32, mask: *const f32, scale: f32, d: *mut f32,
            ) -> f32 {
                // SAFETY: forwarded contract of `generic::masked_error`.
                unsafe { g::masked_error::<S>(n, z, t, mask, scale, d) }
            }

            $(#[$attr])*
            pub(super) unsafe fn transpose(
                src: &[f32], ld_src: usize, rows: usize, cols: usize, dst: &mut [f32], ld_dst: usize,
            ) {
                isa_entries!(@transpose $name, src, ld_src, rows, cols, dst, ld_dst)
            }
        }
    };
    (@transpose avx512, $src:ident, $ld_src:ident, $rows:ident, $cols:ident, $dst:ident, $ld_dst:ident) => {{
        // 16 x 16 register blocks; the caller checked that both extents are multiples of 16.
        for r0 in (0..$rows).step_by(16) {
            for c0 in (0..$cols).step_by(16) {
                // SAFETY: block (r0, c0) lies inside both matrices (extents checked by the
                // safe wrapper), and `avx512f` is enabled on this function.
                unsafe {
                    super::simd::transpose16(
                        $src.as_ptr().add(r0 * $ld_src + c0), $ld_src,
                        $dst.as_mut_ptr().add(c0 * $ld_dst + r0), $ld_dst,
                    )
                }
            }
        }
    }};
    (@compact avx512, $z:ident, $idx:ident, $val:ident) => {{
        use core::arch::x86_64::*;
        let len = $z.len();
        let mut n = 0usize;
        let mut i = 0usize;
        // SAFETY: `avx512f` is enabled on this function; each compress store writes
        // popcount(mask) <= 16 entries at offset n <= i, inside idx/val (len >= z.len(),
        // checked by the safe wrapper); loads read z[i..i + 16] with i + 16 <= len.
        unsafe {
            let mut lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
            let step = _mm512_set1_epi32(16);
            let zero = _mm512_setzero_ps();
            while i + 16 <= len {
                let v = _mm512_loadu_ps($z.as_ptr().add(i));
                // Not (v <= 0), unordered: true for v > 0 and for NaN.
                let m = _mm512_cmp_ps_mask::<_CMP_NLE_UQ>(v, zero);
                _mm512_mask_compressstoreu_ps($val.as_mut_ptr().add(n), m, v);
                _mm512_mask_compressstoreu_epi32($idx.as_mut_ptr().add(n).cast::<i32>(), m, lane);
                n += m.count_ones() as usize;
                lane = _mm512_add_epi32(lane, step);
                i += 16;
            }
        }
        n + g::relu_compact_from(&$z[i..], i, &mut $idx[n..], &mut $val[n..])
    }};
    (@transpose avx2, $src:ident, $ld_src:ident, $rows:ident, $cols:ident, $dst:ident, $ld_dst:ident) => {{
        // 8 x 8 register blocks; the caller checked that both extents are multiples of 16.
        for r0 in (0..$rows).step_by(8) {
            for c0 in (0..$cols).step_by(8) {
                // SAFETY: block (r0, c0) lies inside both matrices (extents checked by the
                // safe wrapper), and `avx2` is enabled on this function.
                unsafe {
                    super::simd::transpose8(
                        $src.as_ptr().add(r0 * $ld_src + c0), $ld_src,
                        $dst.as_mut_ptr().add(c0 * $ld_dst + r0), $ld_dst,
                    )
                }
            }
        }
    }};
    (@compact $other:ident, $z:ident, $idx:ident, $val:ident) => {
        g::relu_compact($z, $idx, $val)
    };
    (@transpose $other:ident, $src:ident, $ld_src:ident, $rows:ident, $cols:ident, $dst:ident, $ld_dst:ident) => {
        g::transpose($src, $ld_src, $rows, $cols, $dst, $ld_dst)
    };
}

#[cfg(target_arch = "x86_64")]
isa_entries!(avx512, super::simd::Avx512, [#[target_feature(enable = "avx512f")]],
    m1 = 1 x 8, wide = 4 x 4 if nv >= 4, narrow = 8 x 1, spmv = 8, peak = 24);
#[cfg(target_arch = "x86_64")]
isa_entries!(avx2, super::simd::Avx2, [#[target_feature(enable = "avx2,fma")]],
    m1 = 1 x 8, wide = 2 x 4 if nv >= 4, narrow = 4 x 2, spmv = 8, peak = 12);
isa_entries!(portable, super::simd::Portable, [#[inline(never)]],
    m1 = 1 x 4, wide = 2 x 2 if nv >= 2, narrow = 2 x 1, spmv = 4, peak = 8);

/// Dispatches one call to the variant of `$isa`. The `unsafe` is sound because an [`Isa`]
/// proves the CPU features (see [`Isa::new`]) and the callers have checked all extents.
macro_rules! dispatch {
    ($isa:expr, $f:ident($($arg:expr),* $(,)?)) => {
        match $isa.0 {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa(Avx512)` exists only if `avx512f` was detected; extents checked.
            IsaKind::Avx512 => unsafe { avx512::$f($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Isa(Avx2)` exists only if `avx2` and `fma` were detected; extents checked.
            IsaKind::Avx2 => unsafe { avx2::$f($($arg),*) },
            // SAFETY: no CPU features needed; extents checked.
            _ => unsafe { portable::$f($($arg),*) },
        }
    };
}

/// `C[m x n] += alpha * L[m x k] * R[k x n]`.
///
/// `R` is row-major with stride `ldr`, `C` row-major with stride `ldc`, `L` strided.
///
/// # Panics
/// If `n` is not a multiple of 16, if any operand is too short for the shape, or if rows of
/// `C` overlap (`ldc < n` with `m > 1`). These are programming errors: every shape in this crate
/// is fixed at construction.
pub fn gemm(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    l: Lhs<'_>,
    r: &[f32],
    ldr: usize,
    c: &mut [f32],
    ldc: usize,
) {
    assert!(
        n.is_multiple_of(16),
        "gemm: n = {n} is not a multiple of 16"
    );
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(
        l.data.len() > (m - 1) * l.rs + (k - 1) * l.cs,
        "gemm: L too short"
    );
    assert!(r.len() >= (k - 1) * ldr + n, "gemm: R too short");
    assert!(c.len() >= (m - 1) * ldc + n, "gemm: C too short");
    assert!(m == 1 || ldc >= n, "gemm: rows of C overlap");
    let (lp, rp, cp) = (l.data.as_ptr(), r.as_ptr(), c.as_mut_ptr());
    dispatch!(isa, gemm(m, n, k, alpha, lp, l.rs, l.cs, rp, ldr, cp, ldc));
}

/// The active (positive, or NaN) units of a ReLU layer: their indices, increasing and each
/// below [`ActiveSet::bound`], and their activations. Only [`relu_compact`] writes one, which
/// is what lets [`spmv`] check a single bound instead of every index.
#[derive(Clone, Debug)]
pub struct ActiveSet {
    idx: Vec<u32>,
    val: crate::align::AlignedBuf,
    nnz: usize,
    bound: usize,
}

impl ActiveSet {
    /// Room for a layer of up to `capacity` units.
    #[must_use]
    pub fn new(capacity: usize) -> Self {
        Self {
            idx: vec![0; capacity],
            val: crate::align::AlignedBuf::zeros(capacity),
            nnz: 0,
            bound: 0,
        }
    }

    /// Number of active units.
    #[must_use]
    pub const fn len(&self) -> usize {
        self.nnz
    }

    /// No active unit.
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        self.nnz == 0
    }

    /// Width of the layer the set was taken from (every index is below it).
    #[must_use]
    pub const fn bound(&self) -> usize {
        self.bound
    }

    /// Indices of the active units.
    #[must_use]
    pub fn indices(&self) -> &[u32] {
        &self.idx[..self.nnz]
    }

    /// Activations of the active units.
    #[must_use]
    pub fn values(&self) -> &[f32] {
        &self.val[..self.nnz]
    }

    /// `dst[t] = src[idx[t]]` for the active units (e.g. a gradient restricted to them).
    ///
    /// # Panics
    /// If `src` is shorter than [`Self::bound`] or `dst` shorter than [`Self::len`].
    pub fn gather(&self, src: &[f32], dst: &mut [f32]) {
        let src = &src[..self.bound];
        for (d, &i) in dst[..self.nnz].iter_mut().zip(&self.idx[..self.nnz]) {
            *d = src[i as usize];
        }
    }
}

/// `y[0..n] += sum_t val[t] * R[idx[t] * ldr .. + n]` over the units `idx` of `set`.
///
/// # Panics
/// If `n` is not a multiple of 16, `y` or `val` is too short, or the set's bound exceeds the
/// rows of `r`.
pub fn spmv(
    isa: Isa,
    set: &ActiveSet,
    val: &[f32],
    r: &[f32],
    ldr: usize,
    n: usize,
    y: &mut [f32],
) {
    spmv_impl(isa, set, val, r, ldr, n, None, y);
}

/// `y[0..n] += alpha * sum_t val[t] * R[idx[t] * ldr .. + n]` over the units `idx` of `set`:
/// the sum accumulated from zero and scaled once, rounded as [`gemm`] rounds
/// `C += alpha L R` (a sparse rank update such as `W -= eta d x^T` restricted to the active
/// samples).
///
/// # Panics
/// As [`spmv`].
pub fn spmv_scaled(
    isa: Isa,
    set: &ActiveSet,
    val: &[f32],
    r: &[f32],
    ldr: usize,
    n: usize,
    alpha: f32,
    y: &mut [f32],
) {
    spmv_impl(isa, set, val, r, ldr, n, Some(alpha), y);
}

fn spmv_impl(
    isa: Isa,
    set: &ActiveSet,
    val: &[f32],
    r: &[f32],
    ldr: usize,
    n: usize,
    alpha: Option<f32>,
    y: &mut [f32],
) {
    assert!(
        n.is_multiple_of(16),
        "spmv: n = {n} is not a multiple of 16"
    );
    let nnz = set.nnz;
    assert!(y.len() >= n && val.len() >= nnz, "spmv: y or val too short");
    if n == 0 || nnz == 0 {
        return;
    }
    // Every index is below `bound` (the ActiveSet invariant), so one check covers all rows.
    assert!(
        (set.bound - 1) * ldr + n <= r.len(),
        "spmv: rows of the active set exceed R"
    );
    let (ip, vp, rp, yp) = (set.idx.as_ptr(), val.as_ptr(), r.as_ptr(), y.as_mut_ptr());
    dispatch!(isa, spmv(nnz, ip, vp, rp, ldr, n, alpha, yp));
}

/// `y[o] += sum_{c < k} a[o * lda + c] * x[c]` for `o < m`.
///
/// # Panics
/// If `k` is not a multiple of 16 or an operand is too short.
pub fn dot_rows(isa: Isa, m: usize, k: usize, a: &[f32], lda: usize, x: &[f32], y: &mut [f32]) {
    assert!(
        k.is_multiple_of(16),
        "dot_rows: k = {k} is not a multiple of 16"
    );
    if m == 0 || k == 0 {
        return;
    }
    assert!(
        a.len() >= (m - 1) * lda + k && x.len() >= k && y.len() >= m,
        "dot_rows: extents"
    );
    dispatch!(
        isa,
        dot_rows(m, k, a.as_ptr(), lda, x.as_ptr(), y.as_mut_ptr())
    );
}

/// One LSTM cell update (gate order `i, f, g, o`, each `c.len()` long) in place on `c`, `h`.
///
/// # Panics
/// If `gates` is shorter than `4 * c.len()` or `h` shorter than `c`.
pub fn lstm_cell(isa: Isa, gates: &[f32], c: &mut [f32], h: &mut [f32]) {
    assert!(
        gates.len() >= 4 * c.len() && h.len() >= c.len(),
        "lstm_cell: extents"
    );
    dispatch!(isa, lstm_cell(gates, c, h));
}

/// Fills `set` with the active units of `max(z, 0)`. NaN counts as active so it propagates
/// instead of vanishing.
///
/// # Panics
/// If `z` is longer than the set's capacity.
pub fn relu_compact(isa: Isa, z: &[f32], set: &mut ActiveSet) {
    assert!(
        set.idx.len() >= z.len() && set.val.len() >= z.len(),
        "relu_compact: extents"
    );
    set.nnz = dispatch!(isa, relu_compact(z, &mut set.idx, &mut set.val));
    set.bound = z.len();
}

/// In-place `max(z, 0)`, keeping NaN.
pub fn relu(isa: Isa, z: &mut [f32]) {
    dispatch!(isa, relu(z));
}

/// `d = pre > 0 ? d : 0` element-wise (the ReLU derivative; NaN in `pre` keeps `d`).
///
/// # Panics
/// If `pre` is shorter than `d`.
pub fn relu_mask(isa: Isa, d: &mut [f32], pre: &[f32]) {
    assert!(pre.len() >= d.len(), "relu_mask: extents");
    dispatch!(isa, relu_mask(d, pre));
}

/// `out[i] = sum_{c < cols} a[i * ld + c]`.
///
/// # Panics
/// If `cols` is not a multiple of 16 or `a` is too short.
pub fn row_sums(isa: Isa, a: &[f32], ld: usize, cols: usize, out: &mut [f32]) {
    assert!(
        cols.is_multiple_of(16),
        "row_sums: cols = {cols} is not a multiple of 16"
    );
    if out.is_empty() || cols == 0 {
        out.fill(0.0);
        return;
    }
    assert!(a.len() >= (out.len() - 1) * ld + cols, "row_sums: extents");
    dispatch!(isa, row_sums(a.as_ptr(), ld, cols, out));
}

/// `e = (z - t) * mask; d = scale * e` over `z.len()` floats; returns `sum e^2`.
///
/// # Panics
/// If the length is not a multiple of 16 or the slices differ in length.
pub fn masked_error(
    isa: Isa,
    z: &[f32],
    t: &[f32],
    mask: &[f32],
    scale: f32,
    d: &mut [f32],
) -> f32 {
    let n = z.len();
    assert!(
        n.is_multiple_of(16),
        "masked_error: n = {n} is not a multiple of 16"
    );
    assert!(
        t.len() == n && mask.len() == n && d.len() == n,
        "masked_error: extents"
    );
    dispatch!(
        isa,
        masked_error(
            n,
            z.as_ptr(),
            t.as_ptr(),
            mask.as_ptr(),
            scale,
            d.as_mut_ptr()
        )
    )
}

/// `dst[c * ld_dst + r] = src[r * ld_src + c]` for `r < rows`, `c < cols`.
///
/// # Panics
/// If `rows` or `cols` is not a multiple of 16, or a matrix is too short.
pub fn transpose(
    isa: Isa,
    src: &[f32],
    ld_src: usize,
    rows: usize,
    cols: usize,
    dst: &mut [f32],
    ld_dst: usize,
) {
    assert!(
        rows.is_multiple_of(16) && cols.is_multiple_of(16),
        "transpose: {rows} x {cols}"
    );
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(ld_src >= cols && ld_dst >= rows, "transpose: strides");
    assert!(
        src.len() >= (rows - 1) * ld_src + cols && dst.len() >= (cols - 1) * ld_dst + rows,
        "transpose: extents"
    );
    dispatch!(isa, transpose(src, ld_src, rows, cols, dst, ld_dst));
}

/// The single-core FMA peak of `isa`: `iters` rounds of independent fused multiply-adds on
/// enough accumulators to hide the FMA latency (24 `zmm`, 12 `ymm`, 8 portable vectors), all in
/// registers. Returns `(flops, checksum)`: the FLOPs done (multiply and add counted separately)
/// and a value that depends on every accumulator, so the work cannot be optimised away. Time
/// it to get GFLOP/s (`kernel-bench` and `nmpc-bench` print it as `peak_gflops`). The
/// portable figure is no ceiling: its multiply and add are not fused, and on the Zen 5 of the
/// benchmarks it measured 25 GFLOP/s where the portable GEMMs of the online phase reached 49.
#[must_use]
pub fn fma_peak(isa: Isa, iters: usize) -> (f64, f32) {
    let (acc, lanes) = match isa.0 {
        IsaKind::Avx512 => (24, 16),
        IsaKind::Avx2 => (12, 8),
        IsaKind::Portable => (8, 8),
    };
    let sum = dispatch!(isa, fma_peak(iters));
    (2.0 * (iters * acc * lanes) as f64, sum)
}

/// Measures [`fma_peak`] of `isa`: the best of `reps` timed runs of `iters` rounds, in
/// GFLOP/s.
#[must_use]
pub fn measure_peak_gflops(isa: Isa, iters: usize, reps: usize) -> f64 {
    let mut best = 0.0f64;
    let mut sink = 0.0f32;
    for _ in 0..reps.max(1) {
        let t = std::time::Instant::now();
        let (flops, sum) = fma_peak(isa, iters);
        let s = t.elapsed().as_secs_f64();
        sink += sum;
        best = best.max(flops / s / 1e9);
    }
    std::hint::black_box(sink);
    best
}

/// The reference scalar functions the SIMD activations are built from (for tests).
pub mod scalar {
    /// Branch-free `exp` (see the kernel notes).
    #[must_use]
    pub fn exp(x: f32) -> f32 {
        super::generic::exp(x)
    }
    /// Logistic function.
    #[must_use]
    pub fn sigmoid(x: f32) -> f32 {
        super::generic::sigmoid(x)
    }
    /// Hyperbolic tangent.
    #[must_use]
    pub fn tanh(x: f32) -> f32 {
        super::generic::tanh(x)
    }
}

#[cfg(test)]
mod tests;
