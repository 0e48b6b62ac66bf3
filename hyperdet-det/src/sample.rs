//! What a detector trains and infers on: one keyframe's radar cloud and its ground-truth boxes
//! ([`DetSample`], [`GtBox`], keyframe ego frame), and the per-point feature layout
//! `[x, y, z, rcs, v_d, dt]` the detectors read ([`POINT_FEATURES`],
//! [`DetSample::point_features`]; paper Sec. 3.5). The loaders of `hyperdet-train` build
//! samples, augmentation changes them, voxelization and target assignment read them.

use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::geometry::Box3;

/// Number of point features: `[x, y, z, rcs, v_d, dt]`.
pub const POINT_FEATURES: usize = 6;

/// One point's detector features, `[x, y, z, rcs, v_d, dt]`.
pub type PointFeatures = [f32; POINT_FEATURES];

/// A ground-truth box of a training sample, keyframe ego frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GtBox {
    pub bbox: Box3,
    /// Index into the training class list.
    pub class: usize,
}

/// What a detector trains on: one keyframe's radar cloud and its boxes.
#[derive(Debug, Clone, PartialEq)]
pub struct DetSample {
    pub sample_token: String,
    pub cloud: HyperCloud,
    pub boxes: Vec<GtBox>,
}

impl DetSample {
    /// The detector features of the sample's points, in cloud order; pseudo-radar points (the
    /// refinement's training targets, not measurements) are left out.
    pub fn point_features(&self) -> Vec<PointFeatures> {
        self.cloud
            .points
            .iter()
            .filter(|p| p.origin != Origin::Pseudo)
            .map(|p| [p.xyz[0], p.xyz[1], p.xyz[2], p.rcs, p.v_d, p.dt])
            .collect()
    }
}
