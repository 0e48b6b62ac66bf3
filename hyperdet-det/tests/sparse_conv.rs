//! The sparse convolution engine held against dense convolutions of the densified input,
//! computed by independent engines: candle-core for 2D (forward and autograd), burn's dense
//! `conv3d` for 3D. For random sparse inputs, at the active output sites, the outputs and the
//! gradients of `L = sum(out * R)` (random `R`) with respect to the input features, the weight
//! and the bias agree; submanifold outputs keep the input sites; a regular layer's output sites
//! are exactly the support of the dense convolution of the input's indicator. Every
//! formulation is checked. Then the per-site layers (batch norm), the BEV conversions, the
//! rule-book cache and the errors.

use std::collections::{BTreeSet, HashMap};
use std::sync::Arc;

use burn::module::Module;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_det::sparse::{
    ConvKind, Formulation, Sites, SparseBatchNormConfig, SparseConvConfig, SparseError,
    SparseTensor, merge_to_bev,
};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Every formulation; `RuleBook` on the autodiff device is one recorded operation whose
/// forward and backward run on host buffers (the training path), `RuleBookOps` the same rules
/// as burn tensor ops: both are held against the dense references, gradients included.
const FORMULATIONS: [Formulation; 4] = [
    Formulation::NeighbourTable,
    Formulation::RuleBook,
    Formulation::RuleBookOps,
    Formulation::RuleBookBatched,
];

fn rnd(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
        .fold(0.0f32, f32::max);
    assert!(worst < tol, "{what}: worst relative difference {worst}");
}

/// Random distinct sites: each cell active with probability `p`, rows shuffled.
fn random_sites<const S: usize>(
    shape: [usize; S],
    batch: usize,
    p: f64,
    rng: &mut ChaCha8Rng,
) -> (Vec<u32>, Vec<[i32; S]>) {
    let cells: usize = shape.iter().product();
    let mut rows = Vec::new();
    for b in 0..batch {
        for mut flat in 0..cells {
            if rng.random_bool(p) {
                let mut c = [0i32; S];
                for axis in (0..S).rev() {
                    c[axis] = (flat % shape[axis]) as i32;
                    flat /= shape[axis];
                }
                rows.push((b as u32, c));
            }
        }
    }
    rows.shuffle(rng);
    rows.into_iter().unzip()
}

/// Row-major flat index of `(b, c, coords)` in `[B, C, shape...]`.
fn dense_index<const S: usize>(
    b: usize,
    c: usize,
    channels: usize,
    coords: &[i32; S],
    shape: [usize; S],
) -> usize {
    let mut flat = b * channels + c;
    for axis in 0..S {
        flat = flat * shape[axis] + coords[axis] as usize;
    }
    flat
}

/// What the sparse layer returned and the gradients of `sum(out * R)`.
struct SparseRun<const S: usize> {
    out_batch: Vec<u32>,
    out_coords: Vec<[i32; S]>,
    out_shape: [usize; S],
    out: Vec<f32>,
    r: Vec<f32>,
    gx: Vec<f32>,
    gw: Vec<f32>,
    gb: Vec<f32>,
    /// The forward on a device without autodiff (the per-offset formulation's host path).
    out_plain: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn run_sparse<const S: usize>(
    sites: &Arc<Sites<S>>,
    feats: &[f32],
    config: &SparseConvConfig,
    weight: &[f32],
    bias: &[f32],
    formulation: Formulation,
    seed: u64,
) -> SparseRun<S> {
    let dev = Device::flex().autodiff();
    let (cin, cout) = (config.in_channels, config.out_channels);
    let k = weight.len() / (cin * cout);
    let x = Tensor::<2>::from_data(TensorData::new(feats.to_vec(), [sites.len(), cin]), &dev)
        .require_grad();
    let input = SparseTensor::new(x.clone(), Arc::clone(sites)).unwrap();
    // The same layer (weights, bias) on a device.
    let layer = |dev: &Device| {
        config
            .init_with::<S>(
                Tensor::from_data(TensorData::new(weight.to_vec(), [k, cin, cout]), dev),
                Some(Tensor::from_data(
                    TensorData::new(bias.to_vec(), [cout]),
                    dev,
                )),
            )
            .unwrap()
    };
    let conv = layer(&dev);
    let out = conv.forward_with(&input, formulation).unwrap();
    let n_out = out.len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r = rnd(n_out * cout, &mut rng);
    let rt = Tensor::<2>::from_data(TensorData::new(r.clone(), [n_out, cout]), &dev);
    let grads = (out.features().clone() * rt).sum().backward();
    let gx = to_vec(x.grad(&grads).unwrap());
    let gw = to_vec(conv.weight.val().grad(&grads).unwrap());
    let gb = to_vec(conv.bias.as_ref().unwrap().val().grad(&grads).unwrap());
    let out_sites = out.sites().clone();
    let plain = Device::flex();
    let conv_plain = layer(&plain);
    let x_plain =
        Tensor::<2>::from_data(TensorData::new(feats.to_vec(), [sites.len(), cin]), &plain);
    let out_plain = conv_plain
        .forward_with(
            &SparseTensor::new(x_plain, Arc::clone(sites)).unwrap(),
            formulation,
        )
        .unwrap();
    assert_eq!(
        out_plain.sites().coords(),
        out_sites.coords(),
        "plain-device sites"
    );
    let out_plain = to_vec(out_plain.into_features());
    SparseRun {
        out_plain,
        out_batch: out_sites.batch().to_vec(),
        out_coords: out_sites.coords().to_vec(),
        out_shape: out_sites.spatial_shape(),
        out: to_vec(out.into_features()),
        r,
        gx,
        gw,
        gb,
    }
}

/// A layer case: kernel, stride, padding, dilation per axis.
#[derive(Debug, Clone)]
struct Case<const S: usize> {
    kind: ConvKind,
    kernel: [usize; S],
    stride: [usize; S],
    padding: [usize; S],
    dilation: [usize; S],
}

impl<const S: usize> Case<S> {
    fn config(&self, cin: usize, cout: usize) -> SparseConvConfig {
        SparseConvConfig::new(cin, cout, self.kind)
            .with_kernel_size(self.kernel.to_vec())
            .with_stride(self.stride.to_vec())
            .with_padding(self.padding.to_vec())
            .with_dilation(self.dilation.to_vec())
            .with_bias(true)
    }

    /// The dense padding that makes the dense convolution equal the sparse one.
    fn dense_padding(&self) -> [usize; S] {
        match self.kind {
            ConvKind::Submanifold => {
                std::array::from_fn(|a| (self.kernel[a] - 1) / 2 * self.dilation[a])
            }
            ConvKind::Regular => self.padding,
        }
    }
}

fn subm<const S: usize>(k: [usize; S], d: [usize; S]) -> Case<S> {
    Case {
        kind: ConvKind::Submanifold,
        kernel: k,
        stride: [1; S],
        padding: [0; S],
        dilation: d,
    }
}

fn regular<const S: usize>(k: [usize; S], s: [usize; S], p: [usize; S]) -> Case<S> {
    Case {
        kind: ConvKind::Regular,
        kernel: k,
        stride: s,
        padding: p,
        dilation: [1; S],
    }
}

/// The reference's outputs and gradients, dense, `[B, C_out, out...]` / `[B, C_in, in...]` /
/// `[C_out, C_in, k...]` / `[C_out]`.
struct DenseRef {
    out: Vec<f32>,
    out_dims: Vec<usize>,
    gx: Vec<f32>,
    gw: Vec<f32>,
    gb: Vec<f32>,
    /// The dense conv of the indicator with a ones kernel: > 0 where some input reaches.
    support: Vec<f32>,
}

/// Weight `[K, C_in, C_out]` as a dense `[C_out, C_in, k...]`.
fn dense_weight(w: &[f32], k: usize, cin: usize, cout: usize) -> Vec<f32> {
    let mut out = vec![0.0; w.len()];
    for kk in 0..k {
        for ci in 0..cin {
            for co in 0..cout {
                out[(co * cin + ci) * k + kk] = w[(kk * cin + ci) * cout + co];
            }
        }
    }
    out
}

fn candle_conv2d(
    x: &[f32],
    x_dims: [usize; 4],
    w: &[f32],
    w_dims: [usize; 4],
    b: &[f32],
    case: &Case<2>,
    mask_of: impl Fn(&[usize]) -> Vec<f32>,
) -> DenseRef {
    use candle_core::{Tensor as CT, Var};
    let cd = candle_core::Device::Cpu;
    let [n, cin, h, wd] = x_dims;
    let pad = case.dense_padding();
    assert_eq!(case.stride[0], case.stride[1], "candle takes one stride");
    assert_eq!(
        case.dilation[0], case.dilation[1],
        "candle takes one dilation"
    );
    let (stride, dil) = (case.stride[0], case.dilation[0]);
    // The rows and columns the strided kernel reads: candle's conv2d backward (0.9) returns a
    // wrongly sized input gradient when (padded - span) is not a multiple of the stride, and
    // the cells past the last window are never read (their gradient is 0 either way).
    let used = |n: usize, axis: usize| {
        let span = dil * (case.kernel[axis] - 1) + 1;
        (n + 2 * pad[axis] - span) / stride * stride + span
    };
    let (used_h, used_w) = (used(h, 0), used(wd, 1));
    let padded = |t: &CT| {
        t.pad_with_zeros(2, pad[0], pad[0])
            .unwrap()
            .pad_with_zeros(3, pad[1], pad[1])
            .unwrap()
            .narrow(2, 0, used_h)
            .unwrap()
            .narrow(3, 0, used_w)
            .unwrap()
    };
    let cx = Var::from_tensor(&CT::from_vec(x.to_vec(), (n, cin, h, wd), &cd).unwrap()).unwrap();
    let cw = Var::from_tensor(
        &CT::from_vec(w.to_vec(), candle_core::Shape::from_dims(&w_dims), &cd).unwrap(),
    )
    .unwrap();
    let cout = w_dims[0];
    let cb = Var::from_tensor(&CT::from_vec(b.to_vec(), cout, &cd).unwrap()).unwrap();
    let y = padded(cx.as_tensor())
        .conv2d(cw.as_tensor(), 0, stride, dil, 1)
        .unwrap()
        .broadcast_add(&cb.as_tensor().reshape((1, cout, 1, 1)).unwrap())
        .unwrap();
    let out_dims = y.dims().to_vec();
    let m = CT::from_vec(mask_of(&out_dims), y.dims(), &cd).unwrap();
    let grads = (&y * &m).unwrap().sum_all().unwrap().backward().unwrap();
    let flat = |t: &CT| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    DenseRef {
        out: flat(&y),
        out_dims,
        gx: flat(grads.get(cx.as_tensor()).unwrap()),
        gw: flat(grads.get(cw.as_tensor()).unwrap()),
        gb: flat(grads.get(cb.as_tensor()).unwrap()),
        support: Vec::new(),
    }
}

/// The support of the dense conv of the indicator (candle), `[B, 1, Ho, Wo]`.
fn support2d(ind: &[f32], dims: [usize; 4], case: &Case<2>) -> Vec<f32> {
    use candle_core::Tensor as CT;
    let cd = candle_core::Device::Cpu;
    let pad = case.dense_padding();
    let kh = case.kernel[0];
    let kw = case.kernel[1];
    let x = CT::from_vec(ind.to_vec(), candle_core::Shape::from_dims(&dims), &cd)
        .unwrap()
        .pad_with_zeros(2, pad[0], pad[0])
        .unwrap()
        .pad_with_zeros(3, pad[1], pad[1])
        .unwrap();
    let ones = CT::ones((1, 1, kh, kw), candle_core::DType::F32, &cd).unwrap();
    x.conv2d(&ones, 0, case.stride[0], case.dilation[0], 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

#[allow(clippy::too_many_arguments)]
fn burn_conv3d(
    x: &[f32],
    x_dims: [usize; 5],
    w: &[f32],
    w_dims: [usize; 5],
    b: &[f32],
    case: &Case<3>,
    mask_of: impl Fn(&[usize]) -> Vec<f32>,
    ind: &[f32],
) -> DenseRef {
    let dev = Device::flex().autodiff();
    let opts = ConvOptions::new(case.stride, case.dense_padding(), case.dilation, 1);
    let bx = Tensor::<5>::from_data(TensorData::new(x.to_vec(), x_dims), &dev).require_grad();
    let bw = Tensor::<5>::from_data(TensorData::new(w.to_vec(), w_dims), &dev).require_grad();
    let bb = Tensor::<1>::from_data(TensorData::new(b.to_vec(), [w_dims[0]]), &dev).require_grad();
    let y = burn::tensor::module::conv3d(bx.clone(), bw.clone(), Some(bb.clone()), opts.clone());
    let out_dims = y.dims().to_vec();
    let m = Tensor::<5>::from_data(TensorData::new(mask_of(&out_dims), y.dims()), &dev);
    let grads = (y.clone() * m).sum().backward();
    let ones = Tensor::<5>::ones(
        [1, 1, case.kernel[0], case.kernel[1], case.kernel[2]],
        &Device::flex(),
    );
    let [n, _, d, h, wd] = x_dims;
    let support = burn::tensor::module::conv3d(
        Tensor::<5>::from_data(
            TensorData::new(ind.to_vec(), [n, 1, d, h, wd]),
            &Device::flex(),
        ),
        ones,
        None,
        opts,
    );
    DenseRef {
        out: to_vec(y),
        out_dims,
        gx: to_vec(bx.grad(&grads).unwrap()),
        gw: to_vec(bw.grad(&grads).unwrap()),
        gb: to_vec(bb.grad(&grads).unwrap()),
        support: to_vec(support),
    }
}

/// Densified input `[B, C, shape...]` and indicator `[B, shape...]`.
fn densify<const S: usize>(
    batch: &[u32],
    coords: &[[i32; S]],
    feats: &[f32],
    cin: usize,
    shape: [usize; S],
    b: usize,
) -> (Vec<f32>, Vec<f32>) {
    let cells: usize = shape.iter().product();
    let mut x = vec![0.0; b * cin * cells];
    let mut ind = vec![0.0; b * cells];
    for (i, (bb, c)) in batch.iter().zip(coords).enumerate() {
        for ch in 0..cin {
            x[dense_index(*bb as usize, ch, cin, c, shape)] = feats[i * cin + ch];
        }
        ind[dense_index(*bb as usize, 0, 1, c, shape)] = 1.0;
    }
    (x, ind)
}

/// Checks one case against the dense reference for every formulation.
/// R scattered to a dense output grid of the given dims.
type MaskFn<'a> = &'a dyn Fn(&[usize]) -> Vec<f32>;

/// A dense reference: (input, weight, bias, mask, indicator) -> outputs and gradients.
type DenseEngine<'a> = dyn Fn(&[f32], &[f32], &[f32], MaskFn<'_>, &[f32]) -> DenseRef + 'a;

#[allow(clippy::too_many_arguments)]
fn check_case<const S: usize>(
    case: &Case<S>,
    shape: [usize; S],
    batch_size: usize,
    density: f64,
    cin: usize,
    cout: usize,
    seed: u64,
    dense: &DenseEngine<'_>,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (batch, coords) = random_sites(shape, batch_size, density, &mut rng);
    assert!(!batch.is_empty(), "{case:?}: no sites drawn");
    let sites = Arc::new(Sites::new(batch.clone(), coords.clone(), shape, batch_size).unwrap());
    let feats = rnd(sites.len() * cin, &mut rng);
    let k: usize = case.kernel.iter().product();
    let weight = rnd(k * cin * cout, &mut rng);
    let bias = rnd(cout, &mut rng);
    let (x, ind) = densify(&batch, &coords, &feats, cin, shape, batch_size);
    let wd = dense_weight(&weight, k, cin, cout);
    let config = case.config(cin, cout);
    for formulation in FORMULATIONS {
        let what = format!("{case:?} {formulation:?}");
        let run = run_sparse(
            &sites,
            &feats,
            &config,
            &weight,
            &bias,
            formulation,
            seed + 1,
        );
        // R scattered to the dense output grid.
        let mask_of = |dims: &[usize]| {
            let mut m = vec![0.0f32; dims.iter().product()];
            let mut out_shape = [0usize; S];
            out_shape.copy_from_slice(&dims[2..]);
            for (o, (b, c)) in run.out_batch.iter().zip(&run.out_coords).enumerate() {
                for co in 0..cout {
                    m[dense_index(*b as usize, co, cout, c, out_shape)] = run.r[o * cout + co];
                }
            }
            m
        };
        let reference = dense(&x, &wd, &bias, &mask_of, &ind);
        let mut ref_shape = [0usize; S];
        ref_shape.copy_from_slice(&reference.out_dims[2..]);
        assert_eq!(run.out_shape, ref_shape, "{what}: output grid");
        // Output sites.
        let got: BTreeSet<(u32, [i32; S])> = run
            .out_batch
            .iter()
            .copied()
            .zip(run.out_coords.iter().copied())
            .collect();
        assert_eq!(
            got.len(),
            run.out_batch.len(),
            "{what}: duplicate output sites"
        );
        match case.kind {
            ConvKind::Submanifold => {
                assert_eq!(run.out_batch, batch, "{what}: submanifold batch");
                assert_eq!(run.out_coords, coords, "{what}: submanifold sites");
            }
            ConvKind::Regular => {
                let mut want = BTreeSet::new();
                let cells: usize = ref_shape.iter().product();
                for (flat, v) in reference.support.iter().enumerate() {
                    if *v > 0.5 {
                        let b = (flat / cells) as u32;
                        let mut rest = flat % cells;
                        let mut c = [0i32; S];
                        for axis in (0..S).rev() {
                            c[axis] = (rest % ref_shape[axis]) as i32;
                            rest /= ref_shape[axis];
                        }
                        want.insert((b, c));
                    }
                }
                assert_eq!(got, want, "{what}: output sites vs dense support");
            }
        }
        // Outputs at the output sites.
        let mut want = Vec::with_capacity(run.out.len());
        for (b, c) in run.out_batch.iter().zip(&run.out_coords) {
            for co in 0..cout {
                want.push(reference.out[dense_index(*b as usize, co, cout, c, ref_shape)]);
            }
        }
        close(&run.out, &want, 1e-4, &format!("{what}: forward"));
        close(
            &run.out_plain,
            &want,
            1e-4,
            &format!("{what}: forward without autodiff"),
        );
        // d/dx at the active input sites.
        let mut want = Vec::with_capacity(run.gx.len());
        for (b, c) in batch.iter().zip(&coords) {
            for ci in 0..cin {
                want.push(reference.gx[dense_index(*b as usize, ci, cin, c, shape)]);
            }
        }
        close(&run.gx, &want, 1e-4, &format!("{what}: d/dx"));
        close(
            &dense_weight(&run.gw, k, cin, cout),
            &reference.gw,
            1e-4,
            &format!("{what}: d/dw"),
        );
        close(&run.gb, &reference.gb, 1e-4, &format!("{what}: d/db"));
    }
}

fn check_2d(case: Case<2>, shape: [usize; 2], density: f64, cin: usize, cout: usize, seed: u64) {
    let batch_size = 2;
    let [h, w] = shape;
    let k = case.kernel;
    let dense =
        |x: &[f32], wd: &[f32], b: &[f32], mask_of: &dyn Fn(&[usize]) -> Vec<f32>, ind: &[f32]| {
            let mut r = candle_conv2d(
                x,
                [batch_size, cin, h, w],
                wd,
                [cout, cin, k[0], k[1]],
                b,
                &case,
                mask_of,
            );
            r.support = support2d(ind, [batch_size, 1, h, w], &case);
            r
        };
    check_case(&case, shape, batch_size, density, cin, cout, seed, &dense);
}

fn check_3d(case: Case<3>, shape: [usize; 3], density: f64, cin: usize, cout: usize, seed: u64) {
    let batch_size = 2;
    let [d, h, w] = shape;
    let k = case.kernel;
    let dense =
        |x: &[f32], wd: &[f32], b: &[f32], mask_of: &dyn Fn(&[usize]) -> Vec<f32>, ind: &[f32]| {
            burn_conv3d(
                x,
                [batch_size, cin, d, h, w],
                wd,
                [cout, cin, k[0], k[1], k[2]],
                b,
                &case,
                mask_of,
                ind,
            )
        };
    check_case(&case, shape, batch_size, density, cin, cout, seed, &dense);
}

#[test]
fn submanifold_2d_matches_candle() {
    check_2d(subm([3, 3], [1, 1]), [9, 11], 0.3, 3, 4, 10);
    check_2d(subm([5, 5], [1, 1]), [10, 8], 0.2, 2, 3, 11);
    check_2d(subm([3, 5], [2, 2]), [12, 12], 0.25, 3, 2, 12);
}

#[test]
fn regular_2d_matches_candle() {
    check_2d(regular([3, 3], [2, 2], [1, 1]), [9, 11], 0.2, 3, 4, 20);
    check_2d(regular([2, 2], [2, 2], [0, 0]), [8, 10], 0.3, 2, 3, 21);
    check_2d(regular([3, 3], [1, 1], [0, 0]), [7, 7], 0.15, 3, 2, 22);
    check_2d(regular([3, 1], [3, 3], [2, 0]), [11, 9], 0.3, 2, 3, 23);
    let mut dilated = regular([3, 3], [2, 2], [2, 2]);
    dilated.dilation = [2, 2];
    check_2d(dilated, [12, 10], 0.2, 2, 2, 24);
}

#[test]
fn submanifold_3d_matches_burn_conv3d() {
    check_3d(subm([3, 3, 3], [1, 1, 1]), [5, 7, 6], 0.2, 3, 4, 30);
    check_3d(subm([1, 3, 3], [1, 1, 1]), [4, 6, 6], 0.3, 2, 3, 31);
}

#[test]
fn regular_3d_matches_burn_conv3d() {
    // VoxelNeXt / SECOND downsampling: k3 s2 p1.
    check_3d(
        regular([3, 3, 3], [2, 2, 2], [1, 1, 1]),
        [7, 8, 9],
        0.15,
        3,
        4,
        40,
    );
    // CenterPoint's conv_out: k (3, 1, 1), s (2, 1, 1), no padding.
    check_3d(
        regular([3, 1, 1], [2, 1, 1], [0, 0, 0]),
        [7, 5, 5],
        0.3,
        2,
        3,
        41,
    );
    // Anisotropic stride and padding.
    check_3d(
        regular([2, 3, 3], [1, 2, 3], [0, 1, 2]),
        [5, 7, 8],
        0.2,
        2,
        2,
        42,
    );
}

/// The detectors' widths (16 to 128 columns): where the CPU has AVX-512F, the forward, input
/// gradient and weight gradient run the fused kernels (`sparse/fused.rs`) rather than gather +
/// `gemm` + scatter; they are held to the same dense references and tolerance.
#[test]
fn detector_widths_match_burn_conv3d() {
    check_3d(subm([3, 3, 3], [1, 1, 1]), [6, 7, 6], 0.3, 16, 32, 60);
    check_3d(subm([3, 3, 3], [1, 1, 1]), [5, 6, 7], 0.3, 5, 16, 61);
    check_3d(
        regular([3, 3, 3], [2, 2, 2], [1, 1, 1]),
        [7, 8, 9],
        0.2,
        32,
        64,
        62,
    );
    check_3d(subm([3, 3, 3], [1, 1, 1]), [4, 5, 5], 0.3, 128, 128, 63);
    // Widths without a kernel in one direction: 24 columns (forward) over 16 (input gradient).
    check_3d(subm([3, 3, 3], [1, 1, 1]), [5, 5, 5], 0.3, 16, 24, 64);
}

#[test]
fn kernel_size_one() {
    check_2d(subm([1, 1], [1, 1]), [6, 7], 0.4, 3, 5, 50);
    check_2d(regular([1, 1], [1, 1], [0, 0]), [6, 7], 0.4, 3, 5, 51);
    check_2d(regular([1, 1], [2, 2], [0, 0]), [7, 7], 0.4, 2, 3, 52);
    check_3d(subm([1, 1, 1], [1, 1, 1]), [3, 4, 5], 0.4, 4, 2, 53);
    check_3d(
        regular([1, 1, 1], [2, 2, 2], [0, 0, 0]),
        [5, 4, 5],
        0.4,
        2,
        2,
        54,
    );
}

fn sites_2d(rows: &[[i32; 3]], shape: [usize; 2], b: usize) -> Arc<Sites<2>> {
    Arc::new(Sites::from_byx(rows, shape, b).unwrap())
}

fn features(v: Vec<f32>, rows: usize, cols: usize, dev: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [rows, cols]), dev)
}

#[test]
fn layers_sharing_an_indice_key_build_the_rules_once() {
    let dev = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(60);
    let (batch, coords) = random_sites([6, 8, 8], 1, 0.2, &mut rng);
    let sites = Arc::new(Sites::new(batch, coords, [6, 8, 8], 1).unwrap());
    let x = SparseTensor::new(
        features(rnd(sites.len() * 4, &mut rng), sites.len(), 4, &dev),
        sites,
    )
    .unwrap();
    let cfg = SparseConvConfig::submanifold(4, 4, 3).with_indice_key(Some("subm1".into()));
    let a = cfg.init::<3>(&dev).unwrap();
    let b = cfg.init::<3>(&dev).unwrap();
    let y = a.forward(&x).unwrap().relu();
    let z = b.forward(&y).unwrap();
    assert!(
        Arc::ptr_eq(z.sites(), x.sites()),
        "submanifold keeps the sites"
    );
    assert_eq!(x.cache().builds(), 1, "second layer reused the rules");
    // A strided layer makes new sites and new rules; a submanifold layer with the same key over
    // those sites builds its own entry.
    let down = SparseConvConfig::regular(4, 8, 3, 2, 1)
        .with_indice_key(Some("spconv2".into()))
        .init::<3>(&dev)
        .unwrap();
    let d = down.forward(&z).unwrap();
    let c = SparseConvConfig::submanifold(8, 8, 3)
        .with_indice_key(Some("subm1".into()))
        .init::<3>(&dev)
        .unwrap();
    let e = c.forward(&d).unwrap();
    assert_eq!(x.cache().builds(), 3);
    assert_eq!(e.len(), d.len());
    // Same key, same sites, another geometry: refused.
    let clash = SparseConvConfig::submanifold(8, 8, 5)
        .with_indice_key(Some("subm1".into()))
        .init::<3>(&dev)
        .unwrap();
    assert!(matches!(
        clash.forward(&e),
        Err(SparseError::IndiceKeyConflict { .. })
    ));
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let dev = Device::flex();
    let sites = sites_2d(&[[0, 1, 1], [0, 2, 2]], [4, 4], 1);
    assert!(matches!(
        SparseTensor::new(features(vec![0.0; 6], 3, 2, &dev), Arc::clone(&sites)),
        Err(SparseError::RowCount { sites: 2, rows: 3 })
    ));
    let x = SparseTensor::new(features(vec![0.5; 4], 2, 2, &dev), Arc::clone(&sites)).unwrap();
    let conv = SparseConvConfig::submanifold(3, 2, 3)
        .init::<2>(&dev)
        .unwrap();
    assert!(matches!(
        conv.forward(&x),
        Err(SparseError::Channels { .. })
    ));
    // Built for 3 axes, applied to 2.
    let conv3 = SparseConvConfig::submanifold(2, 2, 3)
        .init::<3>(&dev)
        .unwrap();
    assert!(matches!(
        conv3.forward(&x),
        Err(SparseError::AxisCount { .. })
    ));
    assert!(
        SparseConvConfig::submanifold(2, 2, 2)
            .init::<2>(&dev)
            .is_err()
    );
    assert!(
        SparseConvConfig::regular(2, 2, 3, 0, 1)
            .init::<2>(&dev)
            .is_err()
    );
    assert!(
        SparseConvConfig::regular(2, 2, 3, 1, 0)
            .with_kernel_size(vec![3, 3, 3])
            .init::<2>(&dev)
            .is_err()
    );
    // A kernel larger than the padded grid.
    let big = SparseConvConfig::regular(2, 2, 7, 1, 0)
        .init::<2>(&dev)
        .unwrap();
    assert!(matches!(
        big.forward(&x),
        Err(SparseError::EmptyOutput { .. })
    ));
    // Wrong weight shape.
    assert!(
        SparseConvConfig::submanifold(2, 2, 3)
            .init_with::<2>(Tensor::zeros([9, 2, 3], &dev), None)
            .is_err()
    );
    // Residual over other sites.
    let other = SparseTensor::new(
        features(vec![0.5; 4], 2, 2, &dev),
        sites_2d(&[[0, 1, 1], [0, 3, 3]], [4, 4], 1),
    )
    .unwrap();
    assert!(matches!(
        x.clone().add_residual(&other),
        Err(SparseError::SiteMismatch { .. })
    ));
    assert!(SparseBatchNormConfig::new(0).init(&dev).is_err());
    let bn = SparseBatchNormConfig::new(3).init(&dev).unwrap();
    assert!(matches!(bn.forward(x), Err(SparseError::Channels { .. })));
}

#[test]
fn an_empty_input_gives_an_empty_output() {
    let dev = Device::flex();
    let sites = Arc::new(Sites::<3>::new(vec![], vec![], [4, 4, 4], 1).unwrap());
    let x = SparseTensor::new(Tensor::zeros([0, 2], &dev), sites).unwrap();
    for f in FORMULATIONS {
        for cfg in [
            SparseConvConfig::submanifold(2, 3, 3),
            SparseConvConfig::regular(2, 3, 3, 2, 1),
        ] {
            let y = cfg
                .with_formulation(f)
                .with_bias(true)
                .init::<3>(&dev)
                .unwrap()
                .forward(&x)
                .unwrap();
            assert_eq!(y.len(), 0);
            assert_eq!(y.channels(), 3);
        }
    }
    let bn = SparseBatchNormConfig::new(2).init(&dev).unwrap();
    assert_eq!(bn.forward(x.clone()).unwrap().len(), 0);
    assert_eq!(x.collapse_z().unwrap().len(), 0);
    assert_eq!(x.to_dense().dims(), [1, 2, 4, 4, 4]);
}

#[test]
fn batch_norm_over_active_sites_trains_and_evaluates() {
    let dev = Device::flex().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(70);
    let (n, c) = (50, 3);
    let v: Vec<f32> = rnd(n * c, &mut rng).iter().map(|x| 3.0 * x + 1.5).collect();
    let rows: Vec<[i32; 3]> = (0..n as i32).map(|i| [0, i / 10, i % 10]).collect();
    let x =
        SparseTensor::new(features(v.clone(), n, c, &dev), sites_2d(&rows, [5, 10], 1)).unwrap();
    let bn = SparseBatchNormConfig::new(c).init(&dev).unwrap();
    let y = to_vec(bn.forward(x.clone()).unwrap().into_features());
    let mut mean = vec![0.0f64; c];
    let mut var = vec![0.0f64; c];
    for ch in 0..c {
        mean[ch] = (0..n).map(|i| f64::from(v[i * c + ch])).sum::<f64>() / n as f64;
        var[ch] = (0..n)
            .map(|i| (f64::from(v[i * c + ch]) - mean[ch]).powi(2))
            .sum::<f64>()
            / n as f64;
    }
    let want: Vec<f32> = (0..n * c)
        .map(|i| ((f64::from(v[i]) - mean[i % c]) / (var[i % c] + 1e-3).sqrt()) as f32)
        .collect();
    close(&y, &want, 1e-4, "batch norm (train)");
    // Running stats: (1 - 0.01) * (0, 1) + 0.01 * batch.
    let rm = to_vec(bn.norm.running_mean.value_sync());
    let rv = to_vec(bn.norm.running_var.value_sync());
    let want_rm: Vec<f32> = mean.iter().map(|m| (0.01 * m) as f32).collect();
    let want_rv: Vec<f32> = var.iter().map(|s| (0.99 + 0.01 * s) as f32).collect();
    close(&rm, &want_rm, 1e-5, "running mean");
    close(&rv, &want_rv, 1e-5, "running var");
    // Eval mode: the running statistics.
    let eval = bn.valid();
    let y = to_vec(eval.forward(x).unwrap().into_features());
    let want: Vec<f32> = (0..n * c)
        .map(|i| {
            ((f64::from(v[i]) - f64::from(rm[i % c])) / (f64::from(rv[i % c]) + 1e-3).sqrt()) as f32
        })
        .collect();
    close(&y, &want, 1e-4, "batch norm (eval)");
}

#[test]
fn dense_bev_and_height_compression_place_features() {
    let dev = Device::flex();
    // Sites (b, z, y, x) with features [10 b + z, y + x / 10].
    let rows = [[0, 0, 1, 2], [0, 2, 1, 2], [1, 1, 0, 3], [0, 1, 2, 0]];
    let sites = Arc::new(Sites::from_bzyx(&rows, [3, 3, 4], 2).unwrap());
    let v: Vec<f32> = rows
        .iter()
        .flat_map(|r| [(10 * r[0] + r[1]) as f32, r[2] as f32 + r[3] as f32 / 10.0])
        .collect();
    let x = SparseTensor::new(features(v.clone(), 4, 2, &dev), sites).unwrap();
    let dense = x.to_dense();
    assert_eq!(dense.dims(), [2, 2, 3, 3, 4]);
    let d = to_vec(dense);
    let mut want = vec![0.0f32; 2 * 2 * 3 * 3 * 4];
    for (i, r) in rows.iter().enumerate() {
        for ch in 0..2 {
            let at = ((((r[0] as usize * 2 + ch) * 3 + r[1] as usize) * 3 + r[2] as usize) * 4)
                + r[3] as usize;
            want[at] = v[i * 2 + ch];
        }
    }
    assert_eq!(d, want);
    // HeightCompression: channel c * D + z.
    let hc = x.height_compression();
    assert_eq!(hc.dims(), [2, 6, 3, 4]);
    let hc = to_vec(hc);
    for (i, r) in rows.iter().enumerate() {
        for ch in 0..2 {
            let plane = ch * 3 + r[1] as usize;
            let at = ((r[0] as usize * 6 + plane) * 3 + r[2] as usize) * 4 + r[3] as usize;
            assert_eq!(hc[at], v[i * 2 + ch]);
        }
    }
    // collapse_z sums sites sharing (b, y, x): rows 0 and 1.
    let bev = x.collapse_z().unwrap();
    assert_eq!(bev.spatial_shape(), [3, 4]);
    assert_eq!(bev.len(), 3);
    let f = to_vec(bev.features().clone());
    let at = |b: u32, y: i64, xx: i64| bev.sites().find(b, [y, xx]).unwrap();
    assert_eq!(&f[at(0, 1, 2) * 2..at(0, 1, 2) * 2 + 2], &[2.0, 2.4]);
    assert_eq!(&f[at(1, 0, 3) * 2..at(1, 0, 3) * 2 + 2], &[11.0, 0.3]);
    let dense2 = to_vec(bev.to_dense());
    // b 0, channel 1, y 1, x 2: ((0 * 2 + 1) * 3 + 1) * 4 + 2.
    assert_eq!(dense2[18], 2.4);
}

#[test]
fn bev_merge_scales_and_sums_and_passes_gradients() {
    let dev = Device::flex().autodiff();
    // Stride-8 grid 8 x 8; a stride-16 part (x2) and a stride-32 part (x4).
    let s8 = Arc::new(Sites::from_bzyx(&[[0, 0, 2, 2], [0, 1, 4, 4]], [2, 8, 8], 1).unwrap());
    let s16 = Arc::new(Sites::from_bzyx(&[[0, 0, 1, 1], [0, 0, 3, 3]], [1, 4, 4], 1).unwrap());
    let s32 = Arc::new(Sites::from_bzyx(&[[0, 0, 1, 1]], [1, 2, 2], 1).unwrap());
    let f8 = features(vec![1.0, 2.0], 2, 1, &dev).require_grad();
    let f16 = features(vec![10.0, 20.0], 2, 1, &dev).require_grad();
    let f32_ = features(vec![100.0], 1, 1, &dev).require_grad();
    let a = SparseTensor::new(f8.clone(), s8).unwrap();
    let b = SparseTensor::new(f16.clone(), s16).unwrap();
    let c = SparseTensor::new(f32_.clone(), s32).unwrap();
    let bev = merge_to_bev(&[(&a, 1), (&b, 2), (&c, 4)], [8, 8]).unwrap();
    // (2,2): 1 + 10; (4,4): 2 + 100; (6,6): 20.
    let got: HashMap<[i32; 2], f32> = bev
        .sites()
        .coords()
        .iter()
        .copied()
        .zip(to_vec(bev.features().clone()))
        .collect();
    assert_eq!(got.len(), 3);
    assert_eq!(got[&[2, 2]], 11.0);
    assert_eq!(got[&[4, 4]], 102.0);
    assert_eq!(got[&[6, 6]], 20.0);
    let w = features(vec![1.0, 2.0, 3.0], 3, 1, &dev);
    let grads = (bev.features().clone() * w).sum().backward();
    // Each source row gets the weight of the BEV row it landed on.
    let row = |y: i64| (bev.sites().find(0, [y, y]).unwrap() + 1) as f32;
    assert_eq!(to_vec(f8.grad(&grads).unwrap()), vec![row(2), row(4)]);
    assert_eq!(to_vec(f16.grad(&grads).unwrap()), vec![row(2), row(6)]);
    assert_eq!(to_vec(f32_.grad(&grads).unwrap()), vec![row(4)]);
    // Out of the target grid.
    assert!(matches!(
        merge_to_bev(&[(&a, 2)], [8, 8]),
        Err(SparseError::MergeOutOfRange { .. })
    ));
    assert!(matches!(
        merge_to_bev(&[], [8, 8]),
        Err(SparseError::NoParts { .. })
    ));
}
