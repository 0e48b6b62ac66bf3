//! The samplers and the distillation loss against closed forms of a Gaussian data set, where the
//! exact answer is known:
//!
//! - EDM's Heun sampler ([`heun_sample`]) on the optimal denoiser of data `N(0, sd^2)`,
//!   `D(x; s) = x sd^2 / (s^2 + sd^2)`. The probability-flow ODE `dx/dt = (x - D(x; t)) / t`
//!   then has the solution `x(t) = x_T sqrt(t^2 + sd^2) / sqrt(T^2 + sd^2)`; Heun's error must
//!   fall about 4x per doubling of the steps (second order), Euler's (written out here, as the
//!   first-order contrast) about 2x.
//! - The flow-matching Euler sampler ([`euler_sample`]) on the exact marginal velocity of
//!   `x_t = (1 - t) eps + t x1`, `x1 ~ N(0, sd^2)`: `v(x, t) = x (t sd^2 - (1 - t)) / s(t)^2`
//!   with `s(t)^2 = (1 - t)^2 + t^2 sd^2`, whose flow is `x(t) = x_0 s(t)`, so `x(1) = sd x_0`;
//!   Euler's error must fall about 2x per doubling (first order).
//! - The consistency-distillation loss ([`ConsistencyConfig::distillation_loss_at`]) computed by
//!   hand (Song et al. 2023, Algorithm 2) for a teacher, a student and a target whose outputs
//!   are known in closed form, at given sigma indices: it pins that the teacher steps from
//!   `t_n` to `t_{n+1}` and the target is read at `t_{n+1}`.
//!
//! The data are small (`sd = 0.5`, `|x(0)| <= 0.75`), so the samplers' final [-1, 1] clamp
//! never acts.

use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_gen::consistency::ConsistencyConfig;
use hyperdet_gen::edm::{EdmConfig, heun_sample, karras_sigmas};
use hyperdet_gen::flow::euler_sample;
use hyperdet_gen::unet::{ConditionalNet, NetError};

const SD: f64 = 0.5;
/// The starting noise (or the flow's `x_0`), one keyframe's 2 x 2 view.
const Z: [f32; 4] = [1.5, -1.0, 0.5, -0.25];

fn tensor(v: &[f32], shape: [usize; 4]) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), &Device::flex())
}

fn host(t: Tensor<4>) -> Vec<f64> {
    t.into_data()
        .try_to_vec::<f32>()
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect()
}

/// `max_i |got_i - want_i| / |want_i|`.
fn rel_err(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / w.abs())
        .fold(0.0, f64::max)
}

/// The optimal denoiser of `N(0, SD^2)` data.
fn gaussian_denoiser(x: Tensor<4>, s: f64) -> Result<Tensor<4>, NetError> {
    Ok(x * (SD * SD / (s * s + SD * SD)))
}

#[test]
fn heun_is_second_order_on_the_gaussian_denoiser() {
    let (smin, smax, rho) = (0.002, 80.0, 7.0);
    // The exact ODE solution from x_T = T z down to t = smin (the schedule's last positive
    // sigma, the same for every N), then the sampler's documented final Euler step to 0
    // (EDM Algorithm 1), which for this denoiser is exactly x -> x sd^2 / (smin^2 + sd^2).
    let exact: Vec<f64> = Z
        .iter()
        .map(|&z| {
            let x_smin = smax * f64::from(z) * (smin * smin + SD * SD).sqrt()
                / (smax * smax + SD * SD).sqrt();
            x_smin * SD * SD / (smin * smin + SD * SD)
        })
        .collect();
    let mut heun = Vec::new();
    let mut euler = Vec::new();
    for n in [40, 80, 160] {
        let sigmas = karras_sigmas(n, smin, smax, rho);
        let out = heun_sample(&gaussian_denoiser, tensor(&Z, [1, 1, 2, 2]), &sigmas).unwrap();
        assert_eq!(out.nfe, 2 * n - 1);
        heun.push(rel_err(&host(out.x), &exact));
        // Euler on the same schedule, the first-order contrast.
        let mut x: Vec<f64> = Z.iter().map(|&z| smax * f64::from(z)).collect();
        for w in sigmas.windows(2) {
            let (t, t1) = (w[0], w[1]);
            for v in &mut x {
                let d = (*v - *v * SD * SD / (t * t + SD * SD)) / t;
                *v += (t1 - t) * d;
            }
        }
        euler.push(rel_err(&x, &exact));
    }
    eprintln!("N = 40, 80, 160: Heun relative errors {heun:?}, Euler {euler:?}");
    // Measured (f64 prototype of the same sums): Heun 9.8e-3, 2.3e-3, 5.6e-4 (ratios 4.22,
    // 4.11); Euler 7.0e-2, 3.5e-2, 1.8e-2 (ratios 1.99, 1.99).
    for (hw, ew) in heun.windows(2).zip(euler.windows(2)) {
        let h = hw[0] / hw[1];
        assert!(
            (3.6..4.6).contains(&h),
            "Heun's error should fall ~4x per doubling of the steps: {heun:?} (ratio {h:.3})"
        );
        let e = ew[0] / ew[1];
        assert!(
            (1.8..2.2).contains(&e),
            "Euler's error should fall ~2x per doubling of the steps: {euler:?} (ratio {e:.3})"
        );
    }
    assert!(heun[0] < 2e-2, "Heun at N = 40: relative error {}", heun[0]);
    assert!(
        heun[2] * 10.0 < euler[2],
        "Heun {heun:?} should beat Euler {euler:?} by far at N = 160"
    );
}

#[test]
fn flow_euler_is_first_order_on_the_exact_gaussian_velocity() {
    let field = |x: Tensor<4>, t: f64| -> Result<Tensor<4>, NetError> {
        let s2 = (1.0 - t).powi(2) + t * t * SD * SD;
        Ok(x * ((t * SD * SD - (1.0 - t)) / s2))
    };
    // x(1) = sd x_0.
    let exact: Vec<f64> = Z.iter().map(|&z| SD * f64::from(z)).collect();
    let mut err = Vec::new();
    for n in [20, 40, 80] {
        let out = euler_sample(&field, tensor(&Z, [1, 1, 2, 2]), n).unwrap();
        assert_eq!(out.nfe, n);
        err.push(rel_err(&host(out.x), &exact));
    }
    eprintln!("N = 20, 40, 80: flow Euler relative errors {err:?}");
    // Measured (f64 prototype): 7.2e-2, 3.6e-2, 1.8e-2 (ratios 1.97, 1.98).
    for w in err.windows(2) {
        let r = w[0] / w[1];
        assert!(
            (1.8..2.2).contains(&r),
            "the flow Euler sampler's error should fall ~2x per doubling of the steps: {err:?} (ratio {r:.3})"
        );
    }
    assert!(err[2] < 3e-2, "N = 80: relative error {}", err[2]);
}

/// `F(y) = a y`: ignores the condition, the noise labels and the view.
struct ScaleNet(f64);

impl ConditionalNet for ScaleNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        _cond: Tensor<4>,
        _noise: Tensor<1>,
        _views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        Ok(x * self.0)
    }
}

/// Song et al. (2023), Algorithm 2 with the Heun solver, written out in f64 for: a teacher with
/// `F = 0` under EDM preconditioning (`D(x; s) = c_skip x`, which is the optimal denoiser of
/// `N(0, sigma_data^2)` data), a student with `F = 0` (`f(x, s) = c_skip(s) x`) and a target with
/// `F(y) = a y` (`f(x, s) = (c_skip(s) + a c_out(s) c_in(s)) x`), with the consistency model's
/// `c_skip = sd^2 / ((s - smin)^2 + sd^2)`, `c_out = (s - smin) sd / sqrt(s^2 + sd^2)` and
/// `c_in = 1 / sqrt(s^2 + sd^2)`. The teacher steps from sigma index `n[b] + shift` to the next.
fn hand_loss(sig: &[f64], n: &[usize], shift: isize, x0: &[f32], z: &[f32], a: f64) -> f64 {
    let smin = sig[sig.len() - 1];
    let per = x0.len() / n.len();
    let mut sum = 0.0;
    for (k, (&x0, &z)) in x0.iter().zip(z).enumerate() {
        let i = (n[k / per] as isize + shift) as usize;
        let (t, t1) = (sig[i], sig[i + 1]);
        let xt = f64::from(x0) + t * f64::from(z);
        let den = |x: f64, s: f64| x * SD * SD / (s * s + SD * SD);
        let d = (xt - den(xt, t)) / t;
        let e = xt + (t1 - t) * d;
        let d2 = (e - den(e, t1)) / t1;
        let x2 = xt + (t1 - t) * (d + d2) / 2.0;
        let c_skip = |s: f64| SD * SD / ((s - smin).powi(2) + SD * SD);
        let c_out = |s: f64| (s - smin) * SD / (s * s + SD * SD).sqrt();
        let c_in = |s: f64| 1.0 / (s * s + SD * SD).sqrt();
        let goal = (c_skip(t1) + a * c_out(t1) * c_in(t1)) * x2;
        let pred = c_skip(t) * xt;
        sum += (pred - goal).powi(2);
    }
    sum / x0.len() as f64
}

#[test]
fn distillation_loss_matches_a_hand_computation() {
    let edm = EdmConfig::new();
    let cm = ConsistencyConfig::new().with_steps(6);
    assert_eq!(edm.sigma_data, SD);
    assert_eq!(cm.sigma_data, SD);
    // The Karras sigmas by hand: t_i = (smax^(1/rho) + i/(N-1) (smin^(1/rho) - smax^(1/rho)))^rho.
    let (a7, b7) = (80f64.powf(1.0 / 7.0), 0.002f64.powf(1.0 / 7.0));
    let sig: Vec<f64> = (0..6)
        .map(|i| (a7 + i as f64 / 5.0 * (b7 - a7)).powi(7))
        .collect();
    for (got, want) in cm.sigmas().iter().zip(&sig) {
        assert!((got - want).abs() <= 1e-9 * want, "{got} vs {want}");
    }
    let x0 = [1.0f32, -1.0, -1.0, 1.0, -1.0, -1.0, 1.0, -1.0];
    let z = [0.3f32, -1.2, 0.8, 0.1, -0.5, 0.9, -0.2, 1.4];
    let n = [1usize, 3];
    let target_a = 0.5;
    let cond = tensor(&[0.0; 8], [2, 1, 2, 2]);
    let loss = cm
        .distillation_loss_at(
            &edm,
            &ScaleNet(0.0),
            &ScaleNet(0.0),
            &ScaleNet(target_a),
            tensor(&x0, [2, 1, 2, 2]),
            cond.clone(),
            &[0, 1],
            &n,
            tensor(&z, [2, 1, 2, 2]),
        )
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()[0];
    let loss = f64::from(loss);
    let want = hand_loss(&sig, &n, 0, &x0, &z, target_a);
    eprintln!("distillation loss {loss:.6e}, by hand {want:.6e}");
    // f64 prototype: 0.08844; stepping from t_{n-1} or t_{n+1} instead gives 0.1129 / 0.0978.
    assert!(
        (loss - want).abs() <= 1e-4 * want,
        "distillation loss {loss}, by hand {want}"
    );
    for shift in [-1, 1] {
        let other = hand_loss(&sig, &n, shift, &x0, &z, target_a);
        assert!(
            (other - want).abs() > 0.05 * want,
            "the hand computation should tell the sigma indices apart: shift {shift} gives {other}, {want} unshifted"
        );
    }
    // An index whose next sigma does not exist, and a noise of another shape, are refused.
    let bad = |n: &[usize], z: Tensor<4>| {
        cm.distillation_loss_at(
            &edm,
            &ScaleNet(0.0),
            &ScaleNet(0.0),
            &ScaleNet(0.0),
            tensor(&x0, [2, 1, 2, 2]),
            cond.clone(),
            &[0, 1],
            n,
            z,
        )
        .is_err()
    };
    assert!(bad(&[1, 5], tensor(&z, [2, 1, 2, 2])));
    assert!(bad(&[1], tensor(&z, [2, 1, 2, 2])));
    assert!(bad(&[1, 3], tensor(&z[..4], [1, 1, 2, 2])));
}
