//! Golden test: PPO returns and GAE advantages against mask-lrl
//! `PPOContinualLearnerAgent.iteration` (`use_gae = True`), every `ppo_gae_*.json`.
//!
//! Format and tolerances: `shared/vectors/README.md` (`ppo_gae_<name>.json`).
//! Each file is checked in f64 (tolerance 1e-10) and in f32 (1e-5).

mod common;

use std::path::Path;

use common::{REL_TOL_F32, REL_TOL_F64, array2, compare, finish, load};
use learner::gae::{MASK_LRL_ADVANTAGE_STD_EPS, normalize_advantages, returns_and_advantages};
use ndarray::{Array2, NdFloat, array};

#[allow(non_snake_case)]
#[derive(serde::Deserialize)]
struct Vector {
    T: usize,
    N: usize,
    gamma: f64,
    gae_tau: f64,
    rewards: Vec<Vec<f64>>,
    dones: Vec<Vec<i64>>,
    values: Vec<Vec<f64>>,
    expected: Expected,
}

#[derive(serde::Deserialize)]
struct Expected {
    returns: Vec<Vec<f64>>,
    advantages_raw: Vec<Vec<f64>>,
    advantages_normalized: Vec<Vec<f64>>,
    advantages_mean: f64,
    advantages_std_unbiased: f64,
}

fn check_file<F: NdFloat>(path: &Path, rel: f64, failures: &mut Vec<String>) {
    let file = path.file_name().unwrap().to_string_lossy().into_owned();
    let v: Vector = load(path);
    let cast = |field: &str, x: &[Vec<f64>]| array2(&file, field, x).mapv(|e| F::from(e).unwrap());
    let rewards = cast("rewards", &v.rewards);
    assert_eq!(rewards.dim(), (v.T, v.N), "{file}: rewards vs T, N");
    let dones: Vec<Vec<f64>> = v
        .dones
        .iter()
        .map(|r| {
            r.iter()
                .map(|&d| {
                    assert!(d == 0 || d == 1, "{file}: done {d} is not 0/1");
                    d as f64
                })
                .collect()
        })
        .collect();
    // m_t = 1 − done_t: the original's `terminals`.
    let masks = array2(&file, "dones", &dones).mapv(|d| F::from(1.0 - d).unwrap());
    let values = cast("values", &v.values);
    let gamma = F::from(v.gamma).unwrap();
    let gae_tau = F::from(v.gae_tau).unwrap();

    let targets =
        returns_and_advantages(rewards.view(), masks.view(), values.view(), gamma, gae_tau)
            .unwrap_or_else(|e| panic!("{file}: rejected the input: {e}"));
    let mut normalized = targets.advantages.clone();
    let stats = normalize_advantages(
        &mut normalized,
        F::from(MASK_LRL_ADVANTAGE_STD_EPS).unwrap(),
    )
    .unwrap_or_else(|e| panic!("{file}: normalisation failed: {e}"));

    let back = |x: &Array2<F>| x.mapv(|e| e.to_f64().unwrap());
    let e = &v.expected;
    let fields = [
        (
            "returns",
            back(&targets.returns),
            array2(&file, "returns", &e.returns),
        ),
        (
            "advantages_raw",
            back(&targets.advantages),
            array2(&file, "advantages_raw", &e.advantages_raw),
        ),
        (
            "advantages_normalized",
            back(&normalized),
            array2(&file, "advantages_normalized", &e.advantages_normalized),
        ),
        (
            "advantages_mean",
            array![[stats.mean]],
            array![[e.advantages_mean]],
        ),
        (
            "advantages_std_unbiased",
            array![[stats.std_unbiased]],
            array![[e.advantages_std_unbiased]],
        ),
    ];
    for (field, actual, expected) in fields {
        if let Err(msg) = compare(&file, field, &actual, &expected, rel) {
            failures.push(format!("[{}] {msg}", std::any::type_name::<F>()));
        }
    }
}

fn check_family<F: NdFloat>(rel: f64) {
    let files = testkit::family_files("ppo_gae_");
    let mut failures = Vec::new();
    for path in &files {
        check_file::<F>(path, rel, &mut failures);
    }
    finish("ppo_gae_", files.len(), failures);
}

#[test]
fn ppo_gae_f64_matches_mask_lrl() {
    check_family::<f64>(REL_TOL_F64);
}

#[test]
fn ppo_gae_f32_matches_mask_lrl() {
    check_family::<f32>(REL_TOL_F32);
}
