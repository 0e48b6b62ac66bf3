//! # hyperdet-data
//!
//! Everything HyperDet knows about data, with no tensor framework: from files on disk to the
//! refined radar cloud a detector or generator consumes.
//! Not here: config files, progress output, backends (those live in `hyperdet-train`).
//! Bad input never panics: every failure is a typed error naming the file, table, field or token.
//!
//! Modules, in the order data flows:
//! - [`synth`]: the synthetic world, written as a TruckScenes-format dataset;
//! - [`pcd`]: PCD point files (the three encodings), read and written;
//! - [`truckscenes`]: the MAN TruckScenes tables (read, index, check, write), categories, splits;
//! - [`dataset`]: a dataset root to per-keyframe [`Frame`]s (radar sweeps, LiDAR, poses, boxes);
//! - [`ground`]: ground removal (a port of Patchwork++);
//! - [`refine`]: radar refinement (accumulation, validation, compensation) and the pseudo-radar
//!   target;
//! - [`cloud`]: the radar cloud that flows between the stages ([`cloud::HyperCloud`]);
//! - [`cloud_file`]: that cloud on disk (the refinement cache);
//! - [`metrics`]: point-set metrics (input quality, generation);
//! - [`stats`]: statistics of a dataset against the real data's;
//! - shared by all: [`geometry`] (poses, boxes), [`box_index`] (points in many boxes),
//!   [`atomic`] (atomic writes), [`mapped`] (memory-mapped inputs), [`error`].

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
pub mod omnihd;
pub mod pcd;
pub mod refine;
pub mod stats;
pub mod synth;
pub mod truckscenes;

pub use dataset::{Dataset, Frame, FrameOptions};
pub use error::DatasetError;
