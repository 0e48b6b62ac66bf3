//! Conditional flow matching (Lipman et al. 2023, "Flow Matching for Generative Modeling",
//! optimal-transport path with sigma_min = 0; paper Sec. 3.4; ALGORITHMS.md 5), over the same
//! [`ConditionalNet`] as EDM. One convention throughout: noise at t = 0, data at t = 1.
//!
//! Time conditioning: the network's noise label is `1000 t` (the DDPM/ADM timestep range the
//! sinusoidal embedding's frequencies `f_i` in `[1e-4, 1]` were designed for). The network
//! input is `x_t` unscaled: on this path its variance stays within [1/2, 1] for unit-variance
//! data, and the views are in {-1, 1}.

use burn::config::Config;
use burn::tensor::Tensor;
use rand::Rng;

use crate::edm::Sampled;
use crate::noise;
use crate::unet::{ConditionalNet, NetError};

/// Noise label fed to the network at time t.
pub const TIME_SCALE: f64 = 1000.0;

/// Flow-matching settings.
#[derive(Config, Debug, PartialEq)]
pub struct FlowConfig {
    /// Euler steps N of the sampler (NFE = N).
    #[config(default = 40)]
    pub steps: usize,
}

/// `v(x, t)` for one t shared by the batch; closures are velocity fields (for oracle tests).
pub trait VelocityField {
    fn velocity(&self, x: Tensor<4>, t: f64) -> Result<Tensor<4>, NetError>;
}

impl<F: Fn(Tensor<4>, f64) -> Result<Tensor<4>, NetError>> VelocityField for F {
    fn velocity(&self, x: Tensor<4>, t: f64) -> Result<Tensor<4>, NetError> {
        self(x, t)
    }
}

/// Euler from `x_0 = eps` at t = 0 to t = 1 in N equal steps:
/// `x_{k+1} = x_k + (1/N) v(x_k, k/N)`; NFE = N; the output is clamped to [-1, 1].
pub fn euler_sample(
    field: &impl VelocityField,
    eps: Tensor<4>,
    steps: usize,
) -> Result<Sampled, NetError> {
    if steps == 0 {
        return Err(NetError::Argument(
            "flow sampler needs at least one step".into(),
        ));
    }
    let dt = 1.0 / steps as f64;
    let mut x = eps;
    for k in 0..steps {
        x = x.clone() + field.velocity(x, k as f64 * dt)? * dt;
    }
    Ok(Sampled {
        x: x.clamp(-1.0, 1.0),
        nfe: steps,
    })
}

impl FlowConfig {
    /// `v(x_t, t, c) = F(x_t, 1000 t; c, view)`, one t per sample.
    pub fn velocity<N: ConditionalNet>(
        &self,
        net: &N,
        x: Tensor<4>,
        t: &[f64],
        cond: Tensor<4>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        let labels: Vec<f64> = t.iter().map(|&t| TIME_SCALE * t).collect();
        let d = x.device();
        net.forward_net(x, cond, noise::labels(&labels, &d), views)
    }

    /// `mean ||v(x_t, t, c) - (x0 - eps)||^2` with `x_t = (1 - t) eps + t x0`, t and eps given.
    pub fn loss_at<N: ConditionalNet>(
        &self,
        net: &N,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        t: &[f64],
        eps: Tensor<4>,
    ) -> Result<Tensor<1>, NetError> {
        if t.len() != x0.dims()[0] || eps.dims() != x0.dims() {
            return Err(NetError::Shape(format!(
                "flow loss: x0 {:?}, noise {:?}, {} times",
                x0.dims(),
                eps.dims(),
                t.len()
            )));
        }
        let tt = noise::per_sample(t, &x0.device());
        // x_t = (1 - t) eps + t x0.
        let xt = eps.clone() * (tt.clone().neg() + 1.0) + x0.clone() * tt;
        let v = self.velocity(net, xt, t, cond, views)?;
        // ||v - (x0 - eps)||^2.
        Ok((v - (x0 - eps)).powi_scalar(2).mean())
    }

    /// One training loss with `t ~ U[0, 1]` and `eps ~ N(0, I)` drawn from `rng`.
    pub fn loss<N: ConditionalNet>(
        &self,
        net: &N,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Tensor<1>, NetError> {
        let b = x0.dims()[0];
        let t: Vec<f64> = (0..b).map(|_| rng.random_range(0.0..1.0)).collect();
        let eps = noise::normal(x0.dims(), rng, &x0.device());
        self.loss_at(net, x0, cond, views, &t, eps)
    }

    /// Samples target views for `cond` with N Euler steps from Gaussian noise (NFE = N).
    pub fn sample<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Sampled, NetError> {
        let eps = noise::normal(cond.dims(), rng, &cond.device());
        self.sample_from(net, cond, views, eps)
    }

    /// [`Self::sample`] from the unit Gaussian noise `eps` (the condition's shape) given by the
    /// caller, e.g. drawn per keyframe.
    pub fn sample_from<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        eps: Tensor<4>,
    ) -> Result<Sampled, NetError> {
        let b = views.len();
        let field = |x: Tensor<4>, t: f64| self.velocity(net, x, &vec![t; b], cond.clone(), views);
        euler_sample(&field, eps, self.steps)
    }
}
