//! Consistency distillation of the EDM teacher into a one-step student (Song et al. 2023,
//! "Consistency Models", Algorithm 2 with the Heun ODE solver; paper Sec. 3.4 and 4.5;
//! ALGORITHMS.md 5), over the same [`ConditionalNet`]. The library pieces only: the
//! boundary-condition parameterisation, the per-step distillation loss and the samplers; the
//! training loop (student initialised from the teacher, EMA target `mu = 0.95`, checkpoints)
//! belongs to the trainer.

use burn::config::Config;
use burn::tensor::Tensor;
use rand::Rng;

use crate::edm::{EdmConfig, Sampled, karras_sigmas};
use crate::noise;
use crate::unet::{ConditionalNet, NetError};

/// Consistency-model constants (Song et al. and the paper's teacher schedule).
#[derive(Config, Debug, PartialEq)]
pub struct ConsistencyConfig {
    #[config(default = 0.5)]
    pub sigma_data: f64,
    /// The boundary sigma where `f(x, smin) = x` (the teacher's smallest sigma, 0.002).
    #[config(default = 0.002)]
    pub sigma_min: f64,
    #[config(default = 80.0)]
    pub sigma_max: f64,
    #[config(default = 7.0)]
    pub rho: f64,
    /// N: the teacher's Karras sigmas the distillation steps between (the paper's 40).
    #[config(default = 40)]
    pub steps: usize,
    /// EMA rate of the target network (Song et al. CD: 0.95), for the trainer.
    #[config(default = 0.95)]
    pub ema: f64,
}

impl ConsistencyConfig {
    /// `c_skip = sd^2 / ((s - smin)^2 + sd^2)`: 1 at `s = smin`.
    pub fn c_skip(&self, s: f64) -> f64 {
        let sd2 = self.sigma_data * self.sigma_data;
        sd2 / ((s - self.sigma_min).powi(2) + sd2)
    }

    /// `c_out = (s - smin) sd / sqrt(s^2 + sd^2)`: 0 at `s = smin`.
    pub fn c_out(&self, s: f64) -> f64 {
        (s - self.sigma_min) * self.sigma_data / (s * s + self.sigma_data * self.sigma_data).sqrt()
    }

    /// `c_in = 1 / sqrt(s^2 + sd^2)` (as EDM, so the student starts from the teacher's `F`).
    pub fn c_in(&self, s: f64) -> f64 {
        1.0 / (s * s + self.sigma_data * self.sigma_data).sqrt()
    }

    /// `c_noise = ln(s) / 4` (as EDM).
    pub fn c_noise(&self, s: f64) -> f64 {
        s.ln() / 4.0
    }

    /// The N distillation sigmas `t_0 = smax > ... > t_{N-1} = smin` (no trailing 0).
    pub fn sigmas(&self) -> Vec<f64> {
        let mut t = karras_sigmas(self.steps, self.sigma_min, self.sigma_max, self.rho);
        t.pop();
        t
    }

    /// `f(x, s) = c_skip(s) x + c_out(s) F(c_in(s) x, c_noise(s))`, one sigma per sample.
    pub fn consistency_fn<N: ConditionalNet>(
        &self,
        net: &N,
        x: Tensor<4>,
        sigma: &[f64],
        cond: Tensor<4>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        if sigma.iter().any(|&s| !s.is_finite() || s < self.sigma_min) {
            return Err(NetError::Argument(format!(
                "consistency sigmas must be >= sigma_min = {}: {sigma:?}",
                self.sigma_min
            )));
        }
        crate::edm::preconditioned(net, x, sigma, cond, views, |s| {
            [self.c_skip(s), self.c_out(s), self.c_in(s), self.c_noise(s)]
        })
    }

    /// One-step generation `f(smax z, smax)` (NFE 1), clamped.
    pub fn sample_one_step<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Sampled, NetError> {
        self.sample_multistep(net, cond, views, &[], rng)
    }

    /// Multi-step consistency sampling (Song et al. Algorithm 1): `x = f(smax z, smax)`, then
    /// for each `tau` (decreasing, in (smin, smax)): `x = f(x + sqrt(tau^2 - smin^2) z, tau)`.
    /// NFE = 1 + taus; clamped.
    pub fn sample_multistep<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        taus: &[f64],
        rng: &mut impl Rng,
    ) -> Result<Sampled, NetError> {
        check_taus(taus, self.sigma_min, self.sigma_max)?;
        let d = cond.device();
        let z: Vec<Tensor<4>> = (0..=taus.len())
            .map(|_| noise::normal(cond.dims(), rng, &d))
            .collect();
        self.sample_multistep_from(net, cond, views, taus, z)
    }

    /// [`Self::sample_multistep`] from the unit Gaussian noise given by the caller (the
    /// condition's shape each): `z[0]` for the first step, `z[i + 1]` for `taus[i]`.
    pub fn sample_multistep_from<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        taus: &[f64],
        z: Vec<Tensor<4>>,
    ) -> Result<Sampled, NetError> {
        check_taus(taus, self.sigma_min, self.sigma_max)?;
        if z.len() != 1 + taus.len() {
            return Err(NetError::Argument(format!(
                "multi-step sampling with {} taus takes {} noise tensors, got {}",
                taus.len(),
                1 + taus.len(),
                z.len()
            )));
        }
        let b = views.len();
        let smax = self.sigma_max;
        let mut z = z.into_iter();
        let z0 = z.next().expect("one noise tensor at least");
        let mut x = self.consistency_fn(net, z0 * smax, &vec![smax; b], cond.clone(), views)?;
        for (&tau, z) in taus.iter().zip(z) {
            x = x.clamp(-1.0, 1.0);
            let xt = x + z * (tau * tau - self.sigma_min * self.sigma_min).sqrt();
            x = self.consistency_fn(net, xt, &vec![tau; b], cond.clone(), views)?;
        }
        Ok(Sampled {
            x: x.clamp(-1.0, 1.0),
            nfe: 1 + taus.len(),
        })
    }

    /// One consistency-distillation loss (Song et al. Algorithm 2):
    /// `n ~ U{0..N-2}` per sample, then `z ~ N(0, I)`, both drawn from `rng` in that order, and
    /// [`Self::distillation_loss_at`].
    #[allow(clippy::too_many_arguments)]
    pub fn distillation_loss<T: ConditionalNet, S: ConditionalNet, E: ConditionalNet>(
        &self,
        edm: &EdmConfig,
        teacher: &T,
        student: &S,
        target: &E,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Tensor<1>, NetError> {
        if self.steps < 2 {
            return Err(NetError::Argument(
                "distillation needs N >= 2 sigmas".into(),
            ));
        }
        let b = x0.dims()[0];
        let n: Vec<usize> = (0..b)
            .map(|_| rng.random_range(0..self.steps - 1))
            .collect();
        let z = noise::normal(x0.dims(), rng, &x0.device());
        self.distillation_loss_at(edm, teacher, student, target, x0, cond, views, &n, z)
    }

    /// The consistency-distillation loss for given sigma indices `n` (one per sample, each in
    /// `0..N-1`, into [`Self::sigmas`]) and noise `z`: `x_t = x0 + t_n z`; one teacher Heun step
    /// from `t_n` to `t_{n+1}` without gradient, `x2 = x_t + (t_{n+1} - t_n) (d + d') / 2`; loss
    /// `mean ||f_theta(x_t, t_n) - stopgrad f_theta-(x2, t_{n+1})||^2`.
    ///
    /// `teacher` (EDM preconditioning by `edm`) and `target` (the EMA copy of the student) are
    /// best passed as `valid()` modules: their outputs are taken off the graph either way.
    /// Only `student` gets gradients.
    #[allow(clippy::too_many_arguments)]
    pub fn distillation_loss_at<T: ConditionalNet, S: ConditionalNet, E: ConditionalNet>(
        &self,
        edm: &EdmConfig,
        teacher: &T,
        student: &S,
        target: &E,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        n: &[usize],
        z: Tensor<4>,
    ) -> Result<Tensor<1>, NetError> {
        if self.steps < 2 {
            return Err(NetError::Argument(
                "distillation needs N >= 2 sigmas".into(),
            ));
        }
        let b = x0.dims()[0];
        if n.len() != b || z.dims() != x0.dims() {
            return Err(NetError::Shape(format!(
                "distillation loss: x0 {:?}, noise {:?}, {} sigma indices",
                x0.dims(),
                z.dims(),
                n.len()
            )));
        }
        if let Some(&i) = n.iter().find(|&&i| i + 1 >= self.steps) {
            return Err(NetError::Argument(format!(
                "distillation sigma index {i}: must be below N - 1 = {} (it steps to index i + 1)",
                self.steps - 1
            )));
        }
        let sig = self.sigmas();
        let t_n: Vec<f64> = n.iter().map(|&i| sig[i]).collect();
        let t_n1: Vec<f64> = n.iter().map(|&i| sig[i + 1]).collect();
        let d = x0.device();
        // x_t = x0 + t_n z.
        let xt = x0 + z * noise::per_sample(&t_n, &d);
        // Teacher Heun step t_n -> t_{n+1}, off the graph.
        let (xp, cp) = (xt.clone().inner(), cond.clone().inner());
        let pd = xp.device();
        let dt = noise::per_sample(
            &t_n.iter()
                .zip(&t_n1)
                .map(|(a, b)| b - a)
                .collect::<Vec<_>>(),
            &pd,
        );
        let den = edm
            .denoise(teacher, xp.clone(), &t_n, cp.clone(), views)?
            .inner();
        let dx = (xp.clone() - den) / noise::per_sample(&t_n, &pd);
        let euler = xp.clone() + dx.clone() * dt.clone();
        let den2 = edm
            .denoise(teacher, euler.clone(), &t_n1, cp.clone(), views)?
            .inner();
        let dx2 = (euler - den2) / noise::per_sample(&t_n1, &pd);
        let x2 = xp + (dx + dx2) * dt * 0.5;
        // stopgrad f_theta-(x2, t_{n+1}).
        let goal = self
            .consistency_fn(target, x2, &t_n1, cp, views)?
            .inner()
            .detach();
        let pred = self.consistency_fn(student, xt, &t_n, cond, views)?;
        let goal = if pred.is_autodiff() {
            goal.autodiff()
        } else {
            goal
        };
        Ok((pred - goal).powi_scalar(2).mean())
    }
}

/// Multi-step taus must decrease inside `(sigma_min, sigma_max)`.
fn check_taus(taus: &[f64], sigma_min: f64, sigma_max: f64) -> Result<(), NetError> {
    if taus.iter().any(|&t| !(t > sigma_min && t < sigma_max))
        || taus.windows(2).any(|w| w[1] >= w[0])
    {
        return Err(NetError::Argument(format!(
            "multi-step taus must decrease inside (sigma_min, sigma_max): {taus:?}"
        )));
    }
    Ok(())
}
