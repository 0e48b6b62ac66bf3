//! Voxel CenterPoint (OpenPCDet `VoxelResBackBone8x` + `HeightCompression` + `BaseBEVBackbone`
//! + `CenterHead`).
//!
//! Sparse 3D backbone to stride 8 (input subm conv, four stages, conv4 with z padding 0), the
//! z-compressing `conv_out` (k (3, 1, 1), stride (2, 1, 1)), height compression to a dense BEV
//! map `[B, C * D, H, W]`, the 2D backbone (blocks of 3x3 convs at strides 1 and 2, each
//! upsampled back to stride 8 by a transposed conv and concatenated), the shared 3x3 head conv
//! and, per class group, a separate head of two 3x3 convs per output.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor, activation};

use super::blocks::{ConvBnRelu, HM_BIAS_INIT, REG_OUTPUTS, Stage, input_and_stages};
use super::config::{DetectorConfig, centerpoint_depth};
use super::voxelnext::input_tensor;
use super::{BevCells, HeadOutput, ModelError, NetOutput};
use crate::sparse::{ConvKind, SparseConvConfig};
use crate::voxel::Voxels;

fn bn2d(c: usize, momentum: f64, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c)
        .with_epsilon(1e-3)
        .with_momentum(momentum)
        .init(device)
}

fn conv3(cin: usize, cout: usize, stride: usize, bias: bool, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [3, 3])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .with_bias(bias)
        .init(device)
}

/// Conv2d + BN + ReLU.
#[derive(Module, Debug)]
pub struct DenseCbr {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

impl DenseCbr {
    fn new(cin: usize, cout: usize, stride: usize, bias: bool, m: f64, device: &Device) -> Self {
        Self {
            conv: conv3(cin, cout, stride, bias, device),
            bn: bn2d(cout, m, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        activation::relu(self.bn.forward(hyperdet_gen::dense::conv2d(&self.conv, x)))
    }
}

/// One block of the BEV backbone and its upsampling.
#[derive(Module, Debug)]
pub struct BevBlock {
    pub layers: Vec<DenseCbr>,
    pub up: ConvTranspose2d,
    pub up_bn: BatchNorm,
}

/// A separate head's output: conv3 + BN + ReLU, conv3.
#[derive(Module, Debug)]
pub struct DenseOut {
    pub hidden: DenseCbr,
    pub out: Conv2d,
}

impl DenseOut {
    fn new(c: usize, out: usize, hm: bool, m: f64, device: &Device) -> Self {
        let mut o = conv3(c, out, 1, true, device);
        if hm {
            o.bias = Some(Param::from_tensor(Tensor::full(
                [out],
                HM_BIAS_INIT,
                device,
            )));
        }
        Self {
            hidden: DenseCbr::new(c, c, 1, true, m, device),
            out: o,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        hyperdet_gen::dense::conv2d(&self.out, self.hidden.forward(x))
    }
}

#[derive(Module, Debug)]
pub struct DenseGroupHead {
    pub hm: DenseOut,
    pub reg: Vec<DenseOut>,
}

#[derive(Module, Debug)]
pub struct CenterPoint {
    pub input: ConvBnRelu,
    pub stages: Vec<Stage>,
    pub conv_out: ConvBnRelu,
    pub blocks: Vec<BevBlock>,
    pub shared: DenseCbr,
    pub heads: Vec<DenseGroupHead>,
    /// `[h, w]` of the stride-8 BEV map the heads predict on.
    #[module(skip)]
    pub bev_shape: [usize; 2],
}

impl CenterPoint {
    pub fn new(cfg: &DetectorConfig, device: &Device) -> Result<Self, ModelError> {
        let ch = &cfg.backbone_channels;
        let m = cfg.bn_momentum;
        let (input, stages) = input_and_stages(
            ch,
            cfg.blocks_per_stage,
            |i| if i == 3 { 0 } else { 1 },
            m,
            device,
        )?;
        let c = ch[3];
        let conv_out = ConvBnRelu::new(
            SparseConvConfig::new(c, c, ConvKind::Regular)
                .with_kernel_size(vec![3, 1, 1])
                .with_stride(vec![2, 1, 1])
                .with_padding(vec![0])
                .with_indice_key(Some("spconv_down2".into())),
            m,
            device,
        )?;
        let [d, _, _] = cfg.grid.shape().map_err(|e| ModelError::Config {
            key: "grid".into(),
            why: e.to_string(),
        })?;
        let depth = centerpoint_depth(d)?;
        let b = &cfg.bev_backbone;
        let mut cin = c * depth;
        let mut blocks = Vec::new();
        for i in 0..b.layer_nums.len() {
            let f = b.num_filters[i];
            let mut layers = vec![DenseCbr::new(cin, f, b.layer_strides[i], false, m, device)];
            for _ in 0..b.layer_nums[i] {
                layers.push(DenseCbr::new(f, f, 1, false, m, device));
            }
            let us = b.upsample_strides[i];
            let up = ConvTranspose2dConfig::new([f, b.num_upsample_filters[i]], [us, us])
                .with_stride([us, us])
                .with_bias(false)
                .init(device);
            blocks.push(BevBlock {
                layers,
                up,
                up_bn: bn2d(b.num_upsample_filters[i], m, device),
            });
            cin = f;
        }
        let bev_c: usize = b.num_upsample_filters.iter().sum();
        let hc = cfg.head_channels;
        let shared = DenseCbr::new(bev_c, hc, 1, true, m, device);
        let heads = cfg
            .class_groups
            .iter()
            .map(|g| DenseGroupHead {
                hm: DenseOut::new(hc, g.len(), true, m, device),
                reg: REG_OUTPUTS
                    .iter()
                    .map(|&o| DenseOut::new(hc, o, false, m, device))
                    .collect(),
            })
            .collect();
        Ok(Self {
            input,
            stages,
            conv_out,
            blocks,
            shared,
            heads,
            bev_shape: cfg.bev_shape()?,
        })
    }

    pub fn forward(&self, voxels: &Voxels, device: &Device) -> Result<NetOutput, ModelError> {
        let x = input_tensor(voxels, device)?;
        let mut x = self.input.forward(&x)?;
        for s in &self.stages {
            x = s.forward(x)?;
        }
        let x = self.conv_out.forward(&x)?;
        let [_, h, w] = x.spatial_shape();
        let bev_shape = self.bev_shape;
        if [h, w] != bev_shape {
            return Err(ModelError::Config {
                key: "grid".into(),
                why: format!("backbone map {h} x {w} is not the stride-8 map {bev_shape:?}"),
            });
        }
        let mut x = x.height_compression();
        let mut ups = Vec::new();
        for blk in &self.blocks {
            for l in &blk.layers {
                x = l.forward(x);
            }
            ups.push(activation::relu(
                blk.up_bn.forward(blk.up.forward(x.clone())),
            ));
        }
        let x = if ups.len() == 1 {
            ups.pop().expect("one")
        } else {
            Tensor::cat(ups, 1)
        };
        let x = self.shared.forward(x);
        let [bsz, _, h, w] = x.dims();
        let rows_of = |t: Tensor<4>| {
            let [_, c, _, _] = t.dims();
            t.permute([0, 2, 3, 1]).reshape([bsz * h * w, c])
        };
        let heads = self
            .heads
            .iter()
            .map(|g| {
                let hm = rows_of(g.hm.forward(x.clone()));
                let reg = Tensor::cat(
                    g.reg
                        .iter()
                        .map(|o| rows_of(o.forward(x.clone())))
                        .collect(),
                    1,
                );
                HeadOutput { hm, reg }
            })
            .collect();
        let mut rows = Vec::with_capacity(bsz * h * w);
        for b in 0..bsz {
            for y in 0..h {
                for xx in 0..w {
                    rows.push([b as i32, y as i32, xx as i32]);
                }
            }
        }
        Ok(NetOutput {
            cells: BevCells {
                rows,
                shape: [h, w],
                batch_size: bsz,
                dense: true,
            },
            heads,
        })
    }
}
