//! The fused GRU against hand-computed values, a plain f64 reference implementation of PyTorch's
//! equations, finite differences of that reference, and burn's own `BiGru`.

use std::collections::HashMap;

use burn::module::Param;
use burn::nn::{BiGru, BiGruConfig, Linear};
use rand::RngExt;
use skillrl::nn::gru::{Gru, GruConfig, INPUT_CHUNK};
use skillrl::nn::{self, Device, Module, Tensor};

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// One direction's weights in PyTorch's layout: `w_ih` `[3H, in]`, `w_hh` `[3H, H]`, gates r, z, n.
#[derive(Clone)]
struct RefDirection {
    w_ih: Vec<f64>,
    w_hh: Vec<f64>,
    b_ih: Vec<f64>,
    b_hh: Vec<f64>,
}

/// A plain-loops f64 GRU, written straight from PyTorch's documented equations.
#[derive(Clone)]
struct RefGru {
    input: usize,
    hidden: usize,
    layers: usize,
    dirs: usize,
    /// Index `l·dirs + d`.
    weights: Vec<RefDirection>,
}

impl RefGru {
    fn random(seed: u64, input: usize, hidden: usize, layers: usize, dirs: usize, scale: f64) -> Self {
        let mut rng = skillrl::rng::seeded(seed);
        let mut draw = |n: usize| (0..n).map(|_| rng.random_range(-scale..scale)).collect::<Vec<f64>>();
        let mut weights = Vec::new();
        for l in 0..layers {
            let inp = if l == 0 { input } else { dirs * hidden };
            for _ in 0..dirs {
                weights.push(RefDirection {
                    w_ih: draw(3 * hidden * inp),
                    w_hh: draw(3 * hidden * hidden),
                    b_ih: draw(3 * hidden),
                    b_hh: draw(3 * hidden),
                });
            }
        }
        Self {
            input,
            hidden,
            layers,
            dirs,
            weights,
        }
    }

    /// The weights under PyTorch's `state_dict` names, as f32.
    fn pytorch_dict(&self) -> HashMap<String, Vec<f32>> {
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let mut dict = HashMap::new();
        for l in 0..self.layers {
            for d in 0..self.dirs {
                let w = &self.weights[l * self.dirs + d];
                let suffix = if d == 0 { format!("_l{l}") } else { format!("_l{l}_reverse") };
                dict.insert(format!("weight_ih{suffix}"), f32s(&w.w_ih));
                dict.insert(format!("weight_hh{suffix}"), f32s(&w.w_hh));
                dict.insert(format!("bias_ih{suffix}"), f32s(&w.b_ih));
                dict.insert(format!("bias_hh{suffix}"), f32s(&w.b_hh));
            }
        }
        dict
    }

    /// One step of one direction: h' from the input vector `x` and the previous state `h`.
    fn cell(&self, w: &RefDirection, x: &[f64], h: &[f64]) -> Vec<f64> {
        let hn = self.hidden;
        let gate = |row: usize| {
            let mut gi = w.b_ih[row];
            for (i, xi) in x.iter().enumerate() {
                gi += w.w_ih[row * x.len() + i] * xi;
            }
            let mut gh = w.b_hh[row];
            for (j, hj) in h.iter().enumerate() {
                gh += w.w_hh[row * hn + j] * hj;
            }
            (gi, gh)
        };
        (0..hn)
            .map(|k| {
                let (ir, hr) = gate(k);
                let (iz, hz) = gate(hn + k);
                let (inn, hnn) = gate(2 * hn + k);
                let r = sigmoid(ir + hr);
                let z = sigmoid(iz + hz);
                let n = (inn + r * hnn).tanh();
                (1.0 - z) * n + z * h[k]
            })
            .collect()
    }

    /// `x` `[B, T, in]`, `h0` `[layers·dirs, B, H]` (zeros if `None`). Returns the top layer's
    /// outputs `[B, T, dirs·H]` and the final states `[layers·dirs, B, H]`, flattened row-major.
    fn forward(&self, x: &[f64], batch: usize, time: usize, h0: Option<&[f64]>) -> (Vec<f64>, Vec<f64>) {
        let hn = self.hidden;
        // seq[b][t] = input vector of the current layer.
        let mut seq: Vec<Vec<Vec<f64>>> = (0..batch)
            .map(|b| (0..time).map(|t| x[(b * time + t) * self.input..][..self.input].to_vec()).collect())
            .collect();
        let mut finals = vec![0.0; self.layers * self.dirs * batch * hn];
        for l in 0..self.layers {
            let mut next: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); time]; batch];
            for d in 0..self.dirs {
                let w = &self.weights[l * self.dirs + d];
                for b in 0..batch {
                    let row = l * self.dirs + d;
                    let mut h = match h0 {
                        Some(h0) => h0[(row * batch + b) * hn..][..hn].to_vec(),
                        None => vec![0.0; hn],
                    };
                    let order: Vec<usize> = if d == 0 { (0..time).collect() } else { (0..time).rev().collect() };
                    for t in order {
                        h = self.cell(w, &seq[b][t], &h);
                        next[b][t].extend_from_slice(&h);
                    }
                    finals[(row * batch + b) * hn..][..hn].copy_from_slice(&h);
                }
            }
            seq = next;
        }
        let out = seq.into_iter().flatten().flatten().collect();
        (out, finals)
    }
}

fn random_vec(seed: u64, n: usize, scale: f64) -> Vec<f64> {
    let mut rng = skillrl::rng::seeded(seed);
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Builds a GRU through `nn::init_seeded`: burn's RNG is process-wide, and tests run in parallel.
fn init(cfg: &GruConfig, device: &Device) -> Gru {
    nn::init_seeded(device, 0, |d| cfg.init(d).unwrap())
}

fn ours(reference: &RefGru, device: &Device) -> Gru {
    let dict = reference.pytorch_dict();
    let cfg = GruConfig::new(reference.input, reference.hidden, reference.layers, reference.dirs == 2);
    init(&cfg, device).load_pytorch(|name| dict.get(name).map(Vec::as_slice)).unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - y).abs()).fold(0.0, f64::max)
}

#[test]
fn two_steps_by_hand() {
    // H = 2, input 1, one layer, one direction. PyTorch layout: rows r0 r1 z0 z1 n0 n1.
    let w_ih = [0.5, -0.3, 0.2, 0.7, -0.6, 0.4];
    let w_hh = [
        0.1, -0.2, // r0
        0.3, 0.4, // r1
        -0.5, 0.2, // z0
        0.6, -0.1, // z1
        0.2, 0.3, // n0
        -0.4, 0.5, // n1
    ];
    let b_ih = [0.05, -0.1, 0.15, -0.2, 0.25, -0.3];
    let b_hh = [-0.05, 0.1, 0.0, 0.2, -0.15, 0.1];
    let xs = [0.8, -1.2];

    // By hand: h1 from h0 = 0, then h2 from h1.
    let step = |x: f64, h: [f64; 2]| -> [f64; 2] {
        let r0 = sigmoid(w_ih[0] * x + b_ih[0] + w_hh[0] * h[0] + w_hh[1] * h[1] + b_hh[0]);
        let r1 = sigmoid(w_ih[1] * x + b_ih[1] + w_hh[2] * h[0] + w_hh[3] * h[1] + b_hh[1]);
        let z0 = sigmoid(w_ih[2] * x + b_ih[2] + w_hh[4] * h[0] + w_hh[5] * h[1] + b_hh[2]);
        let z1 = sigmoid(w_ih[3] * x + b_ih[3] + w_hh[6] * h[0] + w_hh[7] * h[1] + b_hh[3]);
        let n0 = (w_ih[4] * x + b_ih[4] + r0 * (w_hh[8] * h[0] + w_hh[9] * h[1] + b_hh[4])).tanh();
        let n1 = (w_ih[5] * x + b_ih[5] + r1 * (w_hh[10] * h[0] + w_hh[11] * h[1] + b_hh[5])).tanh();
        [(1.0 - z0) * n0 + z0 * h[0], (1.0 - z1) * n1 + z1 * h[1]]
    };
    let h1 = step(xs[0], [0.0, 0.0]);
    let h2 = step(xs[1], h1);

    let device = nn::device();
    let dict: HashMap<String, Vec<f32>> = [
        ("weight_ih_l0", f32s(&w_ih)),
        ("weight_hh_l0", f32s(&w_hh)),
        ("bias_ih_l0", f32s(&b_ih)),
        ("bias_hh_l0", f32s(&b_hh)),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let gru = init(&GruConfig::new(1, 2, 1, false), &device)
        .load_pytorch(|name| dict.get(name).map(Vec::as_slice))
        .unwrap();
    let x = nn::tensor_from(&f32s(&xs), [1, 2, 1], &device);
    let (out, hn) = gru.forward(x, None);
    assert_eq!(out.dims(), [1, 2, 2]);
    assert_eq!(hn.dims(), [1, 1, 2]);
    let expected = [h1[0], h1[1], h2[0], h2[1]];
    let out = nn::to_vec(out);
    assert!(max_abs_diff(&out, &expected) <= 1e-6, "outputs {out:?}, by hand {expected:?}");
    let hn = nn::to_vec(hn);
    assert!(max_abs_diff(&hn, &h2) <= 1e-6, "final {hn:?}, by hand {h2:?}");
}

/// Bidirectional, 2 layers, T long enough for several input-projection chunks, with and without h0.
#[test]
fn bidirectional_two_layers_matches_reference() {
    let (batch, time, input, hidden) = (3, 2 * INPUT_CHUNK + 1, 4, 5);
    let reference = RefGru::random(1, input, hidden, 2, 2, 0.8);
    let device = nn::device();
    let gru = ours(&reference, &device);
    let x = random_vec(2, batch * time * input, 1.5);
    let h0 = random_vec(3, 2 * 2 * batch * hidden, 0.9);
    for h0 in [None, Some(&h0)] {
        let (want_out, want_hn) = reference.forward(&x, batch, time, h0.map(Vec::as_slice));
        let h0 = h0.map(|h| nn::tensor_from(&f32s(h), [4, batch, hidden], &device));
        let (out, hn) = gru.forward(nn::tensor_from(&f32s(&x), [batch, time, input], &device), h0);
        assert_eq!(out.dims(), [batch, time, 2 * hidden]);
        assert_eq!(hn.dims(), [4, batch, hidden]);
        let d_out = max_abs_diff(&nn::to_vec(out), &want_out);
        let d_hn = max_abs_diff(&nn::to_vec(hn), &want_hn);
        assert!(d_out <= 1e-5 && d_hn <= 1e-5, "max |Δ| outputs {d_out:e}, final states {d_hn:e}");
    }
}

/// Unidirectional, 3 layers, a sequence shorter than one chunk and one of exactly one chunk + 1.
#[test]
fn unidirectional_three_layers_matches_reference() {
    let reference = RefGru::random(4, 2, 3, 3, 1, 1.0);
    let device = nn::device();
    let gru = ours(&reference, &device);
    for (batch, time) in [(2, 1), (1, INPUT_CHUNK + 1)] {
        let x = random_vec(5, batch * time * 2, 2.0);
        let (want_out, want_hn) = reference.forward(&x, batch, time, None);
        let (out, hn) = gru.forward(nn::tensor_from(&f32s(&x), [batch, time, 2], &device), None);
        assert_eq!(out.dims(), [batch, time, 3]);
        assert_eq!(hn.dims(), [3, batch, 3]);
        let d = max_abs_diff(&nn::to_vec(out), &want_out).max(max_abs_diff(&nn::to_vec(hn), &want_hn));
        assert!(d <= 1e-5, "T = {time}: max |Δ| {d:e}");
    }
}

/// Autodiff gradients of loss = Σ out·R + Σ h_n·S against central differences (f64) of the
/// reference, for the input, the initial state and a spread of weight entries in both layers and
/// directions.
#[test]
fn gradients_match_finite_differences() {
    check_gradients(Gru::forward);
}

/// The same check for the composed implementation, which `forward` uses off flex.
#[test]
fn composed_gradients_match_finite_differences() {
    check_gradients(Gru::forward_composed);
}

type Forward = fn(&Gru, Tensor<3>, Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>);

fn check_gradients(forward: Forward) {
    let (batch, time, input, hidden) = (2, INPUT_CHUNK + 2, 3, 4);
    let reference = RefGru::random(6, input, hidden, 2, 2, 0.7);
    let x = random_vec(7, batch * time * input, 1.0);
    let h0 = random_vec(8, 4 * batch * hidden, 0.5);
    let r = random_vec(9, batch * time * 2 * hidden, 1.0);
    let s = random_vec(10, 4 * batch * hidden, 1.0);
    let loss = |g: &RefGru, x: &[f64], h0: &[f64]| {
        let (out, hn) = g.forward(x, batch, time, Some(h0));
        out.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>() + hn.iter().zip(&s).map(|(a, b)| a * b).sum::<f64>()
    };

    let device = nn::device();
    let gru = ours(&reference, &device);
    let xt = nn::tensor_from(&f32s(&x), [batch, time, input], &device).require_grad();
    let h0t = nn::tensor_from(&f32s(&h0), [4, batch, hidden], &device).require_grad();
    let (out, hn) = forward(&gru, xt.clone(), Some(h0t.clone()));
    let rt = nn::tensor_from(&f32s(&r), [batch, time, 2 * hidden], &device);
    let st = nn::tensor_from(&f32s(&s), [4, batch, hidden], &device);
    let l = (out * rt).sum() + (hn * st).sum();
    let grads = l.backward();

    let eps = 1e-5;
    let close = |what: &str, got: f32, want: f64| {
        let tol = 1e-4 + 1e-3 * want.abs();
        assert!(
            (f64::from(got) - want).abs() <= tol,
            "{what}: autodiff {got}, finite difference {want}"
        );
    };

    let gx = nn::to_vec(xt.grad(&grads).expect("x gets a gradient"));
    for i in 0..x.len() {
        let (mut plus, mut minus) = (x.clone(), x.clone());
        plus[i] += eps;
        minus[i] -= eps;
        close(
            &format!("dx[{i}]"),
            gx[i],
            (loss(&reference, &plus, &h0) - loss(&reference, &minus, &h0)) / (2.0 * eps),
        );
    }
    let gh0 = nn::to_vec(h0t.grad(&grads).expect("h0 gets a gradient"));
    for i in 0..h0.len() {
        let (mut plus, mut minus) = (h0.clone(), h0.clone());
        plus[i] += eps;
        minus[i] -= eps;
        close(
            &format!("dh0[{i}]"),
            gh0[i],
            (loss(&reference, &x, &plus) - loss(&reference, &x, &minus)) / (2.0 * eps),
        );
    }

    // Weights: ours are stored [in, 3H], the reference's (PyTorch's) [3H, in].
    for l in 0..2 {
        for d in 0..2 {
            let layer = &gru.layers[l];
            let dir = if d == 0 { &layer.fwd } else { layer.bwd.as_ref().unwrap() };
            let inp = if l == 0 { input } else { 2 * hidden };
            let g_ih = nn::to_vec(dir.w_ih.grad(&grads).expect("w_ih gets a gradient"));
            let g_hh = nn::to_vec(dir.w_hh.grad(&grads).expect("w_hh gets a gradient"));
            let g_bih = nn::to_vec(dir.b_ih.grad(&grads).expect("b_ih gets a gradient"));
            let g_bhh = nn::to_vec(dir.b_hh.grad(&grads).expect("b_hh gets a gradient"));
            // One entry per gate (rows k, H + k, 2H + k) and column.
            for gate in 0..3 {
                let row = gate * hidden + (gate + l + d) % hidden;
                let fd = |pick: &dyn Fn(&mut RefDirection) -> &mut f64| {
                    let (mut plus, mut minus) = (reference.clone(), reference.clone());
                    *pick(&mut plus.weights[l * 2 + d]) += eps;
                    *pick(&mut minus.weights[l * 2 + d]) -= eps;
                    (loss(&plus, &x, &h0) - loss(&minus, &x, &h0)) / (2.0 * eps)
                };
                let col = (gate * 2 + l) % inp;
                let tag = format!("layer {l} dir {d} gate {gate}");
                close(
                    &format!("{tag} w_ih"),
                    g_ih[col * 3 * hidden + row],
                    fd(&|w| &mut w.w_ih[row * inp + col]),
                );
                let col = (gate + 1 + d) % hidden;
                close(
                    &format!("{tag} w_hh"),
                    g_hh[col * 3 * hidden + row],
                    fd(&|w| &mut w.w_hh[row * hidden + col]),
                );
                close(&format!("{tag} b_ih"), g_bih[row], fd(&|w| &mut w.b_ih[row]));
                close(&format!("{tag} b_hh"), g_bhh[row], fd(&|w| &mut w.b_hh[row]));
            }
        }
    }
}

#[test]
fn parameter_names_and_pytorch_round_trip() {
    let reference = RefGru::random(11, 3, 2, 2, 2, 0.5);
    let gru = ours(&reference, &nn::device());
    let names: Vec<(String, Vec<usize>)> = nn::named_params(&gru).into_iter().map(|(n, s, _)| (n, s)).collect();
    let mut expected = Vec::new();
    for l in 0..2 {
        let inp = if l == 0 { 3 } else { 4 };
        for d in ["fwd", "bwd"] {
            expected.push((format!("layers.{l}.{d}.w_ih"), vec![inp, 6]));
            expected.push((format!("layers.{l}.{d}.w_hh"), vec![2, 6]));
            expected.push((format!("layers.{l}.{d}.b_ih"), vec![6]));
            expected.push((format!("layers.{l}.{d}.b_hh"), vec![6]));
        }
    }
    assert_eq!(names, expected);

    let dict = reference.pytorch_dict();
    let exported = gru.to_pytorch();
    let shapes = gru.pytorch_shapes();
    assert_eq!(exported.len(), 16);
    assert_eq!(shapes[0], ("weight_ih_l0".to_string(), vec![6, 3]));
    assert_eq!(shapes[5], ("weight_hh_l0_reverse".to_string(), vec![6, 2]));
    for ((name, shape, values), (s_name, s_shape)) in exported.iter().zip(&shapes) {
        assert_eq!((name, shape), (s_name, s_shape));
        assert_eq!(values, &dict[name], "{name} round trip");
    }
}

#[test]
fn load_pytorch_reports_missing_and_misshapen_weights() {
    let gru = init(&GruConfig::new(3, 2, 1, false), &nn::device());
    let err = gru.load_pytorch(|_| None).unwrap_err().to_string();
    assert!(err.contains("weight_ih_l0 is missing"), "{err}");
    let short = [0.0f32; 5];
    let gru = init(&GruConfig::new(3, 2, 1, false), &nn::device());
    let err = gru.load_pytorch(|_| Some(&short[..])).unwrap_err().to_string();
    assert!(err.contains("weight_ih_l0 has 5 values, expected 18"), "{err}");
}

#[test]
fn config_validation_and_init() {
    for (cfg, field) in [
        (GruConfig::new(0, 4, 1, true), "gru.input"),
        (GruConfig::new(4, 0, 1, true), "gru.hidden"),
        (GruConfig::new(4, 4, 0, true), "gru.layers"),
    ] {
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains(field) && err.contains("fix:"), "{err}");
        assert!(cfg.init(&nn::device()).is_err());
    }
    let cfg = GruConfig::new(5, 16, 2, true);
    assert_eq!(cfg.output_size(), 32);
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<GruConfig>(&json).unwrap(), cfg);

    // PyTorch's U(−1/√H, 1/√H), reproducible through nn::init_seeded.
    let device = nn::device();
    let a = nn::init_seeded(&device, 3, |d| cfg.init(d).unwrap());
    let b = nn::init_seeded(&device, 3, |d| cfg.init(d).unwrap());
    assert_eq!(a.config(), cfg);
    let k = 1.0 / 4.0;
    let (pa, pb) = (nn::named_params(&a), nn::named_params(&b));
    for ((name, _, va), (_, _, vb)) in pa.iter().zip(&pb) {
        assert_eq!(va, vb, "{name} differs between two inits with the same seed");
        assert!(va.iter().all(|v| v.abs() <= k), "{name} outside ±1/√H");
        let spread = va.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(spread > 0.8 * k, "{name} does not fill ±1/√H (max |w| = {spread})");
    }
}

/// burn's `BiGru` with `reset_after = true` (its default) uses the same equations as PyTorch, so
/// with our weights copied gate by gate (burn: update = z, reset = r, new = n; one `Linear` pair
/// each) two stacked `BiGru`s must agree with our 2-layer GRU.
#[test]
fn matches_burns_bigru() {
    let (batch, time, input, hidden) = (2, 7, 3, 4);
    let reference = RefGru::random(12, input, hidden, 2, 2, 0.8);
    let device = nn::device();
    let gru = ours(&reference, &device);

    let linear = |w: &[f64], b: &[f64], rows: std::ops::Range<usize>, cols: usize| {
        // PyTorch rows `rows` of a [3H, cols] matrix, transposed to burn's [cols, H].
        let mut t = vec![0.0f32; cols * rows.len()];
        for (j, row) in rows.clone().enumerate() {
            for c in 0..cols {
                t[c * rows.len() + j] = w[row * cols + c] as f32;
            }
        }
        Linear {
            weight: Param::from_tensor(nn::tensor_from(&t, [cols, rows.len()], &device)),
            bias: Some(Param::from_tensor(nn::tensor_from(&f32s(&b[rows]), [hidden], &device))),
        }
    };
    let mut stack: Vec<BiGru> = Vec::new();
    for l in 0..2 {
        let inp = if l == 0 { input } else { 2 * hidden };
        // Every parameter is replaced below, so burn's lazy initialisers never draw.
        let mut bigru = BiGruConfig::new(inp, hidden, true).init(&device);
        for d in 0..2 {
            let w = &reference.weights[l * 2 + d];
            let g = if d == 0 { &mut bigru.forward } else { &mut bigru.reverse };
            for (gate, controller) in [(0, &mut g.reset_gate), (1, &mut g.update_gate), (2, &mut g.new_gate)] {
                let rows = gate * hidden..(gate + 1) * hidden;
                controller.input_transform = linear(&w.w_ih, &w.b_ih, rows.clone(), inp);
                controller.hidden_transform = linear(&w.w_hh, &w.b_hh, rows, hidden);
            }
        }
        stack.push(bigru);
    }

    let x = nn::tensor_from(&f32s(&random_vec(13, batch * time * input, 1.0)), [batch, time, input], &device);
    let (ours_out, ours_hn) = gru.forward(x.clone(), None);
    let (mid, hn0) = stack[0].forward(x, None);
    let (burn_out, hn1) = stack[1].forward(mid, None);
    let burn_hn = Tensor::cat(vec![hn0, hn1], 0);
    let diff = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
    assert!(diff(ours_out, burn_out) <= 1e-5);
    assert!(diff(ours_hn, burn_hn) <= 1e-5);
}

/// The fused kernel (what `forward` runs on flex) against the composed tensor-op implementation:
/// outputs, final states and every gradient, on an odd-sized problem, with and without h0, one
/// and two directions; and the fused forward off autodiff equals the fused forward on it.
#[test]
fn fused_kernel_equals_composed() {
    let (batch, time, input, hidden) = (5, 2 * INPUT_CHUNK + 1, 3, 7);
    let device = nn::device();
    let mut rng = skillrl::rng::seeded(11);
    for (layers, bidirectional, with_h0) in [(2, true, true), (2, true, false), (3, false, true)] {
        let dirs = if bidirectional { 2 } else { 1 };
        let gru = init(&GruConfig::new(input, hidden, layers, bidirectional), &device);
        let x = nn::standard_normal(&mut rng, [batch, time, input], &device).require_grad();
        let h0 = with_h0.then(|| nn::standard_normal(&mut rng, [layers * dirs, batch, hidden], &device).require_grad());
        let r = nn::standard_normal(&mut rng, [batch, time, dirs * hidden], &device);
        let s = nn::standard_normal(&mut rng, [layers * dirs, batch, hidden], &device);
        let case = format!("{layers} layers, {dirs} directions, h0 {with_h0}");

        let run = |forward: Forward| {
            let (out, hn) = forward(&gru, x.clone(), h0.clone());
            let grads = ((out.clone() * r.clone()).sum() + (hn.clone() * s.clone()).sum()).backward();
            let mut values = vec![
                nn::to_vec(out),
                nn::to_vec(hn),
                nn::to_vec(x.grad(&grads).expect("x gets a gradient")),
            ];
            if let Some(h0) = &h0 {
                values.push(nn::to_vec(h0.grad(&grads).expect("h0 gets a gradient")));
            }
            for layer in &gru.layers {
                for dir in std::iter::once(&layer.fwd).chain(layer.bwd.as_ref()) {
                    values.push(nn::to_vec(dir.w_ih.grad(&grads).expect("w_ih gets a gradient")));
                    values.push(nn::to_vec(dir.w_hh.grad(&grads).expect("w_hh gets a gradient")));
                    values.push(nn::to_vec(dir.b_ih.grad(&grads).expect("b_ih gets a gradient")));
                    values.push(nn::to_vec(dir.b_hh.grad(&grads).expect("b_hh gets a gradient")));
                }
            }
            values
        };
        let fused = run(Gru::forward);
        let composed = run(Gru::forward_composed);
        for (k, (a, b)) in fused.iter().zip(&composed).enumerate() {
            assert_eq!(a.len(), b.len(), "{case}: value set {k} differs in size");
            let worst = a.iter().zip(b).map(|(p, q)| (p - q).abs() / (1.0 + q.abs())).fold(0.0f32, f32::max);
            assert!(worst < 2e-5, "{case}: value set {k} differs by {worst}");
        }

        let plain = gru.clone().valid();
        let (out, _) = plain.forward(x.clone().without_autodiff(), h0.clone().map(|h| h.without_autodiff()));
        let worst = nn::to_vec(out)
            .iter()
            .zip(&fused[0])
            .map(|(p, q)| (p - q).abs())
            .fold(0.0f32, f32::max);
        assert!(worst == 0.0, "{case}: the fused forward off autodiff differs by {worst}");
    }
}
