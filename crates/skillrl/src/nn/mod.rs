//! Neural-network building blocks, and the only part of skillrl that talks to burn.
//!
//! Everything else in the crate uses what this module exports, so that a change of burn version
//! (or of framework) stays inside `nn/` (framework-bench.md, "Recommendation").
//!
//! burn 0.22 has no backend type parameter: a [`Tensor`] lives on a [`Device`], and the device
//! decides the backend at run time. [`device`] gives the one skillrl trains on.
//!
//! # Our own flex ops
//!
//! Where profiles showed flex's composed kernels far from this CPU's speed, our own operations
//! replace them, registered through burn's backend-extension mechanism: a whole GRU direction
//! with a hand-written backward pass ([`gru_kernel`]), GELU with its backward pass ([`mod@gelu`]),
//! and the LayerNorm–GELU block with its backward pass ([`mod@norm_gelu`]); their elementwise functions
//! (exp, erf) are [`fastmath`]'s. They run wherever the device is flex ([`flex::runs_on_flex`]);
//! other backends keep burn's ops, and the tests check ours against them. For whole-network
//! inference passes on the host, [`frozen`] copies trained layers into plain arrays.
//!
//! # Determinism
//!
//! burn draws parameter initialisations from **one process-wide RNG** (flex keeps it in a global
//! mutex; [`Device::seed`] replaces it), and its initialisers are **lazy**: `LinearConfig::init`
//! only records a closure, and the random draw happens the first time the parameter is read. So
//! "seed, then init" is not enough for reproducible weights: the draw can happen later, after
//! another thread (another test, say) has used the RNG. [`init_seeded`] therefore seeds, builds,
//! and forces every parameter to materialise, all under one lock. Every burn random draw in
//! skillrl must go through it; noise for sampling should come from [`crate::rng`] via
//! [`standard_normal`] instead, which is deterministic per stream and the same on every backend.

pub mod checkpoint;
pub mod dense;
pub mod embed;
pub mod fastmath;
pub mod flex;
pub mod frozen;
pub mod gaussian;
pub mod gaussian_mlp;
pub mod gelu;
pub mod gru;
pub mod gru_kernel;
pub mod linear;
pub mod mlp;
pub mod norm_gelu;
pub mod optim;

use std::sync::Mutex;

pub use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
pub use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
pub use burn::optim::GradientsParams;
pub use burn::tensor::activation;
pub use burn::tensor::{Bool, Device, Distribution, Gradients, Int, Shape, Tensor, TensorData};

pub use checkpoint::{load, save};
pub use embed::sinusoidal;
pub use frozen::{FrozenLinear, FrozenMlp, FrozenNorm};
pub use gaussian::{DiagGaussian, GaussianHead, GaussianHeadConfig, kl};
pub use gaussian_mlp::{GaussianMlp, GaussianMlpConfig};
pub use gelu::gelu;
pub use gru::{Gru, GruConfig};
pub use linear::{affine, linear};
pub use mlp::{Activation, Mlp, MlpConfig};
pub use norm_gelu::norm_gelu;
pub use optim::{Ema, OptimConfig, OptimKind, Optimizer, Schedule, StepStats, clip_grad_norm, grad_norm};

/// The device skillrl computes on, with autodiff enabled so that the same tensors can be trained.
///
/// Without the `cuda` feature this is burn's pure-Rust `flex` CPU backend (the fastest Rust CPU
/// option for small-net training, framework-bench.md). With `cuda` it is CUDA device 0.
/// Tensors that never need gradients pay almost nothing for the autodiff wrapper, so one device
/// serves training and inference.
pub fn device() -> Device {
    #[cfg(feature = "cuda")]
    let base = Device::cuda(0);
    #[cfg(not(feature = "cuda"))]
    let base = Device::flex();
    base.autodiff()
}

/// `x` `[..., F]` as the `[rows, F]` matrix of its rows.
///
/// Before a network that treats every row alike (a per-step decoder over `[B, H, F]`): burn runs
/// a rank-3 Linear as B products of H rows when that tiles better on a GPU. On flex that packs
/// the weight B times, and the backward pass computes B weight gradients `[B, in, out]` and sums
/// them afterwards; one product of B·H rows does neither (the VAE step took 10–20% less).
pub fn rows<const D: usize>(x: Tensor<D>) -> Tensor<2> {
    let dims = x.dims();
    x.reshape([dims[..D - 1].iter().product(), dims[D - 1]])
}

/// A float tensor of shape `shape` holding `data` (row-major), on `device`.
///
/// # Panics
/// If `data.len()` is not the product of `shape`: a shape bug in the caller, not a data error.
pub fn tensor_from<const D: usize>(data: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    let n: usize = shape.iter().product();
    assert_eq!(
        data.len(),
        n,
        "tensor_from: {} values for shape {shape:?} ({n} elements)",
        data.len()
    );
    Tensor::from_data(TensorData::new(data.to_vec(), shape), device)
}

/// The values of a float tensor, row-major, as f32 (converted if the tensor has another float
/// dtype). Reading back synchronises with the device.
pub fn to_vec<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor.into_data().try_into_vec_as::<f32>().expect("a float tensor converts to f32")
}

/// The single value of a one-element tensor (a loss, say), as f64.
pub fn scalar<const D: usize>(tensor: Tensor<D>) -> f64 {
    let v = to_vec(tensor);
    assert_eq!(v.len(), 1, "scalar: tensor has {} elements, expected 1", v.len());
    f64::from(v[0])
}

/// A tensor of independent N(0, 1) draws from `rng`, on `device`.
///
/// The draws happen on the host from skillrl's own generator, so they depend only on the
/// generator's seed and stream, never on burn's global RNG or on the backend: the reparameterised
/// noise of a run is the same on CPU and GPU.
pub fn standard_normal<const D: usize>(rng: &mut crate::rng::Rng, shape: [usize; D], device: &Device) -> Tensor<D> {
    use rand_distr::{Distribution as _, StandardNormal};
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// Serialises every use of burn's process-wide RNG inside skillrl (see the module docs).
static BURN_RNG: Mutex<()> = Mutex::new(());

/// Builds a module whose random initialisation is a function of `seed` alone.
///
/// Holds a process-wide lock while it seeds burn's RNG for `device`, runs `init`, and reads every
/// parameter once (in the module's field order) so that burn's lazy initialisers draw now, in a
/// fixed order, rather than whenever the parameter is first used. The same seed, device kind and
/// `init` give bit-identical weights; the values differ between backends (CUDA's RNG is not
/// flex's).
///
/// `init` must not itself call [`init_seeded`] (the lock is not re-entrant); build nested
/// modules inside the one `init`. For a fallible build see [`try_init_seeded`].
pub fn init_seeded<M: Module>(device: &Device, seed: u64, init: impl FnOnce(&Device) -> M) -> M {
    try_init_seeded(device, seed, |d| Ok::<M, std::convert::Infallible>(init(d))).unwrap_or_else(|never| match never {})
}

/// [`init_seeded`] for an `init` that returns a `Result` (skillrl's config `init`s validate
/// first): `try_init_seeded(&device, seed, |d| cfg.init(d))?`.
pub fn try_init_seeded<M: Module, E>(device: &Device, seed: u64, init: impl FnOnce(&Device) -> Result<M, E>) -> Result<M, E> {
    // A panic in another init only poisons the guard; the RNG state it protects is reseeded here.
    let _guard = BURN_RNG.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    device.seed(seed);
    let module = init(device)?;
    module.visit(&mut Materialise);
    Ok(module)
}

/// Reads each parameter so that a lazily initialised one draws its values.
struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }

    fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<D, Int>>) {
        let _ = param.val();
    }

    fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<D, Bool>>) {
        let _ = param.val();
    }
}

/// Every float parameter of `module` as `(path, values)`, in field order, where the path is the
/// hierarchical name the checkpoint uses (`layers.0.weight`). For tests and diagnostics.
pub fn named_params<M: Module>(module: &M) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    struct Collect {
        path: Vec<String>,
        out: Vec<(String, Vec<usize>, Vec<f32>)>,
    }
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let dims = t.dims().to_vec();
            self.out.push((self.path.join("."), dims, to_vec(t)));
        }
    }
    let mut c = Collect {
        path: Vec::new(),
        out: Vec::new(),
    };
    module.visit(&mut c);
    c.out
}
