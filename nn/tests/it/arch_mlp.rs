use ndarray::{Array1, Array2, ArrayD, Ix1, Ix2};
use nn::arch::{MlpActorCritic, MlpConfig, Network, views};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::reference::{
    assert_close, check_grad, column, dense, ident, random, random_weights, relu, to_f32, to_f64,
};

/// Reference forward of the MLP: `layers` = [(W, b)] body then actor, critic.
fn mlp_ref(
    x: &Array2<f64>,
    layers: &[(ArrayD<f64>, Option<ArrayD<f64>>)],
) -> (Array2<f64>, Array1<f64>) {
    let n_body = layers.len() - 2;
    let mut h = x.clone();
    for (w, b) in &layers[..n_body] {
        h = dense(&h, w, b.as_ref(), relu);
    }
    let logits = dense(&h, &layers[n_body].0, layers[n_body].1.as_ref(), ident);
    let value = column(&dense(
        &h,
        &layers[n_body + 1].0,
        layers[n_body + 1].1.as_ref(),
        ident,
    ));
    (logits, value)
}

/// Σ G ⊙ logits + Σ g ⊙ value, so that dL/dlogits = G and dL/dvalue = g.
fn linear_loss(
    logits: &Array2<f64>,
    value: &Array1<f64>,
    g_logits: &Array2<f64>,
    g_value: &Array1<f64>,
) -> f64 {
    (logits * g_logits).sum() + (value * g_value).sum()
}

fn upstream(batch: usize, n_actions: usize) -> (Array2<f64>, Array1<f64>) {
    let g = random(&[batch, n_actions], 1.0, 71)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let gv = random(&[batch], 1.0, 72)
        .into_dimensionality::<Ix1>()
        .unwrap();
    (g, gv)
}

fn check_masked(config: MlpConfig, batch: usize, n_probe: usize) {
    let mut net = MlpActorCritic::masked(config.clone()).unwrap();
    assert_eq!(net.masked_shapes(), config.masked_shapes());
    let weights = random_weights(&net.masked_shapes(), 40);
    let eff: Vec<ArrayD<f32>> = weights.iter().map(to_f32).collect();
    let x = random(&[batch, config.input_dim], 1.0, 41)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let (g, gv) = upstream(batch, config.n_actions);

    let out = net
        .forward(&views(&eff), x.mapv(|v| v as f32).view())
        .unwrap();
    let layers: Vec<_> = weights.iter().map(|w| (w.clone(), None)).collect();
    let (logits, value) = mlp_ref(&x, &layers);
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
            &views(&eff),
            g.mapv(|v| v as f32).view(),
            gv.mapv(|v| v as f32).view(),
        )
        .unwrap()
        .to_vec();
    assert_eq!(grads.len(), weights.len());
    let loss = |ws: &[ArrayD<f64>]| {
        let layers: Vec<_> = ws.iter().map(|w| (w.clone(), None)).collect();
        let (l, v) = mlp_ref(&x, &layers);
        linear_loss(&l, &v, &g, &gv)
    };
    for t in 0..weights.len() {
        check_grad("masked mlp dW", &weights, t, &grads[t], n_probe, &loss);
    }
}

#[test]
fn masked_small_mlp_full_gradient() {
    check_masked(
        MlpConfig {
            input_dim: 6,
            hidden: vec![5, 4, 3],
            n_actions: 3,
        },
        4,
        usize::MAX,
    );
}

#[test]
fn masked_ct8_mlp_sampled_gradient() {
    let config = MlpConfig::ctgraph_minigrid(152);
    assert_eq!(
        config.masked_shapes(),
        vec![
            vec![200, 152],
            vec![200, 200],
            vec![200, 200],
            vec![3, 200],
            vec![1, 200]
        ]
    );
    check_masked(config, 8, 40);
}

#[test]
fn plain_multi_head_uses_the_selected_head_only() {
    let config = MlpConfig {
        input_dim: 7,
        hidden: vec![6, 5],
        n_actions: 3,
    };
    let mut net = MlpActorCritic::plain(config.clone(), 3, &mut Pcg64::seed_from_u64(5)).unwrap();
    assert!(net.masked_shapes().is_empty());
    assert_eq!(
        net.param_names()[..4],
        ["l1.weight", "l1.bias", "l2.weight", "l2.bias"]
    );
    assert_eq!(
        net.param_names()[4..8],
        [
            "actor.0.weight",
            "actor.0.bias",
            "critic.0.weight",
            "critic.0.bias"
        ]
    );
    assert_eq!(net.params().len(), 4 + 3 * 4);
    // layer_init: zero biases, heads ×1e-3 (orthogonal rows have norm 1e-3).
    for (name, p) in net.param_names().iter().zip(net.params()) {
        if name.ends_with("bias") {
            assert!(p.iter().all(|&v| v == 0.0), "{name}");
        } else if name.starts_with("actor") {
            let row_norm: f32 = p
                .index_axis(ndarray::Axis(0), 0)
                .iter()
                .map(|v| v * v)
                .sum::<f32>()
                .sqrt();
            assert!((row_norm - 1e-3).abs() < 1e-6, "{name}: {row_norm}");
        }
    }
    // Give the biases non-zero values so their gradients are exercised.
    for (i, p) in net.params_mut().iter_mut().enumerate() {
        *p = to_f32(&random(p.shape(), 0.5, 200 + i as u64));
    }
    net.select_head(1).unwrap();
    assert_eq!(net.head(), 1);
    assert!(net.select_head(3).is_err());

    let params: Vec<ArrayD<f64>> = net.params().iter().map(to_f64).collect();
    let x = random(&[5, 7], 1.0, 43)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let (g, gv) = upstream(5, 3);
    let head = net.head_params(1).start;
    let pick = |ps: &[ArrayD<f64>]| -> Vec<(ArrayD<f64>, Option<ArrayD<f64>>)> {
        let idx = [0, 2, head, head + 2];
        idx.iter()
            .map(|&i| (ps[i].clone(), Some(ps[i + 1].clone())))
            .collect()
    };
    let (logits, value) = mlp_ref(&x, &pick(&params));
    let out = net.forward(&[], x.mapv(|v| v as f32).view()).unwrap();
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
            &[],
            g.mapv(|v| v as f32).view(),
            gv.mapv(|v| v as f32).view(),
        )
        .unwrap()
        .to_vec();
    let active = net.active_params();
    assert_eq!(active, vec![0, 1, 2, 3, 8, 9, 10, 11]);
    for t in 0..params.len() {
        if active.contains(&t) {
            let loss = |ps: &[ArrayD<f64>]| {
                let (l, v) = mlp_ref(&x, &pick(ps));
                linear_loss(&l, &v, &g, &gv)
            };
            check_grad("plain mlp", &params, t, &grads[t], usize::MAX, &loss);
        } else {
            assert!(
                grads[t].iter().all(|&v| v == 0.0),
                "inactive head tensor {t} has a gradient"
            );
        }
    }
}

#[test]
fn wrong_inputs_are_errors() {
    let config = MlpConfig {
        input_dim: 4,
        hidden: vec![3],
        n_actions: 2,
    };
    let mut masked = MlpActorCritic::masked(config.clone()).unwrap();
    let eff: Vec<ArrayD<f32>> = config
        .masked_shapes()
        .iter()
        .map(|s| ArrayD::zeros(s.clone()))
        .collect();
    let x = Array2::<f32>::zeros((2, 4));
    assert!(
        masked.forward(&views(&eff[..2]), x.view()).is_err(),
        "too few effective weights"
    );
    let mut bad = eff.clone();
    bad[0] = ArrayD::zeros(vec![4, 3]);
    let err = masked.forward(&views(&bad), x.view()).unwrap_err();
    assert!(err.to_string().contains("l1"), "{err}");
    assert!(
        masked
            .forward(&views(&eff), Array2::<f32>::zeros((2, 5)).view())
            .is_err()
    );
    let mut plain = MlpActorCritic::plain(config.clone(), 1, &mut Pcg64::seed_from_u64(1)).unwrap();
    assert!(
        plain.forward(&views(&eff), x.view()).is_err(),
        "plain nets take no effective weights"
    );
    assert!(
        MlpActorCritic::masked(MlpConfig {
            hidden: vec![],
            ..config
        })
        .is_err()
    );
}

#[test]
fn product_flops_count_every_product_once() {
    // CT8 at batch 8: L1 152→200, L2 and L3 200→200, actor 200→3, critic 200→1.
    let flops = MlpConfig::ctgraph_minigrid(152).product_flops(8);
    let per_layer: [usize; 5] = [152 * 200, 200 * 200, 200 * 200, 200 * 3, 200];
    let forward: usize = per_layer.iter().map(|mk| 2 * 8 * mk).sum();
    assert_eq!(flops.forward, 1_779_200.0);
    assert_eq!(flops.forward, forward as f64);
    // dW for every layer, dx for all but L1 (its input is the data).
    assert_eq!(
        flops.backward,
        2.0 * flops.forward - (2 * 8 * 152 * 200) as f64
    );
    assert_eq!(flops.train_step(), flops.forward + flops.backward);
    assert_eq!(
        MlpConfig::ctgraph_minigrid(152).product_flops(64).forward,
        8.0 * flops.forward
    );
}
