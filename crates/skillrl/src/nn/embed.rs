//! Sinusoidal timestep embedding for the diffusion denoiser.

use super::{Tensor, tensor_from};

/// Embeds timesteps `t` (shape `[B]`, the raw integer step as a float, 1..T in the reference) as
/// `[B, dim]`:
///
/// ```text
/// half = dim / 2
/// f_k  = exp(−k · ln(10000) / (half − 1)),   k = 0 .. half−1
/// out  = [sin(t·f_0), …, sin(t·f_{half−1}), cos(t·f_0), …, cos(t·f_{half−1})]
/// ```
///
/// This is the reference's (and diffuser's `SinusoidalPosEmb`) variant: the exponent divides by
/// `half − 1`, so the lowest frequency is exactly 1/10000 (reference-spec.md §3.2: dim 128, 64
/// frequencies, k·ln(10000)/63). The frequencies are computed in f64 on the host and rounded
/// once to f32.
///
/// # Panics
/// If `dim` is odd or less than 4 (the formula needs `half − 1 ≥ 1`).
pub fn sinusoidal(t: Tensor<1>, dim: usize) -> Tensor<2> {
    assert!(
        dim >= 4 && dim.is_multiple_of(2),
        "sinusoidal embedding needs an even dim ≥ 4, got {dim}"
    );
    let half = dim / 2;
    let scale = (10000f64).ln() / (half - 1) as f64;
    let freqs: Vec<f32> = (0..half).map(|k| (-(k as f64) * scale).exp() as f32).collect();
    let device = t.device();
    let [b] = t.dims();
    let freqs = tensor_from(&freqs, [1, half], &device);
    let args = t.reshape([b, 1]) * freqs;
    Tensor::cat(vec![args.clone().sin(), args.cos()], 1)
}
