use ndarray::{Array1, Array2, ArrayD, Ix1, Ix2};
use nn::arch::{CwConfig, GaussianActorCritic, Network, views};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::reference::{
    LayerPicker, assert_close, check_grad, column, dense, ident, random, random_weights, to_f32,
    to_f64,
};

struct Out {
    mean: Array2<f64>,
    log_std: Array2<f64>,
    value: Array1<f64>,
}

/// Reference: `layers` = [(W, b)] in mask order aL1, aL2, cL1, cL2, mean, log-std, value.
fn cw_ref(
    x: &Array2<f64>,
    layers: &[(ArrayD<f64>, Option<ArrayD<f64>>)],
    bounds: (f64, f64),
) -> Out {
    let d = |h: &Array2<f64>, i: usize, act: fn(f64) -> f64| {
        dense(h, &layers[i].0, layers[i].1.as_ref(), act)
    };
    let a = d(&d(x, 0, f64::tanh), 1, f64::tanh);
    let c = d(&d(x, 2, f64::tanh), 3, f64::tanh);
    Out {
        mean: d(&a, 4, ident),
        log_std: d(&a, 5, ident).mapv(|v| v.clamp(bounds.0, bounds.1)),
        value: column(&d(&c, 6, ident)),
    }
}

fn run(
    net: &mut GaussianActorCritic,
    eff: &[ArrayD<f32>],
    layers: &LayerPicker,
    params: &[ArrayD<f64>],
    grad_ids: &[usize],
) {
    let config = net.config().clone();
    let bounds = (
        f64::from(config.log_std_bounds.0),
        f64::from(config.log_std_bounds.1),
    );
    let b = 6;
    let x = random(&[b, config.input_dim], 1.0, 51)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let gm = random(&[b, config.action_dim], 1.0, 52)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let gs = random(&[b, config.action_dim], 1.0, 53)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let gv = random(&[b], 1.0, 54).into_dimensionality::<Ix1>().unwrap();
    let want = cw_ref(&x, &layers(params), bounds);
    let out = net
        .forward(&views(eff), x.mapv(|v| v as f32).view())
        .unwrap();
    assert_close(
        "mean",
        &out.mean.mapv(f64::from).into_dyn(),
        &want.mean.into_dyn(),
        1e-4,
    );
    assert_close(
        "log_std",
        &out.log_std.mapv(f64::from).into_dyn(),
        &want.log_std.clone().into_dyn(),
        1e-4,
    );
    assert_close(
        "value",
        &out.value.mapv(f64::from).into_dyn(),
        &want.value.into_dyn(),
        1e-4,
    );
    // Some log-stds must be clamped for the test to cover the clamp's backward.
    let n_clamped = want
        .log_std
        .iter()
        .filter(|&&v| v == bounds.0 || v == bounds.1)
        .count();
    assert!(
        n_clamped > 0 && n_clamped < want.log_std.len(),
        "clamped {n_clamped}"
    );
    let grads = net
        .backward(
            &views(eff),
            gm.mapv(|v| v as f32).view(),
            gs.mapv(|v| v as f32).view(),
            gv.mapv(|v| v as f32).view(),
        )
        .unwrap()
        .to_vec();
    let loss = |ps: &[ArrayD<f64>]| {
        let o = cw_ref(&x, &layers(ps), bounds);
        (&o.mean * &gm).sum() + (&o.log_std * &gs).sum() + (&o.value * &gv).sum()
    };
    for &t in grad_ids {
        check_grad("cw", params, t, &grads[t], 60, &loss);
    }
}

#[test]
fn masked_cw10_gradients() {
    let config = CwConfig::cw10();
    let mut net = GaussianActorCritic::masked(config.clone()).unwrap();
    assert_eq!(
        net.masked_shapes(),
        vec![
            vec![128, 49],
            vec![128, 128],
            vec![128, 49],
            vec![128, 128],
            vec![4, 128],
            vec![4, 128],
            vec![1, 128]
        ]
    );
    assert_eq!(net.masked_names()[4], "mean");
    let mut weights = random_weights(&net.masked_shapes(), 60);
    // Larger log-std head weights push some outputs past the clamp.
    weights[5].mapv_inplace(|v| 3.0 * v);
    let eff: Vec<ArrayD<f32>> = weights.iter().map(to_f32).collect();
    let layers = |ws: &[ArrayD<f64>]| ws.iter().map(|w| (w.clone(), None)).collect();
    run(
        &mut net,
        &eff,
        &layers,
        &weights,
        &(0..7).collect::<Vec<_>>(),
    );
}

#[test]
fn plain_cw10_multi_head_gradients() {
    let config = CwConfig {
        input_dim: 9,
        hidden: 8,
        ..CwConfig::cw10()
    };
    let mut net = GaussianActorCritic::plain(config, 2, &mut Pcg64::seed_from_u64(8)).unwrap();
    assert_eq!(net.params().len(), 8 + 2 * 6);
    for (i, p) in net.params_mut().iter_mut().enumerate() {
        *p = to_f32(&random(p.shape(), 0.6, 300 + i as u64));
    }
    net.select_head(1).unwrap();
    let params: Vec<ArrayD<f64>> = net.params().iter().map(to_f64).collect();
    let head = net.head_params(1).start;
    let layers = move |ps: &[ArrayD<f64>]| {
        [0, 2, 4, 6, head, head + 2, head + 4]
            .iter()
            .map(|&i| (ps[i].clone(), Some(ps[i + 1].clone())))
            .collect()
    };
    let active = net.active_params();
    run(&mut net, &[], &layers, &params, &active);
    let grads = net.grads();
    for t in net.head_params(0) {
        assert!(grads[t].iter().all(|&v| v == 0.0));
    }
}
