//! Batch normalisation over the active sites of a sparse tensor (spconv backbones' `BatchNorm1d`
//! on the feature matrix): statistics over the N rows, per channel.
//!
//! The layer is burn's [`BatchNorm`] applied to `[N, C]` (its parameters, record and train /
//! eval rule; on the CPU backend computed on host buffers by [`super::norm_host`]): batch
//! statistics (and running-stat updates) on an autodiff device with the layer in training
//! mode, running statistics otherwise (after `Module::valid()`, or on a plain device). burn
//! updates the running variance with the biased batch variance where PyTorch uses the unbiased
//! one (a factor `N / (N - 1)`, negligible at thousands of sites).

use burn::config::Config;
use burn::module::{Module, RunningState};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Tensor, TensorData};

use super::error::SparseError;
use super::tensor::SparseTensor;

/// Configuration of [`SparseBatchNorm`]; defaults are OpenPCDet's sparse backbones'
/// (`BatchNorm1d(eps = 1e-3, momentum = 0.01)`).
#[derive(Config, Debug)]
pub struct SparseBatchNormConfig {
    /// Channels.
    pub num_features: usize,
    /// Added to the variance.
    #[config(default = 1e-3)]
    pub epsilon: f64,
    /// Running-stat update weight: `running = (1 - m) running + m batch`.
    #[config(default = 0.01)]
    pub momentum: f64,
}

impl SparseBatchNormConfig {
    /// Builds the layer; an error for zero channels, a non-positive epsilon or a momentum
    /// outside `[0, 1]`.
    pub fn init(&self, device: &Device) -> Result<SparseBatchNorm, SparseError> {
        if self.num_features == 0 {
            return Err(SparseError::NotPositive {
                what: "batch norm num_features",
                values: vec![0],
            });
        }
        let epsilon_ok = self.epsilon.is_finite() && self.epsilon > 0.0;
        let momentum_ok = self.momentum.is_finite() && (0.0..=1.0).contains(&self.momentum);
        if !epsilon_ok || !momentum_ok {
            return Err(SparseError::BadParameter {
                what: "batch norm epsilon / momentum",
                value: format!("{} / {}", self.epsilon, self.momentum),
            });
        }
        let norm = BatchNormConfig::new(self.num_features)
            .with_epsilon(self.epsilon)
            .with_momentum(self.momentum)
            .init(device);
        Ok(SparseBatchNorm { norm })
    }
}

/// Batch norm over active sites.
#[derive(Module, Debug)]
pub struct SparseBatchNorm {
    /// The dense layer applied to the `[N, C]` features.
    pub norm: BatchNorm,
}

impl SparseBatchNorm {
    /// Normalises the features; a tensor with no sites passes through (and leaves the running
    /// statistics alone).
    pub fn forward<const S: usize>(
        &self,
        input: SparseTensor<S>,
    ) -> Result<SparseTensor<S>, SparseError> {
        let [c] = self.norm.gamma.dims();
        if input.channels() != c {
            return Err(SparseError::Channels {
                layer: "sparse batch norm",
                expected: c,
                got: input.channels(),
            });
        }
        if input.is_empty() {
            return Ok(input);
        }
        input.map_features(|f| batch_norm_rows(&self.norm, f))
    }
}

/// burn's [`BatchNorm::forward`] on `[N, C]` rows (batch statistics and a running-stat update on
/// an autodiff device in training mode, running statistics otherwise), on host buffers on the
/// CPU backend ([`super::norm_host`]), through burn's layer on any other device. The detectors'
/// row heads use it too.
pub fn batch_norm_rows(n: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    // burn's layer for other devices, and for no rows (whose statistics it defines).
    if !super::conv::on_host(&x) || x.dims()[0] == 0 {
        return n.forward(x);
    }
    let host = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().ok();
    if x.is_autodiff() && n.training.is_enabled() {
        let Some((out, mean, var)) =
            super::norm_host::batch_norm_train(&x, &n.gamma.val(), &n.beta.val(), n.epsilon)
        else {
            return n.forward(x);
        };
        // The running statistics exactly as burn's layer updates them.
        let device = x.device();
        let c = mean.len();
        let stat = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [c]), &device);
        let update = |running: &RunningState<Tensor<1>>, batch: Vec<f32>| {
            let value = running
                .value_sync()
                .to_device(&device)
                .mul_scalar(1.0 - n.momentum)
                .add(stat(batch).mul_scalar(n.momentum));
            running.update(value.detach());
        };
        update(&n.running_mean, mean);
        update(&n.running_var, var);
        return out;
    }
    if x.is_autodiff() {
        return n.forward(x);
    }
    // Inference: the running statistics folded into a per-channel scale and shift, two
    // broadcast ops (in place on a uniquely held input) instead of burn's four.
    let (Some(gamma), Some(beta), Some(mean), Some(var)) = (
        host(n.gamma.val()),
        host(n.beta.val()),
        host(n.running_mean.value()),
        host(n.running_var.value()),
    ) else {
        return n.forward(x);
    };
    let (scale, shift) = super::norm_host::fold(&gamma, &beta, &mean, &var, n.epsilon);
    let device = x.device();
    let row = |v: Vec<f32>| {
        let c = v.len();
        Tensor::<2>::from_data(TensorData::new(v, [1, c]), &device)
    };
    x.mul(row(scale)).add(row(shift))
}
