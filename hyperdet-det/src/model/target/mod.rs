//! Training targets of the center-based heads (ALGORITHMS.md section 7): the Gaussian heatmap
//! ([`gaussian`]: CenterNet's radius and kernel, OpenPCDet's `centernet_utils`) and the
//! assignment of boxes to the heads' BEV cells ([`assign`]: heatmaps, positives and regression
//! codes for the dense and the sparse head), which draws with that one Gaussian.

pub mod assign;
pub mod gaussian;

pub use assign::{HeadTargets, assign_targets, regression_codes};
pub use gaussian::{
    DEFAULT_MIN_OVERLAP, HeatmapError, draw_gaussian, for_each_kernel_cell, gaussian_kernel,
    gaussian_radius, gaussian_value, heatmap_radius,
};
