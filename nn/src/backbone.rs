//! The frozen backbone of masked layers: signed Kaiming constant weights (SPEC §1.2), and
//! the seeded random streams from which backbone and score initialisations are drawn.
//!
//! ```text
//! c_ℓ = gain / sqrt(fan_in_ℓ),  gain = calculate_gain('relu') = sqrt(2)
//! W_ℓ = sign(W0_ℓ) · c_ℓ,       W0_ℓ ~ U(−1/sqrt(fan_in_ℓ), +1/sqrt(fan_in_ℓ))
//! ```
//!
//! The original draws W0 with PyTorch's default `kaiming_uniform_(a = sqrt(5))` under
//! `torch.manual_seed(seed)`. Torch's RNG stream cannot be reproduced, so W0 comes from a
//! [`Pcg64`] stream derived from (seed, layer) instead; only the sign of W0 is used, so the
//! distribution is the same: each entry is +c or −c with probability ½. W0 is drawn in f64,
//! which makes the torch case sign(0) = 0 (a zero weight) a 2^-53 event rather than torch's
//! 2^-24; it is still reproduced (`sign(0) · c = 0`) should it happen.

use ndarray::{ArrayD, IxDyn};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// A weight shape that PyTorch could not compute a fan-in for.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("layer weight shape {shape:?} is invalid: {rule}")]
pub struct ShapeError {
    /// The offending shape.
    pub shape: Vec<usize>,
    /// The rule it breaks.
    pub rule: &'static str,
}

/// What a derived random stream is used for; part of its seed so that streams never overlap.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum StreamRole {
    /// W0 of one layer (its sign makes the backbone).
    Backbone = 1,
    /// The initial scores S_ℓ,k of one layer for one task slot.
    Scores = 2,
}

/// `fan_in` as `torch.nn.init._calculate_fan_in_and_fan_out` computes it:
/// `shape[1] · Π shape[2..]`, i.e. `in_features` for a linear weight `[out, in]` and
/// `in_channels · kh · kw` for a conv weight `[out, in, kh, kw]`.
pub fn fan_in(shape: &[usize]) -> Result<usize, ShapeError> {
    if shape.len() < 2 {
        return Err(ShapeError {
            shape: shape.to_vec(),
            rule: "a masked weight needs at least 2 dimensions ([out, in, ...])",
        });
    }
    if shape.contains(&0) {
        return Err(ShapeError {
            shape: shape.to_vec(),
            rule: "every dimension must be at least 1",
        });
    }
    Ok(shape[1..].iter().product())
}

/// The backbone constant `c = sqrt(2) / sqrt(fan_in)`, computed in f64 as Python does and
/// rounded once to f32, as torch does when it multiplies the f32 sign tensor by it.
pub fn signed_constant(fan_in: usize) -> f32 {
    let gain = 2f64.sqrt();
    (gain / (fan_in as f64).sqrt()) as f32
}

/// The score initialisation bound of `kaiming_uniform_(a = sqrt(5))`:
/// `gain = sqrt(2 / (1 + 5))`, `bound = sqrt(3) · gain / sqrt(fan_in) = 1/sqrt(fan_in)`,
/// computed in f64 in the same order as torch.
pub fn score_bound(fan_in: usize) -> f64 {
    let gain = (2.0f64 / (1.0 + 5.0)).sqrt();
    let std = gain / (fan_in as f64).sqrt();
    3f64.sqrt() * std
}

/// The signed Kaiming constant backbone weight of layer `layer_idx` with the given shape,
/// drawn from the stream (seed, backbone, layer_idx). The same arguments always give the
/// same tensor.
pub fn backbone_weight(
    seed: u64,
    layer_idx: usize,
    shape: &[usize],
) -> Result<ArrayD<f32>, ShapeError> {
    let fan = fan_in(shape)?;
    let c = signed_constant(fan);
    let bound = 1.0 / (fan as f64).sqrt();
    let mut rng = derived_rng(seed, StreamRole::Backbone, layer_idx, 0);
    let n: usize = shape.iter().product();
    let values = (0..n)
        .map(|_| {
            let u: f64 = rng.random();
            let w0 = -bound + u * (2.0 * bound);
            sign(w0) * c
        })
        .collect();
    Ok(ArrayD::from_shape_vec(IxDyn(shape), values).expect("n is the product of the shape"))
}

/// Initial scores `S ~ U(−bound, bound)` (SPEC §1.3) for one layer and one task slot, drawn
/// from the stream (seed, scores, layer_idx, slot). Because each slot has its own stream, a
/// bank that grows one task at a time holds exactly the scores of one allocated for K tasks
/// up front. Drawn in f32 as torch's `uniform_` does: `from + u · (to − from)`, u ∈ [0, 1).
pub fn initial_scores(
    seed: u64,
    layer_idx: usize,
    slot: usize,
    shape: &[usize],
) -> Result<ArrayD<f32>, ShapeError> {
    let fan = fan_in(shape)?;
    let bound = score_bound(fan) as f32;
    let mut rng = derived_rng(seed, StreamRole::Scores, layer_idx, slot);
    let n: usize = shape.iter().product();
    let values = (0..n)
        .map(|_| {
            let u: f32 = rng.random();
            -bound + u * (bound - -bound)
        })
        .collect();
    Ok(ArrayD::from_shape_vec(IxDyn(shape), values).expect("n is the product of the shape"))
}

/// torch's `sign`: −1, 0 or +1.
fn sign(x: f64) -> f32 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// A PCG64 stream for (seed, role, layer, slot), seeded through a SplitMix64 chain so that
/// neighbouring indices give unrelated streams.
pub(crate) fn derived_rng(seed: u64, role: StreamRole, layer_idx: usize, slot: usize) -> Pcg64 {
    let mut h = splitmix64(seed);
    for part in [role as u64, layer_idx as u64, slot as u64] {
        h = splitmix64(h ^ part);
    }
    Pcg64::seed_from_u64(h)
}

/// SplitMix64 finaliser (Steele, Lea, Flood 2014).
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fan_in_matches_torch_for_linear_and_conv() {
        assert_eq!(fan_in(&[200, 152]).unwrap(), 152);
        assert_eq!(fan_in(&[32, 3, 8, 8]).unwrap(), 192);
        assert_eq!(fan_in(&[64, 32, 4, 4]).unwrap(), 512);
        assert_eq!(fan_in(&[64, 64, 3, 3]).unwrap(), 576);
        assert!(fan_in(&[5]).is_err());
        assert!(fan_in(&[5, 0]).is_err());
    }

    #[test]
    fn constants_match_spec_table() {
        // SPEC §1.2 table, 6 decimals.
        for (fan, c, bound) in [
            (152, 0.114708, 0.081111),
            (192, 0.102062, 0.072169),
            (528, 0.061546, 0.043519),
            (1024, 0.044194, 0.03125),
        ] {
            assert!(
                (signed_constant(fan) as f64 - c).abs() < 5e-7,
                "c for fan_in {fan}"
            );
            assert!(
                (score_bound(fan) - bound).abs() < 5e-7,
                "bound for fan_in {fan}"
            );
        }
    }

    #[test]
    fn backbone_is_plus_minus_c_about_half_each_and_reproducible() {
        let w = backbone_weight(7, 0, &[200, 152]).unwrap();
        let c = signed_constant(152);
        assert!(w.iter().all(|&x| x == c || x == -c));
        let positive = w.iter().filter(|&&x| x > 0.0).count() as f64 / w.len() as f64;
        assert!(
            (positive - 0.5).abs() < 0.01,
            "positive fraction {positive}"
        );
        assert_eq!(w, backbone_weight(7, 0, &[200, 152]).unwrap());
        assert_ne!(w, backbone_weight(8, 0, &[200, 152]).unwrap());
        assert_ne!(w, backbone_weight(7, 1, &[200, 152]).unwrap());
    }

    #[test]
    fn scores_are_within_bound_and_slot_streams_differ() {
        let s0 = initial_scores(3, 2, 0, &[64, 64, 3, 3]).unwrap();
        let s1 = initial_scores(3, 2, 1, &[64, 64, 3, 3]).unwrap();
        let bound = score_bound(576) as f32;
        assert!(s0.iter().all(|&x| (-bound..bound).contains(&x)));
        assert_ne!(s0, s1);
        let on = s0.iter().filter(|&&x| x >= 0.0).count() as f64 / s0.len() as f64;
        assert!((on - 0.5).abs() < 0.02, "initial mask density {on}");
    }
}
