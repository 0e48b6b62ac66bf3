//! The UNet's `GroupNorm` (+ the ResBlocks' per-sample scale-shift `(1 + scale) + shift`, +
//! SiLU) and the convolution that reads it, as ONE operation: forward and backward on host
//! buffers, recorded as one step of burn's autodiff graph on the CPU backend (Flex).
//!
//! Every GroupNorm of the UNet feeds a convolution (a ResBlock's two 3 x 3 convs, an attention
//! block's 1 x 1 `qkv`, the output conv), so the normalised activation need not be kept for the
//! backward at all: the operation keeps its input `x` (which the graph holds anyway: the skip
//! path reads it) and the group statistics, and recomputes the activation per sample in the
//! backward. burn's layers composed keep five to six tensors of the input's size per
//! GroupNorm (the centred input, the standard deviation's broadcast, the normalised map, the
//! scale-shift product, SiLU's input) and the convolution keeps its input: at 512 px, 64
//! channels and three views, 192 MB each, which is what took the paper-scale training step
//! past 23 GB.
//!
//! Per sample `b` (samples in parallel, each on one thread, so the thread count changes no
//! bit), group `g` over `M` values with mean `mu` and `inv = 1 / sqrt(var + eps)`, channel `c`:
//! - forward: `z = (x - mu) inv`, `f = (z gamma_c + beta_c)(1 + s_bc) + t_bc`, `a = silu(f)`
//!   (or `f`), then the convolution of `a` ([`crate::conv2d`]'s per-sample kernel, over bands
//!   of rows); `a` lives only while its sample is convolved;
//! - backward: `a` recomputed, the convolution's `dW`, `dbias` and `dA`; then
//!   `df = dA silu'(f)` with `silu'(f) = sig(f) (1 + f (1 - sig(f)))`, per channel
//!   `S1_c = sum df`, `S2_c = sum df z`, and with `G_c = gamma_c (1 + s_bc)`:
//!   `dx = inv (G_c df - sum_c G_c S1_c / M - z sum_c G_c S2_c / M)`,
//!   `dgamma_c += (1 + s_bc) S2_c`, `dbeta_c += (1 + s_bc) S1_c`,
//!   `dscale_bc = gamma_c S2_c + beta_c S1_c`, `dshift_bc = S1_c`.
//!
//! The activation is computed exactly as [`crate::group_norm`]'s inference pass computes it
//! (the same statistics, coefficients and loops), so the forward's values are those bits
//! convolved. Plain CPU tensors (inference) take the same forward without keeping anything.
//! Other devices and dtypes, and every call with `HYPERDET_NO_FUSED` set, take the composed
//! path ([`group_norm_act`] then [`conv2d`]).

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::nn::GroupNorm;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::autodiff::{Operand, flex, host_f32, record};
use crate::conv2d::{
    Geo, backward_sample, conv2d, forward_sample, geometry, sum_in_order, weight_and_bias,
};
use crate::group_norm::{affine_act, exp, group_norm_act, stats};
use crate::isa::disabled;

/// `conv(act((GN(x)) (1 + scale) + shift))`, `film = Some((scale, shift))` each `[b, c, 1, 1]`,
/// `act` SiLU where `silu`: one host operation on the CPU backend (tracked or plain), else
/// [`group_norm_act`] then [`conv2d`].
pub fn norm_act_conv(
    gn: &GroupNorm,
    x: Tensor<4>,
    film: Option<(Tensor<4>, Tensor<4>)>,
    silu: bool,
    conv: &Conv2d,
) -> Tensor<4> {
    if let Some(out) = host(gn, &x, film.as_ref(), silu, conv) {
        return out;
    }
    conv2d(conv, group_norm_act(gn, x, film, silu))
}

/// The sizes of one normalisation.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Norm {
    batch: usize,
    channels: usize,
    groups: usize,
    /// `h w`.
    pixels: usize,
    eps: f64,
    silu: bool,
}

impl Norm {
    fn sample_len(&self) -> usize {
        self.channels * self.pixels
    }

    fn per_group(&self) -> usize {
        self.channels / self.groups * self.pixels
    }
}

/// The per-sample slices of `(scale, shift)` (`[b, c]` each).
type Film<'a> = Option<(&'a [f32], &'a [f32])>;

fn film_of<'a>(film: Film<'a>, b: usize, c: usize) -> Film<'a> {
    film.map(|(s, t)| (&s[b * c..(b + 1) * c], &t[b * c..(b + 1) * c]))
}

/// `(mean, inv)` of each group of one sample.
fn sample_stats(xb: &[f32], n: Norm) -> Vec<(f64, f64)> {
    xb.chunks_exact(n.per_group())
        .map(|g| {
            let (mean, var) = stats(g);
            (mean, 1.0 / (var + n.eps).sqrt())
        })
        .collect()
}

/// Per channel of one sample `[mean, a, d, inv]` in `f32`: `f = (x - mean) a + d` (as
/// [`crate::group_norm`] computes them, in `f64` then rounded).
fn coefficients(
    st: &[(f64, f64)],
    gamma: &[f32],
    beta: &[f32],
    film: Film<'_>,
    n: Norm,
) -> Vec<[f32; 4]> {
    let cg = n.channels / n.groups;
    (0..n.channels)
        .map(|ch| {
            let (mean, inv) = st[ch / cg];
            let (s, t) = film.map_or((0.0, 0.0), |(s, t)| (s[ch], t[ch]));
            let a = inv * f64::from(gamma[ch]) * (1.0 + f64::from(s));
            let d = f64::from(beta[ch]) * (1.0 + f64::from(s)) + f64::from(t);
            [mean as f32, a as f32, d as f32, inv as f32]
        })
        .collect()
}

/// The activation of one sample.
fn activation(xb: &[f32], coefs: &[[f32; 4]], n: Norm) -> Vec<f32> {
    let mut a = vec![0.0f32; xb.len()];
    for ((dst, src), c) in a
        .chunks_exact_mut(n.pixels)
        .zip(xb.chunks_exact(n.pixels))
        .zip(coefs)
    {
        affine_act(dst, src, [c[0], c[1], c[2]], n.silu);
    }
    a
}

/// The parameters of one call, read on the host.
struct Params<'a> {
    gamma: &'a [f32],
    beta: &'a [f32],
    film: Film<'a>,
    weight: &'a [f32],
}

/// The output `[b, cout, ho, wo]` and each sample's group statistics.
fn forward(
    x: &[f32],
    p: &Params<'_>,
    bias: &[f32],
    n: Norm,
    geo: Geo,
) -> (Vec<f32>, Vec<Vec<(f64, f64)>>) {
    let out_len = geo.cout * geo.n();
    let mut out = vec![0.0f32; n.batch * out_len];
    let st = out
        .par_chunks_mut(out_len.max(1))
        .zip(x.par_chunks(n.sample_len().max(1)))
        .enumerate()
        .map(|(b, (o, xb))| {
            let st = sample_stats(xb, n);
            let coefs = coefficients(&st, p.gamma, p.beta, film_of(p.film, b, n.channels), n);
            let a = activation(xb, &coefs, n);
            forward_sample(o, &a, p.weight, bias, geo, &[geo.cout]);
            st
        })
        .collect();
    (out, st)
}

/// Every gradient of one operation.
struct Grads {
    dx: Vec<f32>,
    dw: Vec<f32>,
    dbias: Vec<f32>,
    dgamma: Vec<f32>,
    dbeta: Vec<f32>,
    /// `[b, c]` each.
    dscale: Vec<f32>,
    dshift: Vec<f32>,
}

fn backward(
    x: &[f32],
    p: &Params<'_>,
    dout: &[f32],
    st: &[Vec<(f64, f64)>],
    n: Norm,
    geo: Geo,
) -> Grads {
    let out_len = geo.cout * geo.n();
    let c = n.channels;
    let mut dx = vec![0.0f32; n.batch * n.sample_len()];
    let per_sample: Vec<_> = dx
        .par_chunks_mut(n.sample_len().max(1))
        .enumerate()
        .map(|(b, dxb)| {
            let xb = &x[b * n.sample_len()..(b + 1) * n.sample_len()];
            let film = film_of(p.film, b, c);
            let coefs = coefficients(&st[b], p.gamma, p.beta, film, n);
            let a = activation(xb, &coefs, n);
            let db = &dout[b * out_len..(b + 1) * out_len];
            let conv = backward_sample(&a, p.weight, db, geo, &[geo.cout], Some(dxb));
            drop(a);
            let norm = norm_backward(dxb, xb, &coefs, &st[b], p.gamma, p.beta, film, n);
            (conv, norm)
        })
        .collect();
    let mut dgamma = vec![0.0f32; c];
    let mut dbeta = vec![0.0f32; c];
    let mut dscale = Vec::with_capacity(n.batch * c);
    let mut dshift = Vec::with_capacity(n.batch * c);
    let mut convs = Vec::with_capacity(n.batch);
    for (conv, [g, bt, s, t]) in per_sample {
        convs.push(conv);
        for (acc, v) in dgamma.iter_mut().zip(g) {
            *acc += v;
        }
        for (acc, v) in dbeta.iter_mut().zip(bt) {
            *acc += v;
        }
        dscale.extend(s);
        dshift.extend(t);
    }
    let (dw, dbias) = sum_in_order(convs, p.weight.len(), geo.cout);
    Grads {
        dx,
        dw,
        dbias,
        dgamma,
        dbeta,
        dscale,
        dshift,
    }
}

/// One sample's normalisation backward: `dxb` holds `dA` on entry and `dx` on return;
/// returns `[dgamma, dbeta, dscale, dshift]` of the sample (`c` values each).
#[allow(clippy::too_many_arguments)]
fn norm_backward(
    dxb: &mut [f32],
    xb: &[f32],
    coefs: &[[f32; 4]],
    st: &[(f64, f64)],
    gamma: &[f32],
    beta: &[f32],
    film: Film<'_>,
    n: Norm,
) -> [Vec<f32>; 4] {
    let (c, p) = (n.channels, n.pixels);
    let cg = c / n.groups;
    let m = n.per_group() as f64;
    let mut s1 = vec![0.0f64; c];
    let mut s2 = vec![0.0f64; c];
    let one_plus = |ch: usize| 1.0 + film.map_or(0.0, |(s, _)| f64::from(s[ch]));
    for (g, &(_, inv)) in st.iter().enumerate().take(n.groups) {
        let (mut sdz, mut sdzz) = (0.0f64, 0.0f64);
        for ch in g * cg..(g + 1) * cg {
            let rows = ch * p..(ch + 1) * p;
            let (a, b) = df_sums(&mut dxb[rows.clone()], &xb[rows], coefs[ch], n.silu);
            (s1[ch], s2[ch]) = (a, b);
            let gc = f64::from(gamma[ch]) * one_plus(ch);
            sdz += gc * a;
            sdzz += gc * b;
        }
        let q = -inv * sdz / m;
        let r = -inv * inv * sdzz / m;
        for ch in g * cg..(g + 1) * cg {
            let rows = ch * p..(ch + 1) * p;
            let pc = inv * f64::from(gamma[ch]) * one_plus(ch);
            input_grad(
                &mut dxb[rows.clone()],
                &xb[rows],
                [coefs[ch][0], pc as f32, q as f32, r as f32],
            );
        }
    }
    let dgamma = (0..c).map(|ch| (one_plus(ch) * s2[ch]) as f32).collect();
    let dbeta = (0..c).map(|ch| (one_plus(ch) * s1[ch]) as f32).collect();
    let dscale = (0..c)
        .map(|ch| (f64::from(gamma[ch]) * s2[ch] + f64::from(beta[ch]) * s1[ch]) as f32)
        .collect();
    let dshift = s1.iter().map(|&v| v as f32).collect();
    [dgamma, dbeta, dscale, dshift]
}

crate::multiversion! {
    /// `d = dA silu'(f)` in place (`d = dA` without SiLU), `f = (x - m) a + dd` and
    /// `z = (x - m) inv` (`coef = [m, a, dd, inv]`); returns `(sum d, sum d z)`, summed in
    /// eight `f32` lanes over runs of 256 values and across runs in `f64`.
    fn df_sums(d: &mut [f32], src: &[f32], coef: [f32; 4], silu: bool) -> (f64, f64) {
        let [m, a, dd, inv] = coef;
        #[inline(always)]
        fn one(dv: f32, v: f32, [m, a, dd, inv]: [f32; 4], silu: bool) -> (f32, f32) {
            let xm = v - m;
            let df = if silu {
                let f = xm * a + dd;
                let sig = 1.0 / (1.0 + exp(-f));
                dv * (sig * (1.0 + f * (1.0 - sig)))
            } else {
                dv
            };
            (df, df * (xm * inv))
        }
        let coef = [m, a, dd, inv];
        let (mut s1, mut s2) = (0.0f64, 0.0f64);
        for (drun, srun) in d.chunks_mut(256).zip(src.chunks(256)) {
            let whole = drun.len() - drun.len() % 8;
            let (dh, dt) = drun.split_at_mut(whole);
            let (sh, st) = srun.split_at(whole);
            let mut acc1 = [0.0f32; 8];
            let mut acc2 = [0.0f32; 8];
            for (dv, sv) in dh.chunks_exact_mut(8).zip(sh.chunks_exact(8)) {
                for l in 0..8 {
                    let (df, dz) = one(dv[l], sv[l], coef, silu);
                    dv[l] = df;
                    acc1[l] += df;
                    acc2[l] += dz;
                }
            }
            s1 += acc1.iter().map(|&v| f64::from(v)).sum::<f64>();
            s2 += acc2.iter().map(|&v| f64::from(v)).sum::<f64>();
            for (dv, &v) in dt.iter_mut().zip(st) {
                let (df, dz) = one(*dv, v, coef, silu);
                *dv = df;
                s1 += f64::from(df);
                s2 += f64::from(dz);
            }
        }
        (s1, s2)
    }
}

crate::multiversion! {
    /// `d = d p + q + (x - m) r` in place (`c = [m, p, q, r]`).
    fn input_grad(d: &mut [f32], src: &[f32], c: [f32; 4]) {
        let [m, p, q, r] = c;
        for (o, &v) in d.iter_mut().zip(src) {
            *o = *o * p + q + (v - m) * r;
        }
    }
}

/// The host operation, `None` where it does not apply.
fn host(
    gn: &GroupNorm,
    x: &Tensor<4>,
    film: Option<&(Tensor<4>, Tensor<4>)>,
    silu: bool,
    conv: &Conv2d,
) -> Option<Tensor<4>> {
    let [b, c, h, w] = x.dims();
    let groups = gn.num_groups;
    if disabled()
        || crate::isa::generic_only()
        || x.dtype() != DType::F32
        || c != gn.num_channels
        || groups == 0
        || c % groups != 0
        || h * w == 0
        || !gn.affine
    {
        return None;
    }
    let geo = geometry(conv, x)?;
    let (gamma, beta) = (gn.gamma.as_ref()?.val(), gn.beta.as_ref()?.val());
    if gamma.dtype() != DType::F32 || beta.dtype() != DType::F32 {
        return None;
    }
    if let Some((s, t)) = film
        && (s.dims() != [b, c, 1, 1] || t.dims() != [b, c, 1, 1])
    {
        return None;
    }
    let n = Norm {
        batch: b,
        channels: c,
        groups,
        pixels: h * w,
        eps: gn.epsilon,
        silu,
    };
    let (weight, bias) = weight_and_bias(conv, &x.device());
    let [ho, wo] = geo.output;
    let out_shape = [b, geo.cout, ho, wo];
    // Tracked (training) or untracked autodiff tensors: one step of the graph.
    let recorded = match film {
        None => record(
            NormConvBackward::<5>,
            [x, &gamma, &beta, &weight, &bias] as [&dyn Operand; 5],
            |[xp, gp, bp, wp, biasp]| {
                let (out, state) = recorded_forward(xp, &gp, &bp, None, wp, &biasp, n, geo);
                (flex(out, out_shape), state, ())
            },
        ),
        Some((s, t)) => record(
            NormConvBackward::<7>,
            [x, &gamma, &beta, &weight, &bias, s, t] as [&dyn Operand; 7],
            |[xp, gp, bp, wp, biasp, sp, tp]| {
                let (out, state) =
                    recorded_forward(xp, &gp, &bp, Some((&sp, &tp)), wp, &biasp, n, geo);
                (flex(out, out_shape), state, ())
            },
        ),
    };
    if let Some((out, ())) = recorded {
        return Some(out);
    }
    // A plain CPU tensor: the forward alone, operands read where they lie.
    let prim = |t: &Tensor<4>| t.clone().try_into_primitive::<Flex>().ok();
    let prim1 = |t: &Tensor<1>| t.clone().try_into_primitive::<Flex>().ok();
    let (xp, wp) = (prim(x)?, prim(&weight)?);
    let (gp, bp, biasp) = (prim1(&gamma)?, prim1(&beta)?, prim1(&bias)?);
    let fp = match film {
        Some((s, t)) => Some((prim(s)?, prim(t)?)),
        None => None,
    };
    let (gv, bv) = (host_f32(&gp), host_f32(&bp));
    let fv = fp.as_ref().map(|(s, t)| (host_f32(s), host_f32(t)));
    let wv = host_f32(&wp);
    let p = Params {
        gamma: &gv,
        beta: &bv,
        film: fv.as_ref().map(|(s, t)| (&s[..], &t[..])),
        weight: &wv,
    };
    let (out, _) = forward(&host_f32(&xp), &p, &host_f32(&biasp), n, geo);
    Some(Tensor::from_data(
        TensorData::new(out, out_shape),
        &x.device(),
    ))
}

/// The forward of a recorded operation and the state its backward reads.
#[allow(clippy::too_many_arguments)]
fn recorded_forward(
    x: FlexTensor,
    gamma: &FlexTensor,
    beta: &FlexTensor,
    film: Option<(&FlexTensor, &FlexTensor)>,
    weight: FlexTensor,
    bias: &FlexTensor,
    n: Norm,
    geo: Geo,
) -> (Vec<f32>, NormConvState) {
    let gamma = host_f32(gamma).into_owned();
    let beta = host_f32(beta).into_owned();
    let film = film.map(|(s, t)| (host_f32(s).into_owned(), host_f32(t).into_owned()));
    let (out, st) = {
        let wv = host_f32(&weight);
        let p = Params {
            gamma: &gamma,
            beta: &beta,
            film: film.as_ref().map(|(s, t)| (&s[..], &t[..])),
            weight: &wv,
        };
        forward(&host_f32(&x), &p, &host_f32(bias), n, geo)
    };
    let state = NormConvState {
        x,
        gamma,
        beta,
        film,
        weight,
        stats: st,
        norm: n,
        geo,
    };
    (out, state)
}

#[derive(Clone, Debug)]
struct NormConvState {
    x: FlexTensor,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    film: Option<(Vec<f32>, Vec<f32>)>,
    weight: FlexTensor,
    stats: Vec<Vec<(f64, f64)>>,
    norm: Norm,
    geo: Geo,
}

/// Operands `[x, gamma, beta, weight, bias]` (`N = 5`), then `scale, shift` (`N = 7`).
#[derive(Debug)]
struct NormConvBackward<const N: usize>;

impl<const N: usize> Backward<Flex, N> for NormConvBackward<N> {
    type State = NormConvState;

    fn backward(
        self,
        ops: Ops<Self::State, N>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let parents: Vec<_> = ops.parents.into_iter().collect();
        let dout = grads.consume::<Flex>(&ops.node);
        let s = ops.state;
        let (n, geo) = (s.norm, s.geo);
        let x_shape = s.x.layout().shape().to_vec();
        let w_shape = s.weight.layout().shape().to_vec();
        let g = {
            let wv = host_f32(&s.weight);
            let p = Params {
                gamma: &s.gamma,
                beta: &s.beta,
                film: s.film.as_ref().map(|(a, b)| (&a[..], &b[..])),
                weight: &wv,
            };
            let xv = host_f32(&s.x);
            let dv = host_f32(&dout);
            backward(&xv, &p, &dv, &s.stats, n, geo)
        };
        drop(dout);
        let (b, c) = (n.batch, n.channels);
        let outs = [
            (g.dx, x_shape),
            (g.dgamma, vec![c]),
            (g.dbeta, vec![c]),
            (g.dw, w_shape),
            (g.dbias, vec![geo.cout]),
            (g.dscale, vec![b, c, 1, 1]),
            (g.dshift, vec![b, c, 1, 1]),
        ];
        for (node, (values, shape)) in parents.into_iter().zip(outs) {
            if let Some(node) = node {
                grads.register::<Flex>(node.id, flex(values, shape));
            }
        }
    }
}

#[cfg(test)]
mod tests;
