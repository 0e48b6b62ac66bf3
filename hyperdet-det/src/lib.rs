//! # hyperdet-det
//!
//! Detection for HyperDet (paper Sec. 3.5 and 4): from a keyframe's radar cloud to scored
//! boxes, and the evaluation that scores them the way the datasets' official devkits do.
//! Not here: reading config files, printing progress, choosing a backend (those live in
//! `hyperdet-train`).
//!
//! Modules, in the order data flows:
//! - [`sample`]: the training / inference sample (cloud + ground-truth boxes) and the point
//!   feature layout `[x, y, z, rcs, v_d, dt]`;
//! - [`augment`]: radar-aware augmentation of a sample (GT database, copy-paste, global);
//! - [`voxel`]: points to a voxel grid with a mean VFE;
//! - [`sparse`]: sparse tensors and sparse convolution on burn;
//! - [`model`]: the VoxelNeXt and CenterPoint detectors, their targets, loss and decoding;
//! - [`loss`]: the heatmap focal loss and the L1 box regression;
//! - [`rotated`]: rotated BEV IoU and NMS (used by decoding);
//! - [`eval`]: the TruckScenes (mAP / NDS) and OmniHD-Scenes (mAP / ODS) evaluation, pure Rust.

pub mod augment;
pub mod eval;
pub mod loss;
pub mod model;
pub mod rotated;
pub mod sample;
pub mod sparse;
pub mod voxel;
