//! Property tests of the mask bank's task lifecycle (SPEC §1.5–§1.9): consolidation and
//! revisits keep a learned task's effective weights, learned tasks never change while others
//! train, and a bank that grows one task at a time computes exactly what a bank allocated for
//! K tasks up front computes, and what a naive K×K reference (written here in f64) computes.

mod maskbank_common;

use maskbank_common::*;
use nn::maskbank::{MaskBank, MaskBankConfig, MaskKind, MaskMethod, UnseenTaskPolicy};
use proptest::prelude::*;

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

/// The curriculum: each of n_tasks in order, repeated `cycles` times (ProcGen revisits).
fn visits(n_tasks: usize, cycles: usize) -> Vec<usize> {
    (0..cycles).flat_map(|_| 0..n_tasks).collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn consolidation_and_revisit_keep_effective_weights(
        method in method(), kind in kind(), seed in 0u64..1000, n_tasks in 1usize..5,
        steps in 1usize..4, cycles in 1usize..3,
    ) {
        let mut bank = bank(method, kind, seed);
        let mut r = rng(seed ^ 0xabc);
        let x = random_tensor(&mut r, &[4, 5]);
        let mut at_end: Vec<Option<Vec<Vec<u32>>>> = vec![None; n_tasks];
        for task in visits(n_tasks, cycles) {
            bank.start_task(task).unwrap();
            for _ in 0..steps {
                let g = random_grads(&bank, &mut r);
                let grads = bank.backward(task, &g).unwrap();
                sgd_step(&mut bank, &grads, 0.5);
            }
            let before = bank.compute_effective_weights(task).unwrap();
            let y_before = linear_forward(&x, &before[0]);
            bank.task_train_end().unwrap();
            let after = bank.effective_weights(task).unwrap().to_vec();
            prop_assert_eq!(bits(&before), bits(&after), "task {} changed at task_train_end", task);
            prop_assert_eq!(y_before, linear_forward(&x, &after[0]));
            // A revisit starts from exactly the consolidated mask.
            bank.start_task(task).unwrap();
            prop_assert_eq!(bits(bank.effective_weights(task).unwrap()), bits(&after));
            let grads = bank.backward(task, &random_grads(&bank, &mut r)).unwrap();
            prop_assert!(grads.beta.is_none(), "a learned task trains its scores directly");
            bank.task_train_end().unwrap();
            at_end[task] = Some(bits(&after));
            // Every learned task other than the one just trained is untouched.
            for (j, recorded) in at_end.iter().enumerate() {
                if let Some(recorded) = recorded {
                    prop_assert_eq!(&bits(&bank.compute_effective_weights(j).unwrap()), recorded, "task {}", j);
                }
            }
        }
        prop_assert_eq!(bank.n_learned(), n_tasks);
        prop_assert_eq!(bank.trained_tasks().to_vec(), (0..n_tasks).collect::<Vec<_>>());
    }

    #[test]
    fn growing_one_task_at_a_time_equals_preallocating_k_and_the_naive_reference(
        method in method(), kind in kind(), seed in 0u64..1000, n_tasks in 1usize..5,
        steps in 1usize..4, cycles in 1usize..3, init_beta in any::<bool>(),
    ) {
        let config = MaskBankConfig {
            method, kind, seed, unseen_task_policy: UnseenTaskPolicy::OwnSlot, init_beta_on_new_task: init_beta,
            combine: Default::default(),
        };
        let mut grown = MaskBank::new(config, &small_shapes()).unwrap();
        let mut preallocated = MaskBank::new(config, &small_shapes()).unwrap();
        preallocated.ensure_task(n_tasks - 1).unwrap();
        let mut naive = Naive::new(&preallocated, n_tasks);
        let mut r = rng(seed + 17);
        for task in visits(n_tasks, cycles) {
            grown.start_task(task).unwrap();
            preallocated.start_task(task).unwrap();
            naive.start_task(task);
            for _ in 0..steps {
                let g = random_grads(&grown, &mut r);
                let grads = grown.backward(task, &g).unwrap();
                let reference = preallocated.backward(task, &g).unwrap();
                prop_assert_eq!(&grads.scores, &reference.scores);
                // β grads agree on the grown bank's rows; the pre-allocated bank's extra rows get 0.
                prop_assert_eq!(grads.beta.is_some(), reference.beta.is_some());
                for (small, large) in grads.beta.iter().flatten().zip(reference.beta.iter().flatten()) {
                    prop_assert_eq!(small.as_slice(), &large[..small.len()]);
                    prop_assert!(large[small.len()..].iter().all(|&v| v == 0.0));
                }
                sgd_step(&mut grown, &grads, 0.5);
                sgd_step(&mut preallocated, &reference, 0.5);
                naive.sgd_step(task, &g, 0.5);
            }
            // Unseen tasks evaluate on their own slot, allocated or not.
            for j in 0..n_tasks {
                prop_assert_eq!(
                    bits(&grown.compute_effective_weights(j).unwrap()),
                    bits(&preallocated.compute_effective_weights(j).unwrap()), "eval of task {}", j
                );
            }
            grown.task_train_end().unwrap();
            preallocated.task_train_end().unwrap();
            naive.task_train_end();
            naive.assert_close(&preallocated);
        }
        // Every slot the grown bank allocated holds exactly the pre-allocated bank's values.
        prop_assert_eq!(grown.n_slots(), n_tasks);
        for key in grown.param_keys() {
            let bits = |b: &MaskBank| b.param(key).unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&grown), bits(&preallocated), "{:?}", key);
        }
    }
}

/// The original's layout, literally: K score tensors per layer allocated up front, a K×K β
/// matrix per layer, everything in f64.
struct Naive {
    method: MaskMethod,
    kind: MaskKind,
    init_beta: bool,
    weight: Vec<Vec<f64>>,
    scores: Vec<Vec<Vec<f64>>>,
    beta: Vec<Vec<Vec<f64>>>,
    trained: Vec<usize>,
    current: Option<(usize, bool)>,
}

impl Naive {
    /// Takes the backbone and initial scores from a freshly pre-allocated bank.
    fn new(bank: &MaskBank, n_tasks: usize) -> Self {
        let f64s = |a: &ndarray::ArrayD<f32>| a.iter().map(|&v| v as f64).collect::<Vec<f64>>();
        let n_layers = bank.n_layers();
        Self {
            method: bank.config().method,
            kind: bank.config().kind,
            init_beta: bank.config().init_beta_on_new_task,
            weight: (0..n_layers)
                .map(|l| f64s(bank.backbone(l).unwrap()))
                .collect(),
            scores: (0..n_layers)
                .map(|l| {
                    (0..n_tasks)
                        .map(|k| f64s(bank.scores(l, k).unwrap()))
                        .collect()
                })
                .collect(),
            beta: vec![vec![vec![0.0; n_tasks]; n_tasks]; n_layers],
            trained: Vec::new(),
            current: None,
        }
    }

    fn combined(&self, k: usize) -> bool {
        self.method != MaskMethod::Ri && k > 0 && k >= self.trained.len()
    }

    fn softmax(&self, layer: usize, k: usize) -> Vec<f64> {
        let row = &self.beta[layer][k][..=k];
        let exps: Vec<f64> = row.iter().map(|x| x.exp()).collect();
        let sum: f64 = exps.iter().sum();
        exps.iter().map(|e| e / sum).collect()
    }

    fn mask_scores(&self, layer: usize, k: usize) -> Vec<f64> {
        if !self.combined(k) {
            return self.scores[layer][k].clone();
        }
        let b = self.softmax(layer, k);
        (0..self.weight[layer].len())
            .map(|i| (0..=k).map(|j| b[j] * self.scores[layer][j][i]).sum())
            .collect()
    }

    fn start_task(&mut self, k: usize) {
        let new = !self.trained.contains(&k);
        if new && self.init_beta && k > 0 {
            for layer in &mut self.beta {
                match self.method {
                    MaskMethod::Ri => {}
                    MaskMethod::Lc => layer[k][..=k].fill(1.0 / (k + 1) as f64),
                    MaskMethod::Blc => {
                        layer[k][..k].fill((0.5 / k as f64).ln());
                        layer[k][k] = 0.5f64.ln();
                    }
                }
            }
        }
        self.current = Some((k, new));
    }

    fn sgd_step(&mut self, k: usize, g_eff: &[ndarray::ArrayD<f32>], lr: f64) {
        for (layer, g_eff) in g_eff.iter().enumerate() {
            let g: Vec<f64> = g_eff
                .iter()
                .zip(&self.weight[layer])
                .map(|(&ge, w)| ge as f64 * w)
                .collect();
            if self.combined(k) {
                let b = self.softmax(layer, k);
                let db: Vec<f64> = (0..=k)
                    .map(|j| {
                        g.iter()
                            .zip(&self.scores[layer][j])
                            .map(|(a, s)| a * s)
                            .sum()
                    })
                    .collect();
                let dot: f64 = (0..=k).map(|j| b[j] * db[j]).sum();
                for s in self.scores[layer][k].iter_mut().zip(&g) {
                    *s.0 -= lr * b[k] * s.1;
                }
                for i in 0..=k {
                    self.beta[layer][k][i] -= lr * b[i] * (db[i] - dot);
                }
            } else {
                for s in self.scores[layer][k].iter_mut().zip(&g) {
                    *s.0 -= lr * s.1;
                }
            }
        }
    }

    fn task_train_end(&mut self) {
        let (k, new) = self.current.take().unwrap();
        if new {
            if self.combined(k) {
                for layer in 0..self.weight.len() {
                    self.scores[layer][k] = self.mask_scores(layer, k);
                }
            }
            self.trained.push(k);
        }
    }

    /// Scores and β agree to f32 rounding; the effective weights agree wherever the combined
    /// score is not within rounding of the binarisation threshold.
    fn assert_close(&self, bank: &MaskBank) {
        assert_eq!(bank.n_learned(), self.trained.len());
        for layer in 0..self.weight.len() {
            for k in 0..self.scores[layer].len() {
                for (i, (&got, want)) in bank
                    .scores(layer, k)
                    .unwrap()
                    .iter()
                    .zip(&self.scores[layer][k])
                    .enumerate()
                {
                    assert!(
                        (got as f64 - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "S[{layer}][{k}][{i}]: {got} vs {want}"
                    );
                }
                if self.method != MaskMethod::Ri {
                    for (j, (&got, want)) in bank
                        .beta_row(layer, k)
                        .unwrap()
                        .iter()
                        .zip(&self.beta[layer][k])
                        .enumerate()
                    {
                        assert!(
                            (got as f64 - want).abs() < 1e-4 * (1.0 + want.abs()),
                            "β[{layer}][{k},{j}]: {got} vs {want}"
                        );
                    }
                }
                let eff = &bank.compute_effective_weights(k).unwrap()[layer];
                for (i, s) in self.mask_scores(layer, k).iter().enumerate() {
                    let m = match self.kind {
                        MaskKind::Binary => f64::from(*s >= 0.0),
                        MaskKind::Continuous => s.max(0.0),
                    };
                    let want = self.weight[layer][i] * m;
                    let got = eff.as_slice().unwrap()[i] as f64;
                    if s.abs() > 1e-4 {
                        assert!(
                            (got - want).abs() < 1e-4,
                            "W_eff[{layer}] task {k} [{i}]: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
