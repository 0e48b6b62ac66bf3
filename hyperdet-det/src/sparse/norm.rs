//! Batch normalisation over the active sites of a sparse tensor (spconv backbones' `BatchNorm1d`
//! on the feature matrix): statistics over the N rows, per channel.
//!
//! The layer is burn's [`BatchNorm`] applied to `[N, C]`, so train / eval follow burn: batch
//! statistics (and running-stat updates) on an autodiff device with the layer in training
//! mode, running statistics otherwise (after `Module::valid()`, or on a plain device). burn
//! updates the running variance with the biased batch variance where PyTorch uses the unbiased
//! one (a factor `N / (N - 1)`, negligible at thousands of sites).

use burn::config::Config;
use burn::module::Module;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::Device;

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
        input.map_features(|f| self.norm.forward(f))
    }
}
