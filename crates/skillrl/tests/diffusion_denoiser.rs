//! The denoiser network: the reference's architecture and size, the shared-conditioning path
//! against the naive one, and the classifier-free-guidance mask.

use std::sync::OnceLock;

use skillrl::diffusion::{Bound, Denoiser, DenoiserConfig, X0Predictor};
use skillrl::nn::{self, Module, Tensor};
use skillrl::rng;

const Z: usize = 16;
const S: usize = 4;

fn net(seed: u64) -> Denoiser {
    let device = nn::device();
    nn::try_init_seeded(&device, seed, |d| DenoiserConfig::default().init(Z, S, d)).unwrap()
}

fn randn<const D: usize>(seed: u64, shape: [usize; D]) -> Tensor<D> {
    nn::standard_normal(&mut rng::seeded(seed), shape, &nn::device())
}

fn max_abs_diff(a: Tensor<2>, b: Tensor<2>) -> f32 {
    nn::to_vec(a)
        .iter()
        .zip(nn::to_vec(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Parameter count from reference-spec §3.2, layer by layer.
#[test]
fn has_the_reference_architecture() {
    let linear = |i: usize, o: usize| i * o + o;
    let ln = |d: usize| 2 * d;
    let embedding = |i: usize| linear(i, 256) + ln(256) + linear(256, 256) + ln(256);
    let block = |d: usize| linear(256, 2 * d) + linear(256, d) + linear(2 * d, d) + linear(d, d) + ln(d);
    let widths = [128, 32, 16, 8];
    let expected = embedding(128)
        + embedding(S)
        + linear(Z, 128)
        + linear(128, 32) + linear(32, 16) + linear(16, 8) // down
        + linear(8, 16) + linear(16, 32) + linear(32, 128) // up
        + widths.iter().map(|&d| ln(d)).sum::<usize>() // shared level norms
        + widths.iter().map(|&d| block(d)).sum::<usize>() // down blocks
        + [16, 32, 128, 128].iter().map(|&d| block(d)).sum::<usize>() // up blocks + final
        + linear(128, Z);
    let params: usize = nn::named_params(&net(0)).iter().map(|(_, _, v)| v.len()).sum();
    assert_eq!(params, expected);
    // The spec's "≈0.72 M parameters" (z = 16).
    assert!((700_000..740_000).contains(&params), "{params}");
}

/// Sampling M latents for N states through the shared condition and time terms gives what the
/// plain per-row call gives on the repeated rows.
#[test]
fn shared_conditioning_equals_the_per_sample_forward() {
    let net = net(1);
    let (n, m) = (3, 5);
    let states = randn(2, [n, S]);
    let z_t = randn(3, [n * m, Z]);
    let t = 37;
    let shared = Bound::new(&net, states.clone()).predict_x0(z_t.clone(), t, true);

    let repeated = states.unsqueeze_dim::<3>(1).repeat_dim(1, m).reshape([n * m, S]);
    let ts = Tensor::<1>::full([n * m], t as f32, &nn::device());
    let naive = net.predict(z_t, repeated, ts, None);
    let diff = max_abs_diff(shared, naive);
    assert!(diff < 1e-5, "shared vs naive: {diff}");
}

/// Each row may sit at its own step (training) and the result matches one row at a time.
#[test]
fn per_row_steps_match_single_rows() {
    let net = net(4);
    let states = randn(5, [4, S]);
    let z_t = randn(6, [4, Z]);
    let steps = [1.0f32, 10.0, 50.0, 100.0];
    let batched = nn::to_vec(net.predict(z_t.clone(), states.clone(), nn::tensor_from(&steps, [4], &nn::device()), None));
    for (i, &t) in steps.iter().enumerate() {
        let one = net.predict(
            z_t.clone().narrow(0, i, 1),
            states.clone().narrow(0, i, 1),
            nn::tensor_from(&[t], [1], &nn::device()),
            None,
        );
        for (a, b) in nn::to_vec(one).iter().zip(&batched[i * Z..(i + 1) * Z]) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}

/// The mask works (the reference's network ignores it): a kept condition changes the output, a
/// dropped one makes the output independent of the condition and equal to the ∅ path the
/// sampler uses.
#[test]
fn condition_mask_really_changes_the_output() {
    let net = net(7);
    let device = nn::device();
    let z_t = randn(8, [2, Z]);
    let t = Tensor::<1>::full([2], 20.0, &device);
    let (a, b) = (randn(9, [2, S]), randn(10, [2, S]));
    let keep = Tensor::<1>::ones([2], &device);
    let drop = Tensor::<1>::zeros([2], &device);

    let kept_a = net.predict(z_t.clone(), a.clone(), t.clone(), Some(keep.clone()));
    let kept_b = net.predict(z_t.clone(), b.clone(), t.clone(), Some(keep));
    assert!(max_abs_diff(kept_a.clone(), kept_b) > 1e-3, "the condition has no effect");

    let dropped_a = net.predict(z_t.clone(), a.clone(), t.clone(), Some(drop.clone()));
    let dropped_b = net.predict(z_t.clone(), b, t, Some(drop));
    assert_eq!(
        nn::to_vec(dropped_a.clone()),
        nn::to_vec(dropped_b),
        "a dropped condition still leaks"
    );
    assert!(max_abs_diff(kept_a, dropped_a.clone()) > 1e-3, "dropping changes nothing");

    let unconditional = Bound::new(&net, a).predict_x0(z_t, 20, false);
    assert!(max_abs_diff(unconditional, dropped_a) < 1e-5);
}

/// Off autodiff on flex, a bound denoiser runs its body as one host pass over tiles of at most
/// 64 latents; its predictions are the ones burn's composed ops make on the autodiff device, with
/// and without the condition. 3 states × 100 latents make a full and a partial tile per state.
#[test]
fn inference_off_autodiff_matches_the_training_forward() {
    let net = net(4);
    let (states, z_t) = (randn(5, [3, S]), randn(6, [3 * 100, Z]));
    let frozen = net.clone().valid();
    let (train, infer) = (Bound::new(&net, states.clone()), Bound::new(&frozen, states.without_autodiff()));
    let host = [true, false].map(|conditioned| {
        let reference = train.predict_x0(z_t.clone(), 12, conditioned);
        let host = infer
            .predict_x0(z_t.clone().without_autodiff(), 12, conditioned)
            .to_device(&nn::device());
        let diff = max_abs_diff(reference, host.clone());
        assert!(diff < 1e-4, "host pass vs training forward (conditioned {conditioned}): {diff}");
        host
    });
    // Not a vacuous match: the host pass sees the condition.
    let [cond, uncond] = host;
    assert!(max_abs_diff(cond, uncond) > 1e-3, "the condition does not reach the host pass");
}

/// One host cache kept across bindings (as a prior keeps it between decisions) predicts exactly
/// what a fresh binding does: for two sets of states, at steps seen first and seen again, with
/// and without the condition. A cache that served the wrong step's time terms would differ.
#[test]
fn a_kept_host_net_predicts_what_a_fresh_binding_does() {
    let net = net(7).valid();
    let host = OnceLock::new();
    let z_t = randn(8, [2 * 10, Z]).without_autodiff();
    for (seed, t) in [(9, 30), (10, 5), (11, 30), (12, 5), (13, 77)] {
        let states = randn(seed, [2, S]).without_autodiff();
        let (kept, fresh) = (Bound::with_host(&net, states.clone(), &host), Bound::new(&net, states));
        for conditioned in [true, false] {
            let (a, b) = (
                kept.predict_x0(z_t.clone(), t, conditioned),
                fresh.predict_x0(z_t.clone(), t, conditioned),
            );
            assert_eq!(nn::to_vec(a), nn::to_vec(b), "states {seed}, t = {t}, conditioned {conditioned}");
        }
    }
    let steps = |t: usize| nn::to_vec(Bound::with_host(&net, randn(9, [2, S]).without_autodiff(), &host).predict_x0(z_t.clone(), t, true));
    assert_ne!(steps(30), steps(5), "the step does not reach the prediction");
}
