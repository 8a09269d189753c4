//! What a trained mask bank says about knowledge reuse (appendix E): the combination weights
//! of MASK LC/BLC ([`softmax`] of a β row, Figures 7, 16, 17) and pairwise L2 distances
//! between tasks' masks ([`pairwise_l2`], Figure 15).
//!
//! Masks and logits come in as plain slices; which tensor of which layer is the caller's
//! business (the `nn` mask bank).

use crate::error::{Error, ErrorKind, check_finite};

/// `softmax(logits)` in f64: the weights `b_j = exp(β_j) / Σ exp(β_i)` that a β row gives
/// its masks (SPEC §1.6). The maximum is subtracted first, so large logits do not overflow.
pub fn softmax(logits: &[f32]) -> Result<Vec<f64>, Error> {
    let logits: Vec<f64> = logits.iter().map(|&b| f64::from(b)).collect();
    crate::error::check_len("logits", logits.len(), 1)?;
    check_finite("logits", &logits)?;
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let exp: Vec<f64> = logits.iter().map(|b| (b - max).exp()).collect();
    let sum: f64 = exp.iter().sum();
    Ok(exp.into_iter().map(|e| e / sum).collect())
}

/// `d[i][j] = ‖m_i − m_j‖₂` for every pair of `masks` (all of one length): a symmetric
/// matrix with a zero diagonal. For binary masks d² counts the weights the two masks
/// disagree on.
pub fn pairwise_l2(masks: &[&[f32]]) -> Result<Vec<Vec<f64>>, Error> {
    let Some(first) = masks.first() else {
        return Err(ErrorKind::TooFewValues {
            field: "masks",
            n: 0,
            min: 1,
        }
        .into());
    };
    for (index, m) in masks.iter().enumerate() {
        if m.len() != first.len() {
            return Err(ErrorKind::LengthMismatch {
                field: "masks",
                index,
                len: m.len(),
                expected: first.len(),
            }
            .into());
        }
        if let Some(value) = m.iter().find(|v| !v.is_finite()) {
            return Err(ErrorKind::NonFinite {
                field: "masks",
                index,
                value: f64::from(*value),
            }
            .into());
        }
    }
    let n = masks.len();
    let mut d = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in i + 1..n {
            let sq: f64 = masks[i]
                .iter()
                .zip(masks[j])
                .map(|(&a, &b)| {
                    let diff = f64::from(a) - f64::from(b);
                    diff * diff
                })
                .sum();
            d[i][j] = sq.sqrt();
            d[j][i] = d[i][j];
        }
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_of_equal_logits_is_uniform() {
        let b = softmax(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(b, [0.25; 4]);
        // BLC's initial row is log-probabilities: the softmax gives them back (SPEC §1.6).
        let b = softmax(&[(0.25f32).ln(), (0.25f32).ln(), (0.5f32).ln()]).unwrap();
        for (got, want) in b.iter().zip([0.25, 0.25, 0.5]) {
            assert!((got - want).abs() < 1e-7, "{b:?}");
        }
        let big = softmax(&[1000.0, 1000.0]).unwrap();
        assert_eq!(big, [0.5, 0.5]);
    }

    #[test]
    fn softmax_rejects_empty_and_non_finite_rows() {
        assert!(matches!(
            softmax(&[]).unwrap_err().kind(),
            ErrorKind::TooFewValues {
                field: "logits",
                ..
            }
        ));
        let err = softmax(&[0.0, f32::NAN]).unwrap_err();
        assert_eq!(err.to_string(), "logits[1] = NaN is not finite");
    }

    #[test]
    fn binary_mask_distance_is_the_root_of_the_disagreements() {
        let a = [1.0, 0.0, 1.0, 1.0];
        let b = [0.0, 0.0, 1.0, 0.0];
        let c = [1.0, 0.0, 1.0, 1.0];
        let d = pairwise_l2(&[&a, &b, &c]).unwrap();
        assert_eq!(d[0][1], 2f64.sqrt());
        assert_eq!(d[1][0], d[0][1]);
        assert_eq!(d[0][2], 0.0);
        assert_eq!(d[1][2], 2f64.sqrt());
        assert!((0..3).all(|i| d[i][i] == 0.0));
    }

    #[test]
    fn masks_of_different_lengths_are_refused() {
        let err = pairwise_l2(&[&[1.0, 0.0], &[1.0]]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "masks[1] has 1 value(s), expected 2 like masks[0]"
        );
        assert!(pairwise_l2(&[]).is_err());
        assert_eq!(pairwise_l2(&[&[1.0]]).unwrap(), [[0.0]]);
    }
}
