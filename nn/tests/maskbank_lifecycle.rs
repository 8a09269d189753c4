//! Task bookkeeping of the mask bank: β initialisation, unseen-task policies, errors, memory.

mod maskbank_common;

use maskbank_common::*;
use nn::maskbank::{
    MaskBank, MaskBankConfig, MaskBankError, MaskKind, MaskMethod, UnseenTaskPolicy,
};

#[test]
fn beta_rows_are_initialised_as_the_original_writes_them() {
    let mut r = rng(0);
    let mut lc = bank(MaskMethod::Lc, MaskKind::Binary, 1);
    let mut blc = bank(MaskMethod::Blc, MaskKind::Binary, 1);
    for k in 0..4 {
        lc.start_task(k).unwrap();
        blc.start_task(k).unwrap();
        if k > 0 {
            assert_eq!(
                lc.beta_row(0, k).unwrap(),
                vec![(1.0 / (k + 1) as f64) as f32; k + 1].as_slice()
            );
            let b = blc.combination_weights(2, k).unwrap().unwrap();
            for (j, bj) in b.iter().enumerate() {
                let want = if j == k { 0.5 } else { 0.5 / k as f32 };
                assert!(
                    (bj - want).abs() < 1e-6,
                    "BLC k={k} b[{j}] = {bj}, want {want}"
                );
            }
            let uniform = lc.combination_weights(1, k).unwrap().unwrap();
            assert!(
                uniform
                    .iter()
                    .all(|&b| (b - 1.0 / (k + 1) as f32).abs() < 1e-7)
            );
        } else {
            assert_eq!(lc.beta_row(0, 0).unwrap(), &[0.0]);
            assert!(lc.combination_weights(0, 0).unwrap().is_none());
        }
        for bank in [&mut lc, &mut blc] {
            let grads = bank.backward(k, &random_grads(bank, &mut r)).unwrap();
            sgd_step(bank, &grads, 0.1);
            bank.task_train_end().unwrap();
        }
    }
}

#[test]
fn procgen_blc_without_beta_init_keeps_zero_rows() {
    let mut config = config(MaskMethod::Blc, MaskKind::Binary, 2);
    config.init_beta_on_new_task = false;
    let mut bank = MaskBank::new(config, &small_shapes()).unwrap();
    bank.start_task(0).unwrap();
    bank.task_train_end().unwrap();
    bank.start_task(1).unwrap();
    assert_eq!(bank.beta_row(0, 1).unwrap(), &[0.0, 0.0]);
    assert_eq!(
        bank.combination_weights(0, 1).unwrap().unwrap(),
        vec![0.5, 0.5]
    );
}

#[test]
fn unseen_tasks_use_slot_zero_or_their_own_slot() {
    let mut r = rng(3);
    let mut zero = bank(MaskMethod::Lc, MaskKind::Binary, 5);
    let mut own_config = config(MaskMethod::Lc, MaskKind::Binary, 5);
    own_config.unseen_task_policy = UnseenTaskPolicy::OwnSlot;
    let mut own = MaskBank::new(own_config, &small_shapes()).unwrap();
    train_visit(&mut zero, 0, 2, &mut r);
    let mut r = rng(3);
    train_visit(&mut own, 0, 2, &mut r);

    assert_eq!(zero.eval_slot(3), 0);
    assert_eq!(
        bits(&zero.compute_effective_weights(3).unwrap()),
        bits(&zero.compute_effective_weights(0).unwrap())
    );

    // Own slot 3, never allocated: the combination of slots 0..=3 with a zero β row, i.e.
    // exactly what a bank allocated up front computes.
    assert_eq!(own.eval_slot(3), 3);
    assert_eq!(own.n_slots(), 1);
    let mut allocated = own.clone();
    allocated.ensure_task(3).unwrap();
    assert_eq!(
        bits(&own.compute_effective_weights(3).unwrap()),
        bits(&allocated.compute_effective_weights(3).unwrap())
    );
    let b = own.combination_weights(0, 3).unwrap().unwrap();
    assert_eq!(b, vec![0.25; 4]);
    assert_ne!(
        bits(&own.compute_effective_weights(3).unwrap()),
        bits(&own.compute_effective_weights(0).unwrap())
    );
}

#[test]
fn ri_ignores_beta_and_never_consolidates() {
    let mut r = rng(8);
    let mut bank = bank(MaskMethod::Ri, MaskKind::Binary, 8);
    train_visit(&mut bank, 0, 1, &mut r);
    bank.start_task(1).unwrap();
    let before = bank.scores(0, 1).unwrap().clone();
    assert!(bank.combination_weights(0, 1).unwrap().is_none());
    assert_eq!(bank.beta_floats(), 0);
    bank.task_train_end().unwrap();
    assert_eq!(bank.scores(0, 1).unwrap(), &before);
    assert_eq!(bank.n_learned(), 2);
}

#[test]
fn lifecycle_errors_name_the_problem() {
    let mut bank = bank(MaskMethod::Lc, MaskKind::Binary, 1);
    assert_eq!(bank.task_train_end(), Err(MaskBankError::NotTraining));
    bank.start_task(0).unwrap();
    assert_eq!(
        bank.start_task(1),
        Err(MaskBankError::AlreadyTraining {
            training: 0,
            requested: 1
        })
    );
    bank.task_train_end().unwrap();
    // Slot 2 first, then slot 1: slot 1 would sit below n_learned with random scores.
    bank.start_task(2).unwrap();
    bank.task_train_end().unwrap();
    let err = bank.start_task(1).unwrap_err();
    assert_eq!(
        err,
        MaskBankError::OutOfOrderNewTask {
            task: 1,
            n_learned: 2
        }
    );
    assert!(err.to_string().contains("n_learned = 2"));
    assert!(matches!(
        bank.scores(0, 9),
        Err(MaskBankError::SlotNotAllocated {
            slot: 9,
            n_slots: 3
        })
    ));
    assert!(matches!(
        bank.backbone(7),
        Err(MaskBankError::UnknownLayer {
            layer: 7,
            n_layers: 3
        })
    ));
    let bad = MaskBank::new(
        config(MaskMethod::Ri, MaskKind::Binary, 1),
        &[vec![3, 4], vec![5]],
    )
    .unwrap_err();
    assert!(
        bad.to_string().contains("masked layer 1") && bad.to_string().contains("[5]"),
        "{bad}"
    );
    assert_eq!(
        MaskBank::new(config(MaskMethod::Ri, MaskKind::Binary, 1), &[]).unwrap_err(),
        MaskBankError::NoLayers
    );
}

/// SPEC §1.10: masked weights, float32 bytes and 1-bit bytes per task.
#[test]
fn memory_per_task_matches_spec_table() {
    // (curriculum, layer shapes, masked weights, float32 bytes, 1-bit bytes)
    type Case = (&'static str, Vec<Vec<usize>>, usize, usize, usize);
    let cases: [Case; 3] = [
        (
            "CT8",
            vec![
                vec![200, 152],
                vec![200, 200],
                vec![200, 200],
                vec![3, 200],
                vec![1, 200],
            ],
            111_200,
            444_800,
            13_900,
        ),
        (
            "ProcGen",
            vec![
                vec![32, 3, 8, 8],
                vec![64, 32, 4, 4],
                vec![64, 64, 3, 3],
                vec![512, 1024],
                vec![15, 528],
                vec![1, 528],
            ],
            608_512,
            2_434_048,
            76_064,
        ),
        (
            "CW10",
            vec![
                vec![128, 49],
                vec![128, 128],
                vec![128, 49],
                vec![128, 128],
                vec![4, 128],
                vec![4, 128],
                vec![1, 128],
            ],
            46_464,
            185_856,
            5_808,
        ),
    ];
    for (name, shapes, weights, float_bytes, bit_bytes) in cases {
        let config = MaskBankConfig {
            method: MaskMethod::Lc,
            kind: MaskKind::Binary,
            seed: 0,
            unseen_task_policy: UnseenTaskPolicy::MaskZero,
            init_beta_on_new_task: true,
            combine: Default::default(),
        };
        let bank = MaskBank::new(config, &shapes).unwrap();
        let m = bank.memory_per_task();
        assert_eq!(
            (m.n_masked_weights, m.score_bytes, m.bitpacked_bytes),
            (weights, float_bytes, bit_bytes),
            "{name}"
        );
    }
}
