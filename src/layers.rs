//! Building blocks the candle networks share (the NeRF branch, the fusion networks, the
//! differentiable CLIP tower): layers written with ops that all have a backward, and the
//! seeded initialisation of named weights.

use std::collections::HashMap;

use anyhow::Result;
use candle_core::{DType, Device, Tensor, D};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// LayerNorm's ε (PyTorch's and CLIP's).
pub const LN_EPS: f64 = 1e-5;

/// Linear (out, in) weight and (out) bias on the last dimension of any (…, in) tensor.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.broadcast_matmul(&w.t()?)?.broadcast_add(b)
}

/// LayerNorm over the last dimension from differentiable ops (candle-nn's LayerNorm runs a
/// fused op without a backward).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(var + LN_EPS)?.sqrt()?)?;
    normed.broadcast_mul(w)?.broadcast_add(b)
}

/// quick_gelu(x) = x·σ(1.702x) (CLIP's activation), from differentiable ops.
pub fn quick_gelu(x: &Tensor) -> candle_core::Result<Tensor> {
    let denominator = (x.affine(-1.702, 0.0)?.exp()? + 1.0)?;
    x.div(&denominator)
}

/// How a tensor is initialised by [`seeded_tensors`].
#[derive(Debug, Clone, Copy)]
pub enum Init {
    /// U(−b, b), b = 1/√fan_in (PyTorch's Linear and Conv2d default).
    Uniform(usize),
    Ones,
    Zeros,
    /// N(0, σ²) by Box–Muller.
    Normal(f64),
}

/// Seeded weights: ChaCha8 from `seed`, the tensors drawn in the order given, in f64 then
/// cast to `dtype` (smoke runs, tests, training starts).
pub fn seeded_tensors(
    specs: impl IntoIterator<Item = (String, Vec<usize>, Init)>,
    seed: u64,
    dtype: DType,
) -> Result<HashMap<String, Tensor>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tensors = HashMap::new();
    for (name, shape, init) in specs {
        let n: usize = shape.iter().product();
        let values: Vec<f64> = (0..n)
            .map(|_| match init {
                Init::Uniform(fan_in) => (2.0 * rng.random::<f64>() - 1.0) / (fan_in as f64).sqrt(),
                Init::Ones => 1.0,
                Init::Zeros => 0.0,
                Init::Normal(sd) => {
                    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
                    sd * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                }
            })
            .collect();
        tensors.insert(name, Tensor::from_vec(values, shape, &Device::Cpu)?.to_dtype(dtype)?);
    }
    Ok(tensors)
}

/// "(768, 3, 16, 16)": a shape as errors print it.
pub fn shape_text(shape: &[usize]) -> String {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!("({})", dims.join(", "))
}
