//! 64-byte aligned `f32` buffers for weights and scratch.
//!
//! Every packed matrix and work vector in this crate lives in an [`AlignedBuf`], so SIMD rows
//! that start at a multiple of 16 floats never straddle a cache line. The buffer is allocated
//! once (in a constructor) and never grows.

use core::ops::{Deref, DerefMut};

/// One cache line of floats; the unit of allocation.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// A fixed-length, zero-initialised, 64-byte aligned `f32` buffer.
#[derive(Clone)]
pub struct AlignedBuf {
    lines: Vec<Line>,
    len: usize,
}

impl AlignedBuf {
    /// A buffer of `len` zeros (the allocation is rounded up to whole cache lines).
    #[must_use]
    pub fn zeros(len: usize) -> Self {
        Self {
            lines: vec![Line([0.0; 16]); len.div_ceil(16)],
            len,
        }
    }

    /// A buffer holding a copy of `data`.
    #[must_use]
    pub fn from_slice(data: &[f32]) -> Self {
        let mut b = Self::zeros(data.len());
        b.copy_from_slice(data);
        b
    }
}

impl Deref for AlignedBuf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        // SAFETY: `Line` is `repr(C)` over `[f32; 16]` with size 64 and no padding, so the
        // vector's storage is `16 * lines.len() >= len` contiguous, initialised floats.
        unsafe { core::slice::from_raw_parts(self.lines.as_ptr().cast::<f32>(), self.len) }
    }
}

impl DerefMut for AlignedBuf {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as in `deref`, and `&mut self` guarantees exclusive access.
        unsafe { core::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f32>(), self.len) }
    }
}

impl core::fmt::Debug for AlignedBuf {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "AlignedBuf(len = {})", self.len)
    }
}

/// Rounds `n` up to a multiple of 16 (one AVX-512 register of `f32`).
#[must_use]
pub const fn pad16(n: usize) -> usize {
    n.div_ceil(16) * 16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aligned_and_zeroed() {
        for len in [0, 1, 15, 16, 17, 300] {
            let b = AlignedBuf::zeros(len);
            assert_eq!(b.len(), len);
            assert_eq!(b.as_ptr() as usize % 64, 0);
            assert!(b.iter().all(|&x| x == 0.0));
        }
        assert_eq!(pad16(0), 0);
        assert_eq!(pad16(13), 16);
        assert_eq!(pad16(32), 32);
        assert_eq!(pad16(300), 304);
    }
}
