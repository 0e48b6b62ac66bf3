//! The heatmap focal loss of CornerNet / CenterNet (Law & Deng 2018, eq. 1; OpenPCDet's
//! `neg_loss_cornernet`):
//!
//! `L = -1/N_pos sum { (1 - p)^alpha log p            where y = 1
//!                   { (1 - y)^beta p^alpha log(1 - p) otherwise`
//!
//! with `p` clamped to `[1e-4, 1 - 1e-4]` (OpenPCDet clamps the sigmoid, so the gradient is zero
//! where the clamp is active) and `N_pos` the number of cells with `y = 1` (at least 1: with no
//! positive the negative sum is returned as is).

use burn::tensor::{Tensor, activation};

use super::error::LossError;

/// The focal loss's constants (defaults: alpha 2, beta 4, clamp 1e-4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalLossConfig {
    /// Exponent of the focusing factor.
    pub alpha: f64,
    /// Exponent of the negative weight `(1 - y)^beta` around a peak.
    pub beta: f64,
    /// Predictions are clamped to `[clamp, 1 - clamp]`.
    pub clamp: f64,
}

impl Default for FocalLossConfig {
    fn default() -> Self {
        Self {
            alpha: 2.0,
            beta: 4.0,
            clamp: 1e-4,
        }
    }
}

/// The focal loss of probabilities `pred` against the Gaussian heatmap `target` (same shape,
/// any rank: `[B, C, H, W]` dense, `[N, C]` sparse). Returns a one-element tensor.
pub fn heatmap_focal_loss<const D: usize>(
    pred: Tensor<D>,
    target: Tensor<D>,
    config: &FocalLossConfig,
) -> Result<Tensor<1>, LossError> {
    if pred.dims() != target.dims() {
        return Err(LossError::Shape {
            what: "focal loss target",
            got: target.dims().to_vec(),
            expected: pred.dims().to_vec(),
        });
    }
    let p = pred.clamp(config.clamp, 1.0 - config.clamp);
    let pos = target.clone().equal_elem(1.0).float();
    let neg = target.clone().lower_elem(1.0).float();
    let one_minus_p = p.clone().neg().add_scalar(1.0);
    let pos_loss = p.clone().log() * one_minus_p.clone().powf_scalar(config.alpha) * pos.clone();
    let neg_weight = target.neg().add_scalar(1.0).powf_scalar(config.beta);
    let neg_loss = one_minus_p.log() * p.powf_scalar(config.alpha) * neg_weight * neg;
    let num_pos = pos.sum().clamp_min(1.0);
    Ok((pos_loss.sum() + neg_loss.sum()).neg() / num_pos)
}

/// [`heatmap_focal_loss`] of `sigmoid(logits)` (the heads predict logits).
pub fn heatmap_focal_loss_from_logits<const D: usize>(
    logits: Tensor<D>,
    target: Tensor<D>,
    config: &FocalLossConfig,
) -> Result<Tensor<1>, LossError> {
    heatmap_focal_loss(activation::sigmoid(logits), target, config)
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;

    fn t1(v: &[f32], dev: &Device) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), dev)
    }

    fn value(t: Tensor<1>) -> f64 {
        f64::from(t.into_data().try_to_vec::<f32>().unwrap()[0])
    }

    #[test]
    fn focal_loss_by_hand() {
        let dev = Device::flex().autodiff();
        let pred = t1(&[0.5, 0.2, 0.9, 1e-6], &dev).require_grad();
        let target = t1(&[1.0, 0.5, 0.0, 0.0], &dev);
        let loss = heatmap_focal_loss(pred.clone(), target, &FocalLossConfig::default()).unwrap();
        // Positive 0.5: log(0.5) (1 - 0.5)^2. Negative 0.2 at y = 0.5: (0.5)^4 0.2^2 log(0.8).
        // Negative 0.9 at y = 0: 0.81 log(0.1). 1e-6 clamps to 1e-4: 1e-8 log(1 - 1e-4).
        let sum = 0.5f64.ln() * 0.25
            + 0.0625 * 0.04 * 0.8f64.ln()
            + 0.81 * 0.1f64.ln()
            + 1e-8 * (1.0 - 1e-4f64).ln();
        let want = -sum / 1.0;
        let grads = loss.clone().backward();
        assert!((value(loss) - want).abs() < 1e-5, "{want}");
        let g = pred
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        // d/dp of -(1 - p)^2 log p at 0.5: -((1 - p)^2 / p - 2 (1 - p) log p) = -(0.5 + ln 2).
        assert!((f64::from(g[0]) + 0.5 + 2f64.ln()).abs() < 1e-5, "{g:?}");
        // d/dp of -(1 - y)^4 p^2 log(1 - p) at p = 0.9, y = 0: -(2 p log(1 - p) - p^2 / (1 - p)).
        let want2 = -(2.0 * 0.9 * 0.1f64.ln() - 0.81 / 0.1);
        assert!((f64::from(g[2]) - want2).abs() < 1e-3, "{g:?}");
        // The clamp is active at 1e-6: no gradient.
        assert_eq!(g[3], 0.0);
    }

    #[test]
    fn no_positive_and_two_positives() {
        let dev = Device::flex();
        let cfg = FocalLossConfig::default();
        let l = heatmap_focal_loss(t1(&[0.3, 0.6], &dev), t1(&[0.0, 0.2], &dev), &cfg).unwrap();
        let want = -(0.09 * 0.7f64.ln() + 0.8f64.powi(4) * 0.36 * 0.4f64.ln());
        assert!((value(l) - want).abs() < 1e-5);
        let l = heatmap_focal_loss(t1(&[0.3, 0.6], &dev), t1(&[1.0, 1.0], &dev), &cfg).unwrap();
        let want = -(0.49 * 0.3f64.ln() + 0.16 * 0.6f64.ln()) / 2.0;
        assert!((value(l) - want).abs() < 1e-5);
        // From logits: sigmoid(0) = 0.5 at a positive.
        let l = heatmap_focal_loss_from_logits(t1(&[0.0], &dev), t1(&[1.0], &dev), &cfg).unwrap();
        assert!((value(l) + 0.25 * 0.5f64.ln()).abs() < 1e-6);
        assert!(heatmap_focal_loss(t1(&[0.3], &dev), t1(&[0.0, 1.0], &dev), &cfg).is_err());
    }
}
