//! The UNet's `GroupNorm` (ADM's GroupNorm32), optionally followed by the ResBlocks'
//! per-sample scale-shift `h (1 + scale) + shift` and by SiLU, as one host pass over each
//! group on plain CPU tensors: the one-step student of `hyperdet infer` and every sampler step
//! run it. burn composes the same as eight tensor operations (reshape, mean, subtract, square,
//! mean, divide, the affine, then the sigmoid through a scalar `exp` per element and the
//! product), each a pass over memory with its own buffer.
//!
//! Autodiff tensors (training) and other devices take burn's layers unchanged, as does every
//! call with `HYPERDET_NO_FUSED` set ([`crate::isa::disabled`]). The group
//! statistics take two passes (mean, then squared deviations), in `f32` lanes over runs of
//! 256 values and in `f64` across runs; the
//! sigmoid uses [`exp`], a polynomial exponential within 2 ulp of `f32::exp` that vectorises.

use burn::backend::Flex;
use burn::nn::GroupNorm;
use burn::tensor::activation;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::autodiff::host_f32;
use crate::isa::disabled;

/// `GN(x)`, then `* (1 + scale) + shift` where `film = Some((scale, shift))` (each `[b, c, 1,
/// 1]`), then SiLU where `silu`: on the host for a plain CPU `f32` tensor, else burn's layers.
pub fn group_norm_act(
    gn: &GroupNorm,
    x: Tensor<4>,
    film: Option<(Tensor<4>, Tensor<4>)>,
    silu: bool,
) -> Tensor<4> {
    if let Some(out) = host(gn, &x, film.as_ref(), silu) {
        return out;
    }
    let mut h = gn.forward(x);
    if let Some((scale, shift)) = film {
        h = h * (scale + 1.0) + shift;
    }
    if silu { activation::silu(h) } else { h }
}

/// The host pass, `None` where it does not apply.
fn host(
    gn: &GroupNorm,
    x: &Tensor<4>,
    film: Option<&(Tensor<4>, Tensor<4>)>,
    silu: bool,
) -> Option<Tensor<4>> {
    let [b, c, h, w] = x.dims();
    let groups = gn.num_groups;
    if disabled()
        || crate::isa::generic_only()
        || x.dtype() != DType::F32
        || c != gn.num_channels
        || groups == 0
        || c % groups != 0
    {
        return None;
    }
    let prim = x.clone().try_into_primitive::<Flex>().ok()?;
    let vec = |t: Tensor<1>| t.into_data().try_into_vec::<f32>().ok();
    let (gamma, beta) = match (gn.affine, &gn.gamma, &gn.beta) {
        (true, Some(g), Some(bt)) => (vec(g.val())?, vec(bt.val())?),
        (false, ..) => (vec![1.0; c], vec![0.0; c]),
        _ => return None,
    };
    let film = match film {
        Some((s, t)) if s.dims() == [b, c, 1, 1] && t.dims() == [b, c, 1, 1] => Some((
            s.clone().into_data().try_into_vec::<f32>().ok()?,
            t.clone().into_data().try_into_vec::<f32>().ok()?,
        )),
        Some(_) => return None,
        None => None,
    };
    // The input read where it lies; the output written once.
    let input = host_f32(&prim);
    let mut out = vec![0.0f32; input.len()];
    let per_channel = h * w;
    let per_group = c / groups * per_channel;
    if per_group == 0 {
        return None;
    }
    let eps = gn.epsilon;
    let run = |(bg, (dst, src)): (usize, (&mut [f32], &[f32]))| {
        let (sample, group) = (bg / groups, bg % groups);
        let (mean, var) = stats(src);
        let inv = 1.0 / (var + eps).sqrt();
        for (k, (drow, srow)) in dst
            .chunks_exact_mut(per_channel)
            .zip(src.chunks_exact(per_channel))
            .enumerate()
        {
            let ch = group * (c / groups) + k;
            // y = ((x - mean) inv gamma + beta) (1 + s) + t = (x - mean) a + d.
            let (s, t) = film.as_ref().map_or((0.0, 0.0), |(s, t)| {
                (s[sample * c + ch], t[sample * c + ch])
            });
            let a = inv * f64::from(gamma[ch]) * (1.0 + f64::from(s));
            let d = f64::from(beta[ch]) * (1.0 + f64::from(s)) + f64::from(t);
            affine_act(drow, srow, [mean as f32, a as f32, d as f32], silu);
        }
    };
    if b * groups > 1 {
        out.par_chunks_mut(per_group)
            .zip(input.par_chunks(per_group))
            .enumerate()
            .for_each(run);
    } else {
        out.chunks_mut(per_group)
            .zip(input.chunks(per_group))
            .enumerate()
            .for_each(run);
    }
    Some(Tensor::from_data(
        TensorData::new(out, [b, c, h, w]),
        &x.device(),
    ))
}

crate::multiversion! {
    /// `(mean, variance)` of a group (two passes: the mean, then squared deviations from it),
    /// summed in eight `f32` lanes over runs of 256 values and across runs in `f64`.
    pub(crate) fn stats(src: &[f32]) -> (f64, f64) {
        #[inline(always)]
        fn sum(src: &[f32], f: impl Fn(f32) -> f32) -> f64 {
            let mut total = 0.0f64;
            for run in src.chunks(256) {
                let mut acc = [0.0f32; 8];
                let whole = run.len() - run.len() % 8;
                for x in run[..whole].chunks_exact(8) {
                    for l in 0..8 {
                        acc[l] += f(x[l]);
                    }
                }
                total += acc.iter().map(|&a| f64::from(a)).sum::<f64>();
                total += run[whole..].iter().map(|&v| f64::from(f(v))).sum::<f64>();
            }
            total
        }
        let n = src.len() as f64;
        let mean = sum(src, |v| v) / n;
        let m = mean as f32;
        let var = sum(src, |v| (v - m) * (v - m)) / n;
        (mean, var)
    }
}

crate::multiversion! {
    /// `dst = (src - m) a + d` (`mad = [m, a, d]`), then `dst = dst / (1 + exp(-dst))` where
    /// `silu`.
    pub(crate) fn affine_act(dst: &mut [f32], src: &[f32], mad: [f32; 3], silu: bool) {
        let [m, a, d] = mad;
        if silu {
            for (o, &v) in dst.iter_mut().zip(src) {
                let y = (v - m) * a + d;
                *o = y / (1.0 + exp(-y));
            }
        } else {
            for (o, &v) in dst.iter_mut().zip(src) {
                *o = (v - m) * a + d;
            }
        }
    }
}

/// `e^x` in `f32` without a libm call, so that loops over it vectorise: `x = n ln 2 + r`
/// (`n` rounded to nearest by the `1.5 * 2^23` shifter, `ln 2` split in two for an exact
/// product), Cephes' degree-6 polynomial for `e^r` on `|r| <= ln 2 / 2`, then `2^n` built in
/// the exponent bits. `x` is clamped to `[-87.3, 88]` (`2^n` stays a normal number), so
/// `exp(-inf)` is `~1.2e-38` rather than 0, and `exp(x)` for `x > 88` is `e^88` (for the sigmoid
/// both are what it needs); `exp(NaN)` is NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const SHIFTER: f32 = 12_582_912.0; // 1.5 * 2^23
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.3, 88.0);
    let t = x * LOG2E + SHIFTER;
    let n = t - SHIFTER;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let er = p * r * r + r + 1.0;
    // The low mantissa bits of `t` hold `n` (|n| <= 127 here).
    let k = (t.to_bits() as i32).wrapping_sub(SHIFTER.to_bits() as i32);
    er * f32::from_bits(((k + 127) << 23) as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::GroupNormConfig;
    use burn::prelude::Device;

    /// Within 2 ulp of the correctly rounded `f32::exp` over the range the clamp keeps,
    /// including both ends and values where `n` changes.
    #[test]
    fn exp_is_within_two_ulp() {
        let mut worst = 0u32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (exp(x), x.exp());
            let ulps = (got.to_bits() as i64 - want.to_bits() as i64).unsigned_abs() as u32;
            assert!(ulps <= 2, "exp({x}) = {got}, want {want} ({ulps} ulp)");
            worst = worst.max(ulps);
            x += 0.001_37;
        }
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1000.0) > 0.0 && exp(-1000.0) < 2e-38);
        assert!(exp(1000.0).is_finite());
        eprintln!("worst {worst} ulp");
    }

    fn tensor(d: &Device, shape: [usize; 4], seed: usize, scale: f32) -> Tensor<4> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((((i + seed) * 2_654_435_761) % 4001) as f32 / 2000.0 - 1.0) * scale + 0.3)
            .collect();
        Tensor::from_data(TensorData::new(v, shape), d)
    }

    /// Against burn's own `GroupNorm`, `* (1 + scale) + shift` and `silu` composed, on a plain
    /// CPU tensor (the host pass is asserted to run) with an affine layer whose gamma and beta
    /// are not the identity, one and several samples, with and without scale-shift and SiLU.
    #[test]
    fn equals_burns_layers_composed() {
        let d = Device::flex();
        for (shape, groups) in [
            ([1usize, 16usize, 8usize, 8usize], 8usize),
            ([3, 32, 5, 7], 4),
        ] {
            let c = shape[1];
            let mut gn = GroupNormConfig::new(groups, c).init(&d);
            let gv: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 * 0.05).collect();
            let bv: Vec<f32> = (0..c).map(|i| i as f32 * 0.03 - 0.2).collect();
            gn.gamma = Some(burn::module::Param::from_tensor(Tensor::from_data(
                TensorData::new(gv, [c]),
                &d,
            )));
            gn.beta = Some(burn::module::Param::from_tensor(Tensor::from_data(
                TensorData::new(bv, [c]),
                &d,
            )));
            let x = tensor(&d, shape, 1, 3.0);
            let s = tensor(&d, [shape[0], c, 1, 1], 2, 0.5);
            let t = tensor(&d, [shape[0], c, 1, 1], 3, 0.5);
            for (film, silu) in [(false, false), (false, true), (true, true), (true, false)] {
                let f = film.then(|| (s.clone(), t.clone()));
                assert!(
                    host(&gn, &x, f.as_ref(), silu).is_some(),
                    "the host pass runs"
                );
                let got = group_norm_act(&gn, x.clone(), f, silu)
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap();
                let mut want = gn.forward(x.clone());
                if film {
                    want = want * (s.clone() + 1.0) + t.clone();
                }
                if silu {
                    want = activation::silu(want);
                }
                let want = want.into_data().try_to_vec::<f32>().unwrap();
                for (k, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
                        "{shape:?} film {film} silu {silu} [{k}]: {a} vs {b}"
                    );
                }
            }
        }
    }

    /// Autodiff tensors keep burn's layers (and so their graph).
    #[test]
    fn autodiff_tensors_take_burns_layers() {
        let d = Device::flex().autodiff();
        let gn = GroupNormConfig::new(2, 4).init(&d);
        let x = tensor(&d, [1, 4, 3, 3], 4, 1.0).require_grad();
        assert!(host(&gn, &x, None, true).is_none());
        let y = group_norm_act(&gn, x.clone(), None, true);
        let g = y.sum().backward();
        assert!(x.grad(&g).is_some());
    }
}
