//! Seeded noise for training and sampling (Sec. 3.4): every random draw of the generative
//! formulations goes through a caller-owned `rand` RNG, so a run with the same seed draws the
//! same noise on any backend (burn's `Tensor::random` uses a global RNG instead).

use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;

/// One N(0, 1) draw: Box-Muller on two uniforms, `sqrt(-2 ln u1) cos(2 pi u2)`, with
/// `u1` in (0, 1] so the logarithm is finite.
pub fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `[B, 1, R, R]`-style tensor of i.i.d. N(0, 1) draws.
pub fn normal<const D: usize>(shape: [usize; D], rng: &mut impl Rng, device: &Device) -> Tensor<D> {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| standard_normal(rng) as f32).collect();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// `n` i.i.d. N(mean, std^2) draws (host side, f64).
pub fn normal_vec(n: usize, mean: f64, std: f64, rng: &mut impl Rng) -> Vec<f64> {
    (0..n).map(|_| mean + std * standard_normal(rng)).collect()
}

/// `[B]` per-sample scalars broadcast over `[B, 1, 1, 1]`.
pub fn per_sample(values: &[f64], device: &Device) -> Tensor<4> {
    let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
    Tensor::from_data(TensorData::new(v, [values.len(), 1, 1, 1]), device)
}

/// `[B]` per-sample scalars as a rank-1 tensor (noise labels).
pub fn labels(values: &[f64], device: &Device) -> Tensor<1> {
    let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
    Tensor::from_data(TensorData::new(v, [values.len()]), device)
}
