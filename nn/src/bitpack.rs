//! 1-bit export of binary masks (SPEC §1.10): one bit per weight for each exported task's
//! mask, plus one sign bit per weight for the backbone, 32x smaller than float32 scores.
//!
//! The export is lossless for *inference* of the exported tasks only: LC/BLC training needs
//! the real-valued scores, so the bank itself keeps float32 (SPEC §11 #12). The effective
//! weights rebuilt from the bits equal the bank's bit for bit (`±c · m`, m ∈ {0, 1}).
//!
//! Bits are packed little-endian within a byte (weight i is bit `i % 8` of byte `i / 8`, in
//! the weight's row-major order); each layer takes ⌈numel/8⌉ bytes and unused bits are 0.
//! File format (safetensors): `backbone_sign.{ℓ}` and `mask.{k}.{ℓ}`, both U8
//! `[⌈numel/8⌉]`; `__metadata__`: `format` = `maskrl.bitmask`, `format_version` = `1`,
//! `layer_shapes`, `task_ids` (the exported tasks), and the bank's `seed` for provenance.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use ndarray::{ArrayBase, ArrayD, Data, Dimension, IxDyn};
use safetensors::SafeTensors;

use crate::backbone;
use crate::maskbank::{MaskBank, MaskBankError, MaskKind};
use crate::snapshot::{Metadata, SnapshotError, SnapshotErrorKind, TensorList, TensorReader, json};

/// The `format` metadata value of a bit-mask file.
pub const FORMAT: &str = "maskrl.bitmask";
/// The `format_version` this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Errors of the bit-packed export.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BitpackError {
    /// Continuous masks carry real values and cannot be stored in one bit.
    #[error("only binary masks can be bit-packed; this bank uses {kind:?} masks")]
    NotBinary { kind: MaskKind },
    /// A backbone entry of 0 (torch's sign(0)) has no sign bit.
    #[error("layer {layer}: backbone entry {index} is 0 and has no sign bit")]
    ZeroBackboneWeight { layer: usize, index: usize },
    /// A task that is not in the export.
    #[error("task {task} was not exported; the file holds tasks {exported:?}")]
    UnknownTask { task: usize, exported: Vec<usize> },
    #[error(transparent)]
    Bank(#[from] MaskBankError),
    #[error(transparent)]
    File(#[from] SnapshotError),
}

/// Bit-packed binary masks of some tasks, with the backbone signs needed to rebuild the
/// effective weights.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BitMasks {
    layer_shapes: Vec<Vec<usize>>,
    /// Sign bit per backbone entry: 1 = +c_ℓ, 0 = −c_ℓ.
    backbone_signs: Vec<Vec<u8>>,
    task_ids: Vec<usize>,
    /// `masks[i][ℓ]`: the mask of task `task_ids[i]` in layer ℓ.
    masks: Vec<Vec<Vec<u8>>>,
    seed: u64,
}

impl BitMasks {
    /// Packs the masks that `bank` uses for each of `tasks` (through its eval-slot rule).
    pub fn export(bank: &MaskBank, tasks: &[usize]) -> Result<Self, BitpackError> {
        if bank.config().kind != MaskKind::Binary {
            return Err(BitpackError::NotBinary {
                kind: bank.config().kind,
            });
        }
        let mut backbone_signs = Vec::with_capacity(bank.n_layers());
        for layer in 0..bank.n_layers() {
            let w = bank.backbone(layer)?;
            if let Some(index) = w.iter().position(|&x| x == 0.0) {
                return Err(BitpackError::ZeroBackboneWeight { layer, index });
            }
            backbone_signs.push(pack_where(w, |x| x > 0.0));
        }
        let masks = tasks
            .iter()
            .map(|&task| {
                bank.masks(task)
                    .iter()
                    .map(|m| pack_where(m, |v| v != 0.0))
                    .collect()
            })
            .collect();
        Ok(Self {
            layer_shapes: bank.layer_shapes(),
            backbone_signs,
            task_ids: tasks.to_vec(),
            masks,
            seed: bank.config().seed,
        })
    }

    /// The exported tasks, in export order.
    pub fn task_ids(&self) -> &[usize] {
        &self.task_ids
    }

    pub fn layer_shapes(&self) -> &[Vec<usize>] {
        &self.layer_shapes
    }

    /// Bytes of mask bits per task (⌈numel/8⌉ per layer).
    pub fn bytes_per_task(&self) -> usize {
        self.layer_shapes
            .iter()
            .map(|s| packed_len(s.iter().product()))
            .sum()
    }

    /// The 0/1 mask of `task`, one tensor per layer.
    pub fn masks(&self, task: usize) -> Result<Vec<ArrayD<f32>>, BitpackError> {
        let i = self.task_index(task)?;
        Ok(self
            .layer_shapes
            .iter()
            .zip(&self.masks[i])
            .map(|(shape, bits)| {
                to_array(shape, unpack(bits, shape.iter().product()).map(f32::from))
            })
            .collect())
    }

    /// `W_ℓ ⊙ M_ℓ` for `task`, equal bit for bit to [`MaskBank::effective_weights`].
    pub fn effective_weights(&self, task: usize) -> Result<Vec<ArrayD<f32>>, BitpackError> {
        let i = self.task_index(task)?;
        Ok(self
            .layer_shapes
            .iter()
            .zip(&self.backbone_signs)
            .zip(&self.masks[i])
            .map(|((shape, signs), bits)| {
                let n: usize = shape.iter().product();
                let c = backbone::signed_constant(shape[1..].iter().product());
                let values = unpack(signs, n)
                    .zip(unpack(bits, n))
                    .map(|(positive, on)| (if positive { c } else { -c }) * f32::from(on));
                to_array(shape, values)
            })
            .collect())
    }

    /// Writes the export as safetensors.
    pub fn save(&self, path: &Path) -> Result<(), BitpackError> {
        let bytes = self.to_bytes()?;
        std::fs::write(path, bytes).map_err(|e| {
            SnapshotError {
                path: path.to_path_buf(),
                kind: e.into(),
            }
            .into()
        })
    }

    /// Reads an export written by [`BitMasks::save`].
    pub fn load(path: &Path) -> Result<Self, BitpackError> {
        let bytes = std::fs::read(path).map_err(|e| SnapshotError {
            path: path.to_path_buf(),
            kind: e.into(),
        })?;
        Self::parse(&bytes).map_err(|kind| {
            SnapshotError {
                path: path.to_path_buf(),
                kind,
            }
            .into()
        })
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, BitpackError> {
        let mut out = TensorList::default();
        for (layer, signs) in self.backbone_signs.iter().enumerate() {
            out.push_u8(
                format!("backbone_sign.{layer}"),
                vec![signs.len()],
                signs.clone(),
            );
        }
        for (task, masks) in self.task_ids.iter().zip(&self.masks) {
            for (layer, bits) in masks.iter().enumerate() {
                out.push_u8(
                    format!("mask.{task}.{layer}"),
                    vec![bits.len()],
                    bits.clone(),
                );
            }
        }
        let metadata = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("format_version".to_string(), FORMAT_VERSION.to_string()),
            ("layer_shapes".to_string(), json(&self.layer_shapes)),
            ("task_ids".to_string(), json(&self.task_ids)),
            ("seed".to_string(), self.seed.to_string()),
        ]);
        out.serialize(metadata).map_err(|e| {
            SnapshotError {
                path: PathBuf::from("<memory>"),
                kind: e.into(),
            }
            .into()
        })
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self, BitpackError> {
        Self::parse(bytes).map_err(|kind| {
            SnapshotError {
                path: PathBuf::from("<memory>"),
                kind,
            }
            .into()
        })
    }

    fn parse(bytes: &[u8]) -> Result<Self, SnapshotErrorKind> {
        let (_, info) = SafeTensors::read_metadata(bytes)?;
        let file = SafeTensors::deserialize(bytes)?;
        let meta = Metadata(info.metadata().clone().unwrap_or_default());
        meta.expect_format(FORMAT, FORMAT_VERSION)?;
        let layer_shapes: Vec<Vec<usize>> = meta.json("layer_shapes")?;
        let task_ids: Vec<usize> = meta.json("task_ids")?;
        let seed: u64 = meta.json("seed")?;
        for (layer, shape) in layer_shapes.iter().enumerate() {
            backbone::fan_in(shape)
                .map_err(|e| meta.bad("layer_shapes", format!("layer {layer}: {e}")))?;
        }
        let mut reader = TensorReader {
            file: &file,
            taken: Vec::new(),
        };
        let mut read_bits = |name: String, shape: &[usize]| {
            let n: usize = shape.iter().product();
            let bits = reader.u8(&name, &[packed_len(n)])?;
            check_padding(&name, &bits, n)?;
            Ok::<_, SnapshotErrorKind>(bits)
        };
        let backbone_signs = layer_shapes
            .iter()
            .enumerate()
            .map(|(layer, shape)| read_bits(format!("backbone_sign.{layer}"), shape))
            .collect::<Result<Vec<_>, _>>()?;
        let masks = task_ids
            .iter()
            .map(|task| {
                layer_shapes
                    .iter()
                    .enumerate()
                    .map(|(layer, shape)| read_bits(format!("mask.{task}.{layer}"), shape))
                    .collect::<Result<Vec<_>, _>>()
            })
            .collect::<Result<Vec<_>, _>>()?;
        if let Some(name) = file
            .names()
            .into_iter()
            .find(|n| !reader.taken.iter().any(|t| t == n))
        {
            return Err(SnapshotErrorKind::UnexpectedTensor {
                name: name.to_string(),
            });
        }
        Ok(Self {
            layer_shapes,
            backbone_signs,
            task_ids,
            masks,
            seed,
        })
    }

    fn task_index(&self, task: usize) -> Result<usize, BitpackError> {
        self.task_ids
            .iter()
            .position(|&t| t == task)
            .ok_or_else(|| BitpackError::UnknownTask {
                task,
                exported: self.task_ids.clone(),
            })
    }
}

/// Bytes holding n bits.
pub fn packed_len(n: usize) -> usize {
    n.div_ceil(8)
}

/// Packs booleans, little-endian within each byte.
pub fn pack(bits: impl Iterator<Item = bool>) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, bit) in bits.enumerate() {
        if i % 8 == 0 {
            out.push(0);
        }
        if bit {
            *out.last_mut().expect("pushed above") |= 1 << (i % 8);
        }
    }
    out
}

/// Packs `keep(v)` of each value of `a` in row-major order, as [`pack`] does; from a
/// contiguous array a whole byte from eight values at a time, with no branches (the learner
/// exports the trained task's mask on every step, 1.6M bits for the ProcGen net).
fn pack_where<S, D>(a: &ArrayBase<S, D>, keep: impl Fn(f32) -> bool) -> Vec<u8>
where
    S: Data<Elem = f32>,
    D: Dimension,
{
    let Some(values) = a.as_slice() else {
        return pack(a.iter().map(|&v| keep(v)));
    };
    let byte = |chunk: &[f32]| {
        chunk
            .iter()
            .enumerate()
            .fold(0u8, |byte, (i, &v)| byte | (u8::from(keep(v)) << i))
    };
    let chunks = values.chunks_exact(8);
    let tail = chunks.remainder();
    let mut out: Vec<u8> = chunks.map(byte).collect();
    if !tail.is_empty() {
        out.push(byte(tail));
    }
    out
}

/// The first n bits of a packed buffer.
pub fn unpack(bytes: &[u8], n: usize) -> impl Iterator<Item = bool> + '_ {
    (0..n).map(move |i| bytes[i / 8] >> (i % 8) & 1 == 1)
}

fn check_padding(name: &str, bits: &[u8], n: usize) -> Result<(), SnapshotErrorKind> {
    let used = n % 8;
    match bits.last() {
        Some(&last) if used != 0 && last >> used != 0 => Err(SnapshotErrorKind::BadValue {
            name: name.to_string(),
            index: bits.len() - 1,
            value: f32::from(last),
            rule: format!("only the low {used} bits of the last byte are used; the rest must be 0"),
        }),
        _ => Ok(()),
    }
}

fn to_array(shape: &[usize], values: impl Iterator<Item = f32>) -> ArrayD<f32> {
    ArrayD::from_shape_vec(IxDyn(shape), values.collect()).expect("n is the product of the shape")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packing_a_slice_equals_packing_its_values_one_by_one() {
        for n in [0, 1, 7, 8, 9, 16, 29] {
            let values: Vec<f32> = (0..n).map(|i| ((i * 5 % 7) as f32) - 3.0).collect();
            let want = pack(values.iter().map(|&v| v > 0.0));
            let contiguous = ndarray::Array1::from(values.clone());
            assert_eq!(pack_where(&contiguous, |v| v > 0.0), want);
            // Every other element of a doubled array: the same values, not contiguous.
            let doubled = ndarray::Array1::from_iter(values.iter().flat_map(|&v| [v, f32::NAN]));
            let strided = doubled.slice(ndarray::s![..;2]);
            assert!(strided.as_slice().is_none() || n <= 1);
            assert_eq!(pack_where(&strided, |v| v > 0.0), want);
        }
    }

    #[test]
    fn pack_unpack_round_trip_with_partial_last_byte() {
        let bits: Vec<bool> = (0..13).map(|i| i % 3 == 0).collect();
        let packed = pack(bits.iter().copied());
        assert_eq!(packed.len(), 2);
        assert_eq!(packed[0], 0b0100_1001);
        assert_eq!(unpack(&packed, 13).collect::<Vec<_>>(), bits);
        assert!(check_padding("x", &packed, 13).is_ok());
        assert!(check_padding("x", &[0, 0b1000_0000], 13).is_err());
    }
}
