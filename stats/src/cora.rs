//! CORA's isolated zero-shot forward transfer and isolated forgetting matrices (SPEC §8.6),
//! as `continual_rl/utils/metrics.py` computes them with `USE_ISOLATED_ZSFT` and
//! `USE_ISOLATED_FORGETTING` on.
//!
//! Rows are the affected tasks i (their eval curves: ProcGen's test tasks), columns the
//! impactors j (the training stint of task j). Each curve is smoothed by a trailing mean of
//! up to 20 points, then divided by the largest |value| any run of the model reached on that
//! task. With stint k = (start_k, end_k) and "last in (a, b)" the last point strictly inside:
//!
//! ```text
//! Z(i←0) = last in stint 0 − first point                        (j < i only)
//! Z(i←j) = last in stint j − last in (0, start_j)               for j > 0
//! F(i←j) = last before start_k − last in stint k,  k = c·n + j  (cycle 0: j > i only)
//! ```
//!
//! Cells are means over runs × 10 with the SEM over runs. The row, column and grand means are
//! taken per run first (a run's cells are not independent) and then averaged, with the SEM of
//! those per-run means, as the original's table code does.

use crate::error::{Error, ErrorKind, check_len};
use crate::metrics::{CurvePoint, check_curve};
use crate::moments::{mean, sample_variance};

/// One run's input.
#[derive(Debug, Clone, PartialEq)]
pub struct CoraRun {
    /// Per affected task i, in curriculum order: its eval curve, sorted by step (global
    /// training steps).
    pub curves: Vec<Vec<CurvePoint>>,
    /// The training stints in the order trained: stint k trains task `k % n` in cycle
    /// `k / n` (n = the number of curves), from `start` to `end` in global steps. A run still
    /// going has fewer stints; the cells that need the missing ones are empty.
    pub stints: Vec<(u64, u64)>,
}

/// The processing parameters (defaults: the original's ProcGen settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoraConfig {
    /// Trailing moving-average window in eval points (`rolling_mean_count`).
    pub smoothing: usize,
    /// Cycles of forgetting columns (`num_cycles_for_forgetting`; the paper reports 1).
    pub forgetting_cycles: usize,
    /// Every value is multiplied by this (`metric_scale`).
    pub scale: f64,
}

impl Default for CoraConfig {
    fn default() -> Self {
        Self {
            smoothing: 20,
            forgetting_cycles: 1,
            scale: 10.0,
        }
    }
}

/// A mean over runs with its standard error (`scipy.stats.sem`, ddof 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanSem {
    pub mean: f64,
    /// `None` with a single run (scipy gives NaN).
    pub sem: Option<f64>,
    /// Runs averaged.
    pub n: usize,
}

/// One matrix: cells `[i][column]` (column = cycle · n + j), its averages and every run's
/// cells, all scaled.
#[derive(Debug, Clone, PartialEq)]
pub struct CoraMatrix {
    pub cells: Vec<Vec<Option<MeanSem>>>,
    /// Per affected task, over its impactors.
    pub row_means: Vec<Option<MeanSem>>,
    /// Per impactor column, over the affected tasks.
    pub column_means: Vec<Option<MeanSem>>,
    pub grand_mean: Option<MeanSem>,
    /// `[run][i][column]`.
    pub per_run: Vec<Vec<Vec<Option<f64>>>>,
}

/// Both matrices of one model (one method's runs).
#[derive(Debug, Clone, PartialEq)]
pub struct CoraTables {
    /// Zero-shot forward transfer: n columns, cells with j < i.
    pub transfer: CoraMatrix,
    /// Forgetting: `forgetting_cycles · n` columns, cells with j > i in cycle 0.
    pub forgetting: CoraMatrix,
}

/// The trailing mean of each value with the up to `window` values ending at it.
pub fn trailing_mean(values: &[f64], window: usize) -> Vec<f64> {
    let window = window.max(1);
    // Each window is summed afresh, as numpy's mean of the original's deque is: a running
    // sum would drift over a 150M-frame curve's 600 points.
    (0..values.len())
        .map(|t| {
            let w = &values[(t + 1).saturating_sub(window)..=t];
            w.iter().sum::<f64>() / w.len() as f64
        })
        .collect()
}

/// Both CORA matrices of a model's runs.
pub fn cora(runs: &[CoraRun], config: &CoraConfig) -> Result<CoraTables, Error> {
    check_len("runs", runs.len(), 1)?;
    if config.smoothing == 0 {
        return Err(ErrorKind::Parameter {
            field: "smoothing",
            value: 0.0,
            rule: "must be at least 1 eval point",
        }
        .into());
    }
    let n = runs[0].curves.len();
    check_len("curves", n, 1)?;
    for (index, r) in runs.iter().enumerate() {
        if r.curves.len() != n {
            return Err(ErrorKind::LengthMismatch {
                field: "runs[].curves",
                index,
                len: r.curves.len(),
                expected: n,
            }
            .into());
        }
        for c in &r.curves {
            check_curve("curve", c)?;
        }
    }
    let processed: Vec<Vec<Vec<CurvePoint>>> = runs
        .iter()
        .map(|r| {
            r.curves
                .iter()
                .map(|c| smooth(c, config.smoothing))
                .collect()
        })
        .collect();
    // Per task, the largest |y| of any run after smoothing; an all-zero task stays as is.
    let max_abs: Vec<f64> = (0..n)
        .map(|i| {
            processed
                .iter()
                .flat_map(|r| r[i].iter().map(|p| p.value.abs()))
                .fold(0.0, f64::max)
        })
        .collect();
    let normalised = |i: usize, v: f64| {
        let max = if max_abs[i] > 0.0 { max_abs[i] } else { 1.0 };
        v / max * config.scale
    };

    let mut transfer = Vec::new();
    let mut forgetting = Vec::new();
    for (r, curves) in runs.iter().zip(&processed) {
        let mut z = vec![vec![None; n]; n];
        let mut f = vec![vec![None; n * config.forgetting_cycles]; n];
        for (i, curve) in curves.iter().enumerate() {
            let y = |v: Option<f64>| v.map(|v| normalised(i, v));
            for (j, cell) in z[i].iter_mut().enumerate().take(i) {
                let Some(&(start, end)) = r.stints.get(j) else {
                    continue;
                };
                let during = y(last_inside(curve, Some(start), Some(end)));
                let baseline = if j == 0 {
                    y(curve.first().map(|p| p.value))
                } else {
                    y(last_inside(curve, Some(0), Some(start)))
                };
                *cell = during.zip(baseline).map(|(d, b)| d - b);
            }
            for (col, cell) in f[i].iter_mut().enumerate() {
                let (c, j) = (col / n, col % n);
                if c == 0 && j <= i {
                    continue;
                }
                let Some(&(start, end)) = r.stints.get(col) else {
                    continue;
                };
                let before = y(last_inside(curve, None, Some(start)));
                let during = y(last_inside(curve, Some(start), Some(end)));
                *cell = before.zip(during).map(|(b, d)| b - d);
            }
        }
        transfer.push(z);
        forgetting.push(f);
    }
    Ok(CoraTables {
        transfer: aggregate(transfer),
        forgetting: aggregate(forgetting),
    })
}

/// A curve smoothed by the trailing mean, at the same steps.
fn smooth(curve: &[CurvePoint], window: usize) -> Vec<CurvePoint> {
    let values: Vec<f64> = curve.iter().map(|p| p.value).collect();
    curve
        .iter()
        .zip(trailing_mean(&values, window))
        .map(|(p, value)| CurvePoint {
            step: p.step,
            value,
        })
        .collect()
}

/// The value of the last point with `lo < step < hi` (an open bound where `None`).
fn last_inside(curve: &[CurvePoint], lo: Option<u64>, hi: Option<u64>) -> Option<f64> {
    curve
        .iter()
        .rev()
        .find(|p| lo.is_none_or(|lo| p.step > lo) && hi.is_none_or(|hi| p.step < hi))
        .map(|p| p.value)
}

/// Cells, row, column and grand means of `[run][i][column]`.
fn aggregate(per_run: Vec<Vec<Vec<Option<f64>>>>) -> CoraMatrix {
    let rows = per_run[0].len();
    let cols = per_run[0].first().map_or(0, Vec::len);
    // Each run's mean over the cells it has where `keep(i, column)`.
    let per_run_means = |keep: &dyn Fn(usize, usize) -> bool| -> Vec<f64> {
        per_run
            .iter()
            .filter_map(|m| {
                let v: Vec<f64> = (0..rows)
                    .flat_map(|i| (0..cols).map(move |c| (i, c)))
                    .filter(|&(i, c)| keep(i, c))
                    .filter_map(|(i, c)| m[i][c])
                    .collect();
                (!v.is_empty()).then(|| mean(&v))
            })
            .collect()
    };
    let cells = (0..rows)
        .map(|i| {
            (0..cols)
                .map(|c| mean_sem(&per_run.iter().filter_map(|m| m[i][c]).collect::<Vec<_>>()))
                .collect()
        })
        .collect();
    let row_means = (0..rows)
        .map(|i| mean_sem(&per_run_means(&|r, _| r == i)))
        .collect();
    let column_means = (0..cols)
        .map(|c| mean_sem(&per_run_means(&|_, col| col == c)))
        .collect();
    let grand_mean = mean_sem(&per_run_means(&|_, _| true));
    CoraMatrix {
        cells,
        row_means,
        column_means,
        grand_mean,
        per_run,
    }
}

fn mean_sem(values: &[f64]) -> Option<MeanSem> {
    if values.is_empty() {
        return None;
    }
    let m = mean(values);
    let n = values.len();
    let sem = (n > 1).then(|| (sample_variance(values, m) / n as f64).sqrt());
    Some(MeanSem { mean: m, sem, n })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(values: &[(u64, f64)]) -> Vec<CurvePoint> {
        values
            .iter()
            .map(|&(step, value)| CurvePoint { step, value })
            .collect()
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    #[test]
    fn trailing_mean_uses_up_to_the_window() {
        let m = trailing_mean(&[1.0, 3.0, 5.0, 7.0], 2);
        assert_eq!(m, vec![1.0, 2.0, 4.0, 6.0]);
        assert_eq!(trailing_mean(&[2.0, 4.0], 20), vec![2.0, 3.0]);
    }

    /// Two tasks, stints (0, 10) and (10, 20); no smoothing (window 1), curves already in
    /// [−1, 1] with max |y| = 1 for both tasks.
    ///
    /// Task 1's curve: 0.2 at 0, 0.5 at 5, 0.6 at 10 (on the boundary: strictly in neither
    /// region), 1.0 at 15. Z(1←0) = last in (0, 10) − first = 0.5 − 0.2 = 0.3 → ×10 = 3.
    /// Task 0's curve: 0 at 0, 1.0 at 8, 0.9 at 10, 0.4 at 18.
    /// F(0←1) = last before 10 − last in (10, 20) = 1.0 − 0.4 = 0.6 → 6.
    #[test]
    fn one_run_by_hand() {
        let run = CoraRun {
            curves: vec![
                curve(&[(0, 0.0), (8, 1.0), (10, 0.9), (18, 0.4)]),
                curve(&[(0, 0.2), (5, 0.5), (10, 0.6), (15, 1.0)]),
            ],
            stints: vec![(0, 10), (10, 20)],
        };
        let config = CoraConfig {
            smoothing: 1,
            ..CoraConfig::default()
        };
        let t = cora(&[run], &config).unwrap();
        let z = &t.transfer;
        assert!(close(z.per_run[0][1][0], 3.0));
        assert_eq!(z.per_run[0][0], vec![None, None]);
        assert_eq!(z.per_run[0][1][1], None);
        assert_eq!(
            z.cells[1][0],
            Some(MeanSem {
                mean: z.per_run[0][1][0].unwrap(),
                sem: None,
                n: 1
            })
        );
        let f = &t.forgetting;
        assert!(close(f.per_run[0][0][1], 6.0));
        assert_eq!(f.per_run[0][1], vec![None, None]);
        assert!(close(f.grand_mean.map(|m| m.mean), 6.0));
        assert_eq!(f.row_means[1], None);
    }

    /// Normalisation by the model's largest |smoothed value| per task, SEMs over two runs,
    /// and the averages taken per run first.
    #[test]
    fn two_runs_three_tasks_by_hand() {
        // Stints of 10 steps; eval points at 5, 15, 25 (inside the stints) and 0.
        let stints = vec![(0, 10), (10, 20), (20, 30)];
        // Run a: task 2 goes 0 → 1 → 2 → 2 (max |y| over both runs = 4 from run b).
        let a = CoraRun {
            curves: vec![
                curve(&[(0, 0.0), (5, 4.0), (15, 2.0), (25, 1.0)]),
                curve(&[(0, 0.0), (5, 1.0), (15, 2.0), (25, 2.0)]),
                curve(&[(0, 0.0), (5, 1.0), (15, 2.0), (25, 2.0)]),
            ],
            stints: stints.clone(),
        };
        let b = CoraRun {
            curves: vec![
                curve(&[(0, 0.0), (5, 2.0), (15, 2.0), (25, 0.0)]),
                curve(&[(0, 0.0), (5, 2.0), (15, 1.0), (25, 1.0)]),
                curve(&[(0, 0.0), (5, 4.0), (15, 4.0), (25, 4.0)]),
            ],
            stints,
        };
        let config = CoraConfig {
            smoothing: 1,
            ..CoraConfig::default()
        };
        let t = cora(&[a, b], &config).unwrap();
        // Task 2 (max 4): Z(2←0) = (y(5) − y(0)) / 4 · 10: a 2.5, b 10.
        // Z(2←1) = (y(15) − y(5)) / 4 · 10: a 2.5, b 0.
        let z = &t.transfer;
        assert!(close(z.per_run[0][2][0], 2.5) && close(z.per_run[1][2][0], 10.0));
        assert!(close(z.per_run[0][2][1], 2.5) && close(z.per_run[1][2][1], 0.0));
        // Task 1 (max 2): Z(1←0) a 5, b 10.
        assert!(close(z.per_run[0][1][0], 5.0) && close(z.per_run[1][1][0], 10.0));
        let cell = z.cells[2][0].unwrap();
        assert!((cell.mean - 6.25).abs() < 1e-12);
        // sem of {2.5, 10}: sd = 7.5/√2, / √2 → 3.75.
        assert!((cell.sem.unwrap() - 3.75).abs() < 1e-12);
        // Row 2 per run: a (2.5 + 2.5)/2 = 2.5, b (10 + 0)/2 = 5 → 3.75.
        assert!(close(z.row_means[2].map(|m| m.mean), 3.75));
        // Column 0 per run: a (5 + 2.5)/2 = 3.75, b (10 + 10)/2 = 10 → 6.875.
        assert!(close(z.column_means[0].map(|m| m.mean), 6.875));
        // Grand per run: a (5 + 2.5 + 2.5)/3, b (10 + 10 + 0)/3.
        assert!(close(
            z.grand_mean.map(|m| m.mean),
            (10.0 / 3.0 + 20.0 / 3.0) / 2.0
        ));
        // Task 0 (max 4): F(0←1) = (y(5) − y(15)) / 4 · 10: a 5, b 0;
        // F(0←2) = (y(15) − y(25)) / 4 · 10: a 2.5, b 5. Task 1 (max 2): F(1←2) a 0, b 0.
        let f = &t.forgetting;
        assert!(close(f.per_run[0][0][1], 5.0) && close(f.per_run[1][0][1], 0.0));
        assert!(close(f.per_run[0][0][2], 2.5) && close(f.per_run[1][0][2], 5.0));
        assert!(close(f.per_run[0][1][2], 0.0) && close(f.per_run[1][1][2], 0.0));
        assert_eq!(f.cells[2], vec![None, None, None]);
        assert!(close(f.column_means[2].map(|m| m.mean), (1.25 + 2.5) / 2.0));
    }

    /// Smoothing happens before the regions are read, and later-cycle columns use the stints
    /// of that cycle for every impactor.
    #[test]
    fn smoothing_and_later_cycles() {
        let run = CoraRun {
            curves: vec![
                curve(&[(0, 1.0), (5, 3.0), (15, 1.0), (25, 1.0), (35, 3.0)]),
                curve(&[(0, 0.0), (5, 0.0), (15, 0.0), (25, 0.0), (35, 0.0)]),
            ],
            stints: vec![(0, 10), (10, 20), (20, 30), (30, 40)],
        };
        let config = CoraConfig {
            smoothing: 2,
            forgetting_cycles: 2,
            scale: 1.0,
        };
        let t = cora(&[run], &config).unwrap();
        // Task 0 smoothed: 1, 2, 2, 1, 2 (max 2) → 0.5, 1, 1, 0.5, 1.
        let f = &t.forgetting.per_run[0];
        // Cycle 0, j = 1: before 10 → 1 (at 5); in (10, 20) → 1 → 0.
        assert!(close(f[0][1], 0.0));
        // Cycle 1, j = 0 (stint 2): before 20 → 1; in (20, 30) → 0.5 → 0.5.
        assert!(close(f[0][2], 0.5));
        // Cycle 1, j = 1 (stint 3): before 30 → 0.5; in (30, 40) → 1 → −0.5.
        assert!(close(f[0][3], -0.5));
        // An all-zero task is not divided by zero.
        assert!(close(f[1][2], 0.0));
        assert_eq!(t.forgetting.cells[0].len(), 4);
    }

    #[test]
    fn missing_stints_leave_cells_empty_and_bad_input_is_named() {
        let run = CoraRun {
            curves: vec![curve(&[(0, 1.0)]), curve(&[(0, 1.0), (5, 2.0)])],
            stints: vec![(0, 10)],
        };
        let t = cora(std::slice::from_ref(&run), &CoraConfig::default()).unwrap();
        assert_eq!(t.forgetting.per_run[0][0][1], None);
        assert!(t.transfer.per_run[0][1][0].is_some());
        let mut short = run.clone();
        short.curves.pop();
        let err = cora(&[run, short], &CoraConfig::default()).unwrap_err();
        assert!(matches!(
            err.kind(),
            ErrorKind::LengthMismatch {
                field: "runs[].curves",
                index: 1,
                ..
            }
        ));
        assert!(cora(&[], &CoraConfig::default()).is_err());
    }
}
