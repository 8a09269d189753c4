//! Snapshots: save → load reproduces the bank exactly, and damaged or mismatching files are
//! rejected with an error naming the file and the problem.

mod maskbank_common;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use maskbank_common::*;
use nn::maskbank::{MaskBank, MaskKind, MaskMethod};
use nn::snapshot::{self, SnapshotErrorKind};
use proptest::prelude::*;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

fn method() -> impl Strategy<Value = MaskMethod> {
    prop_oneof![
        Just(MaskMethod::Ri),
        Just(MaskMethod::Lc),
        Just(MaskMethod::Blc)
    ]
}

fn kind() -> impl Strategy<Value = MaskKind> {
    prop_oneof![Just(MaskKind::Binary), Just(MaskKind::Continuous)]
}

/// A bank that learned `n_tasks` tasks and, optionally, is halfway through the next one.
fn trained_bank(
    method: MaskMethod,
    kind: MaskKind,
    seed: u64,
    n_tasks: usize,
    mid_visit: bool,
) -> MaskBank {
    let mut bank = bank(method, kind, seed);
    let mut r = rng(seed);
    for task in 0..n_tasks {
        train_visit(&mut bank, task, 2, &mut r);
    }
    if mid_visit {
        bank.start_task(n_tasks).unwrap();
        let grads = bank
            .backward(n_tasks, &random_grads(&bank, &mut r))
            .unwrap();
        sgd_step(&mut bank, &grads, 0.5);
    }
    bank
}

fn extras(
    seed: u64,
) -> (
    BTreeMap<String, ndarray::ArrayD<f32>>,
    BTreeMap<String, String>,
) {
    let mut r = rng(seed);
    let tensors = BTreeMap::from([
        ("obs_norm.mean".to_string(), random_tensor(&mut r, &[39])),
        ("obs_norm.var".to_string(), random_tensor(&mut r, &[39])),
    ]);
    let params = BTreeMap::from([
        ("benchmark".to_string(), "ct8".to_string()),
        ("policy_version".to_string(), "1234".to_string()),
    ]);
    (tensors, params)
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("maskrl_{}_{name}.safetensors", std::process::id()))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn save_then_load_round_trips_exactly(
        method in method(), kind in kind(), seed in 0u64..1000, n_tasks in 0usize..4, mid_visit in any::<bool>(),
    ) {
        let bank = trained_bank(method, kind, seed, n_tasks, mid_visit);
        let (tensors, params) = extras(seed);
        let bytes = snapshot::to_bytes(&bank, &tensors, &params).unwrap();
        let loaded = snapshot::from_bytes(&bytes).unwrap();
        prop_assert_eq!(&loaded.bank, &bank);
        prop_assert_eq!(&loaded.tensors, &tensors);
        prop_assert_eq!(&loaded.params, &params);
        for task in 0..n_tasks + 2 {
            prop_assert_eq!(
                bits(&loaded.bank.compute_effective_weights(task).unwrap()),
                bits(&bank.compute_effective_weights(task).unwrap())
            );
        }
        // Writing the loaded bank again gives the same bytes.
        prop_assert_eq!(snapshot::to_bytes(&loaded.bank, &loaded.tensors, &loaded.params).unwrap(), bytes);
    }

    #[test]
    fn any_truncation_is_an_error_not_a_panic(cut in 0usize..10_000) {
        let bank = trained_bank(MaskMethod::Lc, MaskKind::Binary, 1, 2, false);
        let bytes = snapshot::to_bytes(&bank, &BTreeMap::new(), &BTreeMap::new()).unwrap();
        let cut = cut % bytes.len();
        prop_assert!(snapshot::from_bytes(&bytes[..cut]).is_err());
    }
}

#[test]
fn file_round_trip_and_training_continues_identically() {
    let mut bank = trained_bank(MaskMethod::Blc, MaskKind::Continuous, 5, 2, true);
    let path = temp_path("round_trip");
    let (tensors, params) = extras(5);
    snapshot::save(&path, &bank, &tensors, &params).unwrap();
    let mut loaded = snapshot::load(&path).unwrap().bank;
    std::fs::remove_file(&path).unwrap();
    let mut r = rng(77);
    let g = random_grads(&bank, &mut r);
    for b in [&mut bank, &mut loaded] {
        let grads = b.backward(2, &g).unwrap();
        sgd_step(b, &grads, 0.5);
        b.task_train_end().unwrap();
    }
    assert_eq!(loaded, bank);
}

/// Re-serialises a snapshot after `edit` has changed its metadata or tensors.
fn rewrite(
    bytes: &[u8],
    edit: impl FnOnce(&mut HashMap<String, String>, &mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>),
) -> Vec<u8> {
    let (_, info) = SafeTensors::read_metadata(bytes).unwrap();
    let file = SafeTensors::deserialize(bytes).unwrap();
    let mut meta = info.metadata().clone().unwrap();
    let mut tensors: Vec<_> = file
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    edit(&mut meta, &mut tensors);
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

fn set_f32(
    tensors: &mut [(String, Dtype, Vec<usize>, Vec<u8>)],
    name: &str,
    index: usize,
    value: f32,
) {
    let t = tensors.iter_mut().find(|t| t.0 == name).unwrap();
    t.3[4 * index..4 * index + 4].copy_from_slice(&value.to_le_bytes());
}

/// Writes `bytes` to a file and loads it, returning the error and its message.
fn load_error(name: &str, bytes: &[u8]) -> (SnapshotErrorKind, String) {
    let path = temp_path(name);
    std::fs::write(&path, bytes).unwrap();
    let err = snapshot::load(&path).unwrap_err();
    std::fs::remove_file(&path).unwrap();
    let message = err.to_string();
    assert!(
        message.contains(&path.display().to_string()),
        "message does not name the file: {message}"
    );
    (err.kind, message)
}

#[test]
fn damaged_and_mismatching_files_give_clear_errors() {
    let bank = trained_bank(MaskMethod::Lc, MaskKind::Binary, 3, 2, false);
    let good = snapshot::to_bytes(&bank, &BTreeMap::new(), &BTreeMap::new()).unwrap();

    let (kind, msg) = load_error("truncated", &good[..good.len() - 10]);
    assert!(matches!(kind, SnapshotErrorKind::Format(_)), "{msg}");

    let (kind, msg) = load_error("garbage", b"definitely not a safetensors file");
    assert!(matches!(kind, SnapshotErrorKind::Format(_)), "{msg}");

    let bytes = rewrite(&good, |meta, _| {
        meta.remove("format");
    });
    let (kind, msg) = load_error("no_format", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::MissingMetadata { key } if key == "format"),
        "{msg}"
    );

    let bytes = rewrite(&good, |meta, _| {
        meta.insert("format_version".into(), "2".into());
    });
    let (kind, msg) = load_error("version", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::BadMetadata { key, .. } if key == "format_version"),
        "{msg}"
    );

    let bytes = rewrite(&good, |meta, _| {
        meta.insert("method".into(), "supsup".into());
    });
    let (kind, msg) = load_error("method", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::BadMetadata { key, .. } if key == "method"),
        "{msg}"
    );

    let bytes = rewrite(&good, |meta, _| {
        meta.insert("n_slots".into(), "3".into());
    });
    let (kind, msg) = load_error("n_slots", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::MissingTensor { name } if name == "scores.0.2"),
        "{msg}"
    );

    let bytes = rewrite(&good, |meta, _| {
        meta.insert("layer_shapes".into(), "[[6,5],[4,2,3,3],[3,7]]".into());
    });
    let (kind, msg) = load_error("shapes", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::TensorMismatch { name, .. } if name == "backbone.2"),
        "{msg}"
    );

    let bytes = rewrite(&good, |_, tensors| set_f32(tensors, "backbone.1", 4, 0.5));
    let (kind, msg) = load_error("backbone", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::BadValue { name, index: 4, .. } if name == "backbone.1"),
        "{msg}"
    );

    let bytes = rewrite(&good, |_, tensors| set_f32(tensors, "beta.0", 1, 0.25));
    let (kind, msg) = load_error("beta", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::BadValue { name, .. } if name == "beta.0"),
        "{msg}"
    );

    let bytes = rewrite(&good, |_, tensors| {
        tensors.push(("stray".into(), Dtype::F32, vec![1], vec![0; 4]))
    });
    let (kind, msg) = load_error("stray", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::UnexpectedTensor { name } if name == "stray"),
        "{msg}"
    );

    let bytes = rewrite(&good, |_, tensors| {
        let t = tensors.iter_mut().find(|t| t.0 == "scores.0.0").unwrap();
        t.1 = Dtype::I32;
    });
    let (kind, msg) = load_error("dtype", &bytes);
    assert!(
        matches!(&kind, SnapshotErrorKind::TensorMismatch { name, dtype: Dtype::I32, .. } if name == "scores.0.0"),
        "{msg}"
    );

    let bytes = rewrite(&good, |meta, _| {
        meta.insert("task_ids".into(), "[0, 5]".into());
    });
    let (kind, msg) = load_error("tasks", &bytes);
    assert!(matches!(kind, SnapshotErrorKind::Inconsistent(_)), "{msg}");

    let err = snapshot::load(&temp_path("does_not_exist")).unwrap_err();
    assert!(matches!(err.kind, SnapshotErrorKind::Io(_)));
}

#[test]
fn damaged_template_clusters_are_refused_naming_them() {
    let mut config = config(MaskMethod::Lc, MaskKind::Binary, 92);
    config.combine = nn::maskbank::Combine::Templates { max: 2 };
    let mut bank = MaskBank::new(config, &small_shapes()).unwrap();
    let mut r = rng(93);
    for task in 0..3 {
        train_visit(&mut bank, task, 1, &mut r);
    }
    let good = snapshot::to_bytes(&bank, &BTreeMap::new(), &BTreeMap::new()).unwrap();
    assert_eq!(snapshot::from_bytes(&good).unwrap().bank, bank);
    for (key, value, says) in [
        ("templates", "[[0, 1], [0, 2]]", "not a partition"),
        ("templates", "[[0], [1], [2]]", "at most 2 clusters"),
        ("max_templates", "two", "max_templates"),
        ("combine", "supsup", "combine"),
    ] {
        let bytes = rewrite(&good, |meta, _| {
            meta.insert(key.into(), value.into());
        });
        let (_, msg) = load_error(key, &bytes);
        assert!(msg.contains(says), "{key} = {value}: {msg}");
    }
}
