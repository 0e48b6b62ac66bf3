//! Building blocks shared by both detectors: sparse conv + BN + ReLU, spconv's
//! `SparseBasicBlock`, the sparse 3D stages, and the per-output heads.

use burn::module::{Module, Param};
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor, activation};

use std::sync::Arc;

use super::ModelError;
use crate::sample::POINT_FEATURES;
use crate::sparse::Sites;
use crate::sparse::norm::batch_norm_rows;
use crate::sparse::{
    SparseBatchNorm, SparseBatchNormConfig, SparseConv, SparseConvConfig, SparseError, SparseTensor,
};
use crate::voxel::Voxels;

/// OpenPCDet's head bias init for the heatmap (`init_bias = -2.19`: prior 0.1).
pub const HM_BIAS_INIT: f32 = -2.19;

/// The ten regression codes `[dx, dy, z, log l, log w, log h, cos, sin, vx, vy]` as the
/// heads' separate outputs (OpenPCDet `HEAD_ORDER`: center, center_z, dim, rot, vel).
pub const REG_OUTPUTS: [usize; 5] = [2, 1, 3, 2, 2];
pub const REG_CODES: usize = 10;

/// Sparse conv + BN + ReLU.
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    pub conv: SparseConv,
    pub bn: SparseBatchNorm,
}

impl ConvBnRelu {
    pub fn new(
        config: SparseConvConfig,
        momentum: f64,
        device: &Device,
    ) -> Result<Self, SparseError> {
        Self::new_s::<3>(config, momentum, device)
    }

    pub fn new_s<const S: usize>(
        config: SparseConvConfig,
        momentum: f64,
        device: &Device,
    ) -> Result<Self, SparseError> {
        let bn = SparseBatchNormConfig::new(config.out_channels)
            .with_momentum(momentum)
            .init(device)?;
        Ok(Self {
            conv: config.init::<S>(device)?,
            bn,
        })
    }

    pub fn forward<const S: usize>(
        &self,
        x: &SparseTensor<S>,
    ) -> Result<SparseTensor<S>, SparseError> {
        Ok(self.bn.forward(self.conv.forward(x)?)?.relu())
    }
}

/// spconv's `SparseBasicBlock`: subm conv - BN - ReLU - subm conv - BN, + identity, ReLU.
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: SparseConv,
    pub bn1: SparseBatchNorm,
    pub conv2: SparseConv,
    pub bn2: SparseBatchNorm,
}

impl BasicBlock {
    pub fn new<const S: usize>(
        channels: usize,
        key: &str,
        momentum: f64,
        device: &Device,
    ) -> Result<Self, SparseError> {
        let c = || {
            SparseConvConfig::submanifold(channels, channels, 3)
                .with_indice_key(Some(key.to_string()))
        };
        Ok(Self {
            conv1: c().init::<S>(device)?,
            bn1: SparseBatchNormConfig::new(channels)
                .with_momentum(momentum)
                .init(device)?,
            conv2: c().init::<S>(device)?,
            bn2: SparseBatchNormConfig::new(channels)
                .with_momentum(momentum)
                .init(device)?,
        })
    }

    pub fn forward<const S: usize>(
        &self,
        x: SparseTensor<S>,
    ) -> Result<SparseTensor<S>, SparseError> {
        let y = self.bn1.forward(self.conv1.forward(&x)?)?.relu();
        let y = self.bn2.forward(self.conv2.forward(&y)?)?;
        Ok(y.add_residual(&x)?.relu())
    }
}

/// What a sparse 3D stage is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageSpec {
    pub in_channels: usize,
    pub channels: usize,
    /// Starts with a strided (k3, s2) conv.
    pub downsample: bool,
    /// z padding of that conv (OpenPCDet's conv4 of `VoxelResBackBone8x` pads z by 0, every
    /// other strided conv by 1).
    pub z_padding: usize,
    pub blocks: usize,
    /// Stage number, for the indice keys (`spconv{i}`, `res{i}`).
    pub index: usize,
}

/// A sparse 3D stage: an optional downsampling conv (k3, s2) + BN + ReLU, then residual blocks.
#[derive(Module, Debug)]
pub struct Stage {
    pub down: Option<ConvBnRelu>,
    pub blocks: Vec<BasicBlock>,
}

impl Stage {
    pub fn new(spec: StageSpec, momentum: f64, device: &Device) -> Result<Self, SparseError> {
        let StageSpec {
            in_channels,
            channels,
            downsample,
            z_padding,
            blocks,
            index,
        } = spec;
        let down = if downsample {
            let cfg =
                SparseConvConfig::new(in_channels, channels, crate::sparse::ConvKind::Regular)
                    .with_kernel_size(vec![3])
                    .with_stride(vec![2])
                    .with_padding(vec![z_padding, 1, 1])
                    .with_indice_key(Some(format!("spconv{index}")));
            Some(ConvBnRelu::new(cfg, momentum, device)?)
        } else {
            None
        };
        let blocks = (0..blocks)
            .map(|_| BasicBlock::new::<3>(channels, &format!("res{index}"), momentum, device))
            .collect::<Result<_, _>>()?;
        Ok(Self { down, blocks })
    }

    pub fn forward(&self, x: SparseTensor<3>) -> Result<SparseTensor<3>, SparseError> {
        let mut x = match &self.down {
            Some(d) => d.forward(&x)?,
            None => x,
        };
        for b in &self.blocks {
            x = b.forward(x)?;
        }
        Ok(x)
    }
}

/// The input subm conv (`subm1`, `POINT_FEATURES` -> `channels[0]`) and the sparse stages, one
/// per entry of `channels` (stage 0 without downsampling; `z_padding(i)` for stage `i`'s strided
/// conv): the 3D part both detectors share.
pub fn input_and_stages(
    channels: &[usize],
    blocks: usize,
    z_padding: impl Fn(usize) -> usize,
    momentum: f64,
    device: &Device,
) -> Result<(ConvBnRelu, Vec<Stage>), SparseError> {
    let input = ConvBnRelu::new(
        SparseConvConfig::submanifold(crate::sample::POINT_FEATURES, channels[0], 3)
            .with_indice_key(Some("subm1".into())),
        momentum,
        device,
    )?;
    let stages = (0..channels.len())
        .map(|i| {
            Stage::new(
                StageSpec {
                    in_channels: channels[i.saturating_sub(1)],
                    channels: channels[i],
                    downsample: i > 0,
                    z_padding: z_padding(i),
                    blocks,
                    index: i + 1,
                },
                momentum,
                device,
            )
        })
        .collect::<Result<_, _>>()?;
    Ok((input, stages))
}

/// A linear layer's weight (`[in, out]`) and bias, set from their init; the heatmap output's
/// bias is set to [`HM_BIAS_INIT`].
fn linear(d_in: usize, d_out: usize, hm: bool, device: &Device) -> Linear {
    let mut l = LinearConfig::new(d_in, d_out).init(device);
    if hm {
        l.bias = Some(Param::from_tensor(Tensor::full(
            [d_out],
            HM_BIAS_INIT,
            device,
        )));
    }
    l
}

/// One output of a separate head on `[N, C]` rows: `Linear + BN + ReLU`, then `Linear`
/// (VoxelNeXt's `SubMConv2d` heads with kernel 1 are exactly per-row linear maps).
#[derive(Module, Debug)]
pub struct RowHead {
    pub hidden: Linear,
    pub bn: BatchNorm,
    pub out: Linear,
}

impl RowHead {
    pub fn new(channels: usize, out: usize, hm: bool, momentum: f64, device: &Device) -> Self {
        Self {
            hidden: linear(channels, channels, false, device),
            bn: BatchNormConfig::new(channels)
                .with_epsilon(1e-3)
                .with_momentum(momentum)
                .init(device),
            out: linear(channels, out, hm, device),
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = activation::relu(batch_norm_rows(&self.bn, self.hidden.forward(x)));
        self.out.forward(h)
    }
}

/// A class group's head on rows: heatmap logits and the ten regression codes.
#[derive(Module, Debug)]
pub struct RowGroupHead {
    pub hm: RowHead,
    pub reg: Vec<RowHead>,
}

impl RowGroupHead {
    pub fn new(channels: usize, classes: usize, momentum: f64, device: &Device) -> Self {
        Self {
            hm: RowHead::new(channels, classes, true, momentum, device),
            reg: REG_OUTPUTS
                .iter()
                .map(|&o| RowHead::new(channels, o, false, momentum, device))
                .collect(),
        }
    }

    /// `(hm logits [N, classes], reg [N, 10])`.
    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let hm = self.hm.forward(x.clone());
        let reg = Tensor::cat(self.reg.iter().map(|h| h.forward(x.clone())).collect(), 1);
        (hm, reg)
    }
}

/// The voxels as a sparse tensor (features `[N, 6]`): both detectors' input.
pub(crate) fn input_tensor(
    voxels: &Voxels,
    device: &Device,
) -> Result<SparseTensor<3>, ModelError> {
    if voxels.is_empty() {
        return Err(ModelError::NoVoxels);
    }
    let sites = Sites::from_bzyx(&voxels.rows, voxels.shape, voxels.batch_size)?;
    let f = Tensor::<2>::from_data(
        burn::tensor::TensorData::new(voxels.features.clone(), [voxels.len(), POINT_FEATURES]),
        device,
    );
    Ok(SparseTensor::new(f, Arc::new(sites))?)
}
