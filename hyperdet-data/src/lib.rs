//! # hyperdet-data
//!
//! Everything HyperDet knows about data, with no tensor framework: geometry on nalgebra, the
//! PCD format, the MAN TruckScenes tables (read, index, check, write), and the dataset API that
//! turns a keyframe into a [`dataset::Frame`] (radar sweeps of the accumulation window, keyframe
//! LiDAR, poses, ego motion, annotations in the keyframe ego frame).
//!
//! Not here: configs files, progress output, backends (those live in `hyperdet-train`).
//! Bad input never panics: every failure is a typed error naming the file, table, field or token.

pub mod atomic;
pub mod box_index;
pub mod cloud;
pub mod cloud_file;
pub mod container;
pub mod dataset;
pub mod error;
pub mod geometry;
pub mod ground;
pub mod hash;
pub mod mapped;
pub mod metrics;
pub mod pcd;
pub mod refine;
pub mod stats;
pub mod synth;
pub mod truckscenes;

pub use dataset::{Dataset, Frame, FrameOptions};
pub use error::DatasetError;
