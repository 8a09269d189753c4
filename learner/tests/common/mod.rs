//! Shared by the learner's golden tests: loading a vector file and the
//! scale-relative comparison that `shared/vectors/README.md` documents.
//!
//! Each test binary uses a different subset of these helpers.
#![allow(dead_code)]

use std::path::Path;

use ndarray::{Array1, Array2, Array3};

/// The README's tolerances: pass when `|actual − expected| <= rel · max(|expected|, S)`,
/// S the largest `|expected|` of the field. The scale term is there because
/// advantages change sign, so a plain relative test fails near zero.
/// The original torch code stays within about 7.3e-7 (f32) and 1e-15 (f64).
pub const REL_TOL_F32: f64 = 1e-5;
pub const REL_TOL_F64: f64 = 1e-10;

/// Reads and parses one vector file; a file that cannot be parsed fails the test.
pub fn load<T: serde::de::DeserializeOwned>(path: &Path) -> T {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("cannot parse {}: {e}", path.display()))
}

/// `[T][B]` nested lists → a `[T, B]` array; ragged input fails the test.
pub fn array2(file: &str, field: &str, rows: &[Vec<f64>]) -> Array2<f64> {
    let n_cols = rows.first().map_or(0, Vec::len);
    let flat: Vec<f64> = rows
        .iter()
        .inspect(|r| assert_eq!(r.len(), n_cols, "{file}: {field} is ragged"))
        .flatten()
        .copied()
        .collect();
    Array2::from_shape_vec((rows.len(), n_cols), flat).expect("length checked row by row")
}

/// `[T][B][A]` nested lists → a `[T, B, A]` array.
pub fn array3(file: &str, field: &str, rows: &[Vec<Vec<f64>>]) -> Array3<f64> {
    let n_b = rows.first().map_or(0, Vec::len);
    let n_a = rows.first().and_then(|r| r.first()).map_or(0, Vec::len);
    let mut flat = Vec::with_capacity(rows.len() * n_b * n_a);
    for r in rows {
        assert_eq!(r.len(), n_b, "{file}: {field} is ragged");
        for c in r {
            assert_eq!(c.len(), n_a, "{file}: {field} is ragged");
            flat.extend_from_slice(c);
        }
    }
    Array3::from_shape_vec((rows.len(), n_b, n_a), flat).expect("length checked")
}

pub fn array1(v: &[f64]) -> Array1<f64> {
    Array1::from_vec(v.to_vec())
}

/// Compares one output field; returns a failure message naming the file, the
/// field, the worst `[t][b]` entry, both values and the distance in f64 ulps.
pub fn compare(
    file: &str,
    field: &str,
    actual: &Array2<f64>,
    expected: &Array2<f64>,
    rel: f64,
) -> Result<(), String> {
    if actual.shape() != expected.shape() {
        return Err(format!(
            "{file}: {field} has shape {:?}, expected {:?}",
            actual.shape(),
            expected.shape()
        ));
    }
    let scale = expected.iter().fold(0.0f64, |m, e| m.max(e.abs()));
    let mut worst: Option<(usize, usize, f64)> = None;
    let mut measure = 0.0f64;
    for ((t, b), &e) in expected.indexed_iter() {
        let a = actual[[t, b]];
        let excess = (a - e).abs() / (rel * e.abs().max(scale));
        // A NaN result must fail, not slip through the comparisons.
        let excess = if excess.is_nan() {
            f64::INFINITY
        } else {
            excess
        };
        measure = measure.max(excess * rel);
        if excess > 1.0 && worst.is_none_or(|(_, _, w)| excess > w) {
            worst = Some((t, b, excess));
        }
    }
    // Shown with --nocapture: the measured distance, to compare with the README's.
    eprintln!("{file}: {field}: max |diff| / max(|e|, S) = {measure:.2e} (tolerance {rel:e})");
    match worst {
        None => Ok(()),
        Some((t, b, excess)) => {
            let (a, e) = (actual[[t, b]], expected[[t, b]]);
            Err(format!(
                "{file}: {field}[{t}][{b}] = {a:e}, expected {e:e} (|diff| {:.3e}, {excess:.2}x the \
                 tolerance {rel:e}·max(|e|, S = {scale:e}); {} ulps)",
                (a - e).abs(),
                ulps(a, e)
            ))
        }
    }
}

fn ulps(a: f64, b: f64) -> u64 {
    let key = |x: f64| {
        let bits = x.to_bits() as i64;
        if bits < 0 { i64::MIN - bits } else { bits }
    };
    key(a).abs_diff(key(b))
}

/// Panics with every failure collected, or reports how many files were checked.
pub fn finish(family: &str, n_files: usize, failures: Vec<String>) {
    assert!(
        failures.is_empty(),
        "{} mismatch(es) in `{family}` vectors:\n{}",
        failures.len(),
        failures.join("\n")
    );
    eprintln!("checked {n_files} `{family}` file(s)");
}
