//! Golden test: Welch t-test against scipy and the bootstrap CI against the
//! 1M-resample target, for every `stats_*.json`.
//!
//! Format and tolerances: `shared/vectors/README.md` (`stats_<name>.json`).

use std::path::Path;

use serde::Deserialize;

use stats::{BootstrapConfig, CiMethod, WelchOutcome, bootstrap_mean_diff_ci, welch_t_test};

/// Means, variances, t and ν: 1e-10 relative (README).
const REL_TOL_MOMENTS: f64 = 1e-10;
/// p: within 1e-8·expected + 1e-14; the absolute term admits 2·(1 − cdf) in f64.
const P_REL: f64 = 1e-8;
const P_ABS: f64 = 1e-14;
/// Seeds of the independent 10,000-resample runs checked per file. Each run
/// lands outside a band with probability about 1e-6 per endpoint (README).
const BOOTSTRAP_SEEDS: [u64; 5] = [1, 2, 3, 4, 5];

#[derive(Deserialize)]
struct Vector {
    a: Vec<f64>,
    b: Vec<f64>,
    n_a: usize,
    n_b: usize,
    expected: Expected,
}

#[derive(Deserialize)]
struct Expected {
    #[serde(deserialize_with = "python_float")]
    mean_a: f64,
    #[serde(deserialize_with = "python_float")]
    mean_b: f64,
    #[serde(deserialize_with = "python_float")]
    mean_diff: f64,
    #[serde(deserialize_with = "python_float")]
    var_a: f64,
    #[serde(deserialize_with = "python_float")]
    var_b: f64,
    #[serde(deserialize_with = "python_float")]
    welch_t: f64,
    #[serde(deserialize_with = "python_float")]
    welch_dof: f64,
    #[serde(deserialize_with = "python_float")]
    p_value_two_sided: f64,
    bootstrap: Bootstrap,
}

#[derive(Deserialize)]
struct Bootstrap {
    n_resamples: usize,
    confidence_level: f64,
    true_ci: [f64; 2],
    accept_band_10k: Bands,
    tolerance_10k: [f64; 2],
}

#[derive(Deserialize)]
struct Bands {
    ci_low: [f64; 2],
    ci_high: [f64; 2],
}

/// A float, or the string a degenerate scipy result was turned into by
/// [`quote_python_specials`] (`"NaN"`, `"Infinity"`, `"-Infinity"`).
fn python_float<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Num {
        F(f64),
        S(String),
    }
    match Num::deserialize(d)? {
        Num::F(x) => Ok(x),
        Num::S(s) => match s.as_str() {
            "NaN" => Ok(f64::NAN),
            "Infinity" => Ok(f64::INFINITY),
            "-Infinity" => Ok(f64::NEG_INFINITY),
            other => Err(serde::de::Error::custom(format!("not a float: {other:?}"))),
        },
    }
}

/// Python's `json.dump` writes bare `NaN` / `Infinity` for scipy's degenerate
/// results, which JSON (and serde_json) rejects: quote them outside strings.
fn quote_python_specials(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let (mut in_string, mut escaped) = (false, false);
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            in_string = escaped || c != '"';
            escaped = !escaped && c == '\\';
        } else if c == '"' {
            in_string = true;
        } else if let Some(token) = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t))
        {
            out.push_str(&format!("\"{token}\""));
            rest = &rest[token.len()..];
            continue;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

fn load(path: &Path) -> Vector {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&quote_python_specials(&text))
        .unwrap_or_else(|e| panic!("cannot parse {}: {e}", path.display()))
}

fn check_rel(file: &str, field: &str, actual: f64, expected: f64, failures: &mut Vec<String>) {
    let ok = (actual - expected).abs() <= REL_TOL_MOMENTS * expected.abs();
    if !ok {
        failures.push(format!(
            "{file}: {field} = {actual:e}, expected {expected:e} (relative tolerance {REL_TOL_MOMENTS:e})"
        ));
    }
}

fn check_welch(file: &str, v: &Vector, failures: &mut Vec<String>) {
    let e = &v.expected;
    let w = welch_t_test(&v.a, &v.b)
        .unwrap_or_else(|err| panic!("{file}: welch_t_test rejected the samples: {err}"));
    check_rel(file, "mean_a", w.mean_a, e.mean_a, failures);
    check_rel(file, "mean_b", w.mean_b, e.mean_b, failures);
    check_rel(file, "mean_diff", w.mean_diff, e.mean_diff, failures);
    check_rel(file, "var_a", w.var_a, e.var_a, failures);
    check_rel(file, "var_b", w.var_b, e.var_b, failures);
    match (w.outcome, e.welch_t) {
        (WelchOutcome::Finite { t, dof, p_value }, t_exp) if t_exp.is_finite() => {
            check_rel(file, "welch_t", t, t_exp, failures);
            check_rel(file, "welch_dof", dof, e.welch_dof, failures);
            let p_exp = e.p_value_two_sided;
            // Shown with --nocapture: the measured distances.
            eprintln!(
                "{file}: t rel err {:.1e}, dof rel err {:.1e}, p rel err {:.1e}",
                ((t - t_exp) / t_exp).abs(),
                ((dof - e.welch_dof) / e.welch_dof).abs(),
                ((p_value - p_exp) / p_exp).abs()
            );
            if (p_value - p_exp).abs() > P_REL * p_exp + P_ABS {
                failures.push(format!(
                    "{file}: p_value_two_sided = {p_value:e}, expected {p_exp:e} \
                     (tolerance {P_REL:e}·expected + {P_ABS:e})"
                ));
            }
        }
        // scipy: both variances 0, means differ → t = ±inf, p = 0.
        (WelchOutcome::Separated { a_greater }, t_exp)
            if t_exp.is_infinite() && a_greater == (t_exp > 0.0) && e.p_value_two_sided == 0.0 => {}
        // scipy: both samples the same constant → t = p = NaN.
        (WelchOutcome::IdenticalConstants, t_exp) if t_exp.is_nan() => {}
        (outcome, t_exp) => failures.push(format!(
            "{file}: Welch outcome {outcome:?}, but scipy's t is {t_exp:e} (p {:e})",
            e.p_value_two_sided
        )),
    }
}

fn check_bootstrap(file: &str, v: &Vector, failures: &mut Vec<String>) {
    let e = &v.expected.bootstrap;
    for seed in BOOTSTRAP_SEEDS {
        let config = BootstrapConfig {
            n_resamples: e.n_resamples,
            confidence_level: e.confidence_level,
            seed,
            method: CiMethod::Percentile,
        };
        let ci = bootstrap_mean_diff_ci(&v.a, &v.b, &config)
            .unwrap_or_else(|err| panic!("{file}: bootstrap rejected the samples: {err}"));
        eprintln!(
            "{file}: seed {seed}: ci [{:.5}, {:.5}] vs true_ci [{:.5}, {:.5}]",
            ci.low, ci.high, e.true_ci[0], e.true_ci[1]
        );
        // Compare with true_ci (1M resamples) through the bands, never with seeded_ci,
        // which only numpy's PCG64 stream reproduces.
        let ends = [
            ("low", ci.low, e.accept_band_10k.ci_low, 0),
            ("high", ci.high, e.accept_band_10k.ci_high, 1),
        ];
        for (end, value, [lo, hi], i) in ends {
            if !(lo..=hi).contains(&value) {
                failures.push(format!(
                    "{file}: seed {seed}: ci {end} = {value:e} outside accept_band_10k [{lo:e}, {hi:e}]"
                ));
            }
            let dist = (value - e.true_ci[i]).abs();
            if dist > e.tolerance_10k[i] {
                failures.push(format!(
                    "{file}: seed {seed}: ci {end} = {value:e} is {dist:e} from true_ci {:e} \
                     (tolerance_10k {:e})",
                    e.true_ci[i], e.tolerance_10k[i]
                ));
            }
        }
    }
}

#[test]
fn stats_match_scipy_and_bootstrap_target() {
    let files = testkit::family_files("stats_");
    let mut failures = Vec::new();
    for path in &files {
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        let v = load(path);
        assert_eq!(
            (v.a.len(), v.b.len()),
            (v.n_a, v.n_b),
            "{file}: n_a, n_b vs the samples"
        );
        check_welch(&file, &v, &mut failures);
        check_bootstrap(&file, &v, &mut failures);
    }
    assert!(
        failures.is_empty(),
        "{} mismatch(es) in `stats_` vectors:\n{}",
        failures.len(),
        failures.join("\n")
    );
    eprintln!("checked {} `stats_` file(s)", files.len());
}

#[test]
fn python_specials_are_quoted_outside_strings_only() {
    let text = r#"{"note": "NaN stays \"NaN\"", "t": -Infinity, "p": NaN, "x": [Infinity]}"#;
    assert_eq!(
        quote_python_specials(text),
        r#"{"note": "NaN stays \"NaN\"", "t": "-Infinity", "p": "NaN", "x": ["Infinity"]}"#
    );
}
