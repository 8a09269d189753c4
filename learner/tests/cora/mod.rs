//! The CORA golden tests' shared reading of their vector files (format:
//! `vectors/README.md`): the parameter formula, CORA's buffer entries as our unrolls, and
//! tensor summaries compared within a tolerance.

#![allow(dead_code)]

use ndarray::ArrayD;
use rand::SeedableRng;
use serde_json::Value;

use learner::config::ImpalaRunConfig;
use learner::trainer::{Optimiser, Plain};
use nn::arch::{NatureCnn, NatureCnnConfig, Network};
use transport::Unroll;

pub fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

pub fn usizes(v: &Value) -> Vec<usize> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect()
}

pub fn base64(text: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = text.bytes().filter(|&c| c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            acc |= u32::from(val(c)) << (18 - 6 * i);
        }
        out.extend(&acc.to_be_bytes()[1..chunk.len()]);
    }
    out
}

/// The vectors' parameter formula (`metadata.param_formula`).
pub fn formula_params(shapes: &[Vec<usize>], fan_in: &[usize], seed: u64) -> Vec<ArrayD<f32>> {
    shapes
        .iter()
        .zip(fan_in)
        .enumerate()
        .map(|(t, (shape, &f))| {
            let n: usize = shape.iter().product();
            let values = (0..n as u64)
                .map(|k| {
                    let h = (k * 2_654_435_761 + (t as u64 + 1) * 40_503 + seed * 2_246_822_519)
                        % (1 << 32);
                    ((h as f64 / 4_294_967_296.0 - 0.5) * 2.0 / (f as f64).sqrt()) as f32
                })
                .collect();
            ArrayD::from_shape_vec(shape.clone(), values).unwrap()
        })
        .collect()
}

pub fn trainer(params: &[ArrayD<f32>]) -> Plain<NatureCnn> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut net = NatureCnn::plain(NatureCnnConfig::procgen(), 1, &mut rng).unwrap();
    for (p, v) in net.params_mut().iter_mut().zip(params) {
        assert_eq!(p.shape(), v.shape());
        *p = v.clone();
    }
    let optimiser = Optimiser::new(&ImpalaRunConfig::default()).unwrap();
    Plain::new(net, optimiser)
}

pub fn log_softmax_at(logits: &[f32], a: usize) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    logits[a] - max - sum.ln()
}

/// One CORA buffer entry: T + 1 indices of frames (CHW bytes) and fields.
pub struct CoraEntry<'a> {
    pub frames: Vec<&'a [u8]>,
    pub reward: Vec<f32>,
    pub done: Vec<bool>,
    pub action: Vec<usize>,
    pub last_action: Vec<usize>,
    pub policy_logits: Vec<Vec<f32>>,
    pub baseline: Vec<f32>,
}

impl<'a> CoraEntry<'a> {
    /// The entry whose field `name` is `col(name)`, one value per index t.
    pub fn from_json(frames: Vec<&'a [u8]>, col: impl Fn(&str) -> Vec<Value>) -> Self {
        Self {
            frames,
            reward: col("reward")
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect(),
            done: col("done").iter().map(|x| x.as_bool().unwrap()).collect(),
            action: col("action")
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect(),
            last_action: col("last_action")
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect(),
            policy_logits: col("policy_logits").iter().map(f32s).collect(),
            baseline: col("baseline")
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect(),
        }
    }

    /// The entry as a one-column unroll in our layout (SPEC §4.2–4.3): row t is frame t
    /// (HWC, 0..255) with the entry's own reward and last action; step t takes index t + 1's
    /// action, reward, done, behaviour logits and value (μ and V of x_t); the lead is index
    /// 0's outputs.
    pub fn unroll(&self) -> Unroll {
        let (c, h, w) = (3, 64, 64);
        let t1 = self.frames.len();
        let mut u = Unroll::with_capacity(0, 0, t1 - 1, 1, c * h * w + 2);
        for t in 0..t1 {
            let chw = self.frames[t];
            for y in 0..h {
                for x in 0..w {
                    for ch in 0..c {
                        u.obs.push(f32::from(chw[(ch * h + y) * w + x]));
                    }
                }
            }
            u.obs.push(self.reward[t]);
            u.obs.push(self.last_action[t] as f32);
            if t > 0 {
                let a = self.action[t];
                u.actions.push(a);
                u.log_probs.push(log_softmax_at(&self.policy_logits[t], a));
                u.rewards.push(self.reward[t]);
                u.dones.push(self.done[t]);
                u.logits.extend_from_slice(&self.policy_logits[t]);
                u.values.push(self.baseline[t]);
            }
        }
        // V_μ(x_T) is not in the entry; no loss reads it.
        u.values.push(0.0);
        u.lead_logits = self.policy_logits[0].clone();
        u.lead_values = vec![self.baseline[0]];
        u.validate().unwrap();
        u
    }
}

/// The network's parameter names, shapes and fan-ins from a vector file's `network`.
pub fn network(v: &Value) -> (Vec<String>, Vec<Vec<usize>>, Vec<usize>) {
    let names: Vec<String> = v["network"]["param_order"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap().to_owned())
        .collect();
    let shapes = names
        .iter()
        .map(|n| usizes(&v["network"]["shapes"][n.as_str()]))
        .collect();
    let fan_in = names
        .iter()
        .map(|n| v["network"]["fan_in"][n.as_str()].as_u64().unwrap() as usize)
        .collect();
    (names, shapes, fan_in)
}

/// Bytes of one 3×64×64 frame.
pub const FRAME: usize = 3 * 64 * 64;

/// `ours` against a tensor summary at its indices and in its sums.
pub fn check(what: &str, ours: &ArrayD<f32>, reference: &Value, rel: f64) {
    assert_eq!(
        ours.shape(),
        usizes(&reference["shape"]).as_slice(),
        "{what}: shape"
    );
    let flat: Vec<f32> = ours.iter().copied().collect();
    let values = f32s(&reference["values"]);
    let scale = values
        .iter()
        .fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    for (&i, &want) in usizes(&reference["indices"]).iter().zip(&values) {
        let (got, want) = (f64::from(flat[i]), f64::from(want));
        assert!(
            (got - want).abs() <= rel * want.abs() + 1e-5 * scale,
            "{what}[{i}]: ours {got:e}, original {want:e}"
        );
    }
    let sum: f64 = flat.iter().map(|&x| f64::from(x)).sum();
    let sum_sq: f64 = flat.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    // A sum that cancels (a softmax layer's gradient sums to 0 over its actions) keeps
    // only rounding noise, of the order of rel·Σ|x| ≤ rel·√(n·Σx²).
    let noise = rel * (flat.len() as f64 * sum_sq).sqrt();
    for (name, got, floor) in [("sum", sum, noise), ("sum_sq", sum_sq, 1e-12)] {
        let want = reference[name].as_f64().unwrap();
        assert!(
            (got - want).abs() <= rel * want.abs() + floor,
            "{what}: {name} ours {got:e}, original {want:e}"
        );
    }
}

pub fn check_dict(what: &str, ours: &[ArrayD<f32>], dict: &Value, names: &[String], rel: f64) {
    for (t, name) in ours.iter().zip(names) {
        check(&format!("{what} {name}"), t, &dict[name.as_str()], rel);
    }
}
