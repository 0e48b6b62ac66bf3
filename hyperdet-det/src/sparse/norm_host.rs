//! Batch norm over the `[N, C]` feature matrix of a sparse tensor on host buffers, for the CPU
//! backend (issue 15): in training, ONE operation of burn's autodiff graph whose forward computes
//! the batch statistics and the normalised output in two passes over the rows and whose
//! backward is the closed form; in inference, one pass `y = x s + t` with the running statistics
//! folded into a per-channel scale and shift.
//!
//! burn's generic `batch_norm_train` (and its backward) reads `[N, C]` as `[batch, channels]`
//! and transposes it to `[C, N]` for every reduction: four transposed copies and about a dozen
//! element-wise passes over the rows per layer and step, which the profile of a VoxelNeXt training step put
//! at a fifth of its time. Here the rows are read in place.
//!
//! Forward (biased batch variance, as burn and PyTorch normalise with):
//! `mean_c = sum_n x_nc / N`, `var_c = sum_n (x_nc - mean_c)^2 / N`,
//! `xhat = (x - mean) / sqrt(var + eps)`, `y = gamma xhat + beta`.
//! Backward: `dbeta_c = sum_n g_nc`, `dgamma_c = sum_n g_nc xhat_nc`,
//! `dx = gamma inv_std (g - dbeta / N - xhat dgamma / N)`.
//! Sums run over fixed row blocks in `f64`, each block's partial in order, so the result does
//! not depend on the thread count.

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Tensor};
use hyperdet_kernels::autodiff::{flex, host_f32, record};
use hyperdet_kernels::multiversion;
use rayon::prelude::*;

/// Rows per block of the reductions (fixed: the order of the sums never depends on threads).
const BLOCK: usize = 2048;

/// Sums over the `n` rows of what `f(row, acc)` adds into a `width`-long accumulator, as
/// block partials added in block order.
fn row_sums(
    n: usize,
    width: usize,
    f: impl Fn(std::ops::Range<usize>, &mut [f64]) + Sync,
) -> Vec<f64> {
    let blocks = n.div_ceil(BLOCK);
    let partials: Vec<Vec<f64>> = (0..blocks)
        .into_par_iter()
        .map(|b| {
            let mut acc = vec![0f64; width];
            f(b * BLOCK..((b + 1) * BLOCK).min(n), &mut acc);
            acc
        })
        .collect();
    let mut total = vec![0f64; width];
    for p in partials {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

// The row loops below are compiled once per instruction set and picked at run time
// (`hyperdet_kernels::multiversion!`): the same source, so the same bits on every set.

multiversion! {
    /// `acc[ch] += x[r, ch]` over the rows of `x` (`c` columns).
    fn sum_rows(x: &[f32], c: usize, acc: &mut [f64]) {
        for row in x.chunks_exact(c) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v as f64;
            }
        }
    }
}

multiversion! {
    /// `acc[ch] += (x[r, ch] - mean[ch])^2` over the rows of `x`.
    fn sum_sq_rows(x: &[f32], c: usize, mean: &[f64], acc: &mut [f64]) {
        for row in x.chunks_exact(c) {
            for ((a, &v), m) in acc.iter_mut().zip(row).zip(mean) {
                let d = v as f64 - m;
                *a += d * d;
            }
        }
    }
}

multiversion! {
    /// `out[r] = x[r] scale + shift`, row by row.
    fn affine_rows(out: &mut [f32], x: &[f32], c: usize, scale: &[f32], shift: &[f32]) {
        for (orow, xrow) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for (((y, &v), &s), &t) in orow.iter_mut().zip(xrow).zip(scale).zip(shift) {
                *y = v * s + t;
            }
        }
    }
}

multiversion! {
    /// `acc_g += g`, `acc_gx += g xhat` over the rows (`xhat = (x - mean) inv`).
    fn grad_sums_rows(
        x: &[f32],
        g: &[f32],
        c: usize,
        mean: &[f32],
        inv: &[f32],
        acc_g: &mut [f64],
        acc_gx: &mut [f64],
    ) {
        for (xr, gr) in x.chunks_exact(c).zip(g.chunks_exact(c)) {
            for ch in 0..c {
                let xhat = (xr[ch] - mean[ch]) * inv[ch];
                acc_g[ch] += gr[ch] as f64;
                acc_gx[ch] += (gr[ch] * xhat) as f64;
            }
        }
    }
}

multiversion! {
    /// `dx = k (g - mean_g - xhat mean_gx)` row by row.
    fn dx_rows(
        out: &mut [f32],
        x: &[f32],
        g: &[f32],
        c: usize,
        coef: [&[f32]; 5],
    ) {
        let [mean, inv, k, mean_g, mean_gx] = coef;
        for ((orow, xr), gr) in out
            .chunks_exact_mut(c)
            .zip(x.chunks_exact(c))
            .zip(g.chunks_exact(c))
        {
            for ch in 0..c {
                let xhat = (xr[ch] - mean[ch]) * inv[ch];
                orow[ch] = k[ch] * (gr[ch] - mean_g[ch] - xhat * mean_gx[ch]);
            }
        }
    }
}

/// Batch statistics of `x` (`[n, c]`, row-major): mean and biased variance per channel.
pub(crate) fn batch_stats(x: &[f32], n: usize, c: usize) -> (Vec<f32>, Vec<f32>) {
    let sums = row_sums(n, c, |rows, acc| {
        sum_rows(&x[rows.start * c..rows.end * c], c, acc);
    });
    let mean: Vec<f64> = sums.iter().map(|s| s / n as f64).collect();
    let sq = row_sums(n, c, |rows, acc| {
        sum_sq_rows(&x[rows.start * c..rows.end * c], c, &mean, acc);
    });
    (
        mean.iter().map(|&m| m as f32).collect(),
        sq.iter().map(|s| (s / n as f64) as f32).collect(),
    )
}

/// `y = x scale + shift` per channel (row-major `[n, c]`).
pub(crate) fn affine(x: &[f32], c: usize, scale: &[f32], shift: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(BLOCK * c)
        .zip(x.par_chunks(BLOCK * c))
        .for_each(|(o, xi)| affine_rows(o, xi, c, scale, shift));
    out
}

/// `1 / sqrt(var + eps)` per channel.
fn inv_std(var: &[f32], eps: f64) -> Vec<f32> {
    var.iter()
        .map(|&v| (1.0 / (v as f64 + eps).sqrt()) as f32)
        .collect()
}

/// The scale and shift of normalising with `mean` / `var` and then applying `gamma` / `beta`.
pub(crate) fn fold(
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    let inv = inv_std(var, eps);
    let scale: Vec<f32> = gamma.iter().zip(&inv).map(|(g, i)| g * i).collect();
    let shift = beta
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    (scale, shift)
}

/// The gradients `[dx, dgamma, dbeta]` of the training forward, given the output gradient `g`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    x: &[f32],
    g: &[f32],
    gamma: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
    n: usize,
    c: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let inv = inv_std(var, eps);
    let sums = row_sums(n, 2 * c, |rows, acc| {
        let (acc_g, acc_gx) = acc.split_at_mut(c);
        let (a, b) = (rows.start * c, rows.end * c);
        grad_sums_rows(&x[a..b], &g[a..b], c, mean, &inv, acc_g, acc_gx);
    });
    let dbeta: Vec<f32> = sums[..c].iter().map(|&s| s as f32).collect();
    let dgamma: Vec<f32> = sums[c..].iter().map(|&s| s as f32).collect();
    let mean_g: Vec<f32> = sums[..c].iter().map(|&s| (s / n as f64) as f32).collect();
    let mean_gx: Vec<f32> = sums[c..].iter().map(|&s| (s / n as f64) as f32).collect();
    let k: Vec<f32> = gamma.iter().zip(&inv).map(|(g, i)| g * i).collect();
    let mut dx = vec![0f32; x.len()];
    dx.par_chunks_mut(BLOCK * c)
        .zip(x.par_chunks(BLOCK * c).zip(g.par_chunks(BLOCK * c)))
        .for_each(|(o, (xb, gb))| dx_rows(o, xb, gb, c, [mean, &inv, &k, &mean_g, &mean_gx]));
    (dx, dgamma, dbeta)
}

/// The backward step's state: the input (a shared buffer), `gamma` and the batch statistics.
#[derive(Clone, Debug)]
struct NormState {
    x: FlexTensor,
    gamma: Vec<f32>,
    mean: Vec<f32>,
    var: Vec<f32>,
    eps: f64,
}

#[derive(Debug)]
struct BatchNormBackward;

impl Backward<Flex, 3> for BatchNormBackward {
    type State = NormState;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let dout = grads.consume::<Flex>(&ops.node);
        let NormState {
            x,
            gamma,
            mean,
            var,
            eps,
        } = ops.state;
        let shape = x.layout().shape();
        let (n, c) = (shape[0], shape[1]);
        let (dx, dgamma, dbeta) = {
            let xs = host_f32(&x);
            let gs = host_f32(&dout);
            backward(&xs, &gs, &gamma, &mean, &var, eps, n, c)
        };
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex(dx, vec![n, c]));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, flex(dgamma, vec![c]));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, flex(dbeta, vec![c]));
        }
    }
}

/// Training batch norm of `x` (`[N, C]`) recorded as one autodiff step: the output and the
/// batch mean and biased variance (for the running statistics); `None` where the operands are
/// not `f32` tensors of the CPU autodiff backend (the caller then takes burn's layer).
pub(crate) fn batch_norm_train(
    x: &Tensor<2>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    eps: f64,
) -> Option<(Tensor<2>, Vec<f32>, Vec<f32>)> {
    if [x.dtype(), gamma.dtype(), beta.dtype()]
        .iter()
        .any(|d| *d != DType::F32)
    {
        return None;
    }
    record(BatchNormBackward, [x, gamma, beta], |[xp, gp, bp]| {
        let shape = xp.layout().shape();
        let (n, c) = (shape[0], shape[1]);
        let gamma_h = host_f32(&gp).into_owned();
        let beta_h = host_f32(&bp).into_owned();
        let (out, mean, var) = {
            let xs = host_f32(&xp);
            let (mean, var) = batch_stats(&xs, n, c);
            let (scale, shift) = fold(&gamma_h, &beta_h, &mean, &var, eps);
            (affine(&xs, c, &scale, &shift), mean, var)
        };
        let state = NormState {
            x: xp,
            gamma: gamma_h,
            mean: mean.clone(),
            var: var.clone(),
            eps,
        };
        (flex(out, [n, c]), state, (mean, var))
    })
    .map(|(out, (mean, var))| (out, mean, var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sparse::{Sites, SparseBatchNorm, SparseBatchNormConfig, SparseTensor};
    use burn::module::Param;
    use burn::tensor::{Device, TensorData};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Arc;

    fn random(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    /// A layer with the given affine parameters and running statistics.
    fn layer(c: usize, p: [&[f32]; 4], dev: &Device) -> SparseBatchNorm {
        let mut bn = SparseBatchNormConfig::new(c).init(dev).unwrap();
        let t = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [c]), dev);
        bn.norm.gamma = Param::from_tensor(t(p[0]));
        bn.norm.beta = Param::from_tensor(t(p[1]));
        bn.norm.running_mean = burn::module::RunningState::new(t(p[2]));
        bn.norm.running_var = burn::module::RunningState::new(t(p[3]));
        bn
    }

    fn vec1(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    fn vec2(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let scale = want.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        let worst = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= tol * scale,
            "{what}: max |diff| {worst} > {tol} x {scale}"
        );
    }

    /// Training mode on the CPU autodiff device against burn's own `BatchNorm` layer (its generic
    /// `batch_norm_train` op and backward): the output, the gradients of `sum(out * R)` with
    /// respect to `x`, gamma and beta, and the running statistics after the update, over more
    /// rows than one reduction block.
    #[test]
    fn training_matches_burns_batch_norm() {
        let (n, c) = (2 * BLOCK + 77, 16);
        let dev = Device::flex().autodiff();
        let params = [
            random(c, 1, 0.5, 1.5),
            random(c, 2, -0.5, 0.5),
            random(c, 3, -1.0, 1.0),
            random(c, 4, 0.5, 2.0),
        ];
        let p = [&params[0][..], &params[1], &params[2], &params[3]];
        let xs = random(n * c, 5, -3.0, 5.0);
        let r = Tensor::<2>::from_data(TensorData::new(random(n * c, 6, -1.0, 1.0), [n, c]), &dev);
        let ours = layer(c, p, &dev);
        let reference = layer(c, p, &dev);
        let run = |f: &dyn Fn(Tensor<2>) -> Tensor<2>, bn: &SparseBatchNorm| {
            let x =
                Tensor::<2>::from_data(TensorData::new(xs.clone(), [n, c]), &dev).require_grad();
            let out = f(x.clone());
            let grads = (out.clone() * r.clone()).sum().backward();
            (
                vec2(out),
                vec2(x.grad(&grads).unwrap()),
                vec1(bn.norm.gamma.val().grad(&grads).unwrap()),
                vec1(bn.norm.beta.val().grad(&grads).unwrap()),
            )
        };
        let got = run(
            &|x| super::super::norm::batch_norm_rows(&ours.norm, x),
            &ours,
        );
        let want = run(&|x| reference.norm.forward(x), &reference);
        assert_close("output", &got.0, &want.0, 1e-5);
        assert_close("dx", &got.1, &want.1, 1e-4);
        assert_close("dgamma", &got.2, &want.2, 1e-4);
        assert_close("dbeta", &got.3, &want.3, 1e-4);
        assert_close(
            "running mean",
            &vec1(ours.norm.running_mean.value()),
            &vec1(reference.norm.running_mean.value()),
            1e-5,
        );
        assert_close(
            "running var",
            &vec1(ours.norm.running_var.value()),
            &vec1(reference.norm.running_var.value()),
            1e-5,
        );
    }

    /// Closed form: one channel, rows (1, 3): mean 2, biased variance 1, `xhat = -+1/sqrt(1+eps)`;
    /// for `L = sum(y * r)` with `r = (1, 0)`, gamma 2: `dbeta = 1`, `dgamma = xhat_0`,
    /// `dx = gamma inv_std (r - 1/2 - xhat xhat_0 / 2)`.
    #[test]
    fn two_rows_by_hand() {
        let eps = 1e-3f64;
        let (mean, var) = batch_stats(&[1.0, 3.0], 2, 1);
        assert_eq!((mean, var), (vec![2.0], vec![1.0]));
        let inv = (1.0 / (1.0 + eps).sqrt()) as f32;
        let (dx, dgamma, dbeta) =
            backward(&[1.0, 3.0], &[1.0, 0.0], &[2.0], &[2.0], &[1.0], eps, 2, 1);
        let x0 = -inv;
        assert_eq!(dbeta, vec![1.0]);
        assert!((dgamma[0] - x0).abs() < 1e-6);
        let want = [
            2.0 * inv * (1.0 - 0.5 - x0 * x0 / 2.0),
            2.0 * inv * (0.0 - 0.5 - (-x0) * x0 / 2.0),
        ];
        assert!(
            (dx[0] - want[0]).abs() < 1e-6 && (dx[1] - want[1]).abs() < 1e-6,
            "{dx:?}"
        );
    }

    /// Inference (no autodiff) with running statistics against burn's layer, through a sparse
    /// tensor; and the reductions are identical on one and on two threads.
    #[test]
    fn inference_matches_and_threads_do_not_change_results() {
        let (n, c) = (BLOCK + 5, 8);
        let dev = Device::flex();
        let params = [
            random(c, 7, 0.5, 1.5),
            random(c, 8, -0.5, 0.5),
            random(c, 9, -1.0, 1.0),
            random(c, 10, 0.5, 2.0),
        ];
        let bn = layer(c, [&params[0], &params[1], &params[2], &params[3]], &dev);
        let xs = random(n * c, 11, -3.0, 5.0);
        let x = Tensor::<2>::from_data(TensorData::new(xs.clone(), [n, c]), &dev);
        let coords: Vec<[i32; 3]> = (0..n as i32).map(|i| [0, i / 100, i % 100]).collect();
        let sites = Arc::new(Sites::<2>::from_byx(&coords, [100, 100], 1).unwrap());
        let st = SparseTensor::<2>::new(x.clone(), sites).unwrap();
        let got = vec2(bn.forward(st).unwrap().features().clone());
        let want = vec2(bn.norm.forward(x));
        assert_close("inference", &got, &want, 1e-5);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let g = random(n * c, 12, -1.0, 1.0);
        let (m, v) = batch_stats(&xs, n, c);
        let all = |pool: &rayon::ThreadPool| {
            pool.install(|| {
                (
                    batch_stats(&xs, n, c),
                    backward(&xs, &g, &params[0], &m, &v, 1e-3, n, c),
                )
            })
        };
        assert_eq!(all(&one), all(&two));
    }
}
