use super::*;
use crate::testing::{assert_close, random, vec_of};
use burn::module::Param;
use burn::nn::conv::Conv2dConfig;
use burn::nn::{GroupNormConfig, PaddingConfig2d};
use burn::tensor::Device;
use burn::tensor::activation;

/// One case: `(batch, cin, cout, h, w, groups, kernel, stride, film, silu)`.
type Case = (
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    bool,
    bool,
);

const CASES: [Case; 6] = [
    (2, 8, 6, 6, 5, 4, 3, 1, true, true),
    (1, 4, 3, 5, 5, 2, 3, 1, false, true),
    (3, 6, 4, 7, 6, 3, 1, 1, false, false),
    (2, 4, 5, 8, 7, 1, 3, 2, true, false),
    (1, 8, 8, 4, 4, 8, 3, 1, true, true),
    (2, 2, 3, 3, 9, 2, 1, 1, true, true),
];

struct Layers {
    gn: GroupNorm,
    conv: Conv2d,
    x: Tensor<4>,
    scale: Tensor<4>,
    shift: Tensor<4>,
}

fn t<const D: usize>(v: Vec<f32>, shape: [usize; D], d: &Device, track: bool) -> Tensor<D> {
    let t = Tensor::<D>::from_data(TensorData::new(v, shape), d);
    if track { t.require_grad() } else { t }
}

fn layers(case: Case, seed: u64, d: &Device, track: bool) -> Layers {
    let (b, cin, cout, h, w, groups, k, s, ..) = case;
    let mut gn = GroupNormConfig::new(groups, cin).init(d);
    // Gamma and beta away from the identity, so that their gradients and their part in the
    // input gradient are exercised.
    let gv: Vec<f32> = random(cin, seed).iter().map(|v| 1.0 + 0.5 * v).collect();
    gn.gamma = Some(Param::from_tensor(t(gv, [cin], d, track)));
    gn.beta = Some(Param::from_tensor(t(
        random(cin, seed + 1),
        [cin],
        d,
        track,
    )));
    let mut conv = Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([s, s])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .init(d);
    conv.weight = Param::from_tensor(t(
        random(cout * cin * k * k, seed + 2),
        [cout, cin, k, k],
        d,
        track,
    ));
    conv.bias = Some(Param::from_tensor(t(
        random(cout, seed + 3),
        [cout],
        d,
        track,
    )));
    // An input with a per-channel offset and scale (GroupNorm sees non-trivial statistics).
    let xv: Vec<f32> = random(b * cin * h * w, seed + 4)
        .iter()
        .enumerate()
        .map(|(i, v)| 2.0 * v + ((i / (h * w)) % cin) as f32 * 0.3)
        .collect();
    let x = t(xv, [b, cin, h, w], d, track);
    let scale = t(random(b * cin, seed + 5), [b, cin, 1, 1], d, track);
    let shift = t(random(b * cin, seed + 6), [b, cin, 1, 1], d, track);
    Layers {
        gn,
        conv,
        x,
        scale,
        shift,
    }
}

/// burn's generic layers composed: `GroupNorm`, `* (1 + scale) + shift`, `silu`, `Conv2d`.
fn burns(l: &Layers, film: bool, silu: bool) -> Tensor<4> {
    let mut h = l.gn.forward(l.x.clone());
    if film {
        h = h * (l.scale.clone() + 1.0) + l.shift.clone();
    }
    if silu {
        h = activation::silu(h);
    }
    l.conv.forward(h)
}

fn ours(l: &Layers, film: bool, silu: bool) -> Tensor<4> {
    let f = film.then(|| (l.scale.clone(), l.shift.clone()));
    assert!(
        host(&l.gn, &l.x, f.as_ref(), silu, &l.conv).is_some(),
        "the host operation runs"
    );
    norm_act_conv(&l.gn, l.x.clone(), f, silu, &l.conv)
}

/// Output and the gradients of `sum(out * R)` for the input, gamma, beta, the weight, the bias,
/// scale and shift against burn's generic layers composed on the autodiff device (the host
/// operation asserted to run), and the output on the plain device: 3 x 3 and 1 x 1 kernels,
/// stride 2, one and several groups and samples, with and without scale-shift and SiLU.
#[test]
fn matches_burns_layers_forward_and_gradients() {
    for (i, &case) in CASES.iter().enumerate() {
        let (b, _, cout, .., film, silu) = case;
        let seed = 40 * i as u64;
        let what = format!("case {i} {case:?}");
        let plain = layers(case, seed, &Device::flex(), false);
        assert_close(
            &format!("{what} plain"),
            &vec_of(ours(&plain, film, silu)),
            &vec_of(burns(&plain, film, silu)),
        );
        let ad = Device::flex().autodiff();
        let (lo, lt) = (layers(case, seed, &ad, true), layers(case, seed, &ad, true));
        let (yo, yt) = (ours(&lo, film, silu), burns(&lt, film, silu));
        assert_eq!(yo.dims(), yt.dims(), "{what}: shape");
        let [_, _, ho, wo] = yt.dims();
        let r = Tensor::<4>::from_data(
            TensorData::new(random(b * cout * ho * wo, seed + 9), [b, cout, ho, wo]),
            &ad,
        );
        assert_close(&what, &vec_of(yo.clone()), &vec_of(yt.clone()));
        let go = (yo * r.clone()).sum().backward();
        let gt = (yt * r).sum().backward();
        let grad4 = |t: &Tensor<4>, g| vec_of(t.grad(g).expect("a gradient"));
        let grad1 = |t: &Tensor<1>, g| vec_of(t.grad(g).expect("a gradient"));
        assert_close(
            &format!("{what} dx"),
            &grad4(&lo.x, &go),
            &grad4(&lt.x, &gt),
        );
        let (wo_, wt_) = (lo.conv.weight.val(), lt.conv.weight.val());
        assert_close(&format!("{what} dw"), &grad4(&wo_, &go), &grad4(&wt_, &gt));
        for (name, a, c) in [
            ("dbias", lo.conv.bias.as_ref(), lt.conv.bias.as_ref()),
            ("dgamma", lo.gn.gamma.as_ref(), lt.gn.gamma.as_ref()),
            ("dbeta", lo.gn.beta.as_ref(), lt.gn.beta.as_ref()),
        ] {
            let (a, c) = (a.unwrap().val(), c.unwrap().val());
            assert_close(&format!("{what} {name}"), &grad1(&a, &go), &grad1(&c, &gt));
        }
        if film {
            assert_close(
                &format!("{what} dscale"),
                &grad4(&lo.scale, &go),
                &grad4(&lt.scale, &gt),
            );
            assert_close(
                &format!("{what} dshift"),
                &grad4(&lo.shift, &go),
                &grad4(&lt.shift, &gt),
            );
        }
    }
}

/// The operation written out in `f64` loops (independent of both the host kernels and burn):
/// `sum(out * r)` of GroupNorm, scale-shift, SiLU and the convolution.
#[allow(clippy::too_many_arguments)]
fn objective(
    x: &[f64],
    gamma: &[f64],
    beta: &[f64],
    scale: &[f64],
    shift: &[f64],
    w: &[f64],
    bias: &[f64],
    r: &[f64],
    case: Case,
) -> f64 {
    let (b, c, cout, h, wd, groups, k, s, film, silu) = case;
    let cg = c / groups;
    let pad = k / 2;
    let (ho, wo) = ((h + 2 * pad - k) / s + 1, (wd + 2 * pad - k) / s + 1);
    let mut a = vec![0.0f64; x.len()];
    for bi in 0..b {
        for g in 0..groups {
            let at = |ch: usize, p: usize| x[(bi * c + ch) * h * wd + p];
            let m = (cg * h * wd) as f64;
            let vals = (g * cg..(g + 1) * cg).flat_map(|ch| (0..h * wd).map(move |p| (ch, p)));
            let mean = vals.clone().map(|(ch, p)| at(ch, p)).sum::<f64>() / m;
            let var = vals
                .clone()
                .map(|(ch, p)| (at(ch, p) - mean).powi(2))
                .sum::<f64>()
                / m;
            for (ch, p) in vals {
                let mut f = (at(ch, p) - mean) / (var + 1e-5).sqrt() * gamma[ch] + beta[ch];
                if film {
                    f = f * (1.0 + scale[bi * c + ch]) + shift[bi * c + ch];
                }
                if silu {
                    f /= 1.0 + (-f).exp();
                }
                a[(bi * c + ch) * h * wd + p] = f;
            }
        }
    }
    let mut total = 0.0;
    for bi in 0..b {
        for co in 0..cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut v = bias[co];
                    for ci in 0..c {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * s + ky) as isize - pad as isize;
                                let ix = (ox * s + kx) as isize - pad as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= wd as isize {
                                    continue;
                                }
                                v += w[((co * c + ci) * k + ky) * k + kx]
                                    * a[(bi * c + ci) * h * wd + iy as usize * wd + ix as usize];
                            }
                        }
                    }
                    total += v * r[((bi * cout + co) * ho + oy) * wo + ox];
                }
            }
        }
    }
    total
}

/// Every gradient of the host operation against central finite differences of [`objective`]
/// in `f64` (step 1e-5): every input, gamma, beta, scale and shift entry and every weight and
/// bias entry, on three small cases (with and without scale-shift and SiLU, stride 1 and 2).
#[test]
fn gradients_match_finite_differences_in_f64() {
    for &i in &[0usize, 3, 5] {
        let case = CASES[i];
        let (b, c, cout, h, wd, groups, k, s, film, silu) = case;
        let seed = 700 + i as u64;
        let n = Norm {
            batch: b,
            channels: c,
            groups,
            pixels: h * wd,
            eps: 1e-5,
            silu,
        };
        let geo = Geo {
            cin: c,
            cout,
            kernel: [k, k],
            stride: [s, s],
            pad: [k / 2, k / 2],
            input: [h, wd],
            output: [
                (h + 2 * (k / 2) - k) / s + 1,
                (wd + 2 * (k / 2) - k) / s + 1,
            ],
        };
        let x: Vec<f32> = random(b * c * h * wd, seed)
            .iter()
            .map(|v| 2.0 * v)
            .collect();
        let gamma: Vec<f32> = random(c, seed + 1).iter().map(|v| 1.0 + 0.5 * v).collect();
        let beta = random(c, seed + 2);
        let scale = random(b * c, seed + 3);
        let shift = random(b * c, seed + 4);
        let w = random(cout * c * k * k, seed + 5);
        let bias = random(cout, seed + 6);
        let r = random(b * geo.cout * geo.n(), seed + 7);
        let p = Params {
            gamma: &gamma,
            beta: &beta,
            film: film.then_some((&scale[..], &shift[..])),
            weight: &w,
        };
        let (_, st) = forward(&x, &p, &bias, n, geo);
        let g = backward(&x, &p, &r, &st, n, geo);
        let f64s = |v: &[f32]| v.iter().map(|&a| f64::from(a)).collect::<Vec<f64>>();
        let mut all = [
            f64s(&x),
            f64s(&gamma),
            f64s(&beta),
            f64s(&scale),
            f64s(&shift),
            f64s(&w),
            f64s(&bias),
        ];
        let rr = f64s(&r);
        let names = ["x", "gamma", "beta", "scale", "shift", "w", "bias"];
        let analytic = [
            &g.dx, &g.dgamma, &g.dbeta, &g.dscale, &g.dshift, &g.dw, &g.dbias,
        ];
        for which in 0..7 {
            if !film && (which == 3 || which == 4) {
                continue;
            }
            let mut numeric = Vec::new();
            for j in 0..all[which].len() {
                let h = 1e-5;
                let keep = all[which][j];
                let at = |v: f64, all: &mut [Vec<f64>; 7]| {
                    all[which][j] = v;
                    let [x, ga, be, sc, sh, w, bi] = &*all;
                    objective(x, ga, be, sc, sh, w, bi, &rr, case)
                };
                let up = at(keep + h, &mut all);
                let down = at(keep - h, &mut all);
                all[which][j] = keep;
                numeric.push(((up - down) / (2.0 * h)) as f32);
            }
            assert_close(
                &format!("case {i} d{}", names[which]),
                analytic[which],
                &numeric,
            );
        }
    }
}

/// One and two threads give the same bits, forward and backward.
#[test]
fn threads_change_no_bit() {
    let case = CASES[0];
    let (b, c, cout, h, wd, groups, ..) = case;
    let n = Norm {
        batch: b,
        channels: c,
        groups,
        pixels: h * wd,
        eps: 1e-5,
        silu: true,
    };
    let geo = Geo {
        cin: c,
        cout,
        kernel: [3, 3],
        stride: [1, 1],
        pad: [1, 1],
        input: [h, wd],
        output: [h, wd],
    };
    let x = random(b * c * h * wd, 1);
    let (gamma, beta) = (random(c, 2), random(c, 3));
    let (scale, shift) = (random(b * c, 4), random(b * c, 5));
    let w = random(cout * c * 9, 6);
    let bias = random(cout, 7);
    let d = random(b * cout * h * wd, 8);
    let p = Params {
        gamma: &gamma,
        beta: &beta,
        film: Some((&scale, &shift)),
        weight: &w,
    };
    let run = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let (out, st) = forward(&x, &p, &bias, n, geo);
                let g = backward(&x, &p, &d, &st, n, geo);
                (out, g.dx, g.dw, g.dgamma, g.dscale)
            })
    };
    assert_eq!(run(1), run(2));
}
