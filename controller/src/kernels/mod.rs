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
        spmv = $snr:literal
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
                r: *const f32, ldr: usize, n: usize, y: *mut f32,
            ) {
                // SAFETY: forwarded contract of `generic::spmv`.
                unsafe { g::spmv::<S, $snr>(nnz, idx, val, r, ldr, n, y) }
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
                g::lstm_cell(gates, c, h)
            }

            $(#[$attr])*
            pub(super) unsafe fn relu_compact(z: &[f32], idx: &mut [u32], val: &mut [f32]) -> usize {
                g::relu_compact(z, idx, val)
            }

            $(#[$attr])*
            pub(super) unsafe fn relu(z: &mut [f32]) {
                g::relu(z)
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
isa_entries!(avx512, super::simd::Avx512, [#[target_feature(enable = "avx512f")]],
    m1 = 1 x 8, wide = 4 x 4 if nv >= 4, narrow = 8 x 1, spmv = 8);
#[cfg(target_arch = "x86_64")]
isa_entries!(avx2, super::simd::Avx2, [#[target_feature(enable = "avx2,fma")]],
    m1 = 1 x 8, wide = 2 x 4 if nv >= 4, narrow = 4 x 2, spmv = 8);
isa_entries!(portable, super::simd::Portable, [#[inline(never)]],
    m1 = 1 x 4, wide = 2 x 2 if nv >= 2, narrow = 2 x 1, spmv = 4);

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

/// `y[0..n] += sum_{t < nnz} val[t] * R[idx[t] * ldr .. + n]`.
///
/// # Panics
/// If `n` is not a multiple of 16, `y` is shorter than `n`, or a row is out of `r`.
pub fn spmv(isa: Isa, idx: &[u32], val: &[f32], r: &[f32], ldr: usize, n: usize, y: &mut [f32]) {
    assert!(
        n.is_multiple_of(16),
        "spmv: n = {n} is not a multiple of 16"
    );
    assert!(
        y.len() >= n && val.len() >= idx.len(),
        "spmv: y or val too short"
    );
    if n == 0 {
        return;
    }
    let rows_ok = idx
        .iter()
        .fold(true, |ok, &i| ok & (i as usize * ldr + n <= r.len()));
    assert!(rows_ok, "spmv: row index out of R");
    let nnz = idx.len();
    dispatch!(
        isa,
        spmv(
            nnz,
            idx.as_ptr(),
            val.as_ptr(),
            r.as_ptr(),
            ldr,
            n,
            y.as_mut_ptr()
        )
    );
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

/// Compacts the active units of `max(z, 0)` into `idx`/`val`; returns how many there are.
/// NaN counts as active so it propagates instead of vanishing.
///
/// # Panics
/// If `idx` or `val` is shorter than `z`.
pub fn relu_compact(isa: Isa, z: &[f32], idx: &mut [u32], val: &mut [f32]) -> usize {
    assert!(
        idx.len() >= z.len() && val.len() >= z.len(),
        "relu_compact: extents"
    );
    dispatch!(isa, relu_compact(z, idx, val))
}

/// In-place `max(z, 0)`, keeping NaN.
pub fn relu(isa: Isa, z: &mut [f32]) {
    dispatch!(isa, relu(z));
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
