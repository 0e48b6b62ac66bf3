//! Training targets of the center-based heads: the Gaussian heatmap (CenterNet's radius and
//! kernel, OpenPCDet's `centernet_utils`). Target assignment per detector builds on these.

pub mod gaussian;

pub use gaussian::{
    DEFAULT_MIN_OVERLAP, HeatmapError, draw_gaussian, gaussian_kernel, gaussian_radius,
    gaussian_value, heatmap_radius,
};
