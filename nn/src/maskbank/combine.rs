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
use crate::optim::RmspropConfig;
#[cfg(test)]
use crate::simd::dots;
use crate::simd::{BLOCK, block_dots, block_squares, with_avx2};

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
    debug_assert_eq!(b.len(), slots.len());
    with_avx2!({
        let mut out = vec![0.0f32; weight.len()];
        let mut block = [0.0f32; BLOCK];
        for start in (0..weight.len()).step_by(BLOCK) {
            let end = (start + BLOCK).min(weight.len());
            let blocks = slots.iter().map(|s| &s[start..end]);
            combined_block(
                kind,
                &weight[start..end],
                b,
                blocks,
                &mut block,
                &mut out[start..end],
            );
        }
        out
    })
}

/// One block of `W ⊙ mask(Σ_j b_j · S_j)`: `acc = b_0·S_0`, then `acc += b_j·S_j` in slot
/// order, then the mask, through `acc` (a block-long scratch). `slots` yields each slot's
/// block, as long as `w`.
#[inline(always)]
fn combined_block<'s>(
    kind: MaskKind,
    w: &[f32],
    b: &[f32],
    mut slots: impl Iterator<Item = &'s [f32]>,
    acc: &mut [f32; BLOCK],
    out: &mut [f32],
) {
    let acc = &mut acc[..w.len()];
    let first = slots.next().expect("a combination has at least one slot");
    for (a, &s) in acc.iter_mut().zip(first) {
        *a = b[0] * s;
    }
    for (&bj, sj) in b[1..].iter().zip(slots) {
        for (a, &s) in acc.iter_mut().zip(sj) {
            *a += bj * s;
        }
    }
    for ((o, &w), &a) in out.iter_mut().zip(w).zip(acc.iter()) {
        *o = w * mask_value(kind, a);
    }
}

/// The combination in [`score_grads_into`]: the scores of slots `0..=k` and b_k.
pub(crate) struct Combination<'a> {
    pub slots: &'a [&'a [f32]],
    pub b_k: f32,
}

/// The backward of one layer in one pass: `G = ∂L/∂W_eff ⊙ W`; when combined, the
/// coefficient gradients `Σ G ⊙ S_j` (returned) and `out = b_k · G`, else `out = G`; and
/// `Σ out²`. Block by block, the operations of [`straight_through`], [`coefficient_grads`],
/// [`scaled`] and `simd::sum_sq` in their order, so the same bits as those four passes.
#[cfg(test)]
pub(crate) fn score_grads_into(
    grad_eff: &[f32],
    weight: &[f32],
    combination: Option<&Combination<'_>>,
    out: &mut [f32],
) -> (Vec<f32>, f64) {
    let n_dots = combination.map_or(0, |c| c.slots.len());
    let mut sums = vec![0.0; weight.len().div_ceil(BLOCK) * (n_dots + 1)];
    score_grads_blocks(grad_eff, weight, combination, out, &mut sums);
    reduce_block_sums(&sums, n_dots)
}

/// [`score_grads_into`] over a run of whole blocks (every slice starts at a block boundary of
/// the layer), leaving the sums per block in `sums`: for each block, its `Σ G ⊙ S_j` for
/// every slot, then its `Σ out²` ([`reduce_block_sums`] adds them up in block order). Workers
/// may take the blocks of a layer in any split: the totals do not change.
pub(crate) fn score_grads_blocks(
    grad_eff: &[f32],
    weight: &[f32],
    combination: Option<&Combination<'_>>,
    out: &mut [f32],
    sums: &mut [f64],
) {
    let n_dots = combination.map_or(0, |c| c.slots.len());
    debug_assert!(grad_eff.len() == weight.len() && out.len() == weight.len());
    debug_assert_eq!(sums.len(), weight.len().div_ceil(BLOCK) * (n_dots + 1));
    with_avx2!({
        let mut blocks: Vec<&[f32]> = Vec::with_capacity(n_dots);
        let mut g = [0.0f32; BLOCK];
        for (start, row) in (0..weight.len())
            .step_by(BLOCK)
            .zip(sums.chunks_exact_mut(n_dots + 1))
        {
            let end = (start + BLOCK).min(weight.len());
            let g = &mut g[..end - start];
            for ((g, &d), &w) in g
                .iter_mut()
                .zip(&grad_eff[start..end])
                .zip(&weight[start..end])
            {
                *g = d * w;
            }
            let out = &mut out[start..end];
            let dots = &mut row[..n_dots];
            match combination {
                Some(c) => {
                    blocks.clear();
                    blocks.extend(c.slots.iter().map(|s| &s[start..end]));
                    dots.fill(0.0);
                    block_dots(g, &blocks, dots);
                    for (o, &g) in out.iter_mut().zip(g.iter()) {
                        *o = g * c.b_k;
                    }
                }
                None => out.copy_from_slice(g),
            }
        }
        // The squares last, four blocks at a time; they fill each row's last entry.
        let mut squares = vec![0.0f64; sums.len() / (n_dots + 1)];
        block_squares(out, &mut squares);
        for (row, sq) in sums.chunks_exact_mut(n_dots + 1).zip(squares) {
            row[n_dots] = sq;
        }
    })
}

/// The coefficient gradients and `Σ out²` of a layer from its per-block sums, added in block
/// order from zero as the one-pass loops add them.
pub(crate) fn reduce_block_sums(sums: &[f64], n_dots: usize) -> (Vec<f32>, f64) {
    let mut totals = vec![0.0f64; n_dots + 1];
    for row in sums.chunks_exact(n_dots + 1) {
        for (t, &v) in totals.iter_mut().zip(row) {
            *t += v;
        }
    }
    let square = totals.pop().expect("one total per dot, then the square");
    (totals.into_iter().map(|t| t as f32).collect(), square)
}

/// The update of one layer in one pass: RMSprop on the trained slot's scores `S_k` with the
/// gradient `g` (times the clipping coefficient, if any), then `W_eff = W ⊙ mask(S)` from
/// the updated scores, `S = Σ_j b_j · S_j` over `old` = `S_0..S_{k−1}` and `S_k` when
/// `b` is given (a combined slot: k ≥ 1, `b.len() = k + 1`), else `S_k`. Block by block, the
/// operations of `clip_grad_norm`'s scaling, `Rmsprop::step` and
/// [`effective_weight_combined`] / [`effective_weight`], so the same bits.
#[allow(clippy::too_many_arguments)]
pub(crate) fn rmsprop_then_effective(
    kind: MaskKind,
    rmsprop: RmspropConfig,
    weight: &[f32],
    scores: &mut [f32],
    square_avg: &mut [f32],
    g: &[f32],
    coef: Option<f32>,
    combination: Option<(&[f32], &[&[f32]])>,
    out: &mut [f32],
) {
    let n = weight.len();
    debug_assert!(scores.len() == n && square_avg.len() == n && g.len() == n && out.len() == n);
    debug_assert!(combination.is_none_or(|(b, old)| !old.is_empty() && b.len() == old.len() + 1));
    with_avx2!({
        let mut block = [0.0f32; BLOCK];
        for start in (0..n).step_by(BLOCK) {
            let end = (start + BLOCK).min(n);
            let s_k = &mut scores[start..end];
            rmsprop.update_slices(s_k, &mut square_avg[start..end], &g[start..end], coef);
            let out = &mut out[start..end];
            let w = &weight[start..end];
            match combination {
                Some((b, old)) => {
                    let blocks = old
                        .iter()
                        .map(|s| &s[start..end])
                        .chain(std::iter::once(&*s_k));
                    combined_block(kind, w, b, blocks, &mut block, out);
                }
                None => {
                    for ((o, &w), &s) in out.iter_mut().zip(w).zip(s_k.iter()) {
                        *o = w * mask_value(kind, s);
                    }
                }
            }
        }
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
#[cfg(test)]
pub(crate) fn straight_through(grad_eff: &[f32], weight: &[f32]) -> Vec<f32> {
    with_avx2!(grad_eff.iter().zip(weight).map(|(&g, &w)| g * w).collect())
}

/// `c · v`, in place.
#[cfg(test)]
pub(crate) fn scaled(mut v: Vec<f32>, c: f32) -> Vec<f32> {
    with_avx2!(v.iter_mut().for_each(|x| *x *= c));
    v
}

/// `∂L/∂b_j = Σ G ⊙ S_j` for every slot, in one pass over G.
#[cfg(test)]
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
    fn fused_backward_is_the_four_passes_bit_for_bit() {
        let n = 3000;
        let wave = |j: usize| -> Vec<f32> {
            (0..n)
                .map(|i| (((i * (2 * j + 7) * 13) % 101) as f32 - 50.0) / 101.0)
                .collect()
        };
        let slots: Vec<Vec<f32>> = (0..3).map(wave).collect();
        let refs: Vec<&[f32]> = slots.iter().map(Vec::as_slice).collect();
        let weight: Vec<f32> = (0..n).map(|i| if i % 5 < 2 { -0.2 } else { 0.2 }).collect();
        let grad_eff = wave(9);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let g = straight_through(&grad_eff, &weight);
        let b_k = 0.37;
        let want_b = coefficient_grads(&g, &refs);
        let want = scaled(g.clone(), b_k);
        let mut out = vec![0.0; n];
        let combination = Combination { slots: &refs, b_k };
        let (got_b, squares) = score_grads_into(&grad_eff, &weight, Some(&combination), &mut out);
        assert_eq!(bits(&got_b), bits(&want_b));
        assert_eq!(bits(&out), bits(&want));
        assert_eq!(squares.to_bits(), crate::simd::sum_sq(&want).to_bits());
        let (none, squares) = score_grads_into(&grad_eff, &weight, None, &mut out);
        assert!(none.is_empty());
        assert_eq!(bits(&out), bits(&g));
        assert_eq!(squares.to_bits(), crate::simd::sum_sq(&g).to_bits());
    }

    #[test]
    fn softmax_backward_sums_to_zero() {
        let b = softmax(&[0.1, -0.4, 0.7]);
        let d = softmax_backward(&b, &[1.0, 2.0, -3.0]);
        assert!(d.iter().sum::<f32>().abs() < 1e-6);
    }
}
