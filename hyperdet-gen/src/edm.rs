//! EDM diffusion (Karras et al. 2022, "Elucidating the Design Space of Diffusion-Based
//! Generative Models"; paper Sec. 3.4; ALGORITHMS.md 5): preconditioning, training loss, noise
//! schedule and the deterministic Heun sampler, over any [`ConditionalNet`]. Equations are
//! from EDM Table 1 and Algorithm 1 (NVlabs/edm `training/networks.py` `EDMPrecond`,
//! `training/loss.py` `EDMLoss`, `generate.py` `edm_sampler` with `S_churn = 0`).
//!
//! Occupancy views are in {-1, 1}; sampled views are clamped to [-1, 1].
//! The loss is the mean over all elements (EDM sums over pixels and averages over the batch:
//! a constant factor, which Adam does not see); with this convention the optimal denoiser of
//! Gaussian data has expected loss exactly 1 at every sigma (the test `edm_weighting_*`).

use burn::config::Config;
use burn::tensor::Tensor;
use rand::Rng;

use crate::noise;
use crate::unet::{ConditionalNet, NetError};

/// EDM's constants (the defaults are the paper's and EDM's).
#[derive(Config, Debug, PartialEq)]
pub struct EdmConfig {
    /// Standard deviation of the data (EDM 0.5).
    #[config(default = 0.5)]
    pub sigma_data: f64,
    /// Mean of ln sigma during training (EDM P_mean -1.2).
    #[config(default = -1.2)]
    pub p_mean: f64,
    /// Standard deviation of ln sigma during training (EDM P_std 1.2).
    #[config(default = 1.2)]
    pub p_std: f64,
    /// Smallest sampling sigma (EDM 0.002).
    #[config(default = 0.002)]
    pub sigma_min: f64,
    /// Largest sampling sigma (EDM 80).
    #[config(default = 80.0)]
    pub sigma_max: f64,
    /// Schedule exponent (EDM 7).
    #[config(default = 7.0)]
    pub rho: f64,
    /// Sampling steps N (the paper's teacher: 40, NFE 79).
    #[config(default = 40)]
    pub steps: usize,
}

/// A sampler's output: the sample clamped to [-1, 1] and the number of network evaluations.
#[derive(Debug, Clone)]
pub struct Sampled {
    pub x: Tensor<4>,
    pub nfe: usize,
}

/// `D(x; sigma)` for one sigma shared by the batch (what a sampler needs); closures
/// `Fn(Tensor<4>, f64) -> Result<Tensor<4>, NetError>` are denoisers, so tests plug oracles.
pub trait Denoiser {
    fn denoise(&self, x: Tensor<4>, sigma: f64) -> Result<Tensor<4>, NetError>;
}

impl<F: Fn(Tensor<4>, f64) -> Result<Tensor<4>, NetError>> Denoiser for F {
    fn denoise(&self, x: Tensor<4>, sigma: f64) -> Result<Tensor<4>, NetError> {
        self(x, sigma)
    }
}

/// Karras schedule, `i = 0..N-1`:
/// `t_i = (smax^(1/rho) + i/(N-1) (smin^(1/rho) - smax^(1/rho)))^rho`, then `t_N = 0`
/// (N + 1 values).
pub fn karras_sigmas(n: usize, sigma_min: f64, sigma_max: f64, rho: f64) -> Vec<f64> {
    let (a, b) = (sigma_max.powf(1.0 / rho), sigma_min.powf(1.0 / rho));
    let mut t: Vec<f64> = (0..n)
        .map(|i| {
            let frac = if n > 1 {
                i as f64 / (n - 1) as f64
            } else {
                0.0
            };
            (a + frac * (b - a)).powf(rho)
        })
        .collect();
    t.push(0.0);
    t
}

/// EDM Algorithm 1 (deterministic): `x_0 = t_0 z`; per step
/// `d = (x - D(x; t_i)) / t_i`, `x' = x + (t_{i+1} - t_i) d`; where `t_{i+1} != 0` the Heun
/// correction `x' = x + (t_{i+1} - t_i) (d + d') / 2` with `d' = (x' - D(x'; t_{i+1})) / t_{i+1}`
/// (Euler at the last step): NFE = 2N - 1. `sigmas` ends with 0; the output is clamped.
pub fn heun_sample(
    denoiser: &impl Denoiser,
    z: Tensor<4>,
    sigmas: &[f64],
) -> Result<Sampled, NetError> {
    if sigmas.len() < 2
        || sigmas.windows(2).any(|w| w[1] >= w[0])
        || sigmas[sigmas.len() - 1] != 0.0
    {
        return Err(NetError::Argument(format!(
            "Heun sampler needs a decreasing schedule ending at 0, got {} values",
            sigmas.len()
        )));
    }
    let mut x = z * sigmas[0];
    let mut nfe = 0;
    for w in sigmas.windows(2) {
        let (t, t_next) = (w[0], w[1]);
        let d = (x.clone() - denoiser.denoise(x.clone(), t)?) / t;
        nfe += 1;
        let euler = x.clone() + d.clone() * (t_next - t);
        x = if t_next != 0.0 {
            let d2 = (euler.clone() - denoiser.denoise(euler, t_next)?) / t_next;
            nfe += 1;
            x + (d + d2) * (0.5 * (t_next - t))
        } else {
            euler
        };
    }
    Ok(Sampled {
        x: x.clamp(-1.0, 1.0),
        nfe,
    })
}

impl EdmConfig {
    /// `c_skip = sd^2 / (s^2 + sd^2)`.
    pub fn c_skip(&self, s: f64) -> f64 {
        let sd2 = self.sigma_data * self.sigma_data;
        sd2 / (s * s + sd2)
    }

    /// `c_out = s sd / sqrt(s^2 + sd^2)`.
    pub fn c_out(&self, s: f64) -> f64 {
        s * self.sigma_data / (s * s + self.sigma_data * self.sigma_data).sqrt()
    }

    /// `c_in = 1 / sqrt(s^2 + sd^2)`.
    pub fn c_in(&self, s: f64) -> f64 {
        1.0 / (s * s + self.sigma_data * self.sigma_data).sqrt()
    }

    /// `c_noise = ln(s) / 4` (the network's noise label).
    pub fn c_noise(&self, s: f64) -> f64 {
        s.ln() / 4.0
    }

    /// `lambda(s) = (s^2 + sd^2) / (s sd)^2`.
    pub fn loss_weight(&self, s: f64) -> f64 {
        (s * s + self.sigma_data * self.sigma_data) / (s * self.sigma_data).powi(2)
    }

    /// The Karras schedule of this config (N + 1 values, ending with 0).
    pub fn schedule(&self) -> Vec<f64> {
        karras_sigmas(self.steps, self.sigma_min, self.sigma_max, self.rho)
    }

    /// `D(x; s) = c_skip x + c_out F(c_in x, c_noise)`, one sigma per sample.
    pub fn denoise<N: ConditionalNet>(
        &self,
        net: &N,
        x: Tensor<4>,
        sigma: &[f64],
        cond: Tensor<4>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        if sigma.iter().any(|&s| !s.is_finite() || s <= 0.0) {
            return Err(NetError::Argument(format!(
                "EDM sigmas must be positive: {sigma:?}"
            )));
        }
        preconditioned(net, x, sigma, cond, views, |s| {
            [self.c_skip(s), self.c_out(s), self.c_in(s), self.c_noise(s)]
        })
    }

    /// Training sigmas: `ln s ~ N(P_mean, P_std^2)`.
    pub fn sample_training_sigmas(&self, n: usize, rng: &mut impl Rng) -> Vec<f64> {
        noise::normal_vec(n, self.p_mean, self.p_std, rng)
            .into_iter()
            .map(f64::exp)
            .collect()
    }

    /// `mean lambda(s) ||D(y + n; s) - y||^2` with `n = s * unit_noise` given (the loss at
    /// fixed sigmas, for tests and for the trainer's per-sigma diagnostics).
    pub fn loss_at<N: ConditionalNet>(
        &self,
        net: &N,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        sigma: &[f64],
        unit_noise: Tensor<4>,
    ) -> Result<Tensor<1>, NetError> {
        let d = x0.device();
        if sigma.len() != x0.dims()[0] || unit_noise.dims() != x0.dims() {
            return Err(NetError::Shape(format!(
                "EDM loss: x0 {:?}, noise {:?}, {} sigmas",
                x0.dims(),
                unit_noise.dims(),
                sigma.len()
            )));
        }
        let s = noise::per_sample(sigma, &d);
        let weight = noise::per_sample(
            &sigma
                .iter()
                .map(|&s| self.loss_weight(s))
                .collect::<Vec<_>>(),
            &d,
        );
        // y + n, n ~ N(0, s^2).
        let yn = x0.clone() + unit_noise * s;
        let dn = self.denoise(net, yn, sigma, cond, views)?;
        // lambda(s) ||D(y + n; s) - y||^2.
        Ok(((dn - x0).powi_scalar(2) * weight).mean())
    }

    /// One training loss: sigmas drawn log-normally and Gaussian noise, both from `rng`.
    /// `x0`, `cond`: `[B, 1, R, R]` in {-1, 1}. Returns the scalar loss (differentiable when
    /// the net lives on an autodiff device).
    pub fn loss<N: ConditionalNet>(
        &self,
        net: &N,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Tensor<1>, NetError> {
        let sigma = self.sample_training_sigmas(x0.dims()[0], rng);
        let n = noise::normal(x0.dims(), rng, &x0.device());
        self.loss_at(net, x0, cond, views, &sigma, n)
    }

    /// Samples target views for `cond` (`[B, 1, R, R]`, one view index per row) with the
    /// Heun sampler over this config's schedule: NFE = 2 steps - 1. Pass the net's `valid()`
    /// copy to avoid recording a graph.
    pub fn sample<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Sampled, NetError> {
        let z = noise::normal(cond.dims(), rng, &cond.device());
        self.sample_from(net, cond, views, z)
    }

    /// [`Self::sample`] from the unit Gaussian noise `z` (the condition's shape) given by the
    /// caller, e.g. drawn per keyframe: `x_0 = sigma_max z`, then Heun.
    pub fn sample_from<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        z: Tensor<4>,
    ) -> Result<Sampled, NetError> {
        let b = views.len();
        let den = |x: Tensor<4>, s: f64| self.denoise(net, x, &vec![s; b], cond.clone(), views);
        heun_sample(&den, z, &self.schedule())
    }
}

/// `c_skip(s) x + c_out(s) F(c_in(s) x, c_noise(s); c, view)`, one sigma per sample: the
/// preconditioned wrapper of EDM (Karras et al. 2022, Table 1) that the consistency model
/// shares with its own coefficients. `coeffs(s) = [c_skip, c_out, c_in, c_noise]`.
pub fn preconditioned<N: ConditionalNet>(
    net: &N,
    x: Tensor<4>,
    sigma: &[f64],
    cond: Tensor<4>,
    views: &[usize],
    coeffs: impl Fn(f64) -> [f64; 4],
) -> Result<Tensor<4>, NetError> {
    let d = x.device();
    let c: Vec<[f64; 4]> = sigma.iter().map(|&s| coeffs(s)).collect();
    let col = |i: usize| noise::per_sample(&c.iter().map(|k| k[i]).collect::<Vec<_>>(), &d);
    let (c_skip, c_out, c_in) = (col(0), col(1), col(2));
    let labels: Vec<f64> = c.iter().map(|k| k[3]).collect();
    let f = net.forward_net(x.clone() * c_in, cond, noise::labels(&labels, &d), views)?;
    Ok(x * c_skip + f * c_out)
}
