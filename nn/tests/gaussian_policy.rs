//! The CW10 Gaussian actor-critic as actors, learners and evaluators see it: its output row
//! (μ then log σ) and the gradient row that goes back through it, and its weights on the
//! wire with the normaliser statistics they were trained with.

use ndarray::{Array1, Array2, ArrayD, ArrayView2};
use nn::arch::{CwConfig, GaussianActorCritic, Network};
use nn::maskbank::{MaskBankConfig, MaskKind, MaskMethod, UnseenTaskPolicy};
use nn::policy::MaskedPolicy;
use nn::wire::PolicyWeights;
use nn::{ActionDist, NetSnapshot, Normaliser, Policy, RowNet};
use rand::SeedableRng;
use rand_pcg::Pcg64;

fn rows(b: usize) -> Array2<f32> {
    Array2::from_shape_fn((b, 49), |(n, i)| {
        ((n * 13 + i * 7) % 11) as f32 / 11.0 - 0.5
    })
}

/// The row gradient `[∂L/∂μ, ∂L/∂log σ]` of a loss linear in the output row lands where a
/// finite difference through `forward_rows` says (inside the clamp).
#[test]
fn the_output_row_is_mean_then_log_std_and_its_gradient_goes_back_through_both() {
    let mut rng = Pcg64::seed_from_u64(3);
    let mut net = GaussianActorCritic::plain(CwConfig::cw10(), 1, &mut rng).unwrap();
    // Heads ×1e-3 keep log σ near 0, well inside its clamp.
    assert_eq!(RowNet::action_dist(&net), ActionDist::Gaussian { dim: 4 });
    assert_eq!(RowNet::n_actions(&net), 8);
    let x = rows(3);
    let w_row = Array2::from_shape_fn((3, 8), |(b, j)| ((b * 8 + j) % 5) as f32 - 2.0);
    let w_v = Array1::from_vec(vec![0.5f32, -1.0, 2.0]);
    let loss = |net: &mut GaussianActorCritic, x: ArrayView2<f32>| -> f64 {
        let (r, v) = net.forward_rows(&[], x).unwrap();
        f64::from((&r * &w_row).sum() + (&v * &w_v).sum())
    };
    loss(&mut net, x.view());
    net.backward_rows(&[], w_row.view(), w_v.view()).unwrap();
    let analytic: Vec<ArrayD<f32>> = net.grads().to_vec();
    // One weight of the mean head, of the log-std head, of each body's first layer.
    let names = net.param_names();
    for name in [
        "mean.0.weight",
        "log_std.0.weight",
        "actor_l1.weight",
        "critic_l1.weight",
    ] {
        let p = names.iter().position(|n| n == name).expect(name);
        let h = 1e-2f32;
        let idx = [1usize, 2];
        let mut up = net.clone();
        up.params_mut()[p][idx.as_slice()] += h;
        let mut down = net.clone();
        down.params_mut()[p][idx.as_slice()] -= h;
        let fd = (loss(&mut up, x.view()) - loss(&mut down, x.view())) / f64::from(2.0 * h);
        let got = f64::from(analytic[p][idx.as_slice()]);
        assert!(
            (got - fd).abs() < 2e-2 * (1.0 + fd.abs()),
            "{name}: backward {got}, finite difference {fd}"
        );
    }
}

/// Continuous masks travel as effective weights with their statistics; the receiver acts
/// bit for bit as the sender's snapshot and holds the same statistics.
#[test]
fn normalised_weights_round_trip_and_act_identically() {
    let bank = MaskBankConfig {
        method: MaskMethod::Lc,
        kind: MaskKind::Continuous,
        seed: 9,
        unseen_task_policy: UnseenTaskPolicy::MaskZero,
        init_beta_on_new_task: true,
        combine: Default::default(),
    };
    let mut policy =
        MaskedPolicy::new(GaussianActorCritic::masked(CwConfig::cw10()).unwrap(), bank).unwrap();
    policy.bank_mut().start_task(0).unwrap();
    let mut stats = Normaliser::new(39);
    let mut row = vec![0.25f32; 49];
    stats.observe(&mut row).unwrap();
    stats.observe(&mut [0.75f32; 49]).unwrap();
    stats.reward(1.5);

    let weights = PolicyWeights::from_bank(policy.bank(), &[0], &[0])
        .unwrap()
        .with_normaliser(Some(stats.clone()));
    let bytes = weights.to_bytes().unwrap();
    let back = PolicyWeights::from_bytes(&bytes).unwrap();
    assert_eq!(back, weights);
    let remote = back.into_snapshot(policy.net(), 10).unwrap();
    assert_eq!(remote.normaliser(), Some(&stats));
    let local = NetSnapshot::masked(policy.bank(), policy.net(), 1).unwrap();
    let x = rows(2);
    assert_eq!(
        remote.infer(0, x.view()).unwrap(),
        local.infer(0, x.view()).unwrap()
    );
    let (plain, none) = PolicyWeights::from_bytes(&bytes)
        .unwrap()
        .split_normaliser();
    assert_eq!(none, Some(stats));
    assert!(matches!(plain, PolicyWeights::Effective { .. }));

    // Damaged statistics are refused, naming them.
    let mut bad = bytes.clone();
    let at = bad.windows(5).position(|w| w == b"\"var\"").unwrap();
    bad[at + 8] = b'x';
    let err = PolicyWeights::from_bytes(&bad).unwrap_err().to_string();
    assert!(err.contains("normaliser"), "{err}");
}
