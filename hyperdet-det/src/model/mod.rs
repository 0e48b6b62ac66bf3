//! The detectors: [`VoxelNeXt`] (fully sparse) and [`CenterPoint`] (sparse 3D + dense BEV),
//! with one output representation, one target assignment, one loss and one decoder
//! (ALGORITHMS.md section 7).
//!
//! Both produce, per class group, heatmap logits `[N, classes]` and ten regression codes
//! `[N, 10]` (`[dx, dy, z, log l, log w, log h, cos, sin, vx, vy]`) on `N` BEV cells at
//! stride 8: VoxelNeXt's active sparse BEV sites, CenterPoint's every cell of its dense map.
//! [`target`] assigns Gaussian heatmaps and regression targets on those cells (dense:
//! truncated window around the centre cell; sparse: over the active cells with the positive at
//! the cell nearest to the centre), [`DetectorNet::loss`] is focal + 0.25 L1, and [`decode`]
//! turns outputs into boxes (top-K, score threshold, rotated NMS per head).
//!
//! Built the burn way: a serialisable [`DetectorConfig`] says what to build,
//! [`DetectorConfig::init`] builds the [`DetectorNet`], whose [`Network`] is an enum with one
//! variant per architecture.

pub mod blocks;
pub mod centerpoint;
pub mod config;
pub mod decode;
mod row_heads;
pub mod target;
pub mod voxelnext;

use burn::module::Module;
use burn::tensor::{DType, Device, Int, Tensor, TensorData};
use thiserror::Error;

pub use centerpoint::CenterPoint;
pub use config::{Arch, DetectorConfig};
pub use decode::{Detection, decode};
pub use target::{HeadTargets, assign_targets};
pub use voxelnext::VoxelNeXt;

use crate::loss::{FocalLossConfig, heatmap_focal_loss_from_logits, l1_regression_loss};
use crate::sample::{GtBox, PointFeatures};
use crate::sparse::SparseError;
use crate::voxel::{VoxelError, Voxels, voxelize};

/// What can go wrong building or running a detector.
#[derive(Debug, Error)]
pub enum ModelError {
    #[error("detector config: {key}: {why}")]
    Config { key: String, why: String },
    #[error("no voxels in the batch (every point outside the grid?)")]
    NoVoxels,
    #[error(transparent)]
    Sparse(#[from] SparseError),
    #[error(transparent)]
    Voxel(#[from] VoxelError),
    #[error("loss: {0}")]
    Loss(String),
}

/// The BEV cells the heads predict on: `[batch, y, x]` per row.
#[derive(Debug, Clone, PartialEq)]
pub struct BevCells {
    pub rows: Vec<[i32; 3]>,
    /// `[h, w]` of the stride-8 map.
    pub shape: [usize; 2],
    pub batch_size: usize,
    /// Every cell of the map in `(b, y, x)` order (CenterPoint) or the active ones.
    pub dense: bool,
}

/// One class group's outputs on the cells.
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// Logits `[N, classes of the group]`.
    pub hm: Tensor<2>,
    /// `[N, 10]`.
    pub reg: Tensor<2>,
}

/// A forward pass's outputs.
#[derive(Debug, Clone)]
pub struct NetOutput {
    pub cells: BevCells,
    pub heads: Vec<HeadOutput>,
}

/// The losses of one step (one-element tensors) and their values.
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor<1>,
    pub hm: f64,
    pub loc: f64,
}

/// The network of one architecture. A detector is one variant (burn's `Module` derive visits
/// only the variant held, so checkpoints hold exactly its tensors); a third architecture is a
/// third variant with its own `new(&DetectorConfig, &Device)` and `forward(&Voxels, &Device)`.
#[derive(Module, Debug)]
pub enum Network {
    VoxelNeXt(VoxelNeXt),
    CenterPoint(CenterPoint),
}

impl Network {
    /// The heads' outputs on the BEV cells.
    pub fn forward(&self, voxels: &Voxels, device: &Device) -> Result<NetOutput, ModelError> {
        match self {
            Self::VoxelNeXt(m) => m.forward(voxels, device),
            Self::CenterPoint(m) => m.forward(voxels, device),
        }
    }
}

/// A built detector: its network and the configuration it was built from (the grid, targets,
/// loss and decoding read it). Built by [`DetectorConfig::init`].
#[derive(Module, Debug)]
pub struct DetectorNet {
    pub net: Network,
    #[module(skip)]
    pub config: DetectorConfig,
}

impl DetectorConfig {
    /// Checks the config ([`DetectorConfig::validate`]) and builds its detector with burn's
    /// initialisers (seed the device first for a reproducible init).
    pub fn init(&self, device: &Device) -> Result<DetectorNet, ModelError> {
        self.validate()?;
        let net = match self.arch {
            Arch::VoxelNeXt => Network::VoxelNeXt(VoxelNeXt::new(self, device)?),
            Arch::CenterPoint => Network::CenterPoint(CenterPoint::new(self, device)?),
        };
        Ok(DetectorNet {
            net,
            config: self.clone(),
        })
    }
}

impl DetectorNet {
    /// Training classes: the groups flattened (a [`GtBox::class`] indexes this list).
    pub fn classes(&self) -> Vec<String> {
        self.config.class_groups.iter().flatten().cloned().collect()
    }

    /// Voxelizes frames of `[x, y, z, rcs, v_d, dt]` points.
    pub fn voxelize(&self, frames: &[&[PointFeatures]]) -> Result<Voxels, ModelError> {
        Ok(voxelize(&self.config.grid, frames)?)
    }

    pub fn forward(&self, voxels: &Voxels, device: &Device) -> Result<NetOutput, ModelError> {
        self.net.forward(voxels, device)
    }

    /// Focal heatmap loss + `loc_weight` x weighted L1, summed over heads (OpenPCDet's
    /// `get_loss`). `boxes[b]` are the boxes of batch entry `b`.
    pub fn loss(
        &self,
        out: &NetOutput,
        boxes: &[Vec<GtBox>],
        device: &Device,
    ) -> Result<Losses, ModelError> {
        let targets = assign_targets(&self.config, &out.cells, boxes);
        let cfg = &self.config.loss;
        let focal = FocalLossConfig::default();
        let mut total: Option<Tensor<1>> = None;
        let (mut hm_sum, mut loc_sum) = (0.0, 0.0);
        for (head, t) in out.heads.iter().zip(&targets) {
            let [n, c] = head.hm.dims();
            let hm_t = Tensor::<2>::from_data(TensorData::new(t.heatmap.clone(), [n, c]), device);
            let hm = heatmap_focal_loss_from_logits(head.hm.clone(), hm_t, &focal)
                .map_err(|e| ModelError::Loss(e.to_string()))?;
            let mut l = hm.clone().mul_scalar(cfg.hm_weight);
            hm_sum += scalar(&hm);
            if !t.index.is_empty() {
                let m = t.index.len();
                let idx = Tensor::<1, Int>::from_data(
                    TensorData::new(t.index.clone(), [m]),
                    (device, DType::I64),
                );
                let pred = head.reg.clone().select(0, idx);
                let target =
                    Tensor::<2>::from_data(TensorData::new(t.reg.clone(), [m, 10]), device);
                let mask = Tensor::<1>::ones([m], device);
                let loc = l1_regression_loss(pred, target, mask, &cfg.code_weights)
                    .map_err(|e| ModelError::Loss(e.to_string()))?;
                loc_sum += scalar(&loc);
                l = l + loc.mul_scalar(cfg.loc_weight);
            }
            total = Some(match total {
                Some(t) => t + l,
                None => l,
            });
        }
        let total = total.ok_or_else(|| ModelError::Loss("no heads".into()))?;
        Ok(Losses {
            total,
            hm: hm_sum,
            loc: loc_sum,
        })
    }
}

fn scalar(t: &Tensor<1>) -> f64 {
    t.clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map(|v| f64::from(v[0]))
        .unwrap_or(f64::NAN)
}
