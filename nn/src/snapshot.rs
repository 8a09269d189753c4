//! Save and load a mask bank (plus named plain tensors and parameters) as safetensors.
//!
//! The file loads with `safetensors.torch.load_file` / `safetensors.numpy.load_file`:
//!
//! | tensor | dtype | shape |
//! |---|---|---|
//! | `backbone.{ℓ}` | F32 | the layer's weight shape (W_ℓ, ±c_ℓ) |
//! | `scores.{ℓ}.{k}` | F32 | the layer's weight shape (S_ℓ,k) |
//! | `beta.{ℓ}` (LC/BLC only) | F32 | `[n_slots, n_slots]`, β_ℓ as the original's matrix, zero above the diagonal |
//! | `extra.{name}` | F32 | any plain tensor passed in by name |
//!
//! `__metadata__` (all values are strings; lists and records are JSON):
//! `format` = `maskrl.maskbank`, `format_version` = `1`, `method` (`ri`/`lc`/`blc`),
//! `kind` (`binary`/`continuous`), `seed`, `unseen_task_policy` (`mask_zero`/`own_slot`),
//! `init_beta_on_new_task` (`true`/`false`), `combine` (`all-masks`/`running-average`/
//! `templates`; absent: `all-masks`), under `templates` also `max_templates` and `templates`
//! (the clusters of learned tasks, `[[0, 3], [1], ...]`), `layer_shapes` (`[[out, in, ...], ...]`),
//! `n_slots`, `task_ids` (trained tasks in the order their first visit ended; n_learned is
//! its length), `seen_tasks`, `current_visit` (`null` or `{"task":k,"first_visit":b}`), and
//! `param.{name}` for every plain parameter passed in by name.
//!
//! Loading checks everything it reads and fails with a [`SnapshotError`] that names the file
//! and the problem.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ndarray::{ArrayD, IxDyn};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::de::DeserializeOwned;

use crate::backbone;
use crate::maskbank::{
    Combine, LayerBank, MaskBank, MaskBankConfig, MaskKind, MaskMethod, TrainingVisit,
    UnseenTaskPolicy, beta_len, beta_row_offset,
};

/// The `format` metadata value of a mask-bank snapshot.
pub const FORMAT: &str = "maskrl.maskbank";
/// The `format_version` this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// A loaded snapshot: the bank, and the plain tensors and parameters stored with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub bank: MaskBank,
    pub tensors: BTreeMap<String, ArrayD<f32>>,
    pub params: BTreeMap<String, String>,
}

/// A snapshot file (or buffer) that could not be written or read.
#[derive(Debug, thiserror::Error)]
#[error("snapshot {}: {kind}", path.display())]
pub struct SnapshotError {
    /// The file, or `<memory>` for a byte buffer.
    pub path: PathBuf,
    pub kind: SnapshotErrorKind,
}

/// What went wrong with a snapshot.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SnapshotErrorKind {
    /// The file could not be read or written.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// Not a valid safetensors file (truncated, bad header, bad offsets).
    #[error("not a valid safetensors file: {0}")]
    Format(#[from] safetensors::SafeTensorError),
    /// A required `__metadata__` entry is absent.
    #[error("metadata entry `{key}` is missing")]
    MissingMetadata { key: String },
    /// A `__metadata__` entry has a value this code cannot accept.
    #[error("metadata entry `{key}` = {value:?} is invalid: {rule}")]
    BadMetadata {
        key: String,
        value: String,
        rule: String,
    },
    /// A tensor the metadata calls for is absent.
    #[error("tensor `{name}` is missing")]
    MissingTensor { name: String },
    /// A tensor nobody asked for (the file mixes formats or is corrupt).
    #[error("tensor `{name}` is not part of the format")]
    UnexpectedTensor { name: String },
    /// A tensor has the wrong dtype or shape.
    #[error(
        "tensor `{name}` is {dtype:?} {shape:?}, expected {expected_dtype:?} {expected_shape:?}"
    )]
    TensorMismatch {
        name: String,
        dtype: Dtype,
        shape: Vec<usize>,
        expected_dtype: Dtype,
        expected_shape: Vec<usize>,
    },
    /// A tensor's values break the format's rules.
    #[error("tensor `{name}` entry {index} = {value}: {rule}")]
    BadValue {
        name: String,
        index: usize,
        value: f32,
        rule: String,
    },
    /// The parts do not form a consistent bank.
    #[error("inconsistent mask bank: {0}")]
    Inconsistent(String),
    /// A plain tensor or parameter name that cannot be stored.
    #[error("name `{name}` is invalid: {rule}")]
    BadName { name: String, rule: &'static str },
}

/// Writes `bank`, the plain `tensors` and the plain `params` to `path` (via a temporary file
/// and a rename, so that a reader never sees a half-written snapshot).
pub fn save(
    path: &Path,
    bank: &MaskBank,
    tensors: &BTreeMap<String, ArrayD<f32>>,
    params: &BTreeMap<String, String>,
) -> Result<(), SnapshotError> {
    let at = |kind| SnapshotError {
        path: path.to_path_buf(),
        kind,
    };
    let bytes = to_bytes(bank, tensors, params).map_err(|e| at(e.kind))?;
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, bytes).map_err(|e| at(e.into()))?;
    std::fs::rename(&tmp, path).map_err(|e| at(e.into()))
}

/// Reads a snapshot written by [`save`].
pub fn load(path: &Path) -> Result<Snapshot, SnapshotError> {
    let bytes = std::fs::read(path).map_err(|e| SnapshotError {
        path: path.to_path_buf(),
        kind: e.into(),
    })?;
    from_bytes_at(&bytes, path)
}

/// The snapshot as safetensors bytes.
pub fn to_bytes(
    bank: &MaskBank,
    tensors: &BTreeMap<String, ArrayD<f32>>,
    params: &BTreeMap<String, String>,
) -> Result<Vec<u8>, SnapshotError> {
    let at = |kind| SnapshotError {
        path: PathBuf::from("<memory>"),
        kind,
    };
    let mut out = TensorList::default();
    for (layer, l) in bank.layer_banks().iter().enumerate() {
        out.push_f32(format!("backbone.{layer}"), &l.weight);
        for (slot, s) in l.scores.iter().enumerate() {
            out.push_f32(format!("scores.{layer}.{slot}"), s);
        }
        if bank.config().method != MaskMethod::Ri {
            out.push_f32(
                format!("beta.{layer}"),
                &dense_beta(&l.beta, bank.n_slots()),
            );
        }
    }
    for (name, t) in tensors {
        check_name(name).map_err(at)?;
        out.push_f32(format!("extra.{name}"), t);
    }
    let mut metadata = header(bank);
    for (name, value) in params {
        check_name(name).map_err(at)?;
        metadata.insert(format!("param.{name}"), value.clone());
    }
    out.serialize(metadata).map_err(|e| at(e.into()))
}

/// What [`tensors_from_bytes`] reads: named tensors and the string metadata.
pub type TensorFile = (BTreeMap<String, ArrayD<f32>>, BTreeMap<String, String>);

/// Named f32 tensors with string metadata as safetensors bytes, without a bank: for state
/// that is not a mask bank (plain networks, optimiser moments). Names are checked as
/// [`to_bytes`] checks its extras; the bytes are deterministic.
pub fn tensors_to_bytes(
    tensors: &BTreeMap<String, ArrayD<f32>>,
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, SnapshotError> {
    let at = |kind| SnapshotError {
        path: PathBuf::from("<memory>"),
        kind,
    };
    let mut out = TensorList::default();
    for (name, t) in tensors {
        check_name(name).map_err(at)?;
        out.push_f32(name.clone(), t);
    }
    out.serialize(metadata.clone().into_iter().collect())
        .map_err(|e| at(e.into()))
}

/// Reads what [`tensors_to_bytes`] wrote: every tensor must be F32. `path` only names the
/// source in errors.
pub fn tensors_from_bytes(bytes: &[u8], path: &Path) -> Result<TensorFile, SnapshotError> {
    let at = |kind| SnapshotError {
        path: path.to_path_buf(),
        kind,
    };
    let (_, info) = SafeTensors::read_metadata(bytes).map_err(|e| at(e.into()))?;
    let file = SafeTensors::deserialize(bytes).map_err(|e| at(e.into()))?;
    let metadata: BTreeMap<String, String> = info
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    let mut reader = TensorReader {
        file: &file,
        taken: Vec::new(),
    };
    let mut tensors = BTreeMap::new();
    for name in file.names() {
        let shape = file
            .tensor(name)
            .map_err(|e| at(e.into()))?
            .shape()
            .to_vec();
        tensors.insert(name.to_string(), reader.f32(name, &shape).map_err(at)?);
    }
    Ok((tensors, metadata))
}

/// Reads a snapshot from safetensors bytes.
pub fn from_bytes(bytes: &[u8]) -> Result<Snapshot, SnapshotError> {
    from_bytes_at(bytes, Path::new("<memory>"))
}

fn from_bytes_at(bytes: &[u8], path: &Path) -> Result<Snapshot, SnapshotError> {
    parse(bytes).map_err(|kind| SnapshotError {
        path: path.to_path_buf(),
        kind,
    })
}

fn parse(bytes: &[u8]) -> Result<Snapshot, SnapshotErrorKind> {
    let (_, info) = SafeTensors::read_metadata(bytes)?;
    let file = SafeTensors::deserialize(bytes)?;
    let meta = Metadata(info.metadata().clone().unwrap_or_default());
    meta.expect_format(FORMAT, FORMAT_VERSION)?;
    let config = MaskBankConfig {
        method: meta.json_str("method")?,
        kind: meta.json_str::<MaskKind>("kind")?,
        seed: meta.json("seed")?,
        unseen_task_policy: meta.json_str::<UnseenTaskPolicy>("unseen_task_policy")?,
        init_beta_on_new_task: meta.json("init_beta_on_new_task")?,
        // Absent in snapshots written before appendix G1 existed: the paper's combination.
        combine: match meta.0.get("combine").map(String::as_str) {
            None | Some("all-masks") => Combine::AllMasks,
            Some("running-average") => Combine::RunningAverage,
            Some("templates") => Combine::Templates {
                max: meta.json("max_templates")?,
            },
            Some(_) => {
                return Err(meta.bad(
                    "combine",
                    "expected `all-masks`, `running-average` or `templates`",
                ));
            }
        },
    };
    let templates: Vec<Vec<usize>> = match config.combine {
        Combine::Templates { .. } => meta.json("templates")?,
        _ => Vec::new(),
    };
    let layer_shapes: Vec<Vec<usize>> = meta.json("layer_shapes")?;
    let n_slots: usize = meta.json("n_slots")?;
    let trained_tasks: Vec<usize> = meta.json("task_ids")?;
    let seen_tasks: Vec<usize> = meta.json("seen_tasks")?;
    let current: Option<TrainingVisit> = meta.json("current_visit")?;

    let mut reader = TensorReader {
        file: &file,
        taken: Vec::new(),
    };
    let mut layers = Vec::with_capacity(layer_shapes.len());
    for (layer, shape) in layer_shapes.iter().enumerate() {
        let name = format!("backbone.{layer}");
        let weight = reader.f32(&name, shape)?;
        check_backbone(&name, &weight)?;
        let scores = (0..n_slots)
            .map(|slot| reader.f32(&format!("scores.{layer}.{slot}"), shape))
            .collect::<Result<Vec<_>, _>>()?;
        let beta = if config.method == MaskMethod::Ri {
            vec![0.0; beta_len(n_slots)]
        } else {
            let name = format!("beta.{layer}");
            lower_triangle(&name, &reader.f32(&name, &[n_slots, n_slots])?)?
        };
        layers.push(LayerBank {
            weight,
            scores,
            beta,
        });
    }
    let mut tensors = BTreeMap::new();
    for name in file.names() {
        if let Some(extra) = name.strip_prefix("extra.") {
            let shape = file.tensor(name)?.shape().to_vec();
            tensors.insert(extra.to_string(), reader.f32(name, &shape)?);
        }
    }
    if let Some(name) = file
        .names()
        .into_iter()
        .find(|n| !reader.taken.iter().any(|t| t == n))
    {
        return Err(SnapshotErrorKind::UnexpectedTensor {
            name: name.to_string(),
        });
    }
    let params = meta
        .0
        .iter()
        .filter_map(|(k, v)| Some((k.strip_prefix("param.")?.to_string(), v.clone())))
        .collect();
    let bank = MaskBank::from_parts(
        config,
        layers,
        n_slots,
        seen_tasks,
        trained_tasks,
        current,
        templates,
    )
    .map_err(SnapshotErrorKind::Inconsistent)?;
    Ok(Snapshot {
        bank,
        tensors,
        params,
    })
}

/// The `__metadata__` describing a bank.
fn header(bank: &MaskBank) -> HashMap<String, String> {
    let config = bank.config();
    let mut header = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("format_version".to_string(), FORMAT_VERSION.to_string()),
        ("method".to_string(), bare(&config.method)),
        ("kind".to_string(), bare(&config.kind)),
        ("seed".to_string(), config.seed.to_string()),
        (
            "unseen_task_policy".to_string(),
            bare(&config.unseen_task_policy),
        ),
        (
            "init_beta_on_new_task".to_string(),
            config.init_beta_on_new_task.to_string(),
        ),
        ("combine".to_string(), config.combine.name().to_string()),
        ("layer_shapes".to_string(), json(&bank.layer_shapes())),
        ("n_slots".to_string(), bank.n_slots().to_string()),
        ("task_ids".to_string(), json(&bank.trained_tasks())),
        ("seen_tasks".to_string(), json(&bank.seen_tasks())),
        ("current_visit".to_string(), json(&bank.current_visit())),
    ]);
    if let Combine::Templates { max } = config.combine {
        header.insert("max_templates".to_string(), max.to_string());
        header.insert("templates".to_string(), json(bank.templates()));
    }
    header
}

pub(crate) fn json<T: serde::Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("plain data always serialises")
}

/// A string-valued enum without its JSON quotes (`lc`).
fn bare<T: serde::Serialize>(value: &T) -> String {
    json(value).trim_matches('"').to_string()
}

/// β in the original's square layout: row k holds β[k, 0..=k], zeros above the diagonal.
fn dense_beta(flat: &[f32], n_slots: usize) -> ArrayD<f32> {
    let mut dense = ArrayD::zeros(IxDyn(&[n_slots, n_slots]));
    for k in 0..n_slots {
        for j in 0..=k {
            dense[[k, j]] = flat[beta_row_offset(k) + j];
        }
    }
    dense
}

/// The flat β of a square matrix, rejecting values above the diagonal (never written).
fn lower_triangle(name: &str, dense: &ArrayD<f32>) -> Result<Vec<f32>, SnapshotErrorKind> {
    let n = dense.shape()[0];
    let mut flat = Vec::with_capacity(beta_len(n));
    for k in 0..n {
        for j in 0..n {
            let v = dense[[k, j]];
            if j <= k {
                flat.push(v);
            } else if v != 0.0 {
                return Err(SnapshotErrorKind::BadValue {
                    name: name.to_string(),
                    index: k * n + j,
                    value: v,
                    rule: format!("β[{k}, {j}] lies above the diagonal and must be 0"),
                });
            }
        }
    }
    Ok(flat)
}

/// Every backbone entry must be ±c_ℓ (or torch's sign(0) = 0).
fn check_backbone(name: &str, weight: &ArrayD<f32>) -> Result<(), SnapshotErrorKind> {
    let fan = backbone::fan_in(weight.shape())
        .map_err(|e| SnapshotErrorKind::Inconsistent(e.to_string()))?;
    let c = backbone::signed_constant(fan);
    match weight.iter().position(|&w| w != c && w != -c && w != 0.0) {
        None => Ok(()),
        Some(index) => Err(SnapshotErrorKind::BadValue {
            name: name.to_string(),
            index,
            value: weight.as_slice().expect("built in standard layout")[index],
            rule: format!("a signed-constant backbone entry must be ±{c} (fan_in {fan})"),
        }),
    }
}

fn check_name(name: &str) -> Result<(), SnapshotErrorKind> {
    if name.is_empty() || name.chars().any(|c| c.is_control()) {
        Err(SnapshotErrorKind::BadName {
            name: name.to_string(),
            rule: "names must be non-empty without control characters",
        })
    } else {
        Ok(())
    }
}

/// `__metadata__` lookups that name the key on failure.
pub(crate) struct Metadata(pub(crate) HashMap<String, String>);

impl Metadata {
    pub(crate) fn get(&self, key: &str) -> Result<&str, SnapshotErrorKind> {
        self.0
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| SnapshotErrorKind::MissingMetadata {
                key: key.to_string(),
            })
    }

    pub(crate) fn bad(&self, key: &str, rule: impl ToString) -> SnapshotErrorKind {
        SnapshotErrorKind::BadMetadata {
            key: key.to_string(),
            value: self.0.get(key).cloned().unwrap_or_default(),
            rule: rule.to_string(),
        }
    }

    /// A value stored as JSON text (numbers, booleans, lists, records).
    pub(crate) fn json<T: DeserializeOwned>(&self, key: &str) -> Result<T, SnapshotErrorKind> {
        serde_json::from_str(self.get(key)?).map_err(|e| self.bad(key, e))
    }

    /// A string enum stored bare (`lc`, not `"lc"`).
    pub(crate) fn json_str<T: DeserializeOwned>(&self, key: &str) -> Result<T, SnapshotErrorKind> {
        serde_json::from_value(serde_json::Value::String(self.get(key)?.to_string()))
            .map_err(|e| self.bad(key, e))
    }

    pub(crate) fn expect_format(
        &self,
        format: &str,
        version: u32,
    ) -> Result<(), SnapshotErrorKind> {
        if self.get("format")? != format {
            return Err(self.bad("format", format!("expected `{format}`")));
        }
        let found: u32 = self.json("format_version")?;
        if found != version {
            return Err(self.bad(
                "format_version",
                format!("this build reads version {version} only"),
            ));
        }
        Ok(())
    }
}

/// `t`'s values in row-major order as little-endian bytes. A standard-layout array on a
/// little-endian machine is one `memcpy`; the per-element loop over an `IxDyn` iterator ran
/// at 0.1 GB/s (80 ms for a ProcGen net's 8 MB, on every publish of its plain weights).
fn f32_le_bytes(t: &ArrayD<f32>) -> Vec<u8> {
    match t.as_slice() {
        Some(values) if cfg!(target_endian = "little") => bytemuck::cast_slice(values).to_vec(),
        _ => {
            let mut out = Vec::with_capacity(4 * t.len());
            for v in t {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out
        }
    }
}

/// Owned tensor bytes waiting to be serialised.
#[derive(Default)]
pub(crate) struct TensorList(Vec<(String, Dtype, Vec<usize>, Vec<u8>)>);

impl TensorList {
    pub(crate) fn push_f32(&mut self, name: String, t: &ArrayD<f32>) {
        self.0
            .push((name, Dtype::F32, t.shape().to_vec(), f32_le_bytes(t)));
    }

    pub(crate) fn push_u8(&mut self, name: String, shape: Vec<usize>, bytes: Vec<u8>) {
        self.0.push((name, Dtype::U8, shape, bytes));
    }

    /// The safetensors bytes: an 8-byte little-endian header length, the JSON header
    /// (`__metadata__` with sorted keys, then the tensors in push order), padded with spaces
    /// to a multiple of 8, then the tensor data. Written here rather than with
    /// `safetensors::serialize`, whose `HashMap` metadata comes out in a random order, so
    /// that the same bank always gives the same bytes.
    pub(crate) fn serialize(
        &self,
        metadata: HashMap<String, String>,
    ) -> Result<Vec<u8>, safetensors::SafeTensorError> {
        let sorted: BTreeMap<String, String> = metadata.into_iter().collect();
        let mut header = format!("{{\"__metadata__\":{}", serde_json::to_string(&sorted)?);
        let mut offset = 0;
        for (name, dtype, shape, bytes) in &self.0 {
            // Checks that the byte length matches dtype and shape.
            TensorView::new(*dtype, shape.clone(), bytes)?;
            let entry = serde_json::json!({
                "dtype": dtype, "shape": shape, "data_offsets": [offset, offset + bytes.len()],
            });
            header.push_str(&format!(",{}:{entry}", serde_json::to_string(name)?));
            offset += bytes.len();
        }
        header.push('}');
        let mut header = header.into_bytes();
        header.resize(header.len().next_multiple_of(8), b' ');
        let mut out = Vec::with_capacity(8 + header.len() + offset);
        out.extend((header.len() as u64).to_le_bytes());
        out.extend(header);
        for (_, _, _, bytes) in &self.0 {
            out.extend(bytes);
        }
        Ok(out)
    }
}

/// Reads named tensors with dtype and shape checks, remembering which were read.
pub(crate) struct TensorReader<'a> {
    pub(crate) file: &'a SafeTensors<'a>,
    pub(crate) taken: Vec<String>,
}

impl TensorReader<'_> {
    fn view(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<&[u8], SnapshotErrorKind> {
        let view = self
            .file
            .tensor(name)
            .map_err(|_| SnapshotErrorKind::MissingTensor {
                name: name.to_string(),
            })?;
        if view.dtype() != dtype || view.shape() != shape {
            return Err(SnapshotErrorKind::TensorMismatch {
                name: name.to_string(),
                dtype: view.dtype(),
                shape: view.shape().to_vec(),
                expected_dtype: dtype,
                expected_shape: shape.to_vec(),
            });
        }
        self.taken.push(name.to_string());
        Ok(view.data())
    }

    pub(crate) fn f32(
        &mut self,
        name: &str,
        shape: &[usize],
    ) -> Result<ArrayD<f32>, SnapshotErrorKind> {
        let data = self.view(name, Dtype::F32, shape)?;
        let values = data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        Ok(ArrayD::from_shape_vec(IxDyn(shape), values)
            .expect("safetensors checked the byte length"))
    }

    pub(crate) fn u8(&mut self, name: &str, shape: &[usize]) -> Result<Vec<u8>, SnapshotErrorKind> {
        Ok(self.view(name, Dtype::U8, shape)?.to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::ShapeBuilder;

    #[test]
    fn tensor_bytes_are_row_major_little_endian_whatever_the_layout() {
        let t = ArrayD::from_shape_vec(IxDyn(&[2, 3]), vec![1.0f32, -2.0, 3.5, 0.0, -0.0, 1e-40])
            .unwrap();
        let want: Vec<u8> = t.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(f32_le_bytes(&t), want);
        // A transposed view is not in standard layout: the bytes follow its logical order.
        let tt = t.t().to_owned();
        assert!(t.t().as_slice().is_none());
        let want_t: Vec<u8> = t.t().iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(f32_le_bytes(&t.t().into_owned()), want_t);
        assert_eq!(f32_le_bytes(&tt), want_t);
        let mut fortran = ArrayD::<f32>::zeros(IxDyn(&[3, 2]).f());
        fortran.assign(&t.t());
        assert!(fortran.as_slice().is_none());
        assert_eq!(f32_le_bytes(&fortran), want_t);
    }
}
