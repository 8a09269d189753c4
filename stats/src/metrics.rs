//! The paper's continual-learning metrics (SPEC §8.3–8.5, §8.7): total
//! evaluation performance, forward transfer, time to reach X % of optimal and
//! final per-task performance.
//!
//! Eval results come in as a matrix `eval[[e, i]]` = p_i(e), the logged value
//! of task i at eval point e (`[n_eval_points, n_tasks]`). Curves for a single
//! task come in as [`CurvePoint`]s, x being whatever step unit the caller uses
//! (iterations, environment steps).

use std::ops::RangeInclusive;

use ndarray::{Array1, ArrayView2, Axis, s};

use crate::error::{Error, ErrorKind, check_finite, check_len};

/// How TEP adds up the instant cumulative returns over eval points (SPEC §8.3 `tep_rule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TepRule {
    /// Σ_e ICR(e), unit spacing: mask-lrl `trainer_ll.py` (the default).
    Sum,
    /// The trapezoid rule over unit-spaced points: Σ_e (ICR(e) + ICR(e+1)) / 2.
    Trapz,
}

/// One point of a task's performance curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    /// Where the point was logged (iteration or environment step).
    pub step: u64,
    /// The task's performance there.
    pub value: f64,
}

/// The "X % of optimal" level of SPEC §8.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Threshold {
    /// X as a fraction: 0.75 for CT and MG, 0.5 for CW.
    pub fraction: f64,
    /// The optimal performance of the task (1 for CT, 1 − 0.9·L*/324 for MG).
    pub optimal: f64,
}

/// ICR(e) = Σ_i p_i(e): the per-point sum over tasks of `eval` `[E, K]`.
pub fn instant_cumulative_return(eval: ArrayView2<f64>) -> Result<Array1<f64>, Error> {
    check_eval("eval", eval)?;
    Ok(eval.sum_axis(Axis(1)))
}

/// Total evaluation performance (TEP, the code's TPOT) of `eval` `[E, K]`.
///
/// ```text
/// ICR(e) = Σ_i p_i(e)
/// Sum:   TPOT = Σ_e ICR(e)
/// Trapz: TPOT = Σ_{e < E−1} (ICR(e) + ICR(e+1)) / 2
/// ```
/// No normalisation (SPEC §8.3 defaults). Pass a column slice of `eval` for a
/// subset of tasks (ProcGen's train and test tasks).
pub fn total_eval_performance(eval: ArrayView2<f64>, rule: TepRule) -> Result<f64, Error> {
    let icr = instant_cumulative_return(eval)?;
    Ok(match rule {
        TepRule::Sum => icr.sum(),
        TepRule::Trapz => icr
            .windows(2)
            .into_iter()
            .map(|w| (w[0] + w[1]) / 2.0)
            .sum(),
    })
}

/// AUC_i of SPEC §8.4: the mean of a task's curve over the points whose step
/// lies in `window` (by default the task's own training window, last
/// iteration included). Errors if no point falls in the window.
pub fn window_auc(curve: &[CurvePoint], window: RangeInclusive<u64>) -> Result<f64, Error> {
    check_curve("curve", curve)?;
    let inside: Vec<f64> = curve
        .iter()
        .filter(|p| window.contains(&p.step))
        .map(|p| p.value)
        .collect();
    check_len("curve points inside the window", inside.len(), 1)?;
    Ok(inside.iter().sum::<f64>() / inside.len() as f64)
}

/// Forward transfer against a single-task-expert reference (SPEC §8.4, Continual World).
///
/// ```text
/// FT_i = (AUC_i − AUC_i^ref) / (1 − AUC_i^ref)
/// ```
/// Undefined (an error naming the reason) when AUC_ref = 1; values of
/// AUC_ref close to 1 legitimately give large |FT| (−13.79 in CW10).
pub fn forward_transfer(auc: f64, auc_ref: f64) -> Result<f64, Error> {
    check_finite("auc", [&auc])?;
    check_finite("auc_ref", [&auc_ref])?;
    if auc_ref == 1.0 {
        return Err(ErrorKind::ReferenceAucIsOne { auc_ref }.into());
    }
    Ok((auc - auc_ref) / (1.0 - auc_ref))
}

/// Steps from the start of a task until its training curve first reaches
/// `threshold.fraction · threshold.optimal` (SPEC §8.5); `None` is "Fail".
///
/// Only the points with a step in `task_window` count, and the result is
/// `step − task_window.start()`. The curve must be sorted by step.
pub fn time_to_threshold(
    curve: &[CurvePoint],
    task_window: RangeInclusive<u64>,
    threshold: Threshold,
) -> Result<Option<u64>, Error> {
    check_curve("curve", curve)?;
    check_finite("threshold.fraction", [&threshold.fraction])?;
    check_finite("threshold.optimal", [&threshold.optimal])?;
    let level = threshold.fraction * threshold.optimal;
    Ok(curve
        .iter()
        .find(|p| task_window.contains(&p.step) && p.value >= level)
        .map(|p| p.step - task_window.start()))
}

/// The "Avg" column of the time-to-X tables: the mean over tasks, "Fail"
/// (`None`) if any task failed.
pub fn mean_time_to_threshold(times: &[Option<u64>]) -> Result<Option<f64>, Error> {
    check_len("times", times.len(), 1)?;
    let reached: Option<Vec<u64>> = times.iter().copied().collect();
    Ok(reached.map(|t| t.iter().map(|&s| s as f64).sum::<f64>() / t.len() as f64))
}

/// Rounds a step count to the nearest multiple of `unit` (10³ for CT and MG,
/// 10⁵ for CW), halves rounding up.
pub fn round_steps(steps: u64, unit: u64) -> Result<u64, Error> {
    if unit == 0 {
        return Err(ErrorKind::Parameter {
            field: "unit",
            value: 0.0,
            rule: "must be at least 1",
        }
        .into());
    }
    Ok((steps + unit / 2) / unit * unit)
}

/// Final per-task performance: for each task, the mean of its last `last_n`
/// eval points (`last_n` = 1: the value at the last point; 5: Continual
/// World's average performance, SPEC §8.7). `eval` is `[E, K]`.
pub fn final_performance(eval: ArrayView2<f64>, last_n: usize) -> Result<Array1<f64>, Error> {
    check_eval("eval", eval)?;
    check_len("last_n", last_n, 1)?;
    check_len("eval points", eval.nrows(), last_n)?;
    let tail = eval.slice(s![eval.nrows() - last_n.., ..]);
    Ok(tail.mean_axis(Axis(0)).expect("last_n >= 1 rows"))
}

/// An eval matrix needs at least one point and one task, all finite.
fn check_eval(field: &'static str, eval: ArrayView2<f64>) -> Result<(), Error> {
    check_len("eval points", eval.nrows(), 1)?;
    check_len("tasks", eval.ncols(), 1)?;
    check_finite(field, eval.iter())
}

/// A curve must be finite and sorted by step.
pub(crate) fn check_curve(field: &'static str, curve: &[CurvePoint]) -> Result<(), Error> {
    check_finite(field, curve.iter().map(|p| &p.value))?;
    for (index, pair) in curve.windows(2).enumerate() {
        if pair[1].step < pair[0].step {
            return Err(ErrorKind::Unsorted {
                field,
                index: index + 1,
                step: pair[1].step,
                previous: pair[0].step,
            }
            .into());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    fn curve(points: &[(u64, f64)]) -> Vec<CurvePoint> {
        points
            .iter()
            .map(|&(step, value)| CurvePoint { step, value })
            .collect()
    }

    /// 3 eval points × 2 tasks: ICR = [1, 1.5, 2].
    #[test]
    fn tep_sum_and_trapz_by_hand() {
        let eval = array![[0.0, 1.0], [0.5, 1.0], [1.0, 1.0]];
        assert_eq!(
            instant_cumulative_return(eval.view()).unwrap(),
            array![1.0, 1.5, 2.0]
        );
        assert_eq!(
            total_eval_performance(eval.view(), TepRule::Sum).unwrap(),
            4.5
        );
        // (1 + 1.5)/2 + (1.5 + 2)/2 = 1.25 + 1.75
        assert_eq!(
            total_eval_performance(eval.view(), TepRule::Trapz).unwrap(),
            3.0
        );
        // One point: the trapezoid has no width.
        let one = array![[0.3, 0.7]];
        assert_eq!(
            total_eval_performance(one.view(), TepRule::Trapz).unwrap(),
            0.0
        );
        // Task subset: the second column only.
        let sub = eval.slice(s![.., 1..]);
        assert_eq!(total_eval_performance(sub, TepRule::Sum).unwrap(), 3.0);
    }

    #[test]
    fn tep_rejects_empty_and_nan() {
        let empty = ndarray::Array2::<f64>::zeros((0, 3));
        assert!(total_eval_performance(empty.view(), TepRule::Sum).is_err());
        let nan = array![[1.0, f64::NAN]];
        let err = total_eval_performance(nan.view(), TepRule::Sum).unwrap_err();
        assert_eq!(err.to_string(), "eval[1] = NaN is not finite");
    }

    /// Task window steps 10..=30 holds 0.2, 0.4, 0.9 → AUC 0.5; reference 0.25 →
    /// FT = (0.5 − 0.25) / 0.75 = 1/3.
    #[test]
    fn forward_transfer_by_hand() {
        let c = curve(&[(0, 9.0), (10, 0.2), (20, 0.4), (30, 0.9), (40, 9.0)]);
        let auc = window_auc(&c, 10..=30).unwrap();
        assert!((auc - 0.5).abs() < 1e-15);
        let ft = forward_transfer(auc, 0.25).unwrap();
        assert!((ft - 1.0 / 3.0).abs() < 1e-15);
        assert!(forward_transfer(0.5, 0.9).unwrap() < -3.99);
        assert_eq!(
            forward_transfer(0.5, 1.0).unwrap_err().kind(),
            &ErrorKind::ReferenceAucIsOne { auc_ref: 1.0 }
        );
        assert!(window_auc(&c, 41..=50).is_err());
    }

    #[test]
    fn time_to_threshold_by_hand() {
        // Task starts at step 1000; the curve reaches 0.75 at step 1000 + 1536.
        let c = curve(&[
            (512, 0.9),
            (1512, 0.1),
            (2024, 0.7),
            (2536, 0.75),
            (3048, 1.0),
        ]);
        let t = Threshold {
            fraction: 0.75,
            optimal: 1.0,
        };
        assert_eq!(time_to_threshold(&c, 1000..=4000, t).unwrap(), Some(1536));
        assert_eq!(round_steps(1536, 1000).unwrap(), 2000);
        assert_eq!(round_steps(1499, 1000).unwrap(), 1000);
        // A point before the task (step 512) does not count; never reached → Fail.
        let high = Threshold {
            fraction: 0.75,
            optimal: 1.5,
        };
        assert_eq!(time_to_threshold(&c, 1000..=4000, high).unwrap(), None);
        assert_eq!(
            mean_time_to_threshold(&[Some(1000), Some(3000)]).unwrap(),
            Some(2000.0)
        );
        assert_eq!(mean_time_to_threshold(&[Some(1000), None]).unwrap(), None);
        let unsorted = curve(&[(10, 0.0), (5, 1.0)]);
        assert!(matches!(
            time_to_threshold(&unsorted, 0..=10, t).unwrap_err().kind(),
            ErrorKind::Unsorted { index: 1, .. }
        ));
    }

    #[test]
    fn final_performance_by_hand() {
        let eval = array![[0.0, 0.2], [0.5, 0.4], [1.0, 0.9]];
        assert_eq!(final_performance(eval.view(), 1).unwrap(), array![1.0, 0.9]);
        let last2 = final_performance(eval.view(), 2).unwrap();
        assert!((last2[0] - 0.75).abs() < 1e-15 && (last2[1] - 0.65).abs() < 1e-15);
        assert!(final_performance(eval.view(), 4).is_err());
    }
}
