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

use super::blocks::{ConvBnRelu, HM_BIAS_INIT, REG_OUTPUTS, Stage, input_and_stages, input_tensor};
use super::config::{DetectorConfig, centerpoint_depth};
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
        activation::relu(
            self.bn
                .forward(hyperdet_kernels::conv2d::conv2d(&self.conv, x)),
        )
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
}

/// [`CenterPoint::heads_forward`] of `heads`.
fn heads_forward(heads: &[DenseGroupHead], x: Tensor<4>) -> Vec<HeadOutput> {
    if heads.is_empty() {
        return Vec::new();
    }
    let [bsz, _, h, w] = x.dims();
    let outs: Vec<&DenseOut> = heads
        .iter()
        .flat_map(|g| std::iter::once(&g.hm).chain(&g.reg))
        .collect();
    let hidden: Vec<&Conv2d> = outs.iter().map(|o| &o.hidden.conv).collect();
    let hidden_rows: usize = hidden.iter().map(|c| c.weight.dims()[0]).sum();
    let (hw, hb, geo) = concatenated(&hidden);
    let y = hyperdet_kernels::conv2d::conv2d_groups(x, hw, hb, geo.0, geo.1, &[hidden_rows]);
    let bns: Vec<&BatchNorm> = outs.iter().map(|o| &o.hidden.bn).collect();
    let y = activation::relu(batch_norm_concatenated(&bns, y));
    let last: Vec<&Conv2d> = outs.iter().map(|o| &o.out).collect();
    let couts: Vec<usize> = last.iter().map(|c| c.weight.dims()[0]).collect();
    let (ow, ob, geo) = concatenated(&last);
    let y = hyperdet_kernels::conv2d::conv2d_groups(y, ow, ob, geo.0, geo.1, &couts);
    let total: usize = couts.iter().sum();
    let rows = y.permute([0, 2, 3, 1]).reshape([bsz * h * w, total]);
    let mut at = 0;
    let mut couts = couts.into_iter();
    heads
        .iter()
        .map(|g| {
            let n_hm: usize = couts.next().unwrap_or(0);
            let n_reg: usize = couts.by_ref().take(g.reg.len()).sum();
            let hm = rows.clone().narrow(1, at, n_hm);
            let reg = rows.clone().narrow(1, at + n_hm, n_reg);
            at += n_hm + n_reg;
            HeadOutput { hm, reg }
        })
        .collect()
}

/// The weights of `convs` concatenated along their outputs, their biases (zeros where one has
/// none) likewise, and their stride and symmetric padding.
///
/// # Panics
/// Where the layers differ in stride or padding, are dilated or grouped, or pad unevenly (CenterPoint's heads are all
/// 3 x 3, stride 1, padding 1 by construction).
fn concatenated(convs: &[&Conv2d]) -> (Tensor<4>, Tensor<1>, ([usize; 2], [usize; 2])) {
    let pad_of = |c: &Conv2d| match c.padding {
        PaddingConfig2d::Explicit(t, l, b, r) if t == b && l == r => [t, l],
        PaddingConfig2d::Valid => [0, 0],
        ref p => panic!("a head convolution padded {p:?}"),
    };
    let geo = (convs[0].stride, pad_of(convs[0]));
    assert!(
        convs
            .iter()
            .all(|c| (c.stride, pad_of(c)) == geo && c.dilation == [1, 1] && c.groups == 1),
        "head convolutions of different geometry"
    );
    let w = Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0);
    let b = Tensor::cat(
        convs
            .iter()
            .map(|c| match &c.bias {
                Some(b) => b.val(),
                None => Tensor::zeros([c.weight.dims()[0]], &c.weight.device()),
            })
            .collect(),
        0,
    );
    (w, b, geo)
}

/// `x`, whose channels are those of `bns` one layer after another, through each layer's
/// batch norm: burn's `BatchNorm::forward` for each slice of channels, as one normalisation of
/// `x` (batch statistics on the autodiff device where the layers train, running statistics
/// otherwise), each layer's running statistics updated from its own channels with its own
/// momentum. Layers that disagree in training mode or epsilon are normalised one by one.
fn batch_norm_concatenated(bns: &[&BatchNorm], x: Tensor<4>) -> Tensor<4> {
    let train = |b: &BatchNorm| x.device().is_autodiff() && b.training.is_enabled();
    let first = bns[0];
    let uniform = bns
        .iter()
        .all(|b| train(b) == train(first) && b.epsilon == first.epsilon);
    let widths: Vec<usize> = bns.iter().map(|b| b.gamma.dims()[0]).collect();
    if !uniform {
        let mut at = 0;
        let parts = bns
            .iter()
            .zip(&widths)
            .map(|(b, &c)| {
                let y = b.forward(x.clone().narrow(1, at, c));
                at += c;
                y
            })
            .collect();
        return Tensor::cat(parts, 1);
    }
    let cat =
        |f: &dyn Fn(&BatchNorm) -> Tensor<1>| Tensor::cat(bns.iter().map(|b| f(b)).collect(), 0);
    let gamma = cat(&|b| b.gamma.val());
    let beta = cat(&|b| b.beta.val());
    if !train(first) {
        let device = x.device();
        let mean = cat(&|b| b.running_mean.value()).to_device(&device);
        let var = cat(&|b| b.running_var.value()).to_device(&device);
        return burn::tensor::module::batch_norm(x, gamma, beta, mean, var, first.epsilon);
    }
    let device = x.device();
    let r = burn::tensor::module::batch_norm_train(x, gamma, beta, first.epsilon);
    let (mean, var) = (r.mean.detach(), r.variance.detach());
    let mut at = 0;
    for (b, &c) in bns.iter().zip(&widths) {
        let m = b.momentum;
        let run = |state: &burn::module::RunningState<Tensor<1>>, batch: &Tensor<1>| {
            let updated = state
                .value_sync()
                .to_device(&device)
                .mul_scalar(1.0 - m)
                .add(batch.clone().narrow(0, at, c).mul_scalar(m));
            state.update(updated.detach());
        };
        run(&b.running_mean, &mean);
        run(&b.running_var, &var);
        at += c;
    }
    r.output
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

    /// Every separate head on the shared map `x [batch, c, h, w]`, as two operations where
    /// OpenPCDet runs two per output: the hidden 3 x 3 convolutions of all heads read the same
    /// map, so they run as one convolution with their weights concatenated (one unfolding of
    /// `x` and one product with `c x outputs` rows instead of `outputs` products with `c`), their
    /// batch norms as one over the concatenated channels (each layer's running statistics
    /// updated from its own channels), and each head's output convolution reads its own slice
    /// of that as one grouped convolution ([`hyperdet_kernels::conv2d::conv2d_groups`]). The same
    /// function as every head through its own layers (a test holds the two together, outputs
    /// and gradients); the parameters and checkpoints are the same.
    fn heads_forward(&self, x: Tensor<4>) -> Vec<HeadOutput> {
        heads_forward(&self.heads, x)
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
        let heads = self.heads_forward(x);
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::RunningState;
    use burn::tensor::TensorData;

    fn values(n: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|i| ((((i + seed) * 2_654_435_761) % 2001) as f32 / 1000.0 - 1.0) * scale)
            .collect()
    }

    /// Heads for groups of 1 and 3 classes on `c` channels, every parameter and running
    /// statistic set from `values` (so that two calls build equal heads with separate state).
    fn heads(c: usize, d: &Device) -> Vec<DenseGroupHead> {
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), d);
        let mut heads: Vec<DenseGroupHead> = [1usize, 3]
            .iter()
            .map(|&k| DenseGroupHead {
                hm: DenseOut::new(c, k, true, 0.1, d),
                reg: REG_OUTPUTS
                    .iter()
                    .map(|&o| DenseOut::new(c, o, false, 0.1, d))
                    .collect(),
            })
            .collect();
        for (g, head) in heads.iter_mut().enumerate() {
            for (k, o) in std::iter::once(&mut head.hm)
                .chain(head.reg.iter_mut())
                .enumerate()
            {
                let s = 20 * g + 3 * k;
                let bn = &mut o.hidden.bn;
                bn.running_mean = RunningState::new(t1(values(c, s, 0.5)));
                bn.running_var = RunningState::new(t1(values(c, s + 1, 0.4)
                    .into_iter()
                    .map(|v| v + 0.6)
                    .collect()));
                bn.gamma = Param::from_tensor(t1(values(c, s + 2, 0.3)
                    .into_iter()
                    .map(|v| v + 1.0)
                    .collect()));
                bn.beta = Param::from_tensor(t1(values(c, s + 3, 0.2)));
                for (conv, seed) in [(&mut o.hidden.conv, s + 4), (&mut o.out, s + 5)] {
                    let dims = conv.weight.dims();
                    let n = dims.iter().product();
                    conv.weight = Param::from_tensor(Tensor::from_data(
                        TensorData::new(values(n, seed, 0.3), dims),
                        d,
                    ));
                    conv.bias = Some(Param::from_tensor(t1(values(dims[0], seed + 7, 0.1))));
                }
            }
        }
        heads
    }

    /// What the merged pass replaces: every output through its own burn layers
    /// (`Conv2d::forward`, `BatchNorm::forward`, ReLU, `Conv2d::forward`), as rows.
    fn per_layer(heads: &[DenseGroupHead], x: Tensor<4>) -> Vec<(Tensor<2>, Tensor<2>)> {
        let [b, _, h, w] = x.dims();
        let rows = |t: Tensor<4>| {
            let c = t.dims()[1];
            t.permute([0, 2, 3, 1]).reshape([b * h * w, c])
        };
        let one = |o: &DenseOut| {
            let y = activation::relu(o.hidden.bn.forward(o.hidden.conv.forward(x.clone())));
            rows(o.out.forward(y))
        };
        heads
            .iter()
            .map(|g| (one(&g.hm), Tensor::cat(g.reg.iter().map(one).collect(), 1)))
            .collect()
    }

    fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    fn assert_close(what: &str, got: Vec<f32>, want: Vec<f32>) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (k, (p, q)) in got.iter().zip(&want).enumerate() {
            assert!(
                (p - q).abs() <= 1e-4 * (1.0 + q.abs()),
                "{what}[{k}]: {p} vs {q}"
            );
        }
    }

    /// The merged heads against every head through its own layers: outputs on the plain
    /// device (running statistics), and on the autodiff device outputs, the gradients of a
    /// weighted sum for the input and every parameter, and each layer's running statistics
    /// after the step.
    #[test]
    fn merged_heads_equal_the_per_layer_heads() {
        let (b, c, h, w) = (2usize, 8usize, 5usize, 6usize);
        let xv = values(b * c * h * w, 3, 1.5);
        for dev in [Device::flex(), Device::flex().autodiff()] {
            let tracked = dev.is_autodiff();
            let ours_heads = heads(c, &dev);
            let ref_heads = heads(c, &dev);
            let x = Tensor::<4>::from_data(TensorData::new(xv.clone(), [b, c, h, w]), &dev);
            let (xo, xr) = if tracked {
                (x.clone().require_grad(), x.require_grad())
            } else {
                (x.clone(), x)
            };
            let ours = heads_forward(&ours_heads, xo.clone());
            let theirs = per_layer(&ref_heads, xr.clone());
            assert_eq!(ours.len(), theirs.len());
            let mut loss_o = Vec::new();
            let mut loss_r = Vec::new();
            for (g, (o, (hm, reg))) in ours.into_iter().zip(theirs).enumerate() {
                assert_eq!(o.hm.dims(), hm.dims(), "group {g} hm shape");
                assert_eq!(o.reg.dims(), reg.dims(), "group {g} reg shape");
                assert_close(
                    &format!("group {g} hm"),
                    vec_of(o.hm.clone()),
                    vec_of(hm.clone()),
                );
                assert_close(
                    &format!("group {g} reg"),
                    vec_of(o.reg.clone()),
                    vec_of(reg.clone()),
                );
                let wts = |t: &Tensor<2>, s: usize| {
                    let [n, k] = t.dims();
                    Tensor::<2>::from_data(TensorData::new(values(n * k, s, 1.0), [n, k]), &dev)
                };
                let (rh, rr) = (wts(&hm, 50 + g), wts(&reg, 60 + g));
                loss_o.push((o.hm * rh.clone()).sum() + (o.reg * rr.clone()).sum());
                loss_r.push((hm * rh).sum() + (reg * rr).sum());
            }
            if !tracked {
                continue;
            }
            let go = Tensor::cat(loss_o, 0).sum().backward();
            let gr = Tensor::cat(loss_r, 0).sum().backward();
            assert_close(
                "dx",
                vec_of(xo.grad(&go).expect("ours")),
                vec_of(xr.grad(&gr).expect("theirs")),
            );
            fn outs(hs: &[DenseGroupHead]) -> Vec<&DenseOut> {
                hs.iter()
                    .flat_map(|g| std::iter::once(&g.hm).chain(&g.reg))
                    .collect()
            }
            let pairs = outs(&ours_heads).into_iter().zip(outs(&ref_heads));
            for (k, (a, r)) in pairs.enumerate() {
                let g4 = |p: &Param<Tensor<4>>, gs| vec_of(p.grad(gs).expect("a gradient"));
                let g1 = |p: &Param<Tensor<1>>, gs| vec_of(p.grad(gs).expect("a gradient"));
                assert_close(
                    &format!("{k} hidden dw"),
                    g4(&a.hidden.conv.weight, &go),
                    g4(&r.hidden.conv.weight, &gr),
                );
                assert_close(
                    &format!("{k} out dw"),
                    g4(&a.out.weight, &go),
                    g4(&r.out.weight, &gr),
                );
                for (what, pa, pr) in [
                    (
                        "hidden db",
                        a.hidden.conv.bias.as_ref(),
                        r.hidden.conv.bias.as_ref(),
                    ),
                    ("out db", a.out.bias.as_ref(), r.out.bias.as_ref()),
                ] {
                    assert_close(
                        &format!("{k} {what}"),
                        g1(pa.unwrap(), &go),
                        g1(pr.unwrap(), &gr),
                    );
                }
                assert_close(
                    &format!("{k} dgamma"),
                    g1(&a.hidden.bn.gamma, &go),
                    g1(&r.hidden.bn.gamma, &gr),
                );
                assert_close(
                    &format!("{k} dbeta"),
                    g1(&a.hidden.bn.beta, &go),
                    g1(&r.hidden.bn.beta, &gr),
                );
                let (ba, br) = (&a.hidden.bn, &r.hidden.bn);
                assert_close(
                    &format!("{k} running mean"),
                    vec_of(ba.running_mean.value_sync()),
                    vec_of(br.running_mean.value_sync()),
                );
                assert_close(
                    &format!("{k} running var"),
                    vec_of(ba.running_var.value_sync()),
                    vec_of(br.running_var.value_sync()),
                );
            }
        }
    }
}
