//! The 1-bit mask export reproduces the bank's effective weights and forward pass exactly.

mod maskbank_common;

use maskbank_common::*;
use nn::bitpack::{BitMasks, BitpackError};
use nn::maskbank::{MaskKind, MaskMethod};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn bitpacked_masks_equal_float_effective_weights(
        method in prop_oneof![Just(MaskMethod::Ri), Just(MaskMethod::Lc), Just(MaskMethod::Blc)],
        seed in 0u64..1000, n_tasks in 1usize..5, steps in 1usize..4,
    ) {
        let mut bank = bank(method, MaskKind::Binary, seed);
        let mut r = rng(seed);
        for task in 0..n_tasks {
            train_visit(&mut bank, task, steps, &mut r);
        }
        // Learned tasks, plus one unseen task (mask slot 0 under the default policy).
        let tasks: Vec<usize> = (0..=n_tasks).collect();
        let export = BitMasks::export(&bank, &tasks).unwrap();
        let reloaded = BitMasks::from_bytes(&export.to_bytes().unwrap()).unwrap();
        prop_assert_eq!(&reloaded, &export);
        let x = random_tensor(&mut r, &[3, 5]);
        for &task in &tasks {
            let from_bank = bank.compute_effective_weights(task).unwrap();
            let from_bits = reloaded.effective_weights(task).unwrap();
            prop_assert_eq!(bits(&from_bits), bits(&from_bank), "task {}", task);
            prop_assert_eq!(linear_forward(&x, &from_bits[0]), linear_forward(&x, &from_bank[0]));
            prop_assert_eq!(reloaded.masks(task).unwrap(), bank.masks(task));
        }
        let memory = bank.memory_per_task();
        prop_assert_eq!(export.bytes_per_task(), memory.bitpacked_bytes);
    }
}

#[test]
fn thirty_two_times_smaller_than_float_scores() {
    let shapes = vec![
        vec![200, 152],
        vec![200, 200],
        vec![200, 200],
        vec![3, 200],
        vec![1, 200],
    ];
    let bank =
        nn::maskbank::MaskBank::new(config(MaskMethod::Lc, MaskKind::Binary, 86), &shapes).unwrap();
    let export = BitMasks::export(&bank, &[0]).unwrap();
    assert_eq!(
        export.bytes_per_task() * 32,
        bank.memory_per_task().score_bytes
    );
}

#[test]
fn continuous_masks_unknown_tasks_and_dirty_padding_are_rejected() {
    let bank = bank(MaskMethod::Lc, MaskKind::Continuous, 1);
    assert!(matches!(
        BitMasks::export(&bank, &[0]),
        Err(BitpackError::NotBinary {
            kind: MaskKind::Continuous
        })
    ));

    let bank = bank_binary();
    let export = BitMasks::export(&bank, &[0]).unwrap();
    let err = export.effective_weights(3).unwrap_err();
    assert!(err.to_string().contains("task 3 was not exported"), "{err}");

    // Layer 0 has 30 weights: 4 bytes, of which the last uses 6 bits.
    let bytes = export.to_bytes().unwrap();
    let (_, info) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let offset =
        8 + bytes.len() - 8 - info.data_len() + info.info("mask.0.0").unwrap().data_offsets.1 - 1;
    let mut dirty = bytes.clone();
    dirty[offset] |= 0b1000_0000;
    let err = BitMasks::from_bytes(&dirty).unwrap_err();
    assert!(
        err.to_string().contains("mask.0.0") && err.to_string().contains("low 6 bits"),
        "{err}"
    );

    let path =
        std::env::temp_dir().join(format!("maskrl_{}_bitmask.safetensors", std::process::id()));
    export.save(&path).unwrap();
    assert_eq!(BitMasks::load(&path).unwrap(), export);
    std::fs::remove_file(&path).unwrap();
}

fn bank_binary() -> nn::maskbank::MaskBank {
    bank(MaskMethod::Ri, MaskKind::Binary, 2)
}
