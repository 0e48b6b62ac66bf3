//! VoxelNeXt's heads for inference on plain CPU tensors in one host pass: every class group's
//! six `Linear + BN + ReLU + Linear` chains (36 at the paper's six groups) over the same rows,
//! block by block of rows, with each chain's batch norm folded into a per-column scale and
//! shift (running statistics, as [`crate::sparse::norm::batch_norm_rows`] folds them) and
//! applied with the ReLU on the hidden block while it is in cache, then the few output columns
//! as dot products. burn runs each chain as six tensor operations with a buffer each.
//!
//! Training (autodiff), other devices and `HYPERDET_NO_FUSED` take the per-chain layers.

use burn::backend::Flex;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use super::blocks::{RowGroupHead, RowHead};

/// Rows per block.
const BLOCK: usize = 128;

/// One chain's parameters on the host.
struct Chain {
    /// Hidden weight `[c, c]` (burn's `Linear` layout, `[in, out]`).
    w: Vec<f32>,
    /// Folded batch norm: `h = relu((x w) scale + shift)`.
    scale: Vec<f32>,
    shift: Vec<f32>,
    /// Output weight transposed, `[outs, c]`, and bias `[outs]`.
    u: Vec<f32>,
    ub: Vec<f32>,
    outs: usize,
}

fn host(t: Tensor<1>) -> Option<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().ok()
}

impl Chain {
    fn new(h: &RowHead, c: usize) -> Option<Self> {
        let [wi, wo] = h.hidden.weight.dims();
        let [ui, outs] = h.out.weight.dims();
        if wi != c || wo != c || ui != c {
            return None;
        }
        let w = h
            .hidden
            .weight
            .val()
            .into_data()
            .try_into_vec::<f32>()
            .ok()?;
        let hb = match &h.hidden.bias {
            Some(b) => host(b.val())?,
            None => vec![0.0; c],
        };
        let gamma = host(h.bn.gamma.val())?;
        let beta = host(h.bn.beta.val())?;
        let mean = host(h.bn.running_mean.value())?;
        let var = host(h.bn.running_var.value())?;
        let (mut scale, mut shift) = (vec![0.0; c], vec![0.0; c]);
        for k in 0..c {
            let s = f64::from(gamma[k]) / (f64::from(var[k]) + h.bn.epsilon).sqrt();
            scale[k] = s as f32;
            shift[k] = ((f64::from(hb[k]) - f64::from(mean[k])) * s + f64::from(beta[k])) as f32;
        }
        let uw = h.out.weight.val().into_data().try_into_vec::<f32>().ok()?;
        let mut u = vec![0.0; outs * c];
        for i in 0..c {
            for o in 0..outs {
                u[o * c + i] = uw[i * outs + o];
            }
        }
        let ub = match &h.out.bias {
            Some(b) => host(b.val())?,
            None => vec![0.0; outs],
        };
        Some(Self {
            w,
            scale,
            shift,
            u,
            ub,
            outs,
        })
    }
}

/// `(hm, reg)` of every group from `x [n, c]` on the host; `None` where the host pass does not
/// apply (an autodiff or non-CPU tensor, another dtype, `HYPERDET_NO_FUSED`, unexpected
/// shapes).
pub(crate) fn forward(
    heads: &[RowGroupHead],
    x: &Tensor<2>,
) -> Option<Vec<(Tensor<2>, Tensor<2>)>> {
    let [n, c] = x.dims();
    if hyperdet_kernels::isa::disabled() || x.dtype() != DType::F32 || n == 0 || c == 0 {
        return None;
    }
    let prim = x.clone().try_into_primitive::<Flex>().ok()?;
    let chains: Vec<Vec<Chain>> = heads
        .iter()
        .map(|g| {
            std::iter::once(&g.hm)
                .chain(&g.reg)
                .map(|h| Chain::new(h, c))
                .collect::<Option<Vec<_>>>()
        })
        .collect::<Option<_>>()?;
    let xs = hyperdet_kernels::autodiff::host_f32(&prim);
    let flat: Vec<&Chain> = chains.iter().flatten().collect();
    // Per block of rows: each chain's outputs, `[rows, outs]`.
    let blocks: Vec<Vec<Vec<f32>>> = xs
        .par_chunks(BLOCK * c)
        .map(|xb| {
            let m = xb.len() / c;
            let mut h = vec![0.0f32; m * c];
            flat.iter()
                .map(|ch| {
                    hyperdet_kernels::matmul::gemm_into(
                        &mut h,
                        xb,
                        false,
                        &ch.w,
                        false,
                        [m, c, c],
                        false,
                    );
                    let mut out = vec![0.0f32; m * ch.outs];
                    for (row, orow) in h.chunks_exact_mut(c).zip(out.chunks_exact_mut(ch.outs)) {
                        for ((v, &s), &t) in row.iter_mut().zip(&ch.scale).zip(&ch.shift) {
                            *v = (*v * s + t).max(0.0);
                        }
                        for (o, y) in orow.iter_mut().enumerate() {
                            *y = dot(row, &ch.u[o * c..(o + 1) * c]) + ch.ub[o];
                        }
                    }
                    out
                })
                .collect()
        })
        .collect();
    // Assemble `[n, classes]` and `[n, 10]` per group from the blocks.
    let device = x.device();
    let mut result = Vec::with_capacity(chains.len());
    let assemble = |chains: &[&Chain], first: usize| -> Tensor<2> {
        let cols: usize = chains.iter().map(|ch| ch.outs).sum();
        let mut v = Vec::with_capacity(n * cols);
        for (bi, block) in blocks.iter().enumerate() {
            let m = BLOCK.min(n - bi * BLOCK);
            for r in 0..m {
                for (k, ch) in chains.iter().enumerate() {
                    v.extend_from_slice(&block[first + k][r * ch.outs..(r + 1) * ch.outs]);
                }
            }
        }
        Tensor::from_data(TensorData::new(v, [n, cols]), &device)
    };
    let mut first = 0;
    for group in &chains {
        let refs: Vec<&Chain> = group.iter().collect();
        result.push((assemble(&refs[..1], first), assemble(&refs[1..], first + 1)));
        first += group.len();
    }
    Some(result)
}

/// `a . b` with eight partial sums (vectorises).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (a8, ar) = a.split_at(a.len() - a.len() % 8);
    let (b8, br) = b.split_at(a8.len());
    for (x, y) in a8.chunks_exact(8).zip(b8.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = acc.iter().sum::<f32>();
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::RunningState;
    use burn::tensor::Device;

    fn values(n: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|i| ((((i + seed) * 2_654_435_761) % 2001) as f32 / 1000.0 - 1.0) * scale)
            .collect()
    }

    /// Against the per-chain layers (burn's `Linear`, the folded batch norm of
    /// `batch_norm_rows`, ReLU, `Linear`), with running statistics and affine parameters that
    /// are not the identity, groups of 1 and 3 classes, a row count that leaves a partial
    /// block and one below a block.
    #[test]
    fn equals_the_per_chain_layers() {
        let d = Device::flex();
        let c = 16;
        let mut heads: Vec<RowGroupHead> = [1usize, 3]
            .iter()
            .map(|&k| RowGroupHead::new(c, k, 0.1, &d))
            .collect();
        let t = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [c]), &d);
        for (g, head) in heads.iter_mut().enumerate() {
            for (k, h) in std::iter::once(&mut head.hm)
                .chain(head.reg.iter_mut())
                .enumerate()
            {
                let s = 10 * g + k;
                h.bn.running_mean = RunningState::new(t(values(c, s, 0.5)));
                h.bn.running_var = RunningState::new(t(values(c, s + 1, 0.4)
                    .into_iter()
                    .map(|v| v + 0.6)
                    .collect()));
                h.bn.gamma = burn::module::Param::from_tensor(t(values(c, s + 2, 0.3)
                    .into_iter()
                    .map(|v| v + 1.0)
                    .collect()));
                h.bn.beta = burn::module::Param::from_tensor(t(values(c, s + 3, 0.2)));
            }
        }
        for n in [300usize, 5] {
            let x = Tensor::<2>::from_data(TensorData::new(values(n * c, n, 1.5), [n, c]), &d);
            let got = forward(&heads, &x).expect("the host pass runs");
            assert_eq!(got.len(), heads.len());
            for ((hm, reg), head) in got.into_iter().zip(&heads) {
                let (want_hm, want_reg) = head.forward(x.clone());
                for (a, b, what) in [(hm, want_hm, "hm"), (reg, want_reg, "reg")] {
                    assert_eq!(a.dims(), b.dims(), "{what} shape");
                    let a = a.into_data().try_into_vec::<f32>().unwrap();
                    let b = b.into_data().try_into_vec::<f32>().unwrap();
                    for (k, (p, q)) in a.iter().zip(&b).enumerate() {
                        assert!(
                            (p - q).abs() <= 1e-4 * (1.0 + q.abs()),
                            "n {n} {what}[{k}]: {p} vs {q}"
                        );
                    }
                }
            }
        }
    }

    /// Autodiff tensors (training) keep the per-chain layers.
    #[test]
    fn autodiff_rows_are_refused() {
        let d = Device::flex().autodiff();
        let heads = vec![RowGroupHead::new(8, 2, 0.1, &d)];
        let x = Tensor::<2>::from_data(TensorData::new(values(40, 1, 1.0), [5, 8]), &d);
        assert!(forward(&heads, &x.require_grad()).is_none());
    }
}
