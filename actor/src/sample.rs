//! Categorical sampling and greedy choice from logits.

use ndarray::ArrayView1;
use rand::Rng;

/// Samples from Categorical(softmax(logits)); returns the action and its log-probability.
pub fn sample_categorical(logits: ArrayView1<f32>, rng: &mut impl Rng) -> (usize, f32) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    let log_sum = sum.ln() + max;
    let u: f32 = rng.random::<f32>() * sum;
    let mut acc = 0.0;
    let last = logits.len() - 1;
    for (a, &l) in logits.iter().enumerate() {
        acc += (l - max).exp();
        if u < acc || a == last {
            return (a, l - log_sum);
        }
    }
    unreachable!("the loop returns at the last action")
}

/// The first action of maximal logit (torch `argmax`).
pub fn argmax(logits: ArrayView1<f32>) -> usize {
    let mut best = 0;
    for (a, &l) in logits.iter().enumerate() {
        if l > logits[best] {
            best = a;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;
    use rand::SeedableRng;

    #[test]
    fn sampling_frequencies_follow_the_softmax() {
        let logits = array![0.0f32, (2.0f32).ln(), (3.0f32).ln()];
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let mut counts = [0usize; 3];
        let n = 60_000;
        for _ in 0..n {
            let (a, lp) = sample_categorical(logits.view(), &mut rng);
            counts[a] += 1;
            assert!((lp - ((a + 1) as f32 / 6.0).ln()).abs() < 1e-5);
        }
        for (a, &c) in counts.iter().enumerate() {
            let p = (a + 1) as f64 / 6.0;
            assert!((c as f64 / n as f64 - p).abs() < 0.01, "{counts:?}");
        }
    }

    #[test]
    fn argmax_takes_the_first_maximum() {
        assert_eq!(argmax(array![0.5f32, 2.0, 2.0, -1.0].view()), 1);
    }
}
