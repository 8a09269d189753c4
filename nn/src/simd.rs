//! Runtime CPU dispatch for the element-wise hot loops (mask combination, straight-through
//! gradients, optimiser updates, norms).
//!
//! The crate is built for baseline x86-64 (SSE2), so that one binary runs anywhere;
//! [`with_avx2!`] re-compiles a loop for AVX-512 and for AVX2 and takes the widest path the
//! CPU has. The loops do the same IEEE operations in the same order per element (no FMA
//! contraction, and reductions keep their explicit lane layout), so every path gives
//! bit-identical results. [`set_isa_cap`] narrows the choice process-wide, so that one
//! machine can test (`tests/isa_paths.rs`) and time (`maskrl bench ... --isa avx2`) the
//! paths another would take: the AVX2 loops once ran scalar unnoticed on AVX-512 machines.

/// The instruction sets the hand-vectorised paths may use, narrowest first. Every path gives
/// the same bits; [`set_isa_cap`] narrows the choice, so that a machine with AVX-512 can
/// test and time its AVX2 and portable paths too.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Baseline x86-64 (SSE2) or another architecture: the loops as the compiler makes them.
    Portable,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F (with AVX2 and FMA).
    Avx512,
}

impl Isa {
    /// The widest level this CPU has.
    pub fn detected() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx2") && has!("fma") {
                return Isa::Avx512;
            }
            if has!("avx2") && has!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// The lower-case name (`portable`, `avx2`, `avx512`).
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

/// The cap [`set_isa_cap`] set, as `Isa as u8`; none (the widest) until then.
static CAP: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(Isa::Avx512 as u8);

/// Lets the vectorised paths use at most `cap` from now on, process-wide (team threads
/// included); returns the level now in use, `cap` or the CPU's widest if that is narrower.
pub fn set_isa_cap(cap: Isa) -> Isa {
    CAP.store(cap as u8, std::sync::atomic::Ordering::Relaxed);
    isa()
}

/// The level the vectorised paths use: the CPU's widest, within the cap.
#[inline]
pub fn isa() -> Isa {
    let cap = match CAP.load(std::sync::atomic::Ordering::Relaxed) {
        0 => Isa::Portable,
        1 => Isa::Avx2,
        _ => Isa::Avx512,
    };
    detected_isa().min(cap)
}

/// [`Isa::detected`], found once.
#[inline]
pub(crate) fn detected_isa() -> Isa {
    static DETECTED: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(Isa::detected)
}

/// Evaluates `$body` in a function compiled with AVX-512F, else AVX2, enabled when the CPU
/// supports it (and [`isa`] allows it), else as plain code. `$body` must be safe code; it is
/// inlined into each path.
macro_rules! with_avx2 {
    ($body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            match $crate::simd::isa() {
                $crate::simd::Isa::Avx512 => {
                    #[target_feature(enable = "avx512f,avx2,fma")]
                    #[inline]
                    unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
                        f()
                    }
                    // SAFETY: AVX-512F (and with it AVX2) is present; the body is safe code.
                    #[allow(unused_unsafe)]
                    let out = unsafe { avx512(|| $body) };
                    out
                }
                $crate::simd::Isa::Avx2 => {
                    #[target_feature(enable = "avx2,fma")]
                    #[inline]
                    unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
                        f()
                    }
                    // SAFETY: AVX2 is present (checked by `isa`); the body is safe code.
                    #[allow(unused_unsafe)]
                    let out = unsafe { avx2(|| $body) };
                    out
                }
                $crate::simd::Isa::Portable => $body,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}
pub(crate) use with_avx2;

const LANES: usize = 8;
/// The block length of every blocked sum here (and of the fused mask-bank passes that must
/// reproduce them).
pub(crate) const BLOCK: usize = 1024;

/// `Σ a ⊙ b` alone: the reference [`dots`] must match bit for bit.
#[cfg(test)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    with_avx2!(blocked_sum(a, b) as f32)
}

/// `Σ a²`, accumulated as every blocked sum here, returned in f64.
pub(crate) fn sum_sq(a: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if isa() >= Isa::Avx2 {
        // SAFETY: AVX2 is present.
        return unsafe { fast::sum_sq(a) };
    }
    blocked_sum(a, a)
}

/// `Σ a²` of each [`BLOCK`]-long block of `a` (the last may be shorter) into `out`, each as
/// [`sum_sq`] forms it, so that `out` added in order from zero is `sum_sq(a)`.
pub(crate) fn block_squares(a: &[f32], out: &mut [f64]) {
    debug_assert_eq!(out.len(), a.len().div_ceil(BLOCK));
    #[cfg(target_arch = "x86_64")]
    if isa() >= Isa::Avx2 {
        // SAFETY: AVX2 is present.
        return unsafe { fast::block_squares(a, out) };
    }
    for (o, block) in out.iter_mut().zip(a.chunks(BLOCK)) {
        *o = block_sum(block, block);
    }
}

/// `totals[j] += Σ a ⊙ bs[j]` over one block (at most [`BLOCK`] entries), each sum exactly
/// as [`block_sum`] forms it, the `bs` in groups of four so that four accumulations are in
/// flight instead of one (each is a chain of dependent adds).
#[inline]
pub(crate) fn block_dots(a: &[f32], bs: &[&[f32]], totals: &mut [f64]) {
    debug_assert!(a.len() <= BLOCK && bs.iter().all(|b| b.len() == a.len()));
    debug_assert_eq!(bs.len(), totals.len());
    #[cfg(target_arch = "x86_64")]
    if isa() >= Isa::Avx2 {
        // SAFETY: AVX2 is present.
        return unsafe { fast::block_dots(a, bs, totals) };
    }
    for (total, b) in totals.iter_mut().zip(bs) {
        *total += block_sum(a, b);
    }
}

/// The lanes and the tail of one block added as [`block_sum`] adds them.
#[inline(always)]
fn finish(acc: [f32; LANES], a_tail: &[f32], b_tail: &[f32]) -> f64 {
    let tail: f32 = a_tail.iter().zip(b_tail).map(|(&x, &y)| x * y).sum();
    acc.iter().map(|&v| v as f64).sum::<f64>() + tail as f64
}

/// AVX2 forms of the blocked sums: one `__m256` per block's eight lanes, the same multiply
/// and add per lane in the same order, so the same bits as the portable loops.
#[cfg(target_arch = "x86_64")]
mod fast {
    use std::arch::x86_64::*;

    use super::{BLOCK, LANES, finish};

    /// Lanes of `acc` as an array.
    #[inline(always)]
    unsafe fn lanes(acc: __m256) -> [f32; LANES] {
        let mut out = [0.0f32; LANES];
        // SAFETY: `out` holds eight floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), acc) };
        out
    }

    /// Σ a ⊙ b over the first `main` entries of `N` pairs at once, one accumulator each.
    #[inline(always)]
    unsafe fn chains<const N: usize>(
        a: [*const f32; N],
        b: [*const f32; N],
        main: usize,
    ) -> [__m256; N] {
        // SAFETY: AVX is present in every caller.
        let mut acc = [unsafe { _mm256_setzero_ps() }; N];
        let mut i = 0;
        while i < main {
            for q in 0..N {
                // SAFETY: the caller's slices hold `main` entries.
                unsafe {
                    let x = _mm256_loadu_ps(a[q].add(i));
                    let y = _mm256_loadu_ps(b[q].add(i));
                    acc[q] = _mm256_add_ps(acc[q], _mm256_mul_ps(x, y));
                }
            }
            i += LANES;
        }
        acc
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn block_dots(a: &[f32], bs: &[&[f32]], totals: &mut [f64]) {
        let main = a.len() / LANES * LANES;
        let group = |bs: &[&[f32]], totals: &mut [f64]| {
            macro_rules! run {
                ($n:literal) => {{
                    let b: [*const f32; $n] = std::array::from_fn(|q| bs[q].as_ptr());
                    // SAFETY: every slice holds `a.len() >= main` entries.
                    let acc = unsafe { chains::<$n>([a.as_ptr(); $n], b, main) };
                    for q in 0..$n {
                        // SAFETY: AVX is present.
                        let l = unsafe { lanes(acc[q]) };
                        totals[q] += finish(l, &a[main..], &bs[q][main..]);
                    }
                }};
            }
            match bs.len() {
                1 => run!(1),
                2 => run!(2),
                3 => run!(3),
                _ => run!(4),
            }
        };
        for (bs, totals) in bs.chunks(4).zip(totals.chunks_mut(4)) {
            group(bs, totals);
        }
    }

    /// Four full blocks at a time, the block sums added in block order.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn sum_sq(a: &[f32]) -> f64 {
        let mut total = 0.0f64;
        // SAFETY: AVX2 is present (this function's own requirement).
        unsafe { each_block_square(a, |sq| total += sq) };
        total
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn block_squares(a: &[f32], out: &mut [f64]) {
        let mut out = out.iter_mut();
        // SAFETY: AVX2 is present.
        unsafe {
            each_block_square(a, |sq| *out.next().expect("one entry per block") = sq);
        }
    }

    /// Calls `f` with each block's `Σ a²` in block order, four full blocks in flight at once.
    #[inline(always)]
    unsafe fn each_block_square(a: &[f32], mut f: impl FnMut(f64)) {
        let mut quads = a.chunks_exact(4 * BLOCK);
        for quad in &mut quads {
            let p: [*const f32; 4] = std::array::from_fn(|q| quad[q * BLOCK..].as_ptr());
            // SAFETY: each pointer starts a full block of `quad`.
            let acc = unsafe { chains::<4>(p, p, BLOCK) };
            for acc in acc {
                // SAFETY: AVX is present.
                f(finish(unsafe { lanes(acc) }, &[], &[]));
            }
        }
        for block in quads.remainder().chunks(BLOCK) {
            let main = block.len() / LANES * LANES;
            // SAFETY: the block holds `main` entries.
            let acc = unsafe { chains::<1>([block.as_ptr()], [block.as_ptr()], main) };
            // SAFETY: AVX is present.
            f(finish(
                unsafe { lanes(acc[0]) },
                &block[main..],
                &block[main..],
            ));
        }
    }
}

/// `Σ a ⊙ b_j` for every `b_j` (eight f32 lanes per block of 1024 entries, the block sums
/// added in f64, so the rounding error does not grow with the length), in one pass over `a`:
/// each 4 KB block of `a` is read once for all `b_j` while it sits in L1 (MASK LC's β
/// gradients take one such sum per earlier mask, over every weight of a layer). The fused
/// mask-bank backward must reproduce it; this is its reference.
#[cfg(test)]
pub(crate) fn dots(a: &[f32], bs: &[&[f32]]) -> Vec<f32> {
    debug_assert!(bs.iter().all(|b| b.len() == a.len()));
    with_avx2!({
        let mut totals = vec![0.0f64; bs.len()];
        for start in (0..a.len()).step_by(BLOCK) {
            let end = (start + BLOCK).min(a.len());
            for (total, b) in totals.iter_mut().zip(bs) {
                *total += block_sum(&a[start..end], &b[start..end]);
            }
        }
        totals.into_iter().map(|t| t as f32).collect()
    })
}

/// `Σ a ⊙ b` block by block, the block sums added in f64 in order (`Σ a²` is `(a, a)`).
#[inline(always)]
fn blocked_sum(a: &[f32], b: &[f32]) -> f64 {
    a.chunks(BLOCK)
        .zip(b.chunks(BLOCK))
        .fold(0.0f64, |total, (a, b)| total + block_sum(a, b))
}

/// One block's `Σ a ⊙ b`: eight f32 lanes, then the lanes and the tail added in f64 — the
/// portable form the AVX2 kernels of `fast` reproduce.
#[inline(always)]
fn block_sum(a: &[f32], b: &[f32]) -> f64 {
    let mut acc = [0.0f32; LANES];
    let (a_main, a_tail) = a.split_at(a.len() / LANES * LANES);
    let (b_main, b_tail) = b.split_at(a_main.len());
    for (x, y) in a_main.chunks_exact(LANES).zip(b_main.chunks_exact(LANES)) {
        for lane in 0..LANES {
            acc[lane] += x[lane] * y[lane];
        }
    }
    finish(acc, a_tail, b_tail)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocked_sums_match_f64_references() {
        for n in [0, 1, 7, 8, 9, 1023, 1024, 1025, 5000] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            let b: Vec<f32> = (0..n)
                .map(|i| ((i * 13 % 89) as f32 - 44.0) / 3.0)
                .collect();
            let want: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            // f32 lanes within a block: the error scales with Σ|a·b|, not with the (cancelling) sum.
            let magnitude: f64 = a
                .iter()
                .zip(&b)
                .map(|(&x, &y)| (x as f64 * y as f64).abs())
                .sum();
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() <= 1e-6 * (1.0 + magnitude),
                "n={n}: {got} vs {want}"
            );
            let want_sq: f64 = a.iter().map(|&x| x as f64 * x as f64).sum();
            let got_sq = sum_sq(&a);
            assert!((got_sq - want_sq).abs() <= 1e-5 * (1.0 + want_sq), "n={n}");
        }
    }

    #[test]
    fn both_paths_agree_bit_for_bit() {
        let a: Vec<f32> = (0..3000)
            .map(|i| ((i * 7919 % 1013) as f32).sin())
            .collect();
        let b: Vec<f32> = (0..3000)
            .map(|i| ((i * 104_729 % 997) as f32).cos())
            .collect();
        let plain = blocked_sum(&a, &b) as f32;
        assert_eq!(dot(&a, &b).to_bits(), plain.to_bits());
    }

    /// `a` and `n_b` vectors `b_j` of length `n`, of varied signs and magnitudes.
    fn dot_inputs(n: usize, n_b: usize) -> (Vec<f32>, Vec<Vec<f32>>) {
        let a = (0..n)
            .map(|i| ((i * 31 % 97) as f32 - 48.0) / 9.0)
            .collect();
        let bs = (0..n_b)
            .map(|j| {
                (0..n)
                    .map(|i| ((i * (j + 5)) % 53) as f32 / 17.0 - 1.5)
                    .collect()
            })
            .collect();
        (a, bs)
    }

    #[test]
    fn fast_sums_are_the_portable_ones_bit_for_bit() {
        for n in [0usize, 3, 8, 1000, 1024, 4096, 4099, 5 * 1024 + 17, 111_200] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 7919 % 1013) as f32).sin() * 3.0)
                .collect();
            let want = blocked_sum(&a, &a);
            assert_eq!(sum_sq(&a).to_bits(), want.to_bits(), "n={n}");
            let mut blocks = vec![0.0; n.div_ceil(BLOCK)];
            block_squares(&a, &mut blocks);
            let added = blocks.iter().fold(0.0f64, |t, &v| t + v);
            assert_eq!(added.to_bits(), want.to_bits(), "n={n}");
        }
        for n in [0, 5, 8, 1023, 1024] {
            for n_b in 1..=9 {
                let (a, bs) = dot_inputs(n, n_b);
                let refs: Vec<&[f32]> = bs.iter().map(Vec::as_slice).collect();
                let mut got = vec![0.25f64; n_b];
                block_dots(&a, &refs, &mut got);
                let want: Vec<u64> = refs
                    .iter()
                    .map(|b| (0.25 + block_sum(&a, b)).to_bits())
                    .collect();
                assert_eq!(
                    got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    want,
                    "n={n} slots={n_b}"
                );
            }
        }
    }

    #[test]
    fn dots_are_each_dot_bit_for_bit() {
        for n in [0, 5, 1024, 2500] {
            let (a, bs) = dot_inputs(n, 3);
            let refs: Vec<&[f32]> = bs.iter().map(Vec::as_slice).collect();
            let each: Vec<u32> = refs.iter().map(|b| dot(&a, b).to_bits()).collect();
            let all: Vec<u32> = dots(&a, &refs).iter().map(|v| v.to_bits()).collect();
            assert_eq!(all, each, "n={n}");
        }
    }
}
