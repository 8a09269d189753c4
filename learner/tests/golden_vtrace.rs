//! Golden test: V-trace against torchbeast `vtrace.py`, every `vtrace_*.json`.
//!
//! Format and tolerances: `shared/vectors/README.md` (`vtrace_<name>.json`).
//! Each file is checked twice: in f64 (tolerance 1e-10) and in f32 (1e-5).

mod common;

use std::path::Path;

use common::{REL_TOL_F32, REL_TOL_F64, array1, array2, array3, compare, finish, load};
use learner::vtrace::{PolicyLogits, VtraceClip, VtraceFromLogitsReturns, from_logits};
use ndarray::{Array2, NdFloat};

#[allow(non_snake_case)]
#[derive(serde::Deserialize)]
struct Vector {
    T: usize,
    B: usize,
    A: usize,
    clip_rho_threshold: f64,
    clip_pg_rho_threshold: f64,
    behaviour_logits: Vec<Vec<Vec<f64>>>,
    target_logits: Vec<Vec<Vec<f64>>>,
    actions: Vec<Vec<i64>>,
    rewards: Vec<Vec<f64>>,
    discounts: Vec<Vec<f64>>,
    values: Vec<Vec<f64>>,
    bootstrap_value: Vec<f64>,
    expected: Expected,
}

#[derive(serde::Deserialize)]
struct Expected {
    log_rhos: Vec<Vec<f64>>,
    vs: Vec<Vec<f64>>,
    pg_advantages: Vec<Vec<f64>>,
    behaviour_action_log_probs: Vec<Vec<f64>>,
    target_action_log_probs: Vec<Vec<f64>>,
}

/// Runs `from_logits` on the file's inputs in precision `F`, results back in f64.
fn run<F: NdFloat>(file: &str, v: &Vector) -> VtraceFromLogitsReturns<f64> {
    let cast2 = |field: &str, x: &[Vec<f64>]| array2(file, field, x).mapv(|e| F::from(e).unwrap());
    let cast3 =
        |field: &str, x: &[Vec<Vec<f64>>]| array3(file, field, x).mapv(|e| F::from(e).unwrap());
    let behaviour = cast3("behaviour_logits", &v.behaviour_logits);
    let target = cast3("target_logits", &v.target_logits);
    assert_eq!(
        behaviour.dim(),
        (v.T, v.B, v.A),
        "{file}: behaviour_logits vs T, B, A"
    );
    let actions: Array2<usize> = array2(
        file,
        "actions",
        &v.actions
            .iter()
            .map(|r| r.iter().map(|&a| a as f64).collect())
            .collect::<Vec<_>>(),
    )
    .mapv(|a| usize::try_from(a as i64).unwrap_or_else(|_| panic!("{file}: negative action {a}")));
    let discounts = cast2("discounts", &v.discounts);
    let rewards = cast2("rewards", &v.rewards);
    let values = cast2("values", &v.values);
    let bootstrap = array1(&v.bootstrap_value).mapv(|e| F::from(e).unwrap());
    let clip = VtraceClip {
        rho_bar: Some(F::from(v.clip_rho_threshold).unwrap()),
        rho_bar_pg: Some(F::from(v.clip_pg_rho_threshold).unwrap()),
        // torchbeast hard-codes c̄ = 1 (README: c_t = min(rho_t, 1)).
        c_bar: F::one(),
    };
    let policy = PolicyLogits {
        behaviour_logits: behaviour.view(),
        target_logits: target.view(),
        actions: actions.view(),
    };
    let out = from_logits(
        policy,
        discounts.view(),
        rewards.view(),
        values.view(),
        bootstrap.view(),
        clip,
    )
    .unwrap_or_else(|e| panic!("{file}: from_logits rejected the input: {e}"));
    let back = |x: Array2<F>| x.mapv(|e| e.to_f64().unwrap());
    VtraceFromLogitsReturns {
        vs: back(out.vs),
        pg_advantages: back(out.pg_advantages),
        log_rhos: back(out.log_rhos),
        behaviour_action_log_probs: back(out.behaviour_action_log_probs),
        target_action_log_probs: back(out.target_action_log_probs),
    }
}

fn check_file<F: NdFloat>(path: &Path, rel: f64, failures: &mut Vec<String>) {
    let file = path.file_name().unwrap().to_string_lossy().into_owned();
    let v: Vector = load(path);
    let out = run::<F>(&file, &v);
    let e = &v.expected;
    let fields = [
        ("log_rhos", &out.log_rhos, &e.log_rhos),
        ("vs", &out.vs, &e.vs),
        ("pg_advantages", &out.pg_advantages, &e.pg_advantages),
        (
            "behaviour_action_log_probs",
            &out.behaviour_action_log_probs,
            &e.behaviour_action_log_probs,
        ),
        (
            "target_action_log_probs",
            &out.target_action_log_probs,
            &e.target_action_log_probs,
        ),
    ];
    for (field, actual, expected) in fields {
        let expected = array2(&file, field, expected);
        if let Err(msg) = compare(&file, field, actual, &expected, rel) {
            failures.push(format!("[{}] {msg}", std::any::type_name::<F>()));
        }
    }
}

fn check_family<F: NdFloat>(rel: f64) {
    let files = testkit::family_files("vtrace_");
    let mut failures = Vec::new();
    for path in &files {
        check_file::<F>(path, rel, &mut failures);
    }
    finish("vtrace_", files.len(), failures);
}

#[test]
fn vtrace_f64_matches_torchbeast() {
    check_family::<f64>(REL_TOL_F64);
}

#[test]
fn vtrace_f32_matches_torchbeast() {
    check_family::<f32>(REL_TOL_F32);
}
