//! The numeric kernels of the mask bank, on flat f32 slices (SPEC §1.3, §1.6).
//!
//! ```text
//! b   = softmax(β_ℓ[k, 0..=k])
//! S~  = Σ_{j<k} b_j · sg(S_j) + b_k · S_k
//! M   = 1[S~ ≥ 0]            (binary)       or   1[S~ ≥ 0] · S~   (continuous)
//! W_eff = W ⊙ M
//! backward (pure straight-through):  G = ∂L/∂M = ∂L/∂W_eff ⊙ W,   ∂L/∂S~ := G
//!   ∂L/∂S_k = b_k · G,   ∂L/∂b_j = Σ G ⊙ S_j,   ∂L/∂β_i = b_i (∂L/∂b_i − Σ_j b_j ∂L/∂b_j)
//! ```

use super::MaskKind;
use crate::simd::{dots, with_avx2};

/// `torch.softmax` over one row, in f32: subtract the maximum, exponentiate, normalise.
pub(crate) fn softmax(logits: &[f32]) -> Vec<f32> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exps: Vec<f32> = logits.iter().map(|&x| (x - max).exp()).collect();
    let sum: f32 = exps.iter().sum();
    exps.into_iter().map(|e| e / sum).collect()
}

/// `S~ = Σ_j b_j · S_j`, summed in slot order j = 0..=k (the order of torch's
/// `stack(...).sum(dim=0)`). `slots[j]` are the score tensors of slots 0..=k, flattened.
pub(crate) fn combine(b: &[f32], slots: &[&[f32]]) -> Vec<f32> {
    debug_assert_eq!(b.len(), slots.len());
    with_avx2!({
        let mut out: Vec<f32> = slots[0].iter().map(|&s| b[0] * s).collect();
        for (&bj, sj) in b.iter().zip(slots).skip(1) {
            for (o, &s) in out.iter_mut().zip(sj.iter()) {
                *o += bj * s;
            }
        }
        out
    })
}

/// `W_eff = W ⊙ mask(S~)`, with the mask computed exactly as the original
/// (`(s >= 0).float()` or `(s >= 0).float() * s`).
pub(crate) fn effective_weight(kind: MaskKind, weight: &[f32], scores: &[f32]) -> Vec<f32> {
    with_avx2!(
        weight
            .iter()
            .zip(scores)
            .map(|(&w, &s)| w * mask_value(kind, s))
            .collect()
    )
}

/// `W ⊙ mask(Σ_j b_j · S_j)` in one blocked pass, so S~ never leaves the cache. Each entry
/// goes through the same operations in the same order as [`combine`] followed by
/// [`effective_weight`], so the result is identical bit for bit.
pub(crate) fn effective_weight_combined(
    kind: MaskKind,
    weight: &[f32],
    b: &[f32],
    slots: &[&[f32]],
) -> Vec<f32> {
    const BLOCK: usize = 1024;
    debug_assert_eq!(b.len(), slots.len());
    with_avx2!({
        let mut out = vec![0.0f32; weight.len()];
        let mut block = [0.0f32; BLOCK];
        for start in (0..weight.len()).step_by(BLOCK) {
            let end = (start + BLOCK).min(weight.len());
            let acc = &mut block[..end - start];
            for (a, &s) in acc.iter_mut().zip(&slots[0][start..end]) {
                *a = b[0] * s;
            }
            for (&bj, sj) in b.iter().zip(slots).skip(1) {
                for (a, &s) in acc.iter_mut().zip(&sj[start..end]) {
                    *a += bj * s;
                }
            }
            for ((o, &w), &a) in out[start..end]
                .iter_mut()
                .zip(&weight[start..end])
                .zip(acc.iter())
            {
                *o = w * mask_value(kind, a);
            }
        }
        out
    })
}

/// One mask entry from one (combined) score.
#[inline(always)]
pub(crate) fn mask_value(kind: MaskKind, s: f32) -> f32 {
    let on = if s >= 0.0 { 1.0f32 } else { 0.0 };
    match kind {
        MaskKind::Binary => on,
        MaskKind::Continuous => on * s,
    }
}

/// `G = ∂L/∂W_eff ⊙ W`, the straight-through gradient with respect to the (combined) scores.
pub(crate) fn straight_through(grad_eff: &[f32], weight: &[f32]) -> Vec<f32> {
    with_avx2!(grad_eff.iter().zip(weight).map(|(&g, &w)| g * w).collect())
}

/// `c · v`, in place.
pub(crate) fn scaled(mut v: Vec<f32>, c: f32) -> Vec<f32> {
    with_avx2!(v.iter_mut().for_each(|x| *x *= c));
    v
}

/// `∂L/∂b_j = Σ G ⊙ S_j` for every slot, in one pass over G.
pub(crate) fn coefficient_grads(g: &[f32], slots: &[&[f32]]) -> Vec<f32> {
    dots(g, slots)
}

/// The softmax Jacobian applied to `∂L/∂b`: `∂L/∂β_i = b_i (∂L/∂b_i − Σ_j b_j ∂L/∂b_j)`.
pub(crate) fn softmax_backward(b: &[f32], grad_b: &[f32]) -> Vec<f32> {
    let dot: f32 = b.iter().zip(grad_b).map(|(&bj, &gj)| bj * gj).sum();
    b.iter()
        .zip(grad_b)
        .map(|(&bi, &gi)| bi * (gi - dot))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_of_equal_logits_is_uniform_and_of_log_probs_is_the_probs() {
        assert_eq!(softmax(&[0.25; 4]), vec![0.25; 4]);
        assert_eq!(softmax(&[0.0; 3]), softmax(&[1.0 / 3.0; 3]));
        let blc = softmax(&[
            (0.5f32 / 3.0).ln(),
            (0.5f32 / 3.0).ln(),
            (0.5f32 / 3.0).ln(),
            0.5f32.ln(),
        ]);
        for (got, want) in blc.iter().zip([0.5 / 3.0, 0.5 / 3.0, 0.5 / 3.0, 0.5]) {
            assert!((got - want).abs() < 1e-7, "{got} vs {want}");
        }
    }

    #[test]
    fn masks_threshold_at_zero_inclusive() {
        assert_eq!(mask_value(MaskKind::Binary, 0.0), 1.0);
        assert_eq!(mask_value(MaskKind::Binary, -1e-30), 0.0);
        assert_eq!(mask_value(MaskKind::Continuous, 0.3), 0.3);
        assert_eq!(mask_value(MaskKind::Continuous, -0.3), 0.0);
    }

    #[test]
    fn fused_combination_is_bitwise_the_two_step_one() {
        let n = 2500;
        let slots: Vec<Vec<f32>> = (0..4)
            .map(|j| {
                (0..n)
                    .map(|i| (((i * (j + 3) * 31) % 97) as f32 - 48.0) / 97.0)
                    .collect()
            })
            .collect();
        let refs: Vec<&[f32]> = slots.iter().map(Vec::as_slice).collect();
        let weight: Vec<f32> = (0..n)
            .map(|i| if i % 3 == 0 { -0.1 } else { 0.1 })
            .collect();
        let b = softmax(&[0.3, -0.2, 0.1, 0.7]);
        for kind in [MaskKind::Binary, MaskKind::Continuous] {
            let two_step = effective_weight(kind, &weight, &combine(&b, &refs));
            let fused = effective_weight_combined(kind, &weight, &b, &refs);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fused), bits(&two_step), "{kind:?}");
        }
    }

    #[test]
    fn softmax_backward_sums_to_zero() {
        let b = softmax(&[0.1, -0.4, 0.7]);
        let d = softmax_backward(&b, &[1.0, 2.0, -3.0]);
        assert!(d.iter().sum::<f32>().abs() < 1e-6);
    }
}
