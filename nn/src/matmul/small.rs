//! Register-blocked AVX2/FMA kernels for products with a short side: the MLP's minibatch of 8
//! (PPO's CT-graph/Minigrid updates) and the actors' batches of 1–4 rows.
//!
//! The `gemm` crate packs both operands into panels before its microkernel runs; at these
//! sizes the packing costs as much as the arithmetic (18% and 28% of a CT8 PPO update). These
//! kernels read the operands where they lie, in the two layouts the linear layers use:
//!
//! ```text
//! dot form   C[i,j] = Σ_l A[i,l]·B[l,j]   A rows and B columns contiguous: y = x·Wᵀ
//! axpy form  C[i,:] = Σ_l A[i,l]·B[l,:]   B and C rows contiguous:          dx = dy·W, dW = dyᵀ·x
//! ```
//! Each element is accumulated in the same order whatever block it falls in (eight lanes over
//! `l` in steps of eight, the lanes summed in a fixed tree, then the tail in order; or one FMA
//! per `l` in order), so a row's result does not depend on the batch it came in.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::simd::Isa;

/// The longest short side these kernels take.
pub(super) const MAX_SHORT: usize = 16;

/// One operand: a pointer and its row and column strides in elements.
#[derive(Clone, Copy)]
pub(super) struct Operand {
    pub ptr: *const f32,
    pub rs: isize,
    pub cs: isize,
}

/// `c ← alpha·c + beta·a·b` for `a: [m, k]`, `b: [k, n]`, `c: [m, n]` (row stride `c_rs`,
/// unit column stride), when a kernel here fits the shapes and layouts; `false` otherwise,
/// with nothing written.
///
/// # Safety
/// Every element `ptr + i·rs + j·cs` of the three operands within their shapes must be
/// valid, `c`'s for writes, and `c` must not overlap `a` or `b`.
pub(super) unsafe fn try_gemm(
    shape: (usize, usize, usize),
    c: *mut f32,
    c_rs: isize,
    alpha: f32,
    a: Operand,
    b: Operand,
    beta: f32,
) -> bool {
    // SAFETY: passed through from the caller.
    unsafe { try_gemm_on(crate::simd::isa(), shape, c, c_rs, alpha, a, b, beta) }
}

/// [`try_gemm`] with at most `isa` (the gemm crate takes products it does not).
///
/// # Safety
/// As [`try_gemm`].
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn try_gemm_on(
    isa: Isa,
    (m, n, k): (usize, usize, usize),
    c: *mut f32,
    c_rs: isize,
    alpha: f32,
    a: Operand,
    b: Operand,
    beta: f32,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // Within what the CPU has, whatever the caller asks for.
        let isa = isa.min(crate::simd::detected_isa());
        if isa < Isa::Avx2 {
            return false;
        }
        let avx512 = isa == Isa::Avx512;
        let out = Out {
            c,
            c_rs,
            alpha,
            beta,
        };
        if m <= MAX_SHORT && a.cs == 1 && b.rs == 1 {
            // SAFETY: AVX2 and FMA (and AVX-512F where taken) are present; the caller
            // vouches for the operands.
            unsafe {
                if avx512 {
                    dot_form_avx512((m, n, k), out, a, b);
                } else {
                    dot_form((m, n, k), out, a, b);
                }
            }
            return true;
        }
        if (m <= MAX_SHORT || k <= MAX_SHORT) && b.cs == 1 {
            // SAFETY: as above.
            unsafe {
                if avx512 {
                    axpy_form_avx512((m, n, k), out, a, b);
                } else {
                    axpy_form((m, n, k), out, a, b);
                }
            }
            return true;
        }
        false
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (isa, (m, n, k), c, c_rs, alpha, a, b, beta);
        false
    }
}

/// Where results go: `c ← alpha·c + beta·acc`, `c` unread when `alpha = 0`.
#[derive(Clone, Copy)]
struct Out {
    c: *mut f32,
    c_rs: isize,
    alpha: f32,
    beta: f32,
}

impl Out {
    #[inline(always)]
    unsafe fn store(self, i: usize, j: usize, acc: f32) {
        // SAFETY: (i, j) lies in C (the kernels' loops stay within m × n).
        unsafe {
            let p = self.c.offset(i as isize * self.c_rs + j as isize);
            *p = if self.alpha == 0.0 {
                self.beta * acc
            } else {
                self.alpha.mul_add(*p, self.beta * acc)
            };
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store8(self, i: usize, j: usize, acc: __m256) {
        // SAFETY: the 8 elements (i, j..j+8) lie in C; AVX is present in the callers.
        unsafe {
            let p = self.c.offset(i as isize * self.c_rs + j as isize);
            let scaled = _mm256_mul_ps(_mm256_set1_ps(self.beta), acc);
            let v = if self.alpha == 0.0 {
                scaled
            } else {
                _mm256_fmadd_ps(_mm256_set1_ps(self.alpha), _mm256_loadu_ps(p), scaled)
            };
            _mm256_storeu_ps(p, v);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store16(self, i: usize, j: usize, acc: __m512) {
        // SAFETY: the 16 elements (i, j..j+16) lie in C; AVX-512F is present in the callers.
        unsafe {
            let p = self.c.offset(i as isize * self.c_rs + j as isize);
            let scaled = _mm512_mul_ps(_mm512_set1_ps(self.beta), acc);
            let v = if self.alpha == 0.0 {
                scaled
            } else {
                _mm512_fmadd_ps(_mm512_set1_ps(self.alpha), _mm512_loadu_ps(p), scaled)
            };
            _mm512_storeu_ps(p, v);
        }
    }
}

/// `C[i,j] = Σ_l A[i,l]·B[l,j]` with `A` rows and `B` columns contiguous: blocks of 4 rows
/// × 2 columns, or 1 row × 8 columns for single rows, eight accumulators either way (two FMAs
/// per cycle at a latency of four need eight in flight).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_form((m, n, k): (usize, usize, usize), out: Out, a: Operand, b: Operand) {
    let mut i = 0;
    // SAFETY (all calls): the blocks stay within m × n; the caller vouches for the rest.
    unsafe {
        while i + 4 <= m {
            dot_rows::<4, 2>(i, (n, k), out, a, b);
            i += 4;
        }
        while i < m {
            dot_rows::<1, 8>(i, (n, k), out, a, b);
            i += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot_rows<const R: usize, const J: usize>(
    i: usize,
    (n, k): (usize, usize),
    out: Out,
    a: Operand,
    b: Operand,
) {
    let mut j = 0;
    // SAFETY: as in `dot_form`.
    unsafe {
        while j + J <= n {
            dot_block::<R, J>(i, j, k, out, a, b);
            j += J;
        }
        while j < n {
            dot_block::<R, 1>(i, j, k, out, a, b);
            j += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot_block<const R: usize, const J: usize>(
    i: usize,
    j: usize,
    k: usize,
    out: Out,
    a: Operand,
    b: Operand,
) {
    // SAFETY: rows i..i+R of A and columns j..j+J of B exist, each `k` long and contiguous.
    unsafe {
        let row = |r: usize| a.ptr.offset((i + r) as isize * a.rs);
        let col = |c: usize| b.ptr.offset((j + c) as isize * b.cs);
        let mut acc = [[_mm256_setzero_ps(); J]; R];
        let main = k / 8 * 8;
        let mut l = 0;
        while l < main {
            let mut bv = [_mm256_setzero_ps(); J];
            for (c, v) in bv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(col(c).add(l));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let av = _mm256_loadu_ps(row(r).add(l));
                for (acc, &bv) in acc.iter_mut().zip(&bv) {
                    *acc = _mm256_fmadd_ps(av, bv, *acc);
                }
            }
            l += 8;
        }
        for (r, acc) in acc.iter().enumerate() {
            for (c, &acc) in acc.iter().enumerate() {
                let mut sum = hsum(acc);
                for l in main..k {
                    sum = (*row(r).add(l)).mul_add(*col(c).add(l), sum);
                }
                out.store(i + r, j + c, sum);
            }
        }
    }
}

/// The eight lanes of `v` added as ((0+4)+(2+6)) + ((1+5)+(3+7)).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn hsum(v: __m256) -> f32 {
    // SAFETY: AVX is present in every caller.
    unsafe {
        let quad = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let pair = _mm_add_ps(quad, _mm_movehl_ps(quad, quad));
        _mm_cvtss_f32(_mm_add_ss(pair, _mm_shuffle_ps(pair, pair, 1)))
    }
}

/// `C[i,:] = Σ_l A[i,l]·B[l,:]` with `B` and `C` rows contiguous: blocks of 4 rows × 16
/// columns (eight accumulators; each `l` costs two loads of B, four broadcasts of A and eight
/// FMAs), then 8-column and single-column edges.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn axpy_form((m, n, k): (usize, usize, usize), out: Out, a: Operand, b: Operand) {
    let mut i = 0;
    // SAFETY (all calls): the blocks stay within m × n; the caller vouches for the rest.
    unsafe {
        while i + 4 <= m {
            axpy_rows::<4>(i, (n, k), out, a, b);
            i += 4;
        }
        while i < m {
            axpy_rows::<1>(i, (n, k), out, a, b);
            i += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn axpy_rows<const R: usize>(
    i: usize,
    (n, k): (usize, usize),
    out: Out,
    a: Operand,
    b: Operand,
) {
    let mut j = 0;
    // SAFETY: as in `axpy_form`.
    unsafe {
        while j + 16 <= n {
            axpy_block::<R, 2>(i, j, k, out, a, b);
            j += 16;
        }
        if j + 8 <= n {
            axpy_block::<R, 1>(i, j, k, out, a, b);
            j += 8;
        }
        for j in j..n {
            for r in 0..R {
                let mut sum = 0.0f32;
                for l in 0..k {
                    let x = *a.ptr.offset((i + r) as isize * a.rs + l as isize * a.cs);
                    sum = x.mul_add(*b.ptr.offset(l as isize * b.rs + j as isize), sum);
                }
                out.store(i + r, j, sum);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn axpy_block<const R: usize, const V: usize>(
    i: usize,
    j: usize,
    k: usize,
    out: Out,
    a: Operand,
    b: Operand,
) {
    // SAFETY: rows i..i+R of A (k long) and columns j..j+8V of B's k rows exist.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for l in 0..k {
            let b_row = b.ptr.offset(l as isize * b.rs + j as isize);
            let mut bv = [_mm256_setzero_ps(); V];
            for (v, bv) in bv.iter_mut().enumerate() {
                *bv = _mm256_loadu_ps(b_row.add(8 * v));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_ps(*a.ptr.offset((i + r) as isize * a.rs + l as isize * a.cs));
                for (acc, &bv) in acc.iter_mut().zip(&bv) {
                    *acc = _mm256_fmadd_ps(x, bv, *acc);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, &acc) in acc.iter().enumerate() {
                out.store8(i + r, j + 8 * v, acc);
            }
        }
    }
}

// AVX-512F versions of both forms. They keep the AVX2 kernels' per-element order, so that a
// result is the same bits on either kind of CPU and in any batch: the dot form holds two rows
// per register, eight lanes each (the AVX2 lane layout, reduced by the same [`hsum`]), and
// the axpy form is the same FMA chain per element, sixteen columns wide.

/// [`dot_form`] with pairs of `A` rows in one register: blocks of 8 rows × 3 columns
/// (twelve accumulators), then 2 rows × 3 columns; a last odd row goes to the AVX2 kernel.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn dot_form_avx512((m, n, k): (usize, usize, usize), out: Out, a: Operand, b: Operand) {
    let mut i = 0;
    // SAFETY (all calls): the blocks stay within m × n; the caller vouches for the rest.
    unsafe {
        while i + 8 <= m {
            dot_pairs::<4>(i, (n, k), out, a, b);
            i += 8;
        }
        while i + 2 <= m {
            dot_pairs::<1>(i, (n, k), out, a, b);
            i += 2;
        }
        if i < m {
            dot_rows::<1, 8>(i, (n, k), out, a, b);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot_pairs<const P: usize>(
    i: usize,
    (n, k): (usize, usize),
    out: Out,
    a: Operand,
    b: Operand,
) {
    let mut j = 0;
    // SAFETY: as in `dot_form_avx512`.
    unsafe {
        while j + 3 <= n {
            dot_pair_block::<P, 3>(i, j, k, out, a, b);
            j += 3;
        }
        while j < n {
            dot_pair_block::<P, 1>(i, j, k, out, a, b);
            j += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn dot_pair_block<const P: usize, const J: usize>(
    i: usize,
    j: usize,
    k: usize,
    out: Out,
    a: Operand,
    b: Operand,
) {
    // SAFETY: rows i..i+2P of A and columns j..j+J of B exist, each `k` long and contiguous.
    unsafe {
        let row = |r: usize| a.ptr.offset((i + r) as isize * a.rs);
        let col = |c: usize| b.ptr.offset((j + c) as isize * b.cs);
        let mut acc = [[_mm512_setzero_ps(); J]; P];
        let main = k / 8 * 8;
        let mut l = 0;
        while l < main {
            let mut bv = [_mm512_setzero_ps(); J];
            for (c, v) in bv.iter_mut().enumerate() {
                let half = _mm256_castps_pd(_mm256_loadu_ps(col(c).add(l)));
                *v = _mm512_castpd_ps(_mm512_broadcast_f64x4(half));
            }
            for (p, acc) in acc.iter_mut().enumerate() {
                let lo = _mm256_castps_pd(_mm256_loadu_ps(row(2 * p).add(l)));
                let hi = _mm256_castps_pd(_mm256_loadu_ps(row(2 * p + 1).add(l)));
                let av = _mm512_castpd_ps(_mm512_insertf64x4(_mm512_castpd256_pd512(lo), hi, 1));
                for (acc, &bv) in acc.iter_mut().zip(&bv) {
                    *acc = _mm512_fmadd_ps(av, bv, *acc);
                }
            }
            l += 8;
        }
        for (p, acc) in acc.iter().enumerate() {
            for (c, &acc) in acc.iter().enumerate() {
                let halves = [
                    _mm512_castps512_ps256(acc),
                    _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(acc), 1)),
                ];
                for (h, &half) in halves.iter().enumerate() {
                    let r = 2 * p + h;
                    let mut sum = hsum(half);
                    for l in main..k {
                        sum = (*row(r).add(l)).mul_add(*col(c).add(l), sum);
                    }
                    out.store(i + r, j + c, sum);
                }
            }
        }
    }
}

/// [`axpy_form`] sixteen columns per register: blocks of 8 rows × 32 columns (sixteen
/// accumulators; each `l` costs two loads of B, eight broadcasts of A and sixteen FMAs),
/// then 16-column blocks; the last columns go to the AVX2 kernel's edges.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn axpy_form_avx512((m, n, k): (usize, usize, usize), out: Out, a: Operand, b: Operand) {
    let mut i = 0;
    // SAFETY (all calls): the blocks stay within m × n; the caller vouches for the rest.
    unsafe {
        while i + 8 <= m {
            axpy_rows_avx512::<8>(i, (n, k), out, a, b);
            i += 8;
        }
        while i + 4 <= m {
            axpy_rows_avx512::<4>(i, (n, k), out, a, b);
            i += 4;
        }
        while i < m {
            axpy_rows_avx512::<1>(i, (n, k), out, a, b);
            i += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn axpy_rows_avx512<const R: usize>(
    i: usize,
    (n, k): (usize, usize),
    out: Out,
    a: Operand,
    b: Operand,
) {
    let mut j = 0;
    // SAFETY: as in `axpy_form_avx512`.
    unsafe {
        while j + 32 <= n {
            axpy_block_avx512::<R, 2>(i, j, k, out, a, b);
            j += 32;
        }
        if j + 16 <= n {
            axpy_block_avx512::<R, 1>(i, j, k, out, a, b);
            j += 16;
        }
        if j + 8 <= n {
            axpy_block::<R, 1>(i, j, k, out, a, b);
            j += 8;
        }
        for j in j..n {
            for r in 0..R {
                let mut sum = 0.0f32;
                for l in 0..k {
                    let x = *a.ptr.offset((i + r) as isize * a.rs + l as isize * a.cs);
                    sum = x.mul_add(*b.ptr.offset(l as isize * b.rs + j as isize), sum);
                }
                out.store(i + r, j, sum);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn axpy_block_avx512<const R: usize, const V: usize>(
    i: usize,
    j: usize,
    k: usize,
    out: Out,
    a: Operand,
    b: Operand,
) {
    // SAFETY: rows i..i+R of A (k long) and columns j..j+16V of B's k rows exist.
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for l in 0..k {
            let b_row = b.ptr.offset(l as isize * b.rs + j as isize);
            let mut bv = [_mm512_setzero_ps(); V];
            for (v, bv) in bv.iter_mut().enumerate() {
                *bv = _mm512_loadu_ps(b_row.add(16 * v));
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.ptr.offset((i + r) as isize * a.rs + l as isize * a.cs));
                for (acc, &bv) in acc.iter_mut().zip(&bv) {
                    *acc = _mm512_fmadd_ps(x, bv, *acc);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, &acc) in acc.iter().enumerate() {
                out.store16(i + r, j + 16 * v, acc);
            }
        }
    }
}
