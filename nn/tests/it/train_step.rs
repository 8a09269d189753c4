use ndarray::{Array1, Array2, ArrayD, ArrayViewMutD, Ix2};
use nn::arch::{MlpActorCritic, MlpConfig, Network, views};
use nn::heads::Categorical;
use nn::optim::{ParamGrad, Rmsprop, RmspropConfig, clip_grad_norm};

use crate::reference::{check_grad, dense, ident, random, random_weights, relu, to_f32};

const C_ENT: f64 = 0.1;

/// PPO-like loss: −mean(A·log π(a)) − c_ent·mean(H) + ½·mean((R − V)²).
fn loss_ref(
    ws: &[ArrayD<f64>],
    x: &Array2<f64>,
    actions: &[usize],
    adv: &[f64],
    ret: &[f64],
) -> f64 {
    let mut h = x.clone();
    for w in &ws[..3] {
        h = dense(&h, w, None, relu);
    }
    let logits = dense(&h, &ws[3], None, ident);
    let value = dense(&h, &ws[4], None, ident);
    let b = x.nrows() as f64;
    let mut total = 0.0;
    for (i, row) in logits.rows().into_iter().enumerate() {
        let max = row.fold(f64::NEG_INFINITY, |m, &v| m.max(v));
        let lse = row.mapv(|v| (v - max).exp()).sum().ln() + max;
        let lp = row.mapv(|v| v - lse);
        let entropy = -lp.iter().map(|&l| l.exp() * l).sum::<f64>();
        total +=
            -adv[i] * lp[actions[i]] - C_ENT * entropy + 0.5 * (ret[i] - value[[i, 0]]).powi(2);
    }
    total / b
}

#[test]
fn ppo_like_loss_gradient_clip_and_rmsprop_step() {
    let config = MlpConfig {
        input_dim: 10,
        hidden: vec![8, 8, 8],
        n_actions: 3,
    };
    let mut net = MlpActorCritic::masked(config.clone()).unwrap();
    let weights = random_weights(&net.config().masked_shapes(), 10);
    let mut eff: Vec<ArrayD<f32>> = weights.iter().map(to_f32).collect();
    let b = 8;
    let x = random(&[b, 10], 1.0, 11)
        .into_dimensionality::<Ix2>()
        .unwrap();
    let actions = [0usize, 1, 2, 2, 1, 0, 0, 2];
    let adv: Vec<f64> = random(&[b], 1.0, 12).iter().copied().collect();
    let ret: Vec<f64> = random(&[b], 2.0, 13).iter().copied().collect();

    let out = net
        .forward(&views(&eff), x.mapv(|v| v as f32).view())
        .unwrap();
    let dist = Categorical::from_logits(out.logits).unwrap();
    let value = out.value.to_owned();
    let d_logp = Array1::from_iter(adv.iter().map(|&a| (-a / b as f64) as f32));
    let d_ent = Array1::from_elem(b, (-C_ENT / b as f64) as f32);
    let d_value =
        Array1::from_iter((0..b).map(|i| ((f64::from(value[i]) - ret[i]) / b as f64) as f32));
    let mut d_logits = Array2::<f32>::zeros((b, 3));
    dist.backward(&actions, d_logp.view(), d_ent.view(), d_logits.view_mut())
        .unwrap();
    let mut grads = net
        .backward(&views(&eff), d_logits.view(), d_value.view())
        .unwrap()
        .to_vec();
    let loss = |ws: &[ArrayD<f64>]| loss_ref(ws, &x, &actions, &adv, &ret);
    for t in 0..5 {
        check_grad("ppo loss", &weights, t, &grads[t], usize::MAX, &loss);
    }

    // Clip hard enough to bite, then one RMSprop step on the effective weights.
    let norm_before: f64 = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&v| f64::from(v).powi(2))
        .sum::<f64>()
        .sqrt();
    let max_norm = (norm_before / 2.0) as f32;
    let mut gv: Vec<ArrayViewMutD<'_, f32>> = grads.iter_mut().map(|g| g.view_mut()).collect();
    let reported = clip_grad_norm(&mut gv, max_norm).unwrap();
    assert!((f64::from(reported) - norm_before).abs() < 1e-5 * norm_before);
    let coef = f64::from(max_norm) / (norm_before + 1e-6);
    let before = eff.clone();
    let config = RmspropConfig::ppo();
    let mut opt = Rmsprop::new(config).unwrap();
    opt.step(
        eff.iter_mut()
            .zip(&grads)
            .enumerate()
            .map(|(id, (p, g))| ParamGrad::new(id, p.view_mut(), g.view())),
    )
    .unwrap();
    for t in 0..5 {
        let raw = net.grads()[t].clone();
        for ((&p0, &p1), &g) in before[t].iter().zip(eff[t].iter()).zip(raw.iter()) {
            let g = f64::from(g) * coef;
            let v = (1.0 - 0.99) * g * g;
            let want =
                f64::from(p0) - f64::from(config.lr) * g / (v.sqrt() + f64::from(config.eps));
            assert!(
                (f64::from(p1) - want).abs() < 1e-6,
                "tensor {t}: {p1} vs {want}"
            );
        }
    }
}
