//! Matrix products over ndarray views, computed by the `gemm` crate (AVX-512/AVX2 kernels
//! picked at run time), with an explicit thread count; products with a short side (a batch of
//! up to 16 rows) by the register-blocked AVX2/FMA kernels of `small.rs` instead, on one
//! thread (they take microseconds).
//!
//! ```text
//! C ← alpha·C + beta·A·B        A: [m, k], B: [k, n], C: [m, n]
//! ```
//! Any strides work, negative ones included, so transposes are just `a.t()`.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use ndarray::{ArrayView2, ArrayViewMut2, Axis};

use crate::error::{Error, Result};
use crate::team::{self, Team};

mod small;

/// How many threads a kernel may use.
///
/// A learner's products use every core (the batch-640 conv step: 106 ms on one thread, 63 on
/// two); actors and the evaluator use one. Products with a short side (the MLP's batch of 8,
/// actors' batches) take the small kernels whatever the count, on one thread or shared out to
/// a [`Team`] by [`gemm_team`]: through rayon a second thread made them 2–4× slower.
/// The process's thread budget (0: none, every core).
static THREAD_BUDGET: AtomicUsize = AtomicUsize::new(0);

/// Caps [`Threads::all_cores`] for this process at `threads` (`None` lifts the cap). A process
/// that shares its cores with others (a learner beside its actors, several runs on one host)
/// takes its share here, so that no pass waits on a team member that has no core to run on.
/// Set it before building networks: those built earlier keep their count.
pub fn set_thread_budget(threads: Option<usize>) {
    THREAD_BUDGET.store(threads.map_or(0, |n| n.max(1)), Ordering::Relaxed);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Threads {
    n: usize,
}

impl Threads {
    /// One thread: no rayon, no synchronisation.
    pub const fn single() -> Self {
        Self { n: 1 }
    }

    /// `n` threads from rayon's global pool; `n = 0` is read as 1.
    pub fn new(n: usize) -> Self {
        Self { n: n.max(1) }
    }

    /// Every core this process may use (the learner's default): the cores the OS reports,
    /// capped by the process's thread budget ([`set_thread_budget`]).
    pub fn all_cores() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        match THREAD_BUDGET.load(Ordering::Relaxed) {
            0 => Self::new(cores),
            budget => Self::new(budget.min(cores)),
        }
    }

    /// The thread count.
    pub fn count(self) -> usize {
        self.n
    }

    /// Whether more than one thread may run.
    pub fn is_parallel(self) -> bool {
        self.n > 1
    }

    pub(crate) fn parallelism(self) -> gemm::Parallelism {
        if self.n == 1 {
            gemm::Parallelism::None
        } else {
            gemm::Parallelism::Rayon(self.n)
        }
    }
}

/// `c ← alpha·c + beta·a·b`.
///
/// With `alpha = 0` the old contents of `c` are not read (they may be uninitialised garbage or
/// NaN), as in BLAS.
pub fn gemm(
    alpha: f32,
    c: &mut ArrayViewMut2<'_, f32>,
    beta: f32,
    a: ArrayView2<'_, f32>,
    b: ArrayView2<'_, f32>,
    threads: Threads,
) -> Result<()> {
    let (m, k) = a.dim();
    let (kb, n) = b.dim();
    if kb != k {
        return Err(Error::shape("gemm rhs", &[kb, n], &[k, n]));
    }
    if c.dim() != (m, n) {
        return Err(Error::shape("gemm dst", c.shape(), &[m, n]));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        // The product is empty: only the scaling of `c` remains.
        if alpha == 0.0 {
            c.fill(0.0);
        } else {
            c.mapv_inplace(|v| alpha * v);
        }
        return Ok(());
    }
    let [c_rs, c_cs] = strides2(c.strides());
    let [a_rs, a_cs] = strides2(a.strides());
    let [b_rs, b_cs] = strides2(b.strides());
    // SAFETY (both kernels): the three pointers come from live ndarray views whose shapes
    // were checked above ([m,k], [k,n], [m,n]), so every `ptr + i·rs + j·cs` a kernel touches
    // lies inside its view. `c` is borrowed mutably, so it cannot alias `a` or `b` (both
    // shared borrows).
    if c_cs == 1 {
        let operand = |ptr, [rs, cs]: [isize; 2]| small::Operand { ptr, rs, cs };
        let done = unsafe {
            small::try_gemm(
                (m, n, k),
                c.as_mut_ptr(),
                c_rs,
                alpha,
                operand(a.as_ptr(), [a_rs, a_cs]),
                operand(b.as_ptr(), [b_rs, b_cs]),
                beta,
            )
        };
        if done {
            return Ok(());
        }
    }
    // SAFETY: see above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            c_cs,
            c_rs,
            alpha != 0.0,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            alpha,
            beta,
            false,
            false,
            false,
            threads.parallelism(),
        );
    }
    Ok(())
}

/// Columns per part when products are shared out to a team: whole blocks of the kernels.
const TEAM_COLUMNS: usize = 32;

/// One product `c ← alpha·c + beta·a·b` for [`gemm_team`].
pub struct Product<'p, 'c, 'a, 'b> {
    pub alpha: f32,
    pub c: &'p mut ArrayViewMut2<'c, f32>,
    pub beta: f32,
    pub a: ArrayView2<'a, f32>,
    pub b: ArrayView2<'b, f32>,
}

/// [`gemm`] of every product in `products`, their columns shared out to `team` in one pass
/// when each is short (the small kernels' shapes) and wide enough to split; otherwise one
/// after the other on `threads`. Every element is the same sum in the same order wherever
/// its columns fall, so the bits do not depend on the team.
pub fn gemm_team(
    team: Option<&Team>,
    products: &mut [Product<'_, '_, '_, '_>],
    threads: Threads,
) -> Result<()> {
    for p in products.iter() {
        let (m, k) = p.a.dim();
        let (kb, n) = p.b.dim();
        if kb != k {
            return Err(Error::shape("gemm rhs", &[kb, n], &[k, n]));
        }
        if p.c.dim() != (m, n) {
            return Err(Error::shape("gemm dst", p.c.shape(), &[m, n]));
        }
    }
    let splittable = |p: &Product<'_, '_, '_, '_>| {
        let (m, k) = p.a.dim();
        (m <= small::MAX_SHORT || k <= small::MAX_SHORT)
            && p.b.ncols() >= 2 * TEAM_COLUMNS
            && p.c.strides()[1] == 1
    };
    let Some(team) = team.filter(|_| products.iter().all(splittable)) else {
        for p in products.iter_mut() {
            gemm(p.alpha, p.c, p.beta, p.a, p.b, threads)?;
        }
        return Ok(());
    };
    let inputs: Vec<_> = products
        .iter()
        .map(|p| (p.alpha, p.beta, p.a, p.b))
        .collect();
    // Parts: (product, column range) and the columns of `c` each writes, one per worker per
    // product.
    let mut parts = Vec::new();
    let mut columns = Vec::new();
    for (i, p) in products.iter_mut().enumerate() {
        let ranges = team::block_parts(p.b.ncols(), TEAM_COLUMNS, team.size());
        let mut rest = p.c.view_mut();
        for r in &ranges[..ranges.len() - 1] {
            let (part, right) = rest.split_at(Axis(1), r.len());
            columns.push(Mutex::new(Some(part)));
            rest = right;
        }
        columns.push(Mutex::new(Some(rest)));
        parts.extend(ranges.into_iter().map(|r| (i, r)));
    }
    team::run_parts(Some(team), parts.len(), &|w| {
        let (i, r) = &parts[w];
        let mut c = team::take_part(&columns, w);
        let (alpha, beta, a, b) = inputs[*i];
        let b = b.slice(ndarray::s![.., r.clone()]);
        gemm(alpha, &mut c, beta, a, b, Threads::single()).expect("shapes checked above");
    });
    Ok(())
}

fn strides2(s: &[isize]) -> [isize; 2] {
    [s[0], s[1]]
}

/// Naive f64 reference of [`gemm`], for tests of every fast path.
#[cfg(test)]
pub(crate) fn gemm_reference(
    alpha: f64,
    c: &ndarray::Array2<f64>,
    beta: f64,
    a: &ndarray::Array2<f64>,
    b: &ndarray::Array2<f64>,
) -> ndarray::Array2<f64> {
    let (m, k) = a.dim();
    let n = b.ncols();
    ndarray::Array2::from_shape_fn((m, n), |(i, j)| {
        let dot: f64 = (0..k).map(|l| a[[i, l]] * b[[l, j]]).sum();
        alpha * c[[i, j]] + beta * dot
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, ShapeBuilder, s};
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    fn random(rng: &mut Pcg64, shape: (usize, usize)) -> Array2<f32> {
        Array2::from_shape_fn(shape, |_| rng.random_range(-1.0f32..1.0))
    }

    #[test]
    fn the_thread_budget_caps_all_cores_and_lifts() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        set_thread_budget(Some(1));
        assert_eq!(Threads::all_cores().count(), 1);
        set_thread_budget(Some(cores + 7));
        assert_eq!(
            Threads::all_cores().count(),
            cores,
            "a budget never adds cores"
        );
        set_thread_budget(Some(0));
        assert_eq!(
            Threads::all_cores().count(),
            1,
            "a zero budget is one thread"
        );
        set_thread_budget(None);
        assert_eq!(Threads::all_cores().count(), cores);
    }

    fn to64(a: &ArrayView2<'_, f32>) -> Array2<f64> {
        a.mapv(f64::from)
    }

    /// Where the product goes: a column-major destination exercises gemm's transposed path;
    /// the short-product kernels take row-major ones only.
    #[derive(Clone, Copy)]
    enum Dst {
        ColumnMajor,
        RowMajor,
    }

    #[allow(clippy::too_many_arguments)]
    fn check(
        dst: Dst,
        alpha: f32,
        beta: f32,
        ta: bool,
        tb: bool,
        m: usize,
        n: usize,
        k: usize,
        threads: Threads,
    ) {
        let mut rng = Pcg64::seed_from_u64((m * 1000 + n * 10 + k) as u64);
        let a_store = random(&mut rng, if ta { (k, m) } else { (m, k) });
        let b_store = random(&mut rng, if tb { (n, k) } else { (k, n) });
        let a = if ta { a_store.t() } else { a_store.view() };
        let b = if tb { b_store.t() } else { b_store.view() };
        let mut c = match dst {
            Dst::ColumnMajor => Array2::<f32>::zeros((m, n).f()),
            Dst::RowMajor => Array2::<f32>::zeros((m, n)),
        };
        c.assign(&random(&mut rng, (m, n)));
        let expected = gemm_reference(
            f64::from(alpha),
            &to64(&c.view()),
            f64::from(beta),
            &to64(&a),
            &to64(&b),
        );
        gemm(alpha, &mut c.view_mut(), beta, a, b, threads).unwrap();
        for ((i, j), &got) in c.indexed_iter() {
            let want = expected[[i, j]];
            assert!(
                (f64::from(got) - want).abs() <= 1e-4 * (1.0 + want.abs()) * (k as f64).sqrt(),
                "c[{i},{j}] = {got}, expected {want} (m={m} n={n} k={k} ta={ta} tb={tb})"
            );
        }
    }

    #[test]
    fn matches_reference_for_all_transposes() {
        for &(m, n, k) in &[
            (1, 1, 1),
            (1, 200, 152),
            (8, 200, 152),
            (64, 3, 200),
            (37, 29, 513),
        ] {
            for ta in [false, true] {
                for tb in [false, true] {
                    let dst = Dst::ColumnMajor;
                    check(dst, 0.0, 1.0, ta, tb, m, n, k, Threads::single());
                    check(dst, 1.0, -0.5, ta, tb, m, n, k, Threads::single());
                    check(dst, 0.5, 2.0, ta, tb, m, n, k, Threads::new(2));
                }
            }
        }
    }

    #[test]
    fn short_products_match_reference_at_every_edge() {
        // Rows and inner lengths around the kernels' blocks (4 rows, 8 and 16 columns, 8
        // lanes), both short sides, and a row-major destination so the kernels take them.
        for m in [1, 2, 3, 4, 5, 8, 13, 16, 17] {
            for (n, k) in [
                (1, 1),
                (3, 7),
                (8, 8),
                (17, 9),
                (24, 157),
                (33, 16),
                (200, 5),
            ] {
                for ta in [false, true] {
                    for tb in [false, true] {
                        for (alpha, beta) in [(0.0, 1.0), (1.0, -0.5)] {
                            for (m, n, k) in [(m, n, k), (n, m, k), (n, k, m)] {
                                let one = Threads::single();
                                check(Dst::RowMajor, alpha, beta, ta, tb, m, n, k, one);
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_row_gives_the_same_bits_alone_and_in_any_batch() {
        // y = x·Wᵀ and dx = dy·W, as the linear layers compute them: an actor's row must
        // not depend on which other rows share its batch.
        let mut rng = Pcg64::seed_from_u64(11);
        let w = random(&mut rng, (37, 157));
        for (x, w) in [
            (random(&mut rng, (13, 157)), w.t()),
            (random(&mut rng, (13, 37)), w.view()),
        ] {
            let product = |rows: ArrayView2<'_, f32>| {
                let mut y = Array2::<f32>::zeros((rows.nrows(), w.ncols()));
                gemm(0.0, &mut y.view_mut(), 1.0, rows, w, Threads::single()).unwrap();
                y
            };
            let all = product(x.view());
            for batch in [1, 3, 4, 5] {
                for start in (0..x.nrows()).step_by(batch) {
                    let end = (start + batch).min(x.nrows());
                    let part = product(x.slice(s![start..end, ..]));
                    for (got, want) in part.iter().zip(all.slice(s![start..end, ..])) {
                        assert_eq!(got.to_bits(), want.to_bits(), "rows {start}..{end}");
                    }
                }
            }
        }
    }

    #[test]
    fn avx512_kernels_give_the_avx2_bits() {
        // Every short-product shape the layers use and the edges around the blocks (2 and 8
        // rows, 3 columns, 8 lanes; 8, 16 and 32 columns): the wide kernels must keep the
        // AVX2 per-element order, so results do not depend on the CPU.
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("skipped: this CPU has no AVX-512F");
            return;
        }
        let mut rng = Pcg64::seed_from_u64(5);
        for m in [1, 2, 3, 7, 8, 9, 10, 16] {
            for (n, k) in [
                (1, 1),
                (5, 7),
                (200, 152),
                (47, 200),
                (3, 9),
                (152, 8),
                (31, 33),
            ] {
                for (ta, tb) in [(false, true), (false, false), (true, false)] {
                    for (alpha, beta) in [(0.0, 1.0), (1.0, -0.5)] {
                        let a_store = random(&mut rng, if ta { (k, m) } else { (m, k) });
                        let b_store = random(&mut rng, if tb { (n, k) } else { (k, n) });
                        let a = if ta { a_store.t() } else { a_store.view() };
                        let b = if tb { b_store.t() } else { b_store.view() };
                        let c0 = random(&mut rng, (m, n));
                        let run = |isa| {
                            let mut c = c0.clone();
                            let [a_rs, a_cs] = strides2(a.strides());
                            let [b_rs, b_cs] = strides2(b.strides());
                            let op = |ptr, rs, cs| small::Operand { ptr, rs, cs };
                            // SAFETY: the views' shapes are [m,k], [k,n] and [m,n]; `c` is
                            // a separate array.
                            let done = unsafe {
                                small::try_gemm_on(
                                    isa,
                                    (m, n, k),
                                    c.as_mut_ptr(),
                                    n as isize,
                                    alpha,
                                    op(a.as_ptr(), a_rs, a_cs),
                                    op(b.as_ptr(), b_rs, b_cs),
                                    beta,
                                )
                            };
                            done.then_some(c)
                        };
                        let (wide, narrow) =
                            (run(crate::simd::Isa::Avx512), run(crate::simd::Isa::Avx2));
                        assert_eq!(wide.is_some(), narrow.is_some());
                        if let (Some(wide), Some(narrow)) = (wide, narrow) {
                            for (w, n2) in wide.iter().zip(&narrow) {
                                assert_eq!(
                                    w.to_bits(),
                                    n2.to_bits(),
                                    "m={m} n={n} k={k} ta={ta} tb={tb}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn products_shared_out_to_a_team_are_the_same_bits() {
        let team = Team::new(3);
        let mut rng = Pcg64::seed_from_u64(9);
        // The MLP's forward, dx and dW at batch 8, and shapes around the 32-column parts.
        for (m, n, k, ta, tb) in [
            (8, 200, 152, false, true),
            (8, 152, 200, false, false),
            (200, 152, 8, true, false),
            (5, 65, 9, false, true),
            (16, 97, 300, false, false),
            (3, 64, 2, true, false),
            (40, 200, 40, false, false),
        ] {
            let a_store = random(&mut rng, if ta { (k, m) } else { (m, k) });
            let b_store = random(&mut rng, if tb { (n, k) } else { (k, n) });
            let a = if ta { a_store.t() } else { a_store.view() };
            let b = if tb { b_store.t() } else { b_store.view() };
            let c0 = random(&mut rng, (m, n));
            for (alpha, beta) in [(0.0, 1.0), (1.0, -0.5)] {
                let mut alone = c0.clone();
                gemm(alpha, &mut alone.view_mut(), beta, a, b, Threads::single()).unwrap();
                let (mut shared, mut twice) = (c0.clone(), c0.clone());
                let (mut s1, mut s2) = (shared.view_mut(), twice.view_mut());
                let product = |c| Product {
                    alpha,
                    c,
                    beta,
                    a,
                    b,
                };
                gemm_team(
                    Some(&team),
                    &mut [product(&mut s1), product(&mut s2)],
                    Threads::single(),
                )
                .unwrap();
                let bits = |c: &Array2<f32>| c.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&shared), bits(&alone), "m={m} n={n} k={k}");
                assert_eq!(bits(&twice), bits(&alone), "m={m} n={n} k={k}");
            }
        }
    }

    #[test]
    fn alpha_zero_ignores_nan_in_destination() {
        let a = Array2::<f32>::ones((2, 3));
        let b = Array2::<f32>::ones((3, 4));
        let mut c = Array2::<f32>::from_elem((2, 4), f32::NAN);
        gemm(
            0.0,
            &mut c.view_mut(),
            1.0,
            a.view(),
            b.view(),
            Threads::single(),
        )
        .unwrap();
        assert!(c.iter().all(|&v| v == 3.0));
    }

    #[test]
    fn strided_and_reversed_views() {
        let mut rng = Pcg64::seed_from_u64(7);
        let a_store = random(&mut rng, (10, 12));
        let b_store = random(&mut rng, (12, 9));
        let a = a_store.slice(s![..;2, ..;-1]); // [5, 12], negative column stride
        let b = b_store.slice(s![..;-1, 1..;2]); // [12, 4]
        let mut c = Array2::<f32>::zeros((5, 4));
        gemm(0.0, &mut c.view_mut(), 1.0, a, b, Threads::single()).unwrap();
        let want = gemm_reference(0.0, &Array2::zeros((5, 4)), 1.0, &to64(&a), &to64(&b));
        for ((i, j), &got) in c.indexed_iter() {
            assert!((f64::from(got) - want[[i, j]]).abs() < 1e-5, "c[{i},{j}]");
        }
    }

    #[test]
    fn empty_inner_dimension_scales_destination() {
        let a = Array2::<f32>::zeros((2, 0));
        let b = Array2::<f32>::zeros((0, 3));
        let mut c = Array2::<f32>::from_elem((2, 3), 2.0);
        gemm(
            0.5,
            &mut c.view_mut(),
            1.0,
            a.view(),
            b.view(),
            Threads::single(),
        )
        .unwrap();
        assert!(c.iter().all(|&v| v == 1.0));
    }

    #[test]
    fn shape_mismatch_is_an_error() {
        let a = Array2::<f32>::zeros((2, 3));
        let b = Array2::<f32>::zeros((4, 3));
        let mut c = Array2::<f32>::zeros((2, 3));
        let err = gemm(
            0.0,
            &mut c.view_mut(),
            1.0,
            a.view(),
            b.view(),
            Threads::single(),
        );
        assert!(err.is_err());
    }
}
