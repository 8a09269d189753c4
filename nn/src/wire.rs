//! A policy's weights as bytes, for actors and evaluators in other processes.
//!
//! Binary masks travel bit-packed ([`BitMasks`]: 1 bit per weight plus the backbone's sign
//! bits, 13.6 KB per task for the CT8 net instead of 0.43 MB of float scores); continuous
//! masks as float effective weights; the plain baseline as its parameters. The receiver
//! rebuilds a [`NetSnapshot`] that answers bit for bit as the learner's own snapshot.
//!
//! Layout: one tag byte (`B`its, `E`ffective, `P`lain), a u32 LE header length, a JSON
//! header (`tasks`, and for bits the bank `slots` of those tasks), then the payload
//! (BitMasks bytes, or safetensors of the tensors).

use std::collections::BTreeMap;
use std::path::Path;

use ndarray::ArrayD;
use serde::{Deserialize, Serialize};

use crate::bitpack::BitMasks;
use crate::error::{Error, Result};
use crate::infer::{NetSnapshot, RowNet};
use crate::maskbank::{MaskBank, MaskKind};
use crate::normalise::Normaliser;
use crate::snapshot::{tensors_from_bytes, tensors_to_bytes};

/// A policy's weights for some curriculum tasks.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyWeights {
    /// Binary masks: curriculum task `tasks[i]` uses bank slot `slots[i]`, packed in `bits`.
    Bits {
        tasks: Vec<usize>,
        slots: Vec<usize>,
        bits: BitMasks,
    },
    /// Continuous masks: the effective weights `W ⊙ M` of each task, `[task][layer]`.
    Effective {
        tasks: Vec<usize>,
        weights: Vec<Vec<ArrayD<f32>>>,
    },
    /// The plain network's parameters (one network for every task).
    Plain { params: Vec<ArrayD<f32>> },
    /// Weights whose inputs are normalised with `normaliser`'s statistics (CW10).
    Normalised {
        normaliser: Normaliser,
        weights: Box<PolicyWeights>,
    },
}

#[derive(Serialize, Deserialize)]
struct Header {
    tasks: Vec<usize>,
    #[serde(default)]
    slots: Vec<usize>,
}

impl PolicyWeights {
    /// The masks `bank` gives curriculum tasks `tasks` (task `tasks[i]` through bank slot
    /// `slots[i]`).
    pub fn from_bank(bank: &MaskBank, tasks: &[usize], slots: &[usize]) -> Result<Self> {
        if tasks.len() != slots.len() {
            return Err(Error::value(
                "slots",
                format!("{slots:?}"),
                format!("one slot per task of {tasks:?}"),
            ));
        }
        Ok(match bank.config().kind {
            MaskKind::Binary => {
                // Tasks may share a slot (ProcGen's train and test levels): pack each once.
                let mut unique = slots.to_vec();
                unique.sort_unstable();
                unique.dedup();
                PolicyWeights::Bits {
                    tasks: tasks.to_vec(),
                    slots: slots.to_vec(),
                    bits: BitMasks::export(bank, &unique).map_err(wire_error)?,
                }
            }
            MaskKind::Continuous => PolicyWeights::Effective {
                tasks: tasks.to_vec(),
                weights: slots
                    .iter()
                    .map(|&s| bank.compute_effective_weights(s))
                    .collect::<std::result::Result<_, _>>()
                    .map_err(wire_error)?,
            },
        })
    }

    /// The weights without their normaliser, and it.
    pub fn split_normaliser(self) -> (PolicyWeights, Option<Normaliser>) {
        match self {
            PolicyWeights::Normalised {
                normaliser,
                weights,
            } => (*weights, Some(normaliser)),
            w => (w, None),
        }
    }

    /// `self` with `normaliser` (replacing any it had), or without one.
    pub fn with_normaliser(self, normaliser: Option<Normaliser>) -> PolicyWeights {
        let (weights, _) = self.split_normaliser();
        match normaliser {
            Some(normaliser) => PolicyWeights::Normalised {
                normaliser,
                weights: Box::new(weights),
            },
            None => weights,
        }
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let (tag, header, payload) = match self {
            // `N`, the statistics' JSON length (u32 LE) and JSON, then the inner encoding.
            PolicyWeights::Normalised {
                normaliser,
                weights,
            } => {
                let json = normaliser.to_json();
                let inner = weights.to_bytes()?;
                let mut out = Vec::with_capacity(5 + json.len() + inner.len());
                out.push(b'N');
                out.extend_from_slice(&(json.len() as u32).to_le_bytes());
                out.extend_from_slice(&json);
                out.extend_from_slice(&inner);
                return Ok(out);
            }
            PolicyWeights::Bits { tasks, slots, bits } => (
                b'B',
                Header {
                    tasks: tasks.clone(),
                    slots: slots.clone(),
                },
                bits.to_bytes().map_err(wire_error)?,
            ),
            PolicyWeights::Effective { tasks, weights } => {
                let tensors = tasks
                    .iter()
                    .zip(weights)
                    .flat_map(|(t, layers)| {
                        layers
                            .iter()
                            .enumerate()
                            .map(move |(l, w)| (format!("w.{t}.{l}"), w.clone()))
                    })
                    .collect();
                (
                    b'E',
                    Header {
                        tasks: tasks.clone(),
                        slots: Vec::new(),
                    },
                    tensors_bytes(&tensors)?,
                )
            }
            PolicyWeights::Plain { params } => {
                let tensors = params
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (format!("p.{i}"), p.clone()))
                    .collect();
                (
                    b'P',
                    Header {
                        tasks: Vec::new(),
                        slots: Vec::new(),
                    },
                    tensors_bytes(&tensors)?,
                )
            }
        };
        let header = serde_json::to_vec(&header).expect("a header always serialises");
        let mut out = Vec::with_capacity(5 + header.len() + payload.len());
        out.push(tag);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&payload);
        Ok(out)
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| {
            Error::value("policy weights", format!("{} bytes", bytes.len()), reason)
        };
        if bytes.len() < 5 {
            return Err(bad("shorter than the 5-byte prefix".into()));
        }
        let len = u32::from_le_bytes(bytes[1..5].try_into().expect("4 bytes")) as usize;
        let body = bytes
            .get(5..)
            .filter(|b| b.len() >= len)
            .ok_or_else(|| bad(format!("the header claims {len} bytes")))?;
        if bytes[0] == b'N' {
            let normaliser = Normaliser::from_json(&body[..len])?;
            let weights = PolicyWeights::from_bytes(&body[len..])?;
            if matches!(weights, PolicyWeights::Normalised { .. }) {
                return Err(bad("a normaliser inside a normaliser".into()));
            }
            return Ok(weights.with_normaliser(Some(normaliser)));
        }
        let header: Header =
            serde_json::from_slice(&body[..len]).map_err(|e| bad(format!("header: {e}")))?;
        let payload = &body[len..];
        let tensors = || {
            tensors_from_bytes(payload, Path::new("<policy weights>"))
                .map(|(t, _)| t)
                .map_err(|e| bad(e.to_string()))
        };
        let take = |t: &mut BTreeMap<String, ArrayD<f32>>, name: String| {
            t.remove(&name)
                .ok_or_else(|| bad(format!("tensor {name} is missing")))
        };
        match bytes[0] {
            b'B' => {
                if header.slots.len() != header.tasks.len() {
                    return Err(bad("one slot per task".into()));
                }
                let bits = BitMasks::from_bytes(payload).map_err(|e| bad(e.to_string()))?;
                if let Some(s) = header.slots.iter().find(|s| !bits.task_ids().contains(s)) {
                    return Err(bad(format!("slot {s} is not among the packed masks")));
                }
                Ok(PolicyWeights::Bits {
                    tasks: header.tasks,
                    slots: header.slots,
                    bits,
                })
            }
            b'E' => {
                let mut t = tensors()?;
                let n_layers = t.len() / header.tasks.len().max(1);
                let weights = header
                    .tasks
                    .iter()
                    .map(|task| {
                        (0..n_layers)
                            .map(|l| take(&mut t, format!("w.{task}.{l}")))
                            .collect::<Result<Vec<_>>>()
                    })
                    .collect::<Result<_>>()?;
                Ok(PolicyWeights::Effective {
                    tasks: header.tasks,
                    weights,
                })
            }
            b'P' => {
                let mut t = tensors()?;
                let params = (0..t.len())
                    .map(|i| take(&mut t, format!("p.{i}")))
                    .collect::<Result<_>>()?;
                Ok(PolicyWeights::Plain { params })
            }
            tag => Err(bad(format!("unknown encoding tag {tag:#04x}"))),
        }
    }

    /// The snapshot these weights describe, on a copy of `net` (whose architecture must be
    /// the sender's), answering for curriculum tasks `0..n_tasks`.
    pub fn into_snapshot<N: RowNet>(self, net: &N, n_tasks: usize) -> Result<NetSnapshot<N>> {
        match self {
            PolicyWeights::Normalised {
                normaliser,
                weights,
            } => Ok(weights
                .into_snapshot(net, n_tasks)?
                .with_normaliser(Some(normaliser))),
            PolicyWeights::Bits { tasks, slots, bits } => {
                let weights = slots
                    .iter()
                    .map(|&s| bits.effective_weights(s))
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(wire_error)?;
                NetSnapshot::for_tasks(net, n_tasks, tasks.into_iter().zip(weights).collect())
            }
            PolicyWeights::Effective { tasks, weights } => {
                NetSnapshot::for_tasks(net, n_tasks, tasks.into_iter().zip(weights).collect())
            }
            PolicyWeights::Plain { params } => {
                let mut net = net.clone();
                let shapes = |ps: &[ArrayD<f32>]| -> Vec<Vec<usize>> {
                    ps.iter().map(|p| p.shape().to_vec()).collect()
                };
                if shapes(net.params()) != shapes(&params) {
                    return Err(Error::value(
                        "params",
                        format!("{:?}", shapes(&params)),
                        format!("the network's shapes are {:?}", shapes(net.params())),
                    ));
                }
                net.params_mut().clone_from_slice(&params);
                Ok(NetSnapshot::plain(&net, n_tasks))
            }
        }
    }
}

fn tensors_bytes(tensors: &BTreeMap<String, ArrayD<f32>>) -> Result<Vec<u8>> {
    tensors_to_bytes(tensors, &BTreeMap::new()).map_err(wire_error)
}

fn wire_error(e: impl std::fmt::Display) -> Error {
    Error::value("policy weights", "<encoded>", e.to_string())
}
