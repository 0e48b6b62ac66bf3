//! Dense 2D convolution on host buffers for the generator's UNet and CenterPoint's BEV backbone
//! and heads: `im2col` plus one [`gemm_into`] per sample, recorded as one operation of burn's
//! autodiff graph on the CPU backend (Flex, [`crate::autodiff::record`]), like the detectors'
//! sparse layers (`hyperdet_det::sparse`). burn 0.22's CPU convolution runs 2D convolutions through its 3D kernel and computes the input gradient as a transposed 3D
//! convolution; in the CenterPoint training profile those were the largest items.
//!
//! Per sample `b`, with `col_b [cin kh kw, ho wo]` the unfolded input (zero where the window
//! leaves the padded map) and `W` the weight as `[cout, cin kh kw]` (burn's `[cout, cin, kh,
//! kw]` row-major):
//! - forward: `out_b = W col_b + bias`;
//! - backward: `dW = sum_b dOut_b col_b^T`, `dbias = sum_b rowsum(dOut_b)`, and
//!   `dX_b = col2im(W^T dOut_b)` (the unfolding's adjoint: each column entry added back to the
//!   input cell it was read from).
//!
//! The forward keeps only `x` for the backward (`col_b` is unfolded again there). Samples run
//! in parallel (a lone sample runs on one thread: the `gemm` crate's own threading, and
//! splitting the output channels over two threads, each measured slower than one thread on
//! CenterPoint's BEV sizes, e.g. its forward at 2 threads 72-74 and 84-85 ms against 63-67 ms);
//! their weight gradients are summed in sample order, so the thread count changes no bit. Other
//! devices, dtypes, dilations, groups or `Same` padding take burn's layer.

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::autodiff::{flex, host_f32, record};
use crate::matmul::gemm_into;

/// The geometry of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Geo {
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    pub(crate) kernel: [usize; 2],
    pub(crate) stride: [usize; 2],
    /// Padding before the first row and column.
    pub(crate) pad: [usize; 2],
    pub(crate) input: [usize; 2],
    pub(crate) output: [usize; 2],
}

impl Geo {
    /// Rows of the unfolded input (`cin kh kw`).
    pub(crate) fn k(&self) -> usize {
        self.cin * self.kernel[0] * self.kernel[1]
    }

    /// Output cells per sample.
    pub(crate) fn n(&self) -> usize {
        self.output[0] * self.output[1]
    }
}

/// `conv` applied to `x` (`[batch, cin, h, w]`): on host buffers where `x` lives on the CPU
/// backend as `f32` and the layer has no dilation or groups, else burn's layer.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(geo) = geometry(conv, &x) else {
        return conv.forward(x);
    };
    let (weight, bias) = weight_and_bias(conv, &x.device());
    host_conv(&x, &weight, &bias, geo, &[geo.cout]).unwrap_or_else(|| conv.forward(x))
}

/// The geometry of `conv` on `x` where the host kernels apply to it (`f32`, no dilation or
/// groups, explicit or valid padding), else `None`.
pub(crate) fn geometry(conv: &Conv2d, x: &Tensor<4>) -> Option<Geo> {
    if crate::isa::generic_only() {
        return None;
    }
    let [_, cin, h, w] = x.dims();
    let [cout, wcin, kh, kw] = conv.weight.dims();
    // Explicit and valid padding (what the detectors use); `Same` takes burn's layer.
    let ((top, bottom), (left, right)) = match conv.padding {
        PaddingConfig2d::Explicit(t, l, b, r) => ((t, b), (l, r)),
        PaddingConfig2d::Valid => ((0, 0), (0, 0)),
        PaddingConfig2d::Same => return None,
    };
    let [sh, sw] = conv.stride;
    let fits = conv.groups == 1
        && conv.dilation == [1, 1]
        && wcin == cin
        && x.dtype() == DType::F32
        && conv.weight.val().dtype() == DType::F32
        && sh > 0
        && sw > 0
        && h + top + bottom >= kh
        && w + left + right >= kw;
    fits.then(|| Geo {
        cin,
        cout,
        kernel: [kh, kw],
        stride: [sh, sw],
        pad: [top, left],
        input: [h, w],
        output: [
            (h + top + bottom - kh) / sh + 1,
            (w + left + right - kw) / sw + 1,
        ],
    })
}

/// The layer's weight and its bias (zeros where it has none).
pub(crate) fn weight_and_bias(
    conv: &Conv2d,
    device: &burn::tensor::Device,
) -> (Tensor<4>, Tensor<1>) {
    let bias = conv
        .bias
        .as_ref()
        .map(|b| b.val())
        .unwrap_or_else(|| Tensor::zeros([conv.weight.dims()[0]], device));
    (conv.weight.val(), bias)
}

/// A grouped convolution with groups of unequal widths: group `i` reads the `i`-th of
/// `couts.len()` equal slices of `x`'s channels (`[batch, groups cin_g, h, w]`) and writes the
/// next `couts[i]` output channels, with `weight [sum couts, cin_g, kh, kw]`, `bias [sum
/// couts]`, zero padding `pad` on both sides of each axis; the output is `[batch, sum couts,
/// ho, wo]`. With one group, a plain convolution. Many convolutions of one input (one group,
/// the weights concatenated) or of the slices of one input (CenterPoint's separate heads) run
/// as one operation: one unfolding and one product where separate layers would each take
/// theirs. On host buffers like [`conv2d`]; elsewhere (another device or dtype) per group
/// with burn's convolution, then concatenated.
///
/// # Panics
/// Where the shapes disagree: `x`'s channels not `groups x cin_g`, `weight` not `sum couts`
/// rows, `bias` not `sum couts` values, a kernel larger than the padded map, a zero stride.
pub fn conv2d_groups(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    stride: [usize; 2],
    pad: [usize; 2],
    couts: &[usize],
) -> Tensor<4> {
    let [_, cin, h, w] = x.dims();
    let [cout, cin_g, kh, kw] = weight.dims();
    let groups = couts.len();
    assert!(groups > 0, "conv2d_groups: no groups");
    assert_eq!(cin, groups * cin_g, "conv2d_groups: input channels");
    assert_eq!(
        couts.iter().sum::<usize>(),
        cout,
        "conv2d_groups: weight rows"
    );
    assert_eq!(bias.dims(), [cout], "conv2d_groups: bias");
    let [sh, sw] = stride;
    let [ph, pw] = pad;
    assert!(
        sh > 0 && sw > 0 && h + 2 * ph >= kh && w + 2 * pw >= kw,
        "conv2d_groups: stride {stride:?} or kernel [{kh}, {kw}] on a {h} x {w} map padded {pad:?}"
    );
    let geo = Geo {
        cin,
        cout,
        kernel: [kh, kw],
        stride,
        pad,
        input: [h, w],
        output: [(h + 2 * ph - kh) / sh + 1, (w + 2 * pw - kw) / sw + 1],
    };
    let f32s =
        x.dtype() == DType::F32 && weight.dtype() == DType::F32 && !crate::isa::generic_only();
    if f32s && let Some(out) = host_conv(&x, &weight, &bias, geo, couts) {
        return out;
    }
    let opts = burn::tensor::ops::ConvOptions::new(stride, pad, [1, 1], 1);
    let mut co = 0;
    let outs = couts
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            let o = burn::tensor::module::conv2d(
                x.clone().narrow(1, i * cin_g, cin_g),
                weight.clone().narrow(0, co, c),
                Some(bias.clone().narrow(0, co, c)),
                opts.clone(),
            );
            co += c;
            o
        })
        .collect::<Vec<_>>();
    Tensor::cat(outs, 1)
}

/// The convolution on host buffers where `x` lives on the CPU backend (tracked or plain), else
/// `None`.
fn host_conv(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    geo: Geo,
    couts: &[usize],
) -> Option<Tensor<4>> {
    if let Some(out) = record_conv(x, weight, bias, geo, couts) {
        return Some(out);
    }
    // A plain CPU tensor (an autodiff one that reached here must keep its graph: burn's layer).
    // Its operands read where they lie (no copies).
    let (Ok(xp), Ok(wp), Ok(bp)) = (
        x.clone().try_into_primitive::<Flex>(),
        weight.clone().try_into_primitive::<Flex>(),
        bias.clone().try_into_primitive::<Flex>(),
    ) else {
        return None;
    };
    let [b, ..] = x.dims();
    let out = forward_host(
        &host_f32(&xp),
        &host_f32(&wp),
        &host_f32(&bp),
        b,
        geo,
        couts,
    );
    let [ho, wo] = geo.output;
    Some(Tensor::from_data(
        TensorData::new(out, [b, geo.cout, ho, wo]),
        &x.device(),
    ))
}

/// Floats one band of unfolded input may hold (512 KiB, a Zen 1 core's L2): the unfolded
/// input is written and at once read by the product band by band, so that it stays in cache, and
/// a 512 px map with 128 input channels (1.2 GB unfolded per sample) never holds more than this
/// per thread. Measured on a Zen 1 core (one thread, two alternating runs each): with 8 Mi
/// floats (every convolution of the 64 and 128 px `gen_mini` nets in one band) the evaluation
/// of three views took 111-116 ms at 64 px and 709-988 ms at 128 px, the training step 312-339
/// and 1821-1917 ms; with 128 Ki floats 82-83 and 273-283 ms at 64 px; at 128 px 64 Ki and
/// 256 Ki floats gave 388-464 ms and 1204-1342 ms; 32 Ki floats was slower again (93-98 ms at
/// 64 px).
const COL_BUDGET: usize = 1 << 17;

#[cfg(test)]
thread_local! {
    /// A smaller [`COL_BUDGET`] for the calling thread (tests of the banded paths).
    static TEST_BUDGET: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// Output rows per band of `g` (all of them where the unfolded sample fits [`COL_BUDGET`]).
fn band_rows(g: Geo) -> usize {
    #[cfg(test)]
    let budget = TEST_BUDGET.with(|b| b.get()).unwrap_or(COL_BUDGET);
    #[cfg(not(test))]
    let budget = COL_BUDGET;
    let per_row = (g.k() * g.output[1]).max(1);
    (budget / per_row).clamp(1, g.output[0].max(1))
}

/// Whether `g` is a 1 x 1 convolution of stride 1 without padding (its unfolded input is the
/// input itself).
fn pointwise(g: Geo) -> bool {
    g.kernel == [1, 1] && g.stride == [1, 1] && g.pad == [0, 0] && g.output == g.input
}

/// The unfolded input of one sample for the output rows `rows`, `[cin kh kw, rows.len() wo]`.
fn im2col_rows(x: &[f32], g: Geo, rows: std::ops::Range<usize>) -> Vec<f32> {
    let [h, w] = g.input;
    let [_, wo] = g.output;
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.pad;
    let (r0, r1) = (rows.start, rows.end);
    let n_band = (r1 - r0) * wo;
    // Appended in order, so that each value is written once (a zeroed buffer would write
    // every value twice; only the padding is zero).
    let mut col = Vec::with_capacity(g.k() * n_band);
    if sh == 1 && sw == 1 && wo == w {
        // Stride 1, as wide as the input: each row of `col` is its plane shifted by
        // `dy w + dx`, one copy, then zeros where `ox + dx` left the row (the copy wrapped
        // the neighbouring row's values in there) and where `oy + dy` left the plane.
        let plane_len = (h * w) as isize;
        for r in 0..g.k() {
            let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            let (dy, dx) = (ky as isize - ph as isize, kx as isize - pw as isize);
            let start = col.len();
            let oy_lo = (-dy).clamp(r0 as isize, r1 as isize) as usize;
            let oy_hi = (h as isize - dy).clamp(oy_lo as isize, r1 as isize) as usize;
            let (a, b) = ((oy_lo - r0) * w, (oy_hi - r0) * w);
            col.resize(start + a, 0.0);
            if b > a {
                let shift = dy * w as isize + dx;
                let (s0, s1) = ((oy_lo * w) as isize + shift, (oy_hi * w) as isize + shift);
                let lead = (-s0).clamp(0, (b - a) as isize);
                let trail = (s1 - plane_len).clamp(0, (b - a) as isize - lead);
                col.resize(col.len() + lead as usize, 0.0);
                col.extend_from_slice(&plane[(s0 + lead) as usize..(s1 - trail) as usize]);
                col.resize(col.len() + trail as usize, 0.0);
                if dx != 0 {
                    let edge = dx.unsigned_abs().min(w);
                    for row in col[start + a..start + b].chunks_exact_mut(w) {
                        if dx > 0 {
                            row[w - edge..].fill(0.0);
                        } else {
                            row[..edge].fill(0.0);
                        }
                    }
                }
            }
            col.resize(start + n_band, 0.0);
        }
        debug_assert_eq!(col.len(), g.k() * n_band);
        return col;
    }
    for r in 0..g.k() {
        let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        let (lo, hi) = valid_range(kx, pw, sw, w, wo);
        for oy in r0..r1 {
            let iy = (oy * sh + ky) as isize - ph as isize;
            if iy < 0 || iy >= h as isize || lo >= hi {
                col.resize(col.len() + wo, 0.0);
                continue;
            }
            let src = &plane[iy as usize * w..(iy as usize + 1) * w];
            col.resize(col.len() + lo, 0.0);
            if sw == 1 {
                let s0 = lo + kx - pw;
                col.extend_from_slice(&src[s0..s0 + (hi - lo)]);
            } else {
                col.extend((lo..hi).map(|ox| src[ox * sw + kx - pw]));
            }
            col.resize(col.len() + (wo - hi), 0.0);
        }
    }
    debug_assert_eq!(col.len(), g.k() * n_band);
    col
}

/// The output columns `lo..hi` whose input column `ox s + kx - pad` lies inside `0..w`.
fn valid_range(kx: usize, pad: usize, s: usize, w: usize, wo: usize) -> (usize, usize) {
    // ox s + kx >= pad  and  ox s + kx - pad < w.
    let lo = pad.saturating_sub(kx).div_ceil(s);
    let hi = if w + pad > kx {
        ((w + pad - kx - 1) / s + 1).min(wo)
    } else {
        0
    };
    (lo.min(hi), hi)
}

/// The adjoint of [`im2col_rows`]: each entry of `col` (the output rows `rows`) added to the
/// input cell it was read from.
fn col2im_add(dx: &mut [f32], col: &[f32], g: Geo, rows: std::ops::Range<usize>) {
    let [h, w] = g.input;
    let [_, wo] = g.output;
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.pad;
    let n_band = rows.len() * wo;
    for (r, row) in col.chunks_exact(n_band.max(1)).take(g.k()).enumerate() {
        let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
        let plane = &mut dx[ci * h * w..(ci + 1) * h * w];
        let (lo, hi) = valid_range(kx, pw, sw, w, wo);
        for oy in rows.clone() {
            let iy = (oy * sh + ky) as isize - ph as isize;
            if iy < 0 || iy >= h as isize {
                continue;
            }
            let dst = &mut plane[iy as usize * w..(iy as usize + 1) * w];
            let src = &row[(oy - rows.start) * wo..(oy - rows.start + 1) * wo];
            if sw == 1 {
                let d0 = lo + kx - pw;
                for (d, s) in dst[d0..d0 + (hi - lo)].iter_mut().zip(&src[lo..hi]) {
                    *d += s;
                }
            } else {
                for ox in lo..hi {
                    dst[ox * sw + kx - pw] += src[ox];
                }
            }
        }
    }
}

/// The groups of a convolution: group `i` reads input channels `i cin_g..(i + 1) cin_g`
/// (`cin_g = cin / couts.len()`) and writes the next `couts[i]` output channels, with the
/// geometry of `g` otherwise; one group (`[cout]`) is an ordinary convolution.
fn group_geos(g: Geo, couts: &[usize]) -> impl Iterator<Item = (usize, usize, Geo)> + '_ {
    let cin_g = g.cin / couts.len().max(1);
    couts
        .iter()
        .enumerate()
        .scan(0usize, move |co, (i, &cout)| {
            let at = *co;
            *co += cout;
            Some((
                i * cin_g,
                at,
                Geo {
                    cin: cin_g,
                    cout,
                    ..g
                },
            ))
        })
}

/// `[batch, cout, ho, wo]` from `x [batch, cin, h, w]`, `w [cout, cin_g, kh, kw]`, `bias
/// [cout]`, per group of `couts` ([`group_geos`]).
fn forward_host(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    batch: usize,
    g: Geo,
    couts: &[usize],
) -> Vec<f32> {
    let [h, wi] = g.input;
    let in_len = g.cin * h * wi;
    let out_len = g.cout * g.n();
    let mut out = vec![0.0f32; batch * out_len];
    out.par_chunks_mut(out_len.max(1))
        .zip(x.par_chunks(in_len.max(1)))
        .for_each(|(o, xb)| forward_sample(o, xb, w, bias, g, couts));
    out
}

/// One sample's output `o [cout, ho wo]` from its input `xb [cin, h, w]`, on the calling
/// thread, over bands of output rows where the unfolded input is large ([`band_rows`]).
pub(crate) fn forward_sample(
    o: &mut [f32],
    xb: &[f32],
    w: &[f32],
    bias: &[f32],
    g: Geo,
    couts: &[usize],
) {
    let [h, wi] = g.input;
    for (ci, co, sub) in group_geos(g, couts) {
        let xs = &xb[ci * h * wi..(ci + sub.cin) * h * wi];
        let og = &mut o[co * sub.n()..(co + sub.cout) * sub.n()];
        let wg = &w[co * sub.k()..(co + sub.cout) * sub.k()];
        let [ho, wo] = sub.output;
        let band = band_rows(sub);
        if pointwise(sub) {
            // A 1 x 1 convolution's unfolded input is its input.
            gemm_into(
                og,
                wg,
                false,
                xs,
                false,
                [sub.cout, sub.k(), sub.n()],
                false,
            );
        } else if band >= ho {
            let col = im2col_rows(xs, sub, 0..ho);
            gemm_into(
                og,
                wg,
                false,
                &col,
                false,
                [sub.cout, sub.k(), sub.n()],
                false,
            );
        } else {
            let mut tmp = vec![0.0f32; sub.cout * band * wo];
            for r0 in (0..ho).step_by(band) {
                let r1 = (r0 + band).min(ho);
                let nb = (r1 - r0) * wo;
                let col = im2col_rows(xs, sub, r0..r1);
                let t = &mut tmp[..sub.cout * nb];
                gemm_into(t, wg, false, &col, false, [sub.cout, sub.k(), nb], false);
                for (orow, trow) in og.chunks_exact_mut(sub.n()).zip(t.chunks_exact(nb)) {
                    orow[r0 * wo..r1 * wo].copy_from_slice(trow);
                }
            }
        }
        for (row, &b) in og.chunks_exact_mut(sub.n()).zip(&bias[co..]) {
            for v in row {
                *v += b;
            }
        }
    }
}

/// One sample's `(dW, dbias)` from its input `xb` and output gradient `db`, and its input
/// gradient added into `dxb` where given; on the calling thread, over bands of output rows
/// like [`forward_sample`] (the bands' weight gradients summed in row order).
pub(crate) fn backward_sample(
    xb: &[f32],
    w: &[f32],
    db: &[f32],
    g: Geo,
    couts: &[usize],
    mut dxb: Option<&mut [f32]>,
) -> (Vec<f32>, Vec<f32>) {
    let [h, wi] = g.input;
    let mut dw = vec![0.0f32; w.len()];
    let mut dbias = Vec::with_capacity(g.cout);
    for (ci, co, sub) in group_geos(g, couts) {
        let xs = &xb[ci * h * wi..(ci + sub.cin) * h * wi];
        let dg = &db[co * sub.n()..(co + sub.cout) * sub.n()];
        let wg = &w[co * sub.k()..(co + sub.cout) * sub.k()];
        let dwg = &mut dw[co * sub.k()..(co + sub.cout) * sub.k()];
        let [ho, wo] = sub.output;
        if pointwise(sub) {
            // The unfolded input is the input, and its adjoint the identity: the input
            // gradient is added in the product (onto zeros where this is its only term).
            gemm_into(
                dwg,
                dg,
                false,
                xs,
                true,
                [sub.cout, sub.n(), sub.k()],
                false,
            );
            if let Some(dxb) = dxb.as_deref_mut() {
                let dxs = &mut dxb[ci * h * wi..(ci + sub.cin) * h * wi];
                gemm_into(dxs, wg, true, dg, false, [sub.k(), sub.cout, sub.n()], true);
            }
            dbias.extend(
                dg.chunks_exact(sub.n())
                    .map(|r| r.iter().map(|&v| f64::from(v)).sum::<f64>() as f32),
            );
            continue;
        }
        let band = band_rows(sub);
        let mut tmp = Vec::new();
        for r0 in (0..ho).step_by(band.max(1)) {
            let r1 = (r0 + band).min(ho);
            let nb = (r1 - r0) * wo;
            // The output gradient of the band, `[cout, nb]` (the whole map: no copy).
            let dband: &[f32] = if nb == sub.n() {
                dg
            } else {
                tmp.clear();
                for row in dg.chunks_exact(sub.n()) {
                    tmp.extend_from_slice(&row[r0 * wo..r1 * wo]);
                }
                &tmp
            };
            let col = im2col_rows(xs, sub, r0..r1);
            gemm_into(
                dwg,
                dband,
                false,
                &col,
                true,
                [sub.cout, nb, sub.k()],
                r0 > 0,
            );
            drop(col);
            if let Some(dxb) = dxb.as_deref_mut() {
                let mut dcol = vec![0.0f32; sub.k() * nb];
                gemm_into(
                    &mut dcol,
                    wg,
                    true,
                    dband,
                    false,
                    [sub.k(), sub.cout, nb],
                    false,
                );
                col2im_add(
                    &mut dxb[ci * h * wi..(ci + sub.cin) * h * wi],
                    &dcol,
                    sub,
                    r0..r1,
                );
            }
        }
        dbias.extend(
            dg.chunks_exact(sub.n())
                .map(|r| r.iter().map(|&v| f64::from(v)).sum::<f64>() as f32),
        );
    }
    (dw, dbias)
}

/// `(dX, dW, dbias)` of [`forward_host`] from `dout [batch, cout, ho, wo]`.
fn backward_host(
    x: &[f32],
    w: &[f32],
    dout: &[f32],
    batch: usize,
    g: Geo,
    couts: &[usize],
    want_x: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let [h, wi] = g.input;
    let in_len = g.cin * h * wi;
    let out_len = g.cout * g.n();
    let w_len = w.len();
    let sample = |b: usize, dxb: Option<&mut [f32]>| {
        let xb = &x[b * in_len..(b + 1) * in_len];
        let db = &dout[b * out_len..(b + 1) * out_len];
        backward_sample(xb, w, db, g, couts, dxb)
    };
    let mut dx = vec![0.0f32; if want_x { batch * in_len } else { 0 }];
    let per_sample: Vec<(Vec<f32>, Vec<f32>)> = if want_x {
        dx.par_chunks_mut(in_len.max(1))
            .enumerate()
            .map(|(b, dxb)| sample(b, Some(dxb)))
            .collect()
    } else {
        (0..batch)
            .into_par_iter()
            .map(|b| sample(b, None))
            .collect()
    };
    let (dw, dbias) = sum_in_order(per_sample, w_len, g.cout);
    (dx, dw, dbias)
}

/// The per-sample weight and bias gradients summed in sample order (so the thread count
/// changes no bit).
pub(crate) fn sum_in_order(
    per_sample: Vec<(Vec<f32>, Vec<f32>)>,
    w_len: usize,
    cout: usize,
) -> (Vec<f32>, Vec<f32>) {
    let mut dw = vec![0.0f32; w_len];
    let mut dbias = vec![0.0f32; cout];
    for (w_b, b_b) in per_sample {
        for (t, v) in dw.iter_mut().zip(w_b) {
            *t += v;
        }
        for (t, v) in dbias.iter_mut().zip(b_b) {
            *t += v;
        }
    }
    (dw, dbias)
}

#[derive(Clone, Debug)]
struct ConvState {
    x: FlexTensor,
    weight: FlexTensor,
    geo: Geo,
    couts: Vec<usize>,
}

#[derive(Debug)]
struct Conv2dBackward;

impl Backward<Flex, 3> for Conv2dBackward {
    type State = ConvState;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w, node_b] = ops.parents;
        let dout = grads.consume::<Flex>(&ops.node);
        let ConvState {
            x,
            weight,
            geo,
            couts,
        } = ops.state;
        let shape = x.layout().shape().to_vec();
        let batch = shape[0];
        let (dx, dw, db) = {
            let xs = host_f32(&x);
            let ws = host_f32(&weight);
            let ds = host_f32(&dout);
            backward_host(&xs, &ws, &ds, batch, geo, &couts, node_x.is_some())
        };
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, flex(dx, shape));
        }
        if let Some(node) = node_w {
            let [kh, kw] = geo.kernel;
            let cin_g = geo.cin / couts.len();
            grads.register::<Flex>(node.id, flex(dw, vec![geo.cout, cin_g, kh, kw]));
        }
        if let Some(node) = node_b {
            grads.register::<Flex>(node.id, flex(db, vec![geo.cout]));
        }
    }
}

/// The convolution recorded as one autodiff step where `x`, `weight` and `bias` live on the CPU
/// autodiff backend, else `None`.
fn record_conv(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    geo: Geo,
    couts: &[usize],
) -> Option<Tensor<4>> {
    let (out, ()) = record(Conv2dBackward, [x, weight, bias], |[xp, wp, bp]| {
        let batch = xp.layout().shape()[0];
        let out = {
            let xs = host_f32(&xp);
            let ws = host_f32(&wp);
            let bs = host_f32(&bp);
            forward_host(&xs, &ws, &bs, batch, geo, couts)
        };
        let [ho, wo] = geo.output;
        let state = ConvState {
            x: xp,
            weight: wp,
            geo,
            couts: couts.to_vec(),
        };
        (flex(out, [batch, geo.cout, ho, wo]), state, ())
    })?;
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, random, vec_of};
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Device;

    /// Output and the gradients of `sum(out * R)` for input, weight and bias against burn's
    /// own `Conv2d` (its 3D-kernel path) on the autodiff device, and the inference path
    /// against it on the plain device: strides 1 and 2, odd map sizes, 1 x 1 and 3 x 3
    /// kernels, with and without bias, batch 1 and 3.
    #[test]
    fn matches_burn_conv2d_forward_and_gradients() {
        let cases = [
            // (batch, cin, cout, h, w, kernel, stride, padding, bias)
            (
                2usize, 3usize, 5usize, 7usize, 9usize, 3usize, 1usize, 1usize, true,
            ),
            (3, 4, 6, 9, 8, 3, 2, 1, false),
            (1, 5, 2, 6, 5, 1, 1, 0, true),
            (2, 2, 3, 5, 5, 3, 1, 0, true),
            (1, 3, 4, 8, 7, 3, 2, 0, false),
            // Stride 1 as wide as the input with shifts of two columns, and wider than it.
            (1, 2, 3, 6, 4, 5, 1, 2, true),
            (2, 2, 2, 3, 2, 5, 1, 2, false),
            (1, 1, 2, 4, 3, 3, 1, 1, true),
        ];
        for (i, &(b, cin, cout, h, w, k, s, p, bias)) in cases.iter().enumerate() {
            let seed = 10 * i as u64;
            let what = format!("case {i}");
            // (`Device::flex().autodiff() == Device::flex()` holds, so the flag says which.)
            for (dev, tracked) in [(Device::flex().autodiff(), true), (Device::flex(), false)] {
                let leaf = |t: Tensor<4>| if tracked { t.require_grad() } else { t };
                let mut conv = Conv2dConfig::new([cin, cout], [k, k])
                    .with_stride([s, s])
                    .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                    .with_bias(bias)
                    .init(&dev);
                conv.weight = burn::module::Param::from_tensor(Tensor::from_data(
                    TensorData::new(random(cout * cin * k * k, seed + 1), [cout, cin, k, k]),
                    &dev,
                ));
                if tracked {
                    conv.weight =
                        burn::module::Param::from_tensor(conv.weight.val().require_grad());
                }
                if bias {
                    conv.bias = Some(burn::module::Param::from_tensor(Tensor::from_data(
                        TensorData::new(random(cout, seed + 2), [cout]),
                        &dev,
                    )));
                }
                if tracked {
                    conv.bias = conv
                        .bias
                        .map(|b| burn::module::Param::from_tensor(b.val().require_grad()));
                }
                let xv = random(b * cin * h * w, seed + 3);
                let x = Tensor::<4>::from_data(TensorData::new(xv, [b, cin, h, w]), &dev);
                let ours = conv2d(&conv, leaf(x.clone()));
                let theirs = conv.forward(leaf(x.clone()));
                assert_eq!(ours.dims(), theirs.dims(), "{what}: shape");
                let [_, _, ho, wo] = theirs.dims();
                let r = Tensor::<4>::from_data(
                    TensorData::new(random(b * cout * ho * wo, seed + 4), [b, cout, ho, wo]),
                    &dev,
                );
                if !tracked {
                    assert_close(&what, &vec_of(ours), &vec_of(theirs));
                    continue;
                }
                let xo = x.clone().require_grad();
                let xt = x.clone().require_grad();
                let go = (conv2d(&conv, xo.clone()) * r.clone()).sum().backward();
                let gt = (conv.forward(xt.clone()) * r).sum().backward();
                assert_close(&what, &vec_of(ours), &vec_of(theirs));
                assert_close(
                    &format!("{what} dx"),
                    &vec_of(xo.grad(&go).expect("input gradient")),
                    &vec_of(xt.grad(&gt).expect("input gradient")),
                );
                let w = conv.weight.val();
                assert_close(
                    &format!("{what} dw"),
                    &vec_of(w.grad(&go).expect("weight gradient")),
                    &vec_of(w.grad(&gt).expect("weight gradient")),
                );
                if let Some(bp) = &conv.bias {
                    let bv = bp.val();
                    assert_close(
                        &format!("{what} db"),
                        &vec_of(bv.grad(&go).expect("bias gradient")),
                        &vec_of(bv.grad(&gt).expect("bias gradient")),
                    );
                }
            }
        }
    }

    /// `conv2d_groups` against burn's own convolution per group on its slice of the input, the
    /// outputs concatenated: output and the gradients of `sum(out * R)` for input, weight and
    /// bias on the autodiff device, the output on the plain device, and the burn fallback
    /// (taken for `f64`) against the host path; one group (convolutions of one input merged),
    /// unequal groups, stride 2.
    #[test]
    fn groups_match_one_burn_conv_per_group() {
        // (batch, cin_g, couts, h, w, kernel, stride, pad)
        type Case = (
            usize,
            usize,
            &'static [usize],
            usize,
            usize,
            usize,
            usize,
            usize,
        );
        let cases: [Case; 4] = [
            (2, 3, &[7], 6, 5, 3, 1, 1),
            (2, 4, &[2, 1, 3], 7, 6, 3, 1, 1),
            (1, 2, &[3, 5], 8, 7, 3, 2, 1),
            (3, 1, &[1, 2, 1, 2], 4, 5, 1, 1, 0),
        ];
        for (i, &(b, cin_g, couts, h, w, k, s, p)) in cases.iter().enumerate() {
            let what = format!("case {i}");
            let seed = 100 + 10 * i as u64;
            let groups = couts.len();
            let cout: usize = couts.iter().sum();
            let cin = groups * cin_g;
            for (dev, tracked) in [(Device::flex().autodiff(), true), (Device::flex(), false)] {
                let t4 = |v: Vec<f32>, s: [usize; 4]| {
                    let t = Tensor::<4>::from_data(TensorData::new(v, s), &dev);
                    if tracked { t.require_grad() } else { t }
                };
                let x = t4(random(b * cin * h * w, seed), [b, cin, h, w]);
                let wt = t4(random(cout * cin_g * k * k, seed + 1), [cout, cin_g, k, k]);
                let bias =
                    Tensor::<1>::from_data(TensorData::new(random(cout, seed + 2), [cout]), &dev);
                let bias = if tracked { bias.require_grad() } else { bias };
                let ours =
                    conv2d_groups(x.clone(), wt.clone(), bias.clone(), [s, s], [p, p], couts);
                // The reference: one burn layer per group.
                let mut co = 0;
                let mut parts = Vec::new();
                for (g, &c) in couts.iter().enumerate() {
                    parts.push(burn::tensor::module::conv2d(
                        x.clone().narrow(1, g * cin_g, cin_g),
                        wt.clone().narrow(0, co, c),
                        Some(bias.clone().narrow(0, co, c)),
                        burn::tensor::ops::ConvOptions::new([s, s], [p, p], [1, 1], 1),
                    ));
                    co += c;
                }
                let theirs = Tensor::cat(parts, 1);
                assert_eq!(ours.dims(), theirs.dims(), "{what}: shape");
                assert_close(&what, &vec_of(ours.clone()), &vec_of(theirs.clone()));
                if !tracked {
                    let f64s = |t: Tensor<4>| t.cast(DType::F64);
                    let fallback = conv2d_groups(
                        f64s(x.clone()),
                        f64s(wt.clone()),
                        bias.clone().cast(DType::F64),
                        [s, s],
                        [p, p],
                        couts,
                    );
                    assert_eq!(fallback.dtype(), DType::F64, "{what}: the fallback ran");
                    assert_close(
                        &format!("{what} fallback"),
                        &vec_of(fallback.cast(DType::F32)),
                        &vec_of(ours),
                    );
                    continue;
                }
                let [_, _, ho, wo] = theirs.dims();
                let r = Tensor::<4>::from_data(
                    TensorData::new(random(b * cout * ho * wo, seed + 3), [b, cout, ho, wo]),
                    &dev,
                );
                let go = (ours * r.clone()).sum().backward();
                let gt = (theirs * r).sum().backward();
                for (name, a, c) in [
                    ("dx", x.grad(&go), x.grad(&gt)),
                    ("dw", wt.grad(&go), wt.grad(&gt)),
                ] {
                    assert_close(
                        &format!("{what} {name}"),
                        &vec_of(a.expect("ours")),
                        &vec_of(c.expect("theirs")),
                    );
                }
                assert_close(
                    &format!("{what} db"),
                    &vec_of(bias.grad(&go).expect("ours").unsqueeze::<4>()),
                    &vec_of(bias.grad(&gt).expect("theirs").unsqueeze::<4>()),
                );
            }
        }
    }

    /// One and two threads give the same bits, forward and backward (samples summed in order).
    #[test]
    fn threads_change_no_bit() {
        let g = Geo {
            cin: 4,
            cout: 8,
            kernel: [3, 3],
            stride: [1, 1],
            pad: [1, 1],
            input: [10, 11],
            output: [10, 11],
        };
        let (b, n_in, n_out) = (3usize, 4 * 110, 8 * 110);
        let x = random(b * n_in, 1);
        let w = random(8 * 4 * 9, 2);
        let d = random(b * n_out, 3);
        let pool = |t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
        };
        let one = pool(1).install(|| backward_host(&x, &w, &d, b, g, &[8], true));
        let two = pool(2).install(|| backward_host(&x, &w, &d, b, g, &[8], true));
        assert_eq!(one, two);
        for batch in [1, 3] {
            let xs = &x[..batch * n_in];
            let f1 = pool(1).install(|| forward_host(xs, &w, &[0.5; 8], batch, g, &[8]));
            let f2 = pool(2).install(|| forward_host(xs, &w, &[0.5; 8], batch, g, &[8]));
            assert_eq!(f1, f2, "forward, batch {batch}");
        }
    }

    /// Over bands of output rows (a budget of one to three rows here) the forward gives the
    /// bits of one band, and the gradients agree within rounding (the bands' weight gradients
    /// are summed band by band): strides 1 and 2, 3 x 3 and 1 x 1, two groups.
    #[test]
    fn bands_of_rows_equal_one_band() {
        for (i, (g, couts)) in [
            (
                Geo {
                    cin: 3,
                    cout: 4,
                    kernel: [3, 3],
                    stride: [1, 1],
                    pad: [1, 1],
                    input: [9, 7],
                    output: [9, 7],
                },
                vec![4],
            ),
            (
                Geo {
                    cin: 4,
                    cout: 5,
                    kernel: [3, 3],
                    stride: [2, 2],
                    pad: [1, 1],
                    input: [10, 9],
                    output: [5, 5],
                },
                vec![2, 3],
            ),
            (
                Geo {
                    cin: 2,
                    cout: 3,
                    kernel: [1, 1],
                    stride: [1, 1],
                    pad: [0, 0],
                    input: [6, 5],
                    output: [6, 5],
                },
                vec![3],
            ),
        ]
        .into_iter()
        .enumerate()
        {
            let seed = 500 + 10 * i as u64;
            let cin_g = g.cin / couts.len();
            let x = random(g.cin * g.input[0] * g.input[1], seed);
            let w = random(g.cout * cin_g * g.kernel[0] * g.kernel[1], seed + 1);
            let bias = random(g.cout, seed + 2);
            let d = random(g.cout * g.n(), seed + 3);
            let run = || {
                let mut o = vec![0.0f32; g.cout * g.n()];
                forward_sample(&mut o, &x, &w, &bias, g, &couts);
                let mut dx = vec![0.0f32; x.len()];
                let (dw, db) = backward_sample(&x, &w, &d, g, &couts, Some(&mut dx));
                (o, dx, dw, db)
            };
            let whole = run();
            for rows in 1..=3 {
                let budget = rows * (g.k() / couts.len()) * g.output[1];
                TEST_BUDGET.with(|b| b.set(Some(budget)));
                let banded = run();
                TEST_BUDGET.with(|b| b.set(None));
                let what = format!("case {i}, {rows} rows per band");
                assert_eq!(banded.0, whole.0, "{what}: forward");
                assert_close(&format!("{what} dx"), &banded.1, &whole.1);
                assert_close(&format!("{what} dw"), &banded.2, &whole.2);
                assert_eq!(banded.3, whole.3, "{what}: dbias");
            }
        }
    }

    #[test]
    fn valid_range_by_hand() {
        // w 5, pad 1, stride 1, kernel column 0: output 0 reads column -1 (outside).
        assert_eq!(valid_range(0, 1, 1, 5, 5), (1, 5));
        assert_eq!(valid_range(2, 1, 1, 5, 5), (0, 4));
        assert_eq!(valid_range(1, 1, 1, 5, 5), (0, 5));
        // stride 2, w 8, pad 1, wo 4: kx 0 -> columns 2 ox - 1: ox 1..4.
        assert_eq!(valid_range(0, 1, 2, 8, 4), (1, 4));
        assert_eq!(valid_range(2, 1, 2, 8, 4), (0, 4));
    }
}
