//! The CenterPoint / VoxelNeXt training losses (OpenPCDet's `FocalLossCenterNet` and
//! `RegLossCenterNet`, ALGORITHMS.md section 7): a heatmap focal loss and an L1 box
//! regression with code weights; total = hm + 0.25 loc is the detector's to form.

pub mod error;
pub mod focal;
pub mod regression;

pub use error::LossError;
pub use focal::{FocalLossConfig, heatmap_focal_loss, heatmap_focal_loss_from_logits};
pub use regression::{DEFAULT_CODE_WEIGHTS, l1_regression_loss, l1_regression_per_code};
