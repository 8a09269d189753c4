//! The task lifecycle: construction, growth, `start_task`, `task_train_end` (consolidation,
//! SPEC §1.7), revisits (§1.8) and the unseen-task policy (§1.9).

use super::{
    Combine, LayerBank, MaskBank, MaskBankConfig, MaskBankError, MaskMethod, TrainingVisit,
    UnseenTaskPolicy, beta_len, beta_row_offset,
};
use ndarray::ArrayD;

use super::combine;
use crate::backbone;

impl MaskBank {
    /// A bank for masked layers with the given weight shapes (`[out, in]` for linear,
    /// `[out, in, kh, kw]` for conv), holding no task slot yet. The backbone is drawn here.
    pub fn new(config: MaskBankConfig, layer_shapes: &[Vec<usize>]) -> Result<Self, MaskBankError> {
        if layer_shapes.is_empty() {
            return Err(MaskBankError::NoLayers);
        }
        check_combine(config.combine)?;
        let layers = layer_shapes
            .iter()
            .enumerate()
            .map(|(layer, shape)| {
                let weight = backbone::backbone_weight(config.seed, layer, shape)
                    .map_err(|source| MaskBankError::Shape { layer, source })?;
                Ok(LayerBank {
                    weight,
                    scores: Vec::new(),
                    beta: Vec::new(),
                })
            })
            .collect::<Result<Vec<_>, MaskBankError>>()?;
        Ok(Self {
            config,
            layers,
            n_slots: 0,
            seen_tasks: Vec::new(),
            trained_tasks: Vec::new(),
            current: None,
            templates: Vec::new(),
            cache: Default::default(),
        })
    }

    /// A bank over tensors made elsewhere — the original's `state_dict` (`weight`,
    /// `scores.{k}` of each `MultitaskMaskLinear`), a golden vector — in place of the seeded
    /// backbone and initial scores: `backbone[ℓ]` must be signed-constant (±c_ℓ, SPEC §1.2)
    /// and `scores[ℓ]` holds one tensor of that shape per slot, the same count in every
    /// layer. β starts at zero and no task has been seen, as in a freshly built network.
    pub fn from_tensors(
        config: MaskBankConfig,
        backbone: Vec<ArrayD<f32>>,
        scores: Vec<Vec<ArrayD<f32>>>,
    ) -> Result<Self, MaskBankError> {
        if backbone.is_empty() {
            return Err(MaskBankError::NoLayers);
        }
        check_combine(config.combine)?;
        if scores.len() != backbone.len() {
            return Err(MaskBankError::LayerCount {
                expected: backbone.len(),
                found: scores.len(),
            });
        }
        let n_slots = scores[0].len();
        let mut layers = Vec::with_capacity(backbone.len());
        for (layer, (weight, slots)) in backbone.into_iter().zip(scores).enumerate() {
            let fan = backbone::fan_in(weight.shape())
                .map_err(|source| MaskBankError::Shape { layer, source })?;
            let c = backbone::signed_constant(fan);
            if let Some((index, &value)) = weight
                .iter()
                .enumerate()
                .find(|&(_, &w)| w != c && w != -c && w != 0.0)
            {
                return Err(MaskBankError::NotSignedConstant {
                    layer,
                    index,
                    value,
                    c,
                });
            }
            if slots.len() != n_slots {
                return Err(MaskBankError::SlotCount {
                    layer,
                    expected: n_slots,
                    found: slots.len(),
                });
            }
            if let Some(s) = slots.iter().find(|s| s.shape() != weight.shape()) {
                return Err(MaskBankError::TensorShape {
                    layer,
                    expected: weight.shape().to_vec(),
                    found: s.shape().to_vec(),
                });
            }
            layers.push(LayerBank {
                weight: weight.as_standard_layout().into_owned(),
                scores: slots
                    .into_iter()
                    .map(|s| s.as_standard_layout().into_owned())
                    .collect(),
                beta: vec![0.0; beta_len(n_slots)],
            });
        }
        Ok(Self {
            config,
            layers,
            n_slots,
            seen_tasks: Vec::new(),
            trained_tasks: Vec::new(),
            current: None,
            templates: Vec::new(),
            cache: Default::default(),
        })
    }

    /// Allocates slots 0..=task (initial random scores, zero β rows) if not yet there.
    /// All lower slots are allocated too, because a combination reads them.
    pub fn ensure_task(&mut self, task: usize) -> Result<(), MaskBankError> {
        while self.n_slots <= task {
            let slot = self.n_slots;
            for (layer, bank) in self.layers.iter_mut().enumerate() {
                let scores =
                    backbone::initial_scores(self.config.seed, layer, slot, bank.weight.shape())
                        .map_err(|source| MaskBankError::Shape { layer, source })?;
                bank.scores.push(scores);
                bank.beta.resize(beta_len(slot + 1), 0.0);
            }
            self.n_slots += 1;
        }
        Ok(())
    }

    /// Starts a training visit of `task` (`task_train_start` / `set_task(k, new_task)`).
    ///
    /// On a first visit with `init_beta_on_new_task` and k > 0, β row k of every layer is
    /// initialised (SPEC §1.6): LC `1/(k+1)` everywhere; BLC `ln(0.5/k)` for the old slots and
    /// `ln 0.5` for slot k, computed as the original (`0.5/(kk−1)` in f64, stored as f32, then
    /// the log in f32). On a revisit nothing is written (SPEC §1.8).
    pub fn start_task(&mut self, task: usize) -> Result<(), MaskBankError> {
        if let Some(visit) = self.current {
            return Err(MaskBankError::AlreadyTraining {
                training: visit.task,
                requested: task,
            });
        }
        let first_visit = !self.trained_tasks.contains(&task);
        let combines = self.config.method != MaskMethod::Ri;
        if first_visit && combines && task < self.n_learned() {
            return Err(MaskBankError::OutOfOrderNewTask {
                task,
                n_learned: self.n_learned(),
            });
        }
        self.ensure_task(task)?;
        if first_visit && combines && self.config.init_beta_on_new_task && task > 0 {
            let n_groups = self.slot_groups(task).len();
            let row = initial_beta_row(self.config.method, self.config.combine, task, n_groups);
            for bank in &mut self.layers {
                let offset = beta_row_offset(task);
                bank.beta[offset..=offset + task].copy_from_slice(&row);
            }
        }
        if let Err(pos) = self.seen_tasks.binary_search(&task) {
            self.seen_tasks.insert(pos, task);
        }
        self.current = Some(TrainingVisit { task, first_visit });
        self.cache.clear();
        Ok(())
    }

    /// Ends the current training visit (`task_train_end`, SPEC §1.7). On a first visit:
    /// consolidate (LC/BLC, k > 0: overwrite S_k with the real-valued combination S~ under
    /// the final β row), then `n_learned` ← the number of distinct tasks trained. On a
    /// revisit nothing changes (the original only refreshes its unused mask cache).
    pub fn task_train_end(&mut self) -> Result<(), MaskBankError> {
        let visit = self.current.take().ok_or(MaskBankError::NotTraining)?;
        if !visit.first_visit {
            return Ok(());
        }
        if self.is_combined(visit.task) {
            for layer in 0..self.layers.len() {
                let combined = self.combined_scores_flat(layer, visit.task).into_owned();
                let scores = &mut self.layers[layer].scores[visit.task];
                scores
                    .as_slice_mut()
                    .expect("scores are kept in standard layout")
                    .copy_from_slice(&combined);
            }
        }
        if let Combine::Templates { max } = self.config.combine
            && self.config.method != MaskMethod::Ri
        {
            match self.templates.len() < max {
                true => self.templates.push(vec![visit.task]),
                false => {
                    let t = self.nearest_template(visit.task);
                    self.templates[t].push(visit.task);
                }
            }
        }
        self.trained_tasks.push(visit.task);
        self.cache.clear();
        Ok(())
    }

    /// The template whose average mask is nearest (L2 over all layers; the first on a tie)
    /// to the mask of slot k's scores; there is at least one.
    fn nearest_template(&self, slot: usize) -> usize {
        let kind = self.config.kind;
        let distance = |members: &[usize]| -> f64 {
            let mut total = 0.0;
            for bank in &self.layers {
                let own = bank.scores[slot].as_slice().expect("standard layout");
                let slots: Vec<&[f32]> = members
                    .iter()
                    .map(|&j| bank.scores[j].as_slice().expect("standard layout"))
                    .collect();
                let b = vec![1.0 / members.len() as f32; members.len()];
                let mean = combine::combine(&b, &slots);
                total += own
                    .iter()
                    .zip(&mean)
                    .map(|(&s, &t)| {
                        let d = combine::mask_value(kind, s) - combine::mask_value(kind, t);
                        f64::from(d) * f64::from(d)
                    })
                    .sum::<f64>();
            }
            total
        };
        let distances: Vec<f64> = self.templates.iter().map(|t| distance(t)).collect();
        (0..distances.len())
            .min_by(|&a, &b| distances[a].total_cmp(&distances[b]))
            .expect("max ≥ 1 templates exist once max are")
    }

    /// The clusters of learned tasks under [`Combine::Templates`], each in the order its
    /// members were consolidated (empty under the other combinations and MASK RI).
    pub fn templates(&self) -> &[Vec<usize>] {
        &self.templates
    }

    /// The slot whose mask a forward pass for `task` uses: the task's own slot once it has
    /// been started, otherwise as the [`UnseenTaskPolicy`] says.
    pub fn eval_slot(&self, task: usize) -> usize {
        if self.seen_tasks.binary_search(&task).is_ok() {
            return task;
        }
        match self.config.unseen_task_policy {
            UnseenTaskPolicy::MaskZero => 0,
            UnseenTaskPolicy::OwnSlot => task,
        }
    }

    /// Whether slot k's mask is the §1.6 combination: LC/BLC, k > 0 and k not learned
    /// (`k >= n_learned`, the original's test).
    pub fn is_combined(&self, slot: usize) -> bool {
        self.config.method != MaskMethod::Ri && slot > 0 && slot >= self.n_learned()
    }

    /// The combination weights `b = softmax(β_ℓ[k, 0..=k])` of layer `layer` for slot k, or
    /// `None` when the slot is not combined. An unallocated row reads as zeros (uniform), as
    /// the original's pre-allocated zero matrix does.
    pub fn combination_weights(
        &self,
        layer: usize,
        slot: usize,
    ) -> Result<Option<Vec<f32>>, MaskBankError> {
        self.check_layer(layer)?;
        Ok(self
            .is_combined(slot)
            .then(|| self.weights_of_slots(layer, slot)))
    }

    pub fn config(&self) -> &MaskBankConfig {
        &self.config
    }

    /// Number of masked layers.
    pub fn n_layers(&self) -> usize {
        self.layers.len()
    }

    /// Weight shape of each masked layer.
    pub fn layer_shapes(&self) -> Vec<Vec<usize>> {
        self.layers
            .iter()
            .map(|l| l.weight.shape().to_vec())
            .collect()
    }

    /// Number of allocated task slots (0..n_slots).
    pub fn n_slots(&self) -> usize {
        self.n_slots
    }

    /// `n_learned`: the number of distinct tasks whose first visit has ended.
    pub fn n_learned(&self) -> usize {
        self.trained_tasks.len()
    }

    /// Tasks whose first visit has ended, in the order they ended.
    pub fn trained_tasks(&self) -> &[usize] {
        &self.trained_tasks
    }

    /// Tasks ever started, sorted.
    pub fn seen_tasks(&self) -> &[usize] {
        &self.seen_tasks
    }

    /// The visit in progress, if any.
    pub fn current_visit(&self) -> Option<TrainingVisit> {
        self.current
    }

    /// Rebuilds a bank from stored parts (snapshots), checking every invariant.
    pub(crate) fn from_parts(
        config: MaskBankConfig,
        layers: Vec<LayerBank>,
        n_slots: usize,
        seen_tasks: Vec<usize>,
        trained_tasks: Vec<usize>,
        current: Option<TrainingVisit>,
        templates: Vec<Vec<usize>>,
    ) -> Result<Self, String> {
        check_combine(config.combine).map_err(|e| e.to_string())?;
        if layers.is_empty() {
            return Err("a mask bank needs at least one masked layer".into());
        }
        for (layer, bank) in layers.iter().enumerate() {
            if bank.scores.len() != n_slots {
                return Err(format!(
                    "layer {layer} has {} score tensors, expected n_slots = {n_slots}",
                    bank.scores.len()
                ));
            }
            if let Some(s) = bank
                .scores
                .iter()
                .find(|s| s.shape() != bank.weight.shape())
            {
                return Err(format!(
                    "layer {layer}: scores of shape {:?} for a weight of shape {:?}",
                    s.shape(),
                    bank.weight.shape()
                ));
            }
            if bank.beta.len() != beta_len(n_slots) {
                return Err(format!(
                    "layer {layer}: β has {} entries, expected {}",
                    bank.beta.len(),
                    beta_len(n_slots)
                ));
            }
        }
        let all_tasks = seen_tasks
            .iter()
            .chain(&trained_tasks)
            .chain(current.iter().map(|v| &v.task));
        if let Some(task) = all_tasks.copied().find(|&t| t >= n_slots) {
            return Err(format!(
                "task {task} is recorded but only slots 0..{n_slots} are stored"
            ));
        }
        if !seen_tasks.windows(2).all(|w| w[0] < w[1]) {
            return Err(format!(
                "seen tasks {seen_tasks:?} are not sorted and distinct"
            ));
        }
        check_templates(&config, &templates, &trained_tasks)?;
        Ok(Self {
            config,
            layers,
            n_slots,
            seen_tasks,
            trained_tasks,
            current,
            templates,
            cache: Default::default(),
        })
    }

    pub(crate) fn layer_banks(&self) -> &[LayerBank] {
        &self.layers
    }

    pub(crate) fn check_layer(&self, layer: usize) -> Result<(), MaskBankError> {
        if layer < self.layers.len() {
            Ok(())
        } else {
            Err(MaskBankError::UnknownLayer {
                layer,
                n_layers: self.layers.len(),
            })
        }
    }

    pub(crate) fn check_slot(&self, slot: usize) -> Result<(), MaskBankError> {
        if slot < self.n_slots {
            Ok(())
        } else {
            Err(MaskBankError::SlotNotAllocated {
                slot,
                n_slots: self.n_slots,
            })
        }
    }
}

fn check_combine(combine: Combine) -> Result<(), MaskBankError> {
    match combine {
        Combine::Templates { max: 0 } => Err(MaskBankError::NoTemplates),
        _ => Ok(()),
    }
}

/// Under templates: a partition of the learned tasks into at most `max` clusters, each in
/// consolidation order; otherwise none.
fn check_templates(
    config: &MaskBankConfig,
    templates: &[Vec<usize>],
    trained: &[usize],
) -> Result<(), String> {
    let Combine::Templates { max } = config.combine else {
        return match templates.is_empty() {
            true => Ok(()),
            false => Err(format!(
                "templates {templates:?} are stored but the combination is {}",
                config.combine.name()
            )),
        };
    };
    if config.method == MaskMethod::Ri {
        return match templates.is_empty() {
            true => Ok(()),
            false => Err(format!("templates {templates:?} are stored for MASK RI")),
        };
    }
    let mut members: Vec<usize> = templates.iter().flatten().copied().collect();
    members.sort_unstable();
    let mut learned = trained.to_vec();
    learned.sort_unstable();
    if templates.len() > max
        || members != learned
        || templates.iter().any(|t| t.is_empty() || !t.is_sorted())
    {
        return Err(format!(
            "templates {templates:?} are not a partition of the learned tasks {trained:?} into at most {max} clusters in consolidation order"
        ));
    }
    Ok(())
}

/// β row k (k > 0) at a task's first visit, as mask-lrl writes it (SPEC §1.6). Under the
/// running average (appendix G1) LC and BLC both start at 0.5 for the average and 0.5 for the
/// task's own scores (equal logits; BLC's rule for one old "mask"). Under templates BLC's
/// rule is over the `n_groups` clusters: `ln(0.5 / n_groups)` each, `ln 0.5` its own.
fn initial_beta_row(method: MaskMethod, combine: Combine, k: usize, n_groups: usize) -> Vec<f32> {
    if combine == Combine::RunningAverage && method != MaskMethod::Ri {
        return vec![0.0; k + 1];
    }
    let n_old = match combine {
        Combine::Templates { .. } => n_groups,
        _ => k,
    };
    match method {
        MaskMethod::Ri => vec![0.0; k + 1],
        // main: `betas.data[task, 0:k] = 1. / k` with k = task + 1.
        MaskMethod::Lc => vec![(1.0 / (k + 1) as f64) as f32; k + 1],
        // maskblc: 0.5 for the new slot, 0.5/(kk−1) for the old ones, then log.
        MaskMethod::Blc => {
            let old = (0.5 / n_old as f64) as f32;
            let mut row = vec![old; k + 1];
            row[k] = 0.5;
            row.into_iter().map(f32::ln).collect()
        }
    }
}
