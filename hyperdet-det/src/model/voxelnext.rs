//! VoxelNeXt (OpenPCDet `VoxelResBackBone8xVoxelNeXt` + `VoxelNeXtHead`): fully sparse.
//!
//! Input subm conv (16) + BN + ReLU; six stages at strides 1..32, each a strided sparse conv
//! (k3, s2, p1) + BN + ReLU (not the first) then residual submanifold blocks; the stride-16 and
//! stride-32 stages are brought to stride 8 (indices x2, x4), merged with stride 8 with z
//! dropped and coinciding sites summed (the sparse BEV map); a regular sparse 2D conv (k3) + BN
//! + ReLU, a submanifold 2D conv (k3, bias) + BN + ReLU; then per class group 1x1 heads.

use burn::module::Module;
use burn::tensor::Device;

use super::blocks::{ConvBnRelu, RowGroupHead, Stage, input_and_stages, input_tensor};
use super::config::DetectorConfig;
use super::{BevCells, HeadOutput, ModelError, NetOutput};
use crate::sparse::{ConvKind, SparseConvConfig, merge_to_bev};
use crate::voxel::Voxels;

#[derive(Module, Debug)]
pub struct VoxelNeXt {
    pub input: ConvBnRelu,
    pub stages: Vec<Stage>,
    pub bev_conv: ConvBnRelu,
    pub shared: ConvBnRelu,
    pub heads: Vec<RowGroupHead>,
    /// `[h, w]` of the stride-8 BEV map the heads predict on.
    #[module(skip)]
    pub bev_shape: [usize; 2],
}

impl VoxelNeXt {
    pub fn new(cfg: &DetectorConfig, device: &Device) -> Result<Self, ModelError> {
        let ch = &cfg.backbone_channels;
        let m = cfg.bn_momentum;
        let (input, stages) = input_and_stages(ch, cfg.blocks_per_stage, |_| 1, m, device)?;
        let c = ch[5];
        let hc = cfg.head_channels;
        let bev_conv = ConvBnRelu::new_s::<2>(
            SparseConvConfig::new(c, hc, ConvKind::Regular)
                .with_kernel_size(vec![3])
                .with_padding(vec![1])
                .with_indice_key(Some("spconv_down2".into())),
            m,
            device,
        )?;
        let shared = ConvBnRelu::new_s::<2>(
            SparseConvConfig::submanifold(hc, hc, 3)
                .with_bias(true)
                .with_indice_key(Some("subm_down2".into())),
            m,
            device,
        )?;
        let heads = cfg
            .class_groups
            .iter()
            .map(|g| RowGroupHead::new(hc, g.len(), m, device))
            .collect();
        Ok(Self {
            input,
            stages,
            bev_conv,
            shared,
            heads,
            bev_shape: cfg.bev_shape()?,
        })
    }

    pub fn forward(&self, voxels: &Voxels, device: &Device) -> Result<NetOutput, ModelError> {
        let x = input_tensor(voxels, device)?;
        let mut x = self.input.forward(&x)?;
        let mut outs = Vec::with_capacity(6);
        for s in &self.stages {
            x = s.forward(x)?;
            outs.push(x.clone());
        }
        let bev_shape = self.bev_shape;
        let bev = merge_to_bev(&[(&outs[3], 1), (&outs[4], 2), (&outs[5], 4)], bev_shape)?;
        let bev = self.bev_conv.forward(&bev)?;
        let bev = self.shared.forward(&bev)?;
        let sites = bev.sites();
        let rows: Vec<[i32; 3]> = sites
            .batch()
            .iter()
            .zip(sites.coords())
            .map(|(&b, c)| [b as i32, c[0], c[1]])
            .collect();
        let f = bev.features().clone();
        // Inference on the CPU: every chain in one host pass; else chain by chain.
        let heads = match super::row_heads::forward(&self.heads, &f) {
            Some(outs) => outs
                .into_iter()
                .map(|(hm, reg)| HeadOutput { hm, reg })
                .collect(),
            None => self
                .heads
                .iter()
                .map(|h| {
                    let (hm, reg) = h.forward(f.clone());
                    HeadOutput { hm, reg }
                })
                .collect(),
        };
        Ok(NetOutput {
            cells: BevCells {
                rows,
                shape: bev_shape,
                batch_size: voxels.batch_size,
                dense: false,
            },
            heads,
        })
    }
}
