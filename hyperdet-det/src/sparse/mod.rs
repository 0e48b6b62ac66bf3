//! Sparse convolution on burn, for the radar detectors' backbones (OpenPCDet's spconv layers,
//! ALGORITHMS.md section 7).
//!
//! A [`SparseTensor`] is a feature matrix `[N, C]` (a burn tensor, autodiff like any other)
//! over [`Sites`]: `N` active cells `(batch, [z,] y, x)` of a grid. Layers:
//! - [`SparseConv`] (built by [`SparseConvConfig`]): submanifold or regular (strided), 2D or
//!   3D, any kernel / stride / padding / dilation; rules built once per indice key
//!   ([`rules`]), four interchangeable [`Formulation`]s (default: (a) per offset, on host
//!   buffers on the CPU backend, for inference and, as one autodiff operation, for training);
//! - [`SparseBatchNorm`] over active sites, [`SparseTensor::relu`],
//!   [`SparseTensor::add_residual`];
//! - BEV: [`SparseTensor::to_dense`], [`SparseTensor::height_compression`] (CenterPoint),
//!   [`SparseTensor::collapse_z`] and [`merge_to_bev`] (VoxelNeXt's sparse BEV).
//!
//! Not here: voxelization (points to sites), the backbones themselves.

pub mod bev;
pub mod conv;
pub mod error;
pub(crate) mod fused;
pub mod geometry;
mod grad;
pub mod hash;
mod host;
pub mod norm;
mod norm_host;
pub mod rules;
pub mod sites;
pub mod tensor;

pub use bev::merge_to_bev;
pub use conv::{ConvSpec, Formulation, SparseConv, SparseConvConfig};
pub use error::SparseError;
pub use geometry::{ConvGeometry, ConvKind};
pub use norm::{SparseBatchNorm, SparseBatchNormConfig};
pub use rules::{RuleBook, RuleCache};
pub use sites::Sites;
pub use tensor::{SparseTensor, SparseTensor2, SparseTensor3};
