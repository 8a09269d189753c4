//! Running-statistics normalisers of observations and rewards (SPEC §3.6; DeepRL
//! `RunningStatsNormalizer` and `RewardRunningStatsNormalizer`, as mask-lrl's CW10 runs use).
//!
//! Per feature, every training value x is first counted, then normalised:
//!
//! ```text
//! m' = m·n/(n+1) + x/(n+1);   v ← v·n/(n+1) + (x − m)(x − m')/(n+1);   m ← m';  n ← n+1
//! x̂  = (x − m) / √(v + 1e-6)        (observations)
//! r̂  = r / √(v_r + 1e-6)            (rewards: no mean subtraction)
//! ```
//!
//! The statistics are shared by all tasks and never reset. They belong to the policy: an
//! actor counts its observations and hands the statistics back with its unroll, the learner
//! publishes them with the next policy and checkpoints them, and evaluation uses the pinned
//! snapshot's statistics read-only.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The ε under the square root.
pub const VAR_EPS: f64 = 1e-6;

/// Count, mean and population variance of a stream of vectors, per feature, in f64.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    pub count: u64,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
}

impl RunningStats {
    /// No values yet, `width` features.
    pub fn new(width: usize) -> Self {
        Self {
            count: 0,
            mean: vec![0.0; width],
            var: vec![0.0; width],
        }
    }

    pub fn width(&self) -> usize {
        self.mean.len()
    }

    /// Counts one vector (the update rule of the module documentation).
    pub fn update(&mut self, x: &[f32]) {
        debug_assert_eq!(x.len(), self.width());
        let n = self.count as f64;
        let (keep, new) = (n / (n + 1.0), 1.0 / (n + 1.0));
        for ((m, v), &x) in self.mean.iter_mut().zip(&mut self.var).zip(x) {
            let x = f64::from(x);
            let m_next = *m * keep + x * new;
            *v = *v * keep + (x - *m) * (x - m_next) * new;
            *m = m_next;
        }
        self.count += 1;
    }

    /// `(x − m) / √(v + ε)` in place.
    pub fn standardise(&self, x: &mut [f32]) {
        for ((x, m), v) in x.iter_mut().zip(&self.mean).zip(&self.var) {
            *x = ((f64::from(*x) - m) / (v + VAR_EPS).sqrt()) as f32;
        }
    }

    /// `x / √(v + ε)` in place.
    pub fn scale(&self, x: &mut [f32]) {
        for (x, v) in x.iter_mut().zip(&self.var) {
            *x = (f64::from(*x) / (v + VAR_EPS).sqrt()) as f32;
        }
    }

    fn check(&self, field: &'static str) -> Result<()> {
        if self.var.len() != self.mean.len() {
            return Err(Error::count(field, self.var.len(), self.mean.len()));
        }
        if let Some(bad) = self
            .mean
            .iter()
            .chain(&self.var)
            .find(|v| !v.is_finite())
            .or_else(|| self.var.iter().find(|&&v| v < 0.0))
        {
            return Err(Error::value(
                field,
                bad,
                "means must be finite and variances finite and non-negative",
            ));
        }
        Ok(())
    }
}

/// The CW10 normalisers: observations standardised on their first `obs.width()` features (the
/// environment's own; the one-hot task label after them passes unchanged, as DummyBody_CL
/// appends it after normalising), rewards scaled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normaliser {
    pub obs: RunningStats,
    pub reward: RunningStats,
}

impl Normaliser {
    /// Fresh statistics for observations whose first `features` values are normalised.
    pub fn new(features: usize) -> Self {
        Self {
            obs: RunningStats::new(features),
            reward: RunningStats::new(1),
        }
    }

    /// A training observation row: counted, then standardised in place.
    pub fn observe(&mut self, row: &mut [f32]) -> Result<()> {
        let k = self.head(row)?;
        self.obs.update(&row[..k]);
        self.obs.standardise(&mut row[..k]);
        Ok(())
    }

    /// An evaluation observation row: standardised with the statistics as they are.
    pub fn standardise(&self, row: &mut [f32]) -> Result<()> {
        let k = self.head(row)?;
        self.obs.standardise(&mut row[..k]);
        Ok(())
    }

    /// A training reward: counted, then scaled.
    pub fn reward(&mut self, r: f32) -> f32 {
        self.reward.update(&[r]);
        let mut out = [r];
        self.reward.scale(&mut out);
        out[0]
    }

    fn head(&self, row: &[f32]) -> Result<usize> {
        let k = self.obs.width();
        if row.len() < k {
            return Err(Error::value(
                "observation row",
                row.len(),
                format!("the normaliser standardises its first {k} features"),
            ));
        }
        Ok(k)
    }

    /// JSON, for checkpoints and the wire.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("statistics always serialise")
    }

    /// From [`Normaliser::to_json`], checked (widths agree, values finite).
    pub fn from_json(bytes: &[u8]) -> Result<Self> {
        let n: Normaliser = serde_json::from_slice(bytes)
            .map_err(|e| Error::value("normaliser", "<json>", e.to_string()))?;
        n.obs.check("normaliser.obs")?;
        n.reward.check("normaliser.reward")?;
        if n.reward.width() != 1 {
            return Err(Error::count("normaliser.reward", n.reward.width(), 1));
        }
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// The running rule gives the population mean and variance of what it counted.
        #[test]
        fn running_statistics_are_the_population_moments(
            xs in proptest::collection::vec(-1e3f32..1e3, 1..200)
        ) {
            let mut s = RunningStats::new(1);
            for &x in &xs {
                s.update(&[x]);
            }
            let n = xs.len() as f64;
            let mean = xs.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
            let var = xs.iter().map(|&x| (f64::from(x) - mean).powi(2)).sum::<f64>() / n;
            prop_assert_eq!(s.count, xs.len() as u64);
            prop_assert!((s.mean[0] - mean).abs() <= 1e-9 * (1.0 + mean.abs()));
            prop_assert!((s.var[0] - var).abs() <= 1e-7 * (1.0 + var));
        }
    }

    #[test]
    fn observe_counts_before_standardising_and_leaves_the_label() {
        let mut n = Normaliser::new(2);
        let mut row = [3.0f32, -1.0, 1.0];
        n.observe(&mut row).unwrap();
        // One value: mean = x, variance 0, so x̂ = 0; the label passes.
        assert_eq!(row, [0.0, 0.0, 1.0]);
        let mut row = [5.0f32, -1.0, 0.0];
        n.observe(&mut row).unwrap();
        // mean 4, variance 1: x̂ = 1/√(1 + 1e-6).
        assert!((row[0] - (1.0 / (1.0f64 + 1e-6).sqrt()) as f32).abs() < 1e-7);
        assert_eq!(row[1], 0.0);
        let before = n.clone();
        let mut row = [4.0f32, -1.0, 0.0];
        n.standardise(&mut row).unwrap();
        assert_eq!(n, before, "evaluation is read-only");
        assert_eq!(row[0], 0.0);
        assert!(n.standardise(&mut [1.0]).is_err());
    }

    #[test]
    fn rewards_are_scaled_without_their_mean() {
        let mut n = Normaliser::new(1);
        // One reward: variance 0, so r̂ = r/√ε, rounded once from f64.
        assert_eq!(n.reward(2.0), (2.0 / VAR_EPS.sqrt()) as f32);
        let r = n.reward(4.0);
        // variance of {2, 4} is 1.
        assert!((r - (4.0 / (1.0f64 + 1e-6).sqrt()) as f32).abs() < 1e-6);
    }

    #[test]
    fn json_round_trips_and_rejects_damage() {
        let mut n = Normaliser::new(3);
        n.observe(&mut [1.0, 2.0, 3.0]).unwrap();
        n.reward(0.5);
        assert_eq!(Normaliser::from_json(&n.to_json()).unwrap(), n);
        let mut bad = n.clone();
        bad.obs.var[1] = -1.0;
        assert!(Normaliser::from_json(&bad.to_json()).is_err());
        let mut bad = n;
        bad.obs.var.pop();
        assert!(Normaliser::from_json(&bad.to_json()).is_err());
        assert!(Normaliser::from_json(b"{").is_err());
    }
}
