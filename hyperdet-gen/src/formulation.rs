//! The generative formulations behind one type: EDM diffusion ([`crate::edm`]), flow matching
//! ([`crate::flow`]) and a distilled consistency model ([`crate::consistency`]), each with its
//! training loss, its sampler, its network evaluations per sample (NFE) and the cost of a
//! sample.
//!
//! Every sampler takes its unit Gaussian noise as an argument ([`Formulation::sample_from`],
//! [`Formulation::noise_draws`] tensors of the condition's shape): a caller that draws noise
//! per keyframe (so that a keyframe's sample does not depend on its batch) runs the very
//! sampler the tests hold against closed forms; [`Formulation::sample`] draws it from an RNG.

use burn::tensor::Tensor;
use rand::Rng;

use crate::consistency::ConsistencyConfig;
use crate::edm::{EdmConfig, Sampled};
use crate::flops::unet_cost;
use crate::flow::FlowConfig;
use crate::noise;
use crate::unet::{ConditionalNet, NetError, UNetConfig};

/// A generative formulation with its constants.
#[derive(Debug, Clone)]
pub enum Formulation {
    /// EDM diffusion, the Heun sampler over the Karras schedule: NFE = 2 steps - 1.
    Edm(EdmConfig),
    /// Flow matching on the straight path, Euler steps: NFE = steps.
    Flow(FlowConfig),
    /// A distilled consistency model: `f(smax z, smax)`, then one more step per `tau`
    /// (decreasing, inside `(sigma_min, sigma_max)`): NFE = 1 + taus.
    Consistency {
        cm: ConsistencyConfig,
        taus: Vec<f64>,
    },
}

impl Formulation {
    /// `edm`, `flow` or `consistency`.
    pub fn name(&self) -> &'static str {
        match self {
            Formulation::Edm(_) => "edm",
            Formulation::Flow(_) => "flow",
            Formulation::Consistency { .. } => "consistency",
        }
    }

    /// Network evaluations per view of one sample.
    pub fn nfe(&self) -> usize {
        match self {
            Formulation::Edm(e) => (2 * e.steps).saturating_sub(1),
            Formulation::Flow(f) => f.steps,
            Formulation::Consistency { taus, .. } => 1 + taus.len(),
        }
    }

    /// How many noise tensors (each of the condition's shape) a sample takes.
    pub fn noise_draws(&self) -> usize {
        match self {
            Formulation::Edm(_) | Formulation::Flow(_) => 1,
            Formulation::Consistency { taus, .. } => 1 + taus.len(),
        }
    }

    /// Analytic GFLOPs of one sample of `views` views at `resolution` px: NFE evaluations of
    /// `unet` per view, norms included.
    pub fn gflops(
        &self,
        unet: &UNetConfig,
        resolution: usize,
        views: usize,
    ) -> Result<f64, NetError> {
        Ok(unet_cost(unet, resolution, true)?.gflops() * views as f64 * self.nfe() as f64)
    }

    /// One training loss (EDM: log-normal sigmas, flow matching: uniform times, and their
    /// Gaussian noise, from `rng`). A consistency model is distilled from its teacher
    /// ([`ConsistencyConfig::distillation_loss`]), not trained alone: an error.
    pub fn loss<N: ConditionalNet>(
        &self,
        net: &N,
        x0: Tensor<4>,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Tensor<1>, NetError> {
        match self {
            Formulation::Edm(e) => e.loss(net, x0, cond, views, rng),
            Formulation::Flow(f) => f.loss(net, x0, cond, views, rng),
            Formulation::Consistency { .. } => Err(NetError::Argument(
                "a consistency model is distilled from its teacher (ConsistencyConfig::distillation_loss)".into(),
            )),
        }
    }

    /// Samples target views for `cond` (`[B, 1, R, R]`, one view index per row) from the
    /// unit Gaussian noise `z` ([`Self::noise_draws`] tensors of `cond`'s shape). Pass the
    /// net's `valid()` copy to avoid recording a graph.
    pub fn sample_from<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        z: Vec<Tensor<4>>,
    ) -> Result<Sampled, NetError> {
        if z.len() != self.noise_draws() {
            return Err(NetError::Argument(format!(
                "the {} sampler takes {} noise tensors, got {}",
                self.name(),
                self.noise_draws(),
                z.len()
            )));
        }
        match self {
            Formulation::Edm(e) => e.sample_from(net, cond, views, one(z)),
            Formulation::Flow(f) => f.sample_from(net, cond, views, one(z)),
            Formulation::Consistency { cm, taus } => {
                cm.sample_multistep_from(net, cond, views, taus, z)
            }
        }
    }

    /// [`Self::sample_from`] with the noise drawn from `rng`, tensor after tensor.
    pub fn sample<N: ConditionalNet>(
        &self,
        net: &N,
        cond: Tensor<4>,
        views: &[usize],
        rng: &mut impl Rng,
    ) -> Result<Sampled, NetError> {
        let d = cond.device();
        let z = (0..self.noise_draws())
            .map(|_| noise::normal(cond.dims(), rng, &d))
            .collect();
        self.sample_from(net, cond, views, z)
    }
}

/// The one tensor of a one-draw sampler (the count is checked by the caller).
fn one(z: Vec<Tensor<4>>) -> Tensor<4> {
    z.into_iter().next().expect("one noise tensor")
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// `F = 0`: EDM's denoiser and the consistency function are `c_skip(s) x`, flow's
    /// velocity 0.
    struct ZeroNet;

    impl ConditionalNet for ZeroNet {
        fn forward_net(
            &self,
            x: Tensor<4>,
            _c: Tensor<4>,
            _n: Tensor<1>,
            _v: &[usize],
        ) -> Result<Tensor<4>, NetError> {
            Ok(x.zeros_like())
        }
    }

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    fn all() -> [Formulation; 3] {
        [
            Formulation::Edm(EdmConfig::new().with_steps(3)),
            Formulation::Flow(FlowConfig::new().with_steps(4)),
            Formulation::Consistency {
                cm: ConsistencyConfig::new(),
                taus: vec![2.0, 0.5],
            },
        ]
    }

    #[test]
    fn nfe_and_noise_draws_are_the_samplers_closed_forms() {
        let [edm, flow, cm] = all();
        // Heun over 3 steps: two evaluations per step but the last (Euler to 0).
        assert_eq!((edm.nfe(), edm.noise_draws(), edm.name()), (5, 1, "edm"));
        assert_eq!(
            (flow.nfe(), flow.noise_draws(), flow.name()),
            (4, 1, "flow")
        );
        assert_eq!(
            (cm.nfe(), cm.noise_draws(), cm.name()),
            (3, 3, "consistency")
        );
    }

    #[test]
    fn sampling_from_given_noise_is_sampling_from_the_rng() {
        let d = Device::flex();
        let cond = Tensor::<4>::zeros([3, 1, 4, 4], &d);
        let views = [0, 1, 2];
        for f in all() {
            let a = f
                .sample(
                    &ZeroNet,
                    cond.clone(),
                    &views,
                    &mut ChaCha8Rng::seed_from_u64(9),
                )
                .unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let z = (0..f.noise_draws())
                .map(|_| noise::normal([3, 1, 4, 4], &mut rng, &d))
                .collect();
            let b = f.sample_from(&ZeroNet, cond.clone(), &views, z).unwrap();
            assert_eq!(a.nfe, f.nfe(), "{}", f.name());
            assert_eq!(b.nfe, f.nfe(), "{}", f.name());
            assert_eq!(values(a.x), values(b.x), "{}", f.name());
        }
    }

    #[test]
    fn the_consistency_sampler_is_song_et_al_algorithm_1() {
        // With F = 0, f(x, s) = c_skip(s) x: x1 = clamp(c_skip(smax) smax z0), then
        // clamp(c_skip(tau) (x1 + sqrt(tau^2 - smin^2) z1)).
        let cm = ConsistencyConfig::new();
        let tau = 1.5;
        let d = Device::flex();
        let z0: Vec<f32> = (0..16).map(|i| (i as f32 - 7.5) * 0.01).collect();
        let z1: Vec<f32> = (0..16).map(|i| ((i * 7) % 16) as f32 * 0.3 - 2.0).collect();
        let t = |v: &[f32]| Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 1, 4, 4]), &d);
        let f = Formulation::Consistency {
            cm: cm.clone(),
            taus: vec![tau],
        };
        let s = f
            .sample_from(&ZeroNet, t(&[0.0; 16]), &[0], vec![t(&z0), t(&z1)])
            .unwrap();
        let (k0, k1) = (cm.c_skip(cm.sigma_max), cm.c_skip(tau));
        let sd = (tau * tau - cm.sigma_min * cm.sigma_min).sqrt();
        let want: Vec<f64> = z0
            .iter()
            .zip(&z1)
            .map(|(&a, &b)| {
                let x1 = (k0 * cm.sigma_max * a as f64).clamp(-1.0, 1.0);
                (k1 * (x1 + sd * b as f64)).clamp(-1.0, 1.0)
            })
            .collect();
        for (g, w) in values(s.x).iter().zip(&want) {
            assert!((*g as f64 - w).abs() < 1e-5, "{g} vs {w}");
        }
        assert_eq!(s.nfe, 2);
    }

    #[test]
    fn a_wrong_noise_count_and_a_consistency_loss_are_errors() {
        let d = Device::flex();
        let cond = Tensor::<4>::zeros([1, 1, 4, 4], &d);
        for f in all() {
            let z = vec![cond.clone(); f.noise_draws() + 1];
            assert!(f.sample_from(&ZeroNet, cond.clone(), &[0], z).is_err());
        }
        let [_, _, cm] = all();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(
            cm.loss(&ZeroNet, cond.clone(), cond, &[0], &mut rng)
                .is_err()
        );
    }
}
