use ndarray::{Array1, Array2, Array4, ArrayD, Axis, Ix1, Ix2, Ix4, concatenate};
use nn::arch::{NatureCnn, NatureCnnConfig, Network, views};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::reference::{
    LayerPicker, assert_close, check_grad, column, conv, dense, flatten, ident, random,
    random_weights, relu, to_f32, to_f64,
};

/// Reference forward; `layers` in mask order conv1, conv2, conv3, fc, policy, baseline.
fn cnn_ref(
    x: &Array4<f64>,
    reward: &Array1<f64>,
    action: &[usize],
    n_actions: usize,
    layers: &[(ArrayD<f64>, Option<ArrayD<f64>>)],
) -> (Array2<f64>, Array1<f64>) {
    let mut h = x.clone();
    for (l, stride) in [4, 2, 1].into_iter().enumerate() {
        h = conv(&h, &layers[l].0, layers[l].1.as_ref(), stride).mapv(relu);
    }
    let fc = dense(&flatten(&h), &layers[3].0, layers[3].1.as_ref(), relu);
    let b = x.dim().0;
    let r = Array2::from_shape_fn((b, 1), |(i, _)| reward[i].clamp(-1.0, 1.0));
    let a = Array2::from_shape_fn(
        (b, n_actions),
        |(i, j)| if action[i] == j { 1.0 } else { 0.0 },
    );
    let z = concatenate(Axis(1), &[fc.view(), r.view(), a.view()]).unwrap();
    (
        dense(&z, &layers[4].0, layers[4].1.as_ref(), ident),
        column(&dense(&z, &layers[5].0, layers[5].1.as_ref(), ident)),
    )
}

/// 44×44 input: conv outputs 10×10, 4×4, 2×2, so the flatten order matters.
fn small_config() -> NatureCnnConfig {
    NatureCnnConfig {
        in_channels: 3,
        image_size: 44,
        n_actions: 5,
        fc: 16,
    }
}

fn check(
    net: &mut NatureCnn,
    eff: &[ArrayD<f32>],
    params: &[ArrayD<f64>],
    layers: &LayerPicker,
    ids: &[usize],
) {
    let cfg = net.config().clone();
    let b = 3;
    let x = random(&[b, 3, cfg.image_size, cfg.image_size], 0.5, 81)
        .mapv(|v| v + 0.5)
        .into_dimensionality::<Ix4>()
        .unwrap();
    let reward = Array1::from(vec![-3.0, 0.25, 1.5]);
    let action = [0usize, 4, 2];
    let g = random(&[b, cfg.n_actions], 1.0, 82)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let gv = random(&[b], 1.0, 83).into_dimensionality::<Ix1>().unwrap();
    let (logits, value) = cnn_ref(&x, &reward, &action, cfg.n_actions, &layers(params));
    let out = net
        .forward(
            &views(eff),
            x.mapv(|v| v as f32).view(),
            reward.mapv(|v| v as f32).view(),
            &action,
        )
        .unwrap();
    assert_close(
        "logits",
        &out.logits.mapv(f64::from).into_dyn(),
        &logits.into_dyn(),
        1e-4,
    );
    assert_close(
        "value",
        &out.value.mapv(f64::from).into_dyn(),
        &value.into_dyn(),
        1e-4,
    );
    let grads = net
        .backward(
            &views(eff),
            g.mapv(|v| v as f32).view(),
            gv.mapv(|v| v as f32).view(),
        )
        .unwrap()
        .to_vec();
    let loss = |ps: &[ArrayD<f64>]| {
        let (l, v) = cnn_ref(&x, &reward, &action, cfg.n_actions, &layers(ps));
        (&l * &g).sum() + (&v * &gv).sum()
    };
    for &t in ids {
        check_grad("cnn", params, t, &grads[t], 25, &loss);
    }
}

#[test]
fn procgen_masked_shapes() {
    let net = NatureCnn::masked(NatureCnnConfig::procgen()).unwrap();
    assert_eq!(
        net.masked_shapes(),
        vec![
            vec![32, 3, 8, 8],
            vec![64, 32, 4, 4],
            vec![64, 64, 3, 3],
            vec![512, 1024],
            vec![15, 528],
            vec![1, 528]
        ]
    );
    let total: usize = net
        .masked_shapes()
        .iter()
        .map(|s| s.iter().product::<usize>())
        .sum();
    assert_eq!(total, 608_512, "SPEC §1.10 masked weights for ProcGen");
}

#[test]
fn masked_cnn_gradients() {
    let mut net = NatureCnn::masked(small_config()).unwrap();
    let weights = random_weights(&net.masked_shapes(), 90);
    let eff: Vec<ArrayD<f32>> = weights.iter().map(to_f32).collect();
    let layers = |ws: &[ArrayD<f64>]| ws.iter().map(|w| (w.clone(), None)).collect();
    check(
        &mut net,
        &eff,
        &weights,
        &layers,
        &(0..6).collect::<Vec<_>>(),
    );
}

/// 45×45: conv1's kernel no longer tiles the input in strides, so it runs through im2col
/// (the space-to-depth form needs the side to be a multiple of the stride), with the frames
/// kept for the backward pass.
#[test]
fn masked_cnn_gradients_through_im2col() {
    let config = NatureCnnConfig {
        image_size: 45,
        ..small_config()
    };
    let mut net = NatureCnn::masked(config).unwrap();
    let weights = random_weights(&net.masked_shapes(), 91);
    let eff: Vec<ArrayD<f32>> = weights.iter().map(to_f32).collect();
    let layers = |ws: &[ArrayD<f64>]| ws.iter().map(|w| (w.clone(), None)).collect();
    check(&mut net, &eff, &weights, &layers, &[0]);
}

#[test]
fn plain_cnn_gradients_and_u8_input() {
    let mut net = NatureCnn::plain(small_config(), 1, &mut Pcg64::seed_from_u64(2)).unwrap();
    // PyTorch default init: |w| ≤ 1/√fan_in.
    let bound = 1.0 / 192f32.sqrt();
    assert!(
        net.params()[0].iter().all(|v| v.abs() <= bound)
            && net.params()[1].iter().all(|v| v.abs() <= bound)
    );
    let params: Vec<ArrayD<f64>> = net.params().iter().map(to_f64).collect();
    let layers = |ps: &[ArrayD<f64>]| {
        (0..6)
            .map(|l| (ps[2 * l].clone(), Some(ps[2 * l + 1].clone())))
            .collect()
    };
    check(
        &mut net,
        &[],
        &params,
        &layers,
        &(0..12).collect::<Vec<_>>(),
    );

    // u8 frames stored HWC, passed as a permuted NCHW view, are divided by 255.
    let frames_hwc = Array4::from_shape_fn((2, 44, 44, 3), |(b, h, w, c)| {
        ((b * 7 + h * 3 + w * 5 + c * 11) % 256) as u8
    });
    let as_nchw = frames_hwc.view().permuted_axes([0, 3, 1, 2]);
    let reward = Array1::from(vec![0.0f32, 1.0]);
    let logits_u8 = net
        .forward_u8(&[], as_nchw, reward.view(), &[1, 2])
        .unwrap()
        .logits
        .to_owned();
    let f = as_nchw.mapv(|v| f32::from(v) / 255.0);
    let logits_f = net
        .forward(&[], f.view(), reward.view(), &[1, 2])
        .unwrap()
        .logits
        .to_owned();
    assert_eq!(logits_u8, logits_f);
}

#[test]
fn bad_previous_action_is_an_error() {
    let mut net = NatureCnn::plain(small_config(), 1, &mut Pcg64::seed_from_u64(2)).unwrap();
    let x = Array4::<f32>::zeros((1, 3, 44, 44));
    let r = Array1::<f32>::zeros(1);
    assert!(net.forward(&[], x.view(), r.view(), &[5]).is_err());
    assert!(net.forward(&[], x.view(), r.view(), &[]).is_err());
    assert!(
        net.forward(
            &[],
            Array4::<f32>::zeros((1, 3, 40, 44)).view(),
            r.view(),
            &[0]
        )
        .is_err()
    );
}

#[test]
fn inference_only_forward_matches_the_training_forward() {
    // The ProcGen size, so that conv1 runs in blocks of a few images with a short last block.
    let config = NatureCnnConfig::procgen();
    let mut net = NatureCnn::plain(config.clone(), 1, &mut Pcg64::seed_from_u64(3)).unwrap();
    net.set_threads(nn::Threads::single());
    let b = 7;
    let side = config.image_size;
    let x = random(&[b, side, side, 3], 0.5, 91)
        .mapv(|v| (v + 0.5) as f32)
        .into_dimensionality::<Ix4>()
        .unwrap();
    let x = x.view().permuted_axes([0, 3, 1, 2]);
    let reward = Array1::from_elem(b, 0.5f32);
    let actions: Vec<usize> = (0..b).map(|i| i % config.n_actions).collect();
    let run = |net: &mut NatureCnn| {
        let out = net.forward(&[], x, reward.view(), &actions).unwrap();
        (out.logits.to_owned(), out.value.to_owned())
    };
    let trained = run(&mut net);
    net.set_inference_only(true);
    let inferred = run(&mut net);
    assert_close(
        "logits",
        &to_f64(&inferred.0.into_dyn()),
        &to_f64(&trained.0.into_dyn()),
        1e-6,
    );
    assert_close(
        "value",
        &to_f64(&inferred.1.into_dyn()),
        &to_f64(&trained.1.into_dyn()),
        1e-6,
    );
    let d_logits = Array2::<f32>::zeros((b, config.n_actions));
    let d_value = Array1::<f32>::zeros(b);
    let err = net
        .backward(&[], d_logits.view(), d_value.view())
        .unwrap_err();
    assert!(err.to_string().contains("inference-only"), "{err}");
    net.set_inference_only(false);
    run(&mut net);
    net.backward(&[], d_logits.view(), d_value.view()).unwrap();
}

#[test]
fn product_flops_follow_the_im2col_products() {
    // 3×64×64 → conv1 32@8×8/4 → 15×15 → conv2 64@4×4/2 → 6×6 → conv3 64@3×3/1 → 4×4
    // → fc 1024→512 → heads on 512 + 1 + 15 = 528 inputs (15 logits, 1 value).
    let flops = NatureCnnConfig::procgen().product_flops(640).unwrap();
    let conv1: usize = 2 * 225 * (3 * 64) * 32;
    let per_frame = conv1
        + 2 * 36 * (32 * 16) * 64
        + 2 * 16 * (64 * 9) * 64
        + 2 * 1024 * 512
        + 2 * 528 * 15
        + 2 * 528;
    assert_eq!(per_frame, 7_369_216);
    assert_eq!(flops.forward, (640 * per_frame) as f64);
    assert_eq!(flops.backward, (640 * (2 * per_frame - conv1)) as f64);
}

#[test]
fn pinned_weights_give_the_same_bits_for_every_weight_set() {
    // Masked form, two weight sets used in turns (an evaluator snapshot's tasks), with and
    // without pinning: the kept patch-order copies must belong to the set they came from.
    let config = small_config();
    let mut plain = NatureCnn::masked(config.clone()).unwrap();
    plain.set_threads(nn::Threads::single());
    plain.set_inference_only(true);
    let mut pinned = plain.clone();
    pinned.set_pinned_weights(true);
    let shapes = plain.masked_shapes();
    let sets: Vec<Vec<ArrayD<f32>>> = (0..2)
        .map(|s| {
            random_weights(&shapes, 50 + 10 * s)
                .iter()
                .map(to_f32)
                .collect()
        })
        .collect();
    let b = 3;
    let side = config.image_size;
    let reward = Array1::from_elem(b, 0.25f32);
    let actions: Vec<usize> = (0..b).map(|i| i % config.n_actions).collect();
    for (round, set) in [0, 1, 0, 1, 1, 0].into_iter().enumerate() {
        let x = random(&[b, config.in_channels, side, side], 1.0, 70 + round as u64)
            .mapv(|v| v as f32)
            .into_dimensionality::<Ix4>()
            .unwrap();
        let run = |net: &mut NatureCnn| {
            let out = net
                .forward(&views(&sets[set]), x.view(), reward.view(), &actions)
                .unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (
                bits(out.logits.to_owned().as_slice().unwrap()),
                bits(out.value.to_owned().as_slice().unwrap()),
            )
        };
        assert_eq!(
            run(&mut pinned),
            run(&mut plain),
            "round {round}, set {set}"
        );
    }
}
