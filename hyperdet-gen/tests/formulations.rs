//! EDM, flow matching and consistency distillation held against closed forms: the Karras
//! schedule, the preconditioning identities, oracle denoisers / velocities that the samplers must
//! turn back into the data exactly, NFE counts, and the EDM loss weighting (the optimal denoiser
//! of Gaussian data has expected loss 1 at every sigma, Monte Carlo).

use std::cell::Cell;

use burn::module::Param;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use hyperdet_gen::consistency::ConsistencyConfig;
use hyperdet_gen::edm::{EdmConfig, heun_sample, karras_sigmas};
use hyperdet_gen::flow::{FlowConfig, TIME_SCALE, euler_sample};
use hyperdet_gen::noise;
use hyperdet_gen::unet::{ConditionalNet, NetError, UNetConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn vec4(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_data().try_to_vec::<f32>().unwrap()[0])
}

fn labels(t: &Tensor<1>) -> Vec<f64> {
    t.clone()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect()
}

/// Random {-1, 1} views `[b, 1, r, r]`.
fn binary(b: usize, r: usize, seed: u64, d: &Device) -> Tensor<4> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..b * r * r)
        .map(|_| if rng.random_bool(0.2) { 1.0 } else { -1.0 })
        .collect();
    Tensor::from_data(TensorData::new(v, [b, 1, r, r]), d)
}

fn max_abs_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
    vec4(a)
        .iter()
        .zip(vec4(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn karras_schedule_closed_form() {
    let t = karras_sigmas(40, 0.002, 80.0, 7.0);
    assert_eq!(t.len(), 41);
    assert!((t[0] - 80.0).abs() < 1e-12 && (t[39] - 0.002).abs() < 1e-15);
    assert_eq!(t[40], 0.0);
    // Values computed independently (Python, float64) from
    // t_i = (80^(1/7) + i/39 (0.002^(1/7) - 80^(1/7)))^7.
    for (i, want) in [
        (1, 69.45094603719689),
        (20, 2.2404397589312026),
        (38, 0.003676589168106146),
    ] {
        assert!((t[i] - want).abs() < 1e-9 * want, "t_{i} = {}", t[i]);
    }
    // rho = 1: a linear ramp.
    let lin = karras_sigmas(5, 1.0, 9.0, 1.0);
    for (a, b) in lin.iter().zip([9.0, 7.0, 5.0, 3.0, 1.0, 0.0]) {
        assert!((a - b).abs() < 1e-12, "{lin:?}");
    }
    // The config's schedule is the paper's.
    assert_eq!(EdmConfig::new().schedule(), t);
    let cm = ConsistencyConfig::new().sigmas();
    assert_eq!(cm.len(), 40);
    assert_eq!(&cm[..], &t[..40]);
}

#[test]
fn edm_preconditioning_closed_form() {
    let e = EdmConfig::new();
    let sd = 0.5f64;
    // At s = sd: c_skip 1/2, c_out sd/sqrt 2, c_in 1/(sd sqrt 2), lambda 2/sd^2, c_noise ln(sd)/4.
    assert!((e.c_skip(sd) - 0.5).abs() < 1e-15);
    assert!((e.c_out(sd) - sd / 2f64.sqrt()).abs() < 1e-15);
    assert!((e.c_in(sd) - 1.0 / (sd * 2f64.sqrt())).abs() < 1e-15);
    assert!((e.loss_weight(sd) - 8.0).abs() < 1e-12);
    assert!((e.c_noise(1.0)).abs() < 1e-15 && (e.c_noise(80.0) - 80f64.ln() / 4.0).abs() < 1e-15);
    for s in [0.002, 0.05, 0.3, 1.0, 7.0, 80.0] {
        // EDM's identities: c_out^2 = sd^2 (1 - c_skip), lambda = 1 / c_out^2, and the effective
        // target (y - c_skip (y + n)) / c_out has unit variance: (1 - c_skip)^2 sd^2 + c_skip^2 s^2
        // = c_out^2.
        let (cs, co) = (e.c_skip(s), e.c_out(s));
        assert!((co * co - sd * sd * (1.0 - cs)).abs() < 1e-12);
        assert!((e.loss_weight(s) * co * co - 1.0).abs() < 1e-9);
        assert!(((1.0 - cs).powi(2) * sd * sd + cs * cs * s * s - co * co).abs() < 1e-12);
        // Unit-variance network input: c_in^2 (sd^2 + s^2) = 1.
        assert!((e.c_in(s).powi(2) * (sd * sd + s * s) - 1.0).abs() < 1e-12);
    }
    // Consistency boundary: c_skip(smin) = 1, c_out(smin) = 0 exactly; far from smin, EDM's.
    let c = ConsistencyConfig::new();
    assert_eq!(c.c_skip(0.002), 1.0);
    assert_eq!(c.c_out(0.002), 0.0);
    // Far from smin, EDM's, differing by the closed-form shift of s by smin:
    // c_out_edm - c_out_cm = smin sd / sqrt(s^2 + sd^2).
    assert!((c.c_skip(80.0) - e.c_skip(80.0)).abs() < 1e-6);
    let shift = 0.002 * sd / (80.0f64 * 80.0 + sd * sd).sqrt();
    assert!((e.c_out(80.0) - c.c_out(80.0) - shift).abs() < 1e-12);
}

#[test]
fn edm_heun_with_oracle_denoiser_returns_the_data() {
    let d = Device::flex();
    let x0 = binary(2, 8, 1, &d);
    for (n, nfe) in [(40, 79), (18, 35), (2, 3), (1, 1)] {
        let calls = Cell::new(0);
        let oracle = |_x: Tensor<4>, s: f64| -> Result<Tensor<4>, NetError> {
            assert!(s > 0.0);
            calls.set(calls.get() + 1);
            Ok(x0.clone())
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let z = noise::normal([2, 1, 8, 8], &mut rng, &d);
        let out = heun_sample(&oracle, z, &karras_sigmas(n, 0.002, 80.0, 7.0)).unwrap();
        assert_eq!(out.nfe, nfe, "N = {n}");
        assert_eq!(calls.get(), nfe, "N = {n}");
        let err = max_abs_diff(out.x, x0.clone());
        assert!(err < 1e-4, "N = {n}: max error {err}");
    }
    // A schedule without the final 0 is refused.
    let oracle = |x: Tensor<4>, _s: f64| -> Result<Tensor<4>, NetError> { Ok(x) };
    assert!(heun_sample(&oracle, x0.clone(), &[80.0, 1.0]).is_err());
}

/// `F` such that `D(x; s) = x0`: inverts the EDM preconditioning from what the net is given
/// (`c_in x` and `c_noise`), so it also checks the wiring of `EdmConfig::denoise`.
struct EdmOracleNet {
    x0: Tensor<4>,
    edm: EdmConfig,
}

impl ConditionalNet for EdmOracleNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        _cond: Tensor<4>,
        noise_labels: Tensor<1>,
        _views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        let d = x.device();
        let s: Vec<f64> = labels(&noise_labels)
            .iter()
            .map(|c| (4.0 * c).exp())
            .collect();
        let col = |f: &dyn Fn(f64) -> f64| {
            noise::per_sample(&s.iter().map(|&s| f(s)).collect::<Vec<_>>(), &d)
        };
        let xin = x / col(&|s| self.edm.c_in(s));
        Ok((self.x0.clone() - xin * col(&|s| self.edm.c_skip(s))) / col(&|s| self.edm.c_out(s)))
    }
}

#[test]
fn edm_sampler_and_loss_with_an_oracle_network() {
    let d = Device::flex();
    let x0 = binary(3, 8, 3, &d);
    let cond = binary(3, 8, 4, &d);
    let edm = EdmConfig::new();
    let net = EdmOracleNet {
        x0: x0.clone(),
        edm: edm.clone(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let out = edm
        .sample(&net, cond.clone(), &[0, 1, 2], &mut rng)
        .unwrap();
    assert_eq!(out.nfe, 79);
    assert!(max_abs_diff(out.x, x0.clone()) < 1e-3);
    let l = scalar(
        edm.loss(&net, x0.clone(), cond, &[0, 1, 2], &mut rng)
            .unwrap(),
    );
    assert!(l < 1e-6, "oracle loss {l}");
}

/// Returns the constant `c` everywhere.
struct ConstNet(f32);

impl ConditionalNet for ConstNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        _c: Tensor<4>,
        _n: Tensor<1>,
        _v: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        Ok(x.zeros_like() + self.0)
    }
}

#[test]
fn edm_weighting_makes_the_optimal_gaussian_loss_one_at_every_sigma() {
    // Data y ~ N(0, sd^2): the optimal denoiser is D* = sd^2 / (s^2 + sd^2) (y + n) = c_skip x,
    // i.e. F* = 0, and its weighted loss lambda E (D* - y)^2 = lambda s^2 sd^2 / (s^2 + sd^2) = 1.
    // A network off by a constant c has loss lambda c_out^2 c^2 more: 1 + c^2.
    let d = Device::flex();
    let edm = EdmConfig::new();
    let (b, r) = (8, 64);
    let m = (b * r * r) as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for s in [0.002, 0.02, 0.2, 0.5, 2.0, 20.0, 80.0] {
        for (c, var) in [(0.0f32, 2.0), (0.5, 2.0 + 4.0 * 0.25)] {
            let y = noise::normal([b, 1, r, r], &mut rng, &d) * edm.sigma_data;
            let n = noise::normal([b, 1, r, r], &mut rng, &d);
            let cond = y.zeros_like();
            let l = scalar(
                edm.loss_at(&ConstNet(c), y, cond, &[0; 8], &[s; 8], n)
                    .unwrap(),
            );
            let want = 1.0 + f64::from(c * c);
            // The per-element loss is (u - c)^2 with u ~ N(0, 1): variance 2 + 4 c^2.
            let tol = 5.0 * (var / m).sqrt();
            assert!(
                (l - want).abs() < tol,
                "sigma {s}, c {c}: {l} vs {want} +- {tol}"
            );
        }
    }
}

#[test]
fn edm_training_sigmas_are_log_normal() {
    let edm = EdmConfig::new();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let n = 200_000;
    let ln: Vec<f64> = edm
        .sample_training_sigmas(n, &mut rng)
        .iter()
        .map(|s| s.ln())
        .collect();
    let mean = ln.iter().sum::<f64>() / n as f64;
    let var = ln.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    // Standard errors: 1.2 / sqrt(n) = 0.0027 for the mean, 1.2 / sqrt(2 n) = 0.0019 for the std.
    assert!((mean + 1.2).abs() < 0.015, "mean {mean}");
    assert!((var.sqrt() - 1.2).abs() < 0.01, "std {}", var.sqrt());
}

#[test]
fn flow_euler_with_oracle_velocity_returns_the_data() {
    let d = Device::flex();
    let x0 = binary(2, 8, 9, &d);
    for n in [1, 5, 40] {
        let calls = Cell::new(0);
        // The conditional OT field towards x0: v(x_t, t) = (x0 - x_t) / (1 - t), which is
        // x0 - eps on the straight path x_t = (1 - t) eps + t x0.
        let oracle = |x: Tensor<4>, t: f64| -> Result<Tensor<4>, NetError> {
            assert!((0.0..1.0).contains(&t));
            calls.set(calls.get() + 1);
            Ok((x0.clone() - x) / (1.0 - t))
        };
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let eps = noise::normal([2, 1, 8, 8], &mut rng, &d);
        let out = euler_sample(&oracle, eps, n).unwrap();
        assert_eq!((out.nfe, calls.get()), (n, n));
        let err = max_abs_diff(out.x, x0.clone());
        assert!(err < 1e-5, "N = {n}: max error {err}");
    }
}

/// The straight-path velocity from what the net is given: `x_t` and `1000 t`.
struct FlowOracleNet {
    x0: Tensor<4>,
}

impl ConditionalNet for FlowOracleNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        _c: Tensor<4>,
        noise_labels: Tensor<1>,
        _v: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        let t: Vec<f64> = labels(&noise_labels)
            .iter()
            .map(|l| 1.0 - l / TIME_SCALE)
            .collect();
        Ok((self.x0.clone() - x) / noise::per_sample(&t, &self.x0.device()))
    }
}

#[test]
fn flow_sampler_and_loss_with_an_oracle_network() {
    let d = Device::flex();
    let x0 = binary(3, 8, 11, &d);
    let cond = binary(3, 8, 12, &d);
    let net = FlowOracleNet { x0: x0.clone() };
    let flow = FlowConfig::new();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let out = flow
        .sample(&net, cond.clone(), &[0, 1, 2], &mut rng)
        .unwrap();
    assert_eq!(out.nfe, 40);
    assert!(max_abs_diff(out.x, x0.clone()) < 1e-4);
    // The loss of the oracle vanishes (t kept away from 1, where f32 labels lose precision).
    let eps = noise::normal([3, 1, 8, 8], &mut rng, &d);
    let l = scalar(
        flow.loss_at(
            &net,
            x0.clone(),
            cond.clone(),
            &[0, 1, 2],
            &[0.0, 0.3, 0.9],
            eps.clone(),
        )
        .unwrap(),
    );
    assert!(l < 1e-6, "oracle flow loss {l}");
    // The zero field's loss is E ||x0 - eps||^2 = E x0^2 + 1 = 2 for {-1, 1} data.
    let l0 = scalar(
        flow.loss_at(
            &ConstNet(0.0),
            x0.clone(),
            cond,
            &[0, 1, 2],
            &[0.1, 0.5, 0.7],
            eps.clone(),
        )
        .unwrap(),
    );
    let want = vec4(x0 - eps).iter().map(|v| f64::from(v * v)).sum::<f64>() / 192.0;
    assert!((l0 - want).abs() < 1e-5, "{l0} vs {want}");
}

/// A UNet whose output is not zero (random output conv).
fn random_unet(d: &Device) -> hyperdet_gen::unet::UNet {
    let cfg = UNetConfig::new()
        .with_base_channels(8)
        .with_channel_mult(vec![1, 2])
        .with_res_blocks(1)
        .with_attention_levels(vec![1])
        .with_groups(4);
    let mut net = cfg.init(d).unwrap();
    let shape = net.out_conv.weight.dims();
    net.out_conv.weight =
        Param::from_tensor(Tensor::random(shape, Distribution::Normal(0.0, 0.5), d));
    net
}

#[test]
fn consistency_boundary_condition_holds_exactly() {
    let d = Device::flex();
    let net = random_unet(&d);
    let cm = ConsistencyConfig::new();
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let x = noise::normal([3, 1, 16, 16], &mut rng, &d);
    let cond = binary(3, 16, 15, &d);
    let at_min = cm
        .consistency_fn(&net, x.clone(), &[0.002; 3], cond.clone(), &[0, 1, 2])
        .unwrap();
    assert_eq!(max_abs_diff(at_min, x.clone()), 0.0);
    // Away from the boundary the random net does move x (so the check above can fail).
    let at_one = cm
        .consistency_fn(&net, x.clone(), &[1.0; 3], cond, &[0, 1, 2])
        .unwrap();
    assert!(max_abs_diff(at_one, x) > 1e-2);
    // Below sigma_min is refused.
    assert!(
        cm.consistency_fn(
            &net,
            binary(1, 16, 1, &d),
            &[0.001],
            binary(1, 16, 2, &d),
            &[0]
        )
        .is_err()
    );
}

/// `F` such that the consistency function is `x0` (0 where `c_out = 0`, the boundary).
struct ConsistencyOracleNet {
    x0: Tensor<4>,
    cm: ConsistencyConfig,
}

impl ConditionalNet for ConsistencyOracleNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        _c: Tensor<4>,
        noise_labels: Tensor<1>,
        _v: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        let d = x.device();
        let s: Vec<f64> = labels(&noise_labels)
            .iter()
            .map(|c| (4.0 * c).exp())
            .collect();
        let col = |f: &dyn Fn(f64) -> f64| {
            noise::per_sample(&s.iter().map(|&s| f(s)).collect::<Vec<_>>(), &d)
        };
        let out: Vec<f64> = s
            .iter()
            .map(|&s| {
                let c = self.cm.c_out(s);
                if c.abs() < 1e-9 { 0.0 } else { 1.0 / c }
            })
            .collect();
        let xin = x / col(&|s| self.cm.c_in(s));
        Ok((self.x0.clone() - xin * col(&|s| self.cm.c_skip(s))) * noise::per_sample(&out, &d))
    }
}

#[test]
fn consistency_distillation_loss_and_samplers() {
    let d = Device::flex();
    let x0 = binary(4, 8, 16, &d);
    let cond = binary(4, 8, 17, &d);
    let views = [0, 1, 2, 0];
    let edm = EdmConfig::new();
    let cm = ConsistencyConfig::new();
    let teacher = EdmOracleNet {
        x0: x0.clone(),
        edm: edm.clone(),
    };
    let student = ConsistencyOracleNet {
        x0: x0.clone(),
        cm: cm.clone(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    // A perfect teacher and a perfect consistency function: nothing to learn. The Heun step of
    // the oracle teacher lands on x0 + t_{n+1} z, where the oracle student is x0 again
    // (up to f32 rounding of the c_skip x cancellation at t_n <= 80).
    let l = scalar(
        cm.distillation_loss(
            &edm,
            &teacher,
            &student,
            &student,
            x0.clone(),
            cond.clone(),
            &views,
            &mut rng,
        )
        .unwrap(),
    );
    assert!(l < 1e-4, "oracle distillation loss {l}");
    // A zero student (f = c_skip x) is not consistent: the loss is well above zero.
    let l = scalar(
        cm.distillation_loss(
            &edm,
            &teacher,
            &ConstNet(0.0),
            &ConstNet(0.0),
            x0.clone(),
            cond.clone(),
            &views,
            &mut rng,
        )
        .unwrap(),
    );
    // (measured 6.8e-4 with this seed: the Karras sigmas are mostly large, where c_skip is tiny
    // and so is a zero student's inconsistency; still above the oracle's bound.)
    assert!(l > 1e-4, "zero-student loss {l}");
    // Samplers: the oracle student gives x0 in one step and in three.
    let one = cm
        .sample_one_step(&student, cond.clone(), &views, &mut rng)
        .unwrap();
    assert_eq!(one.nfe, 1);
    assert!(max_abs_diff(one.x, x0.clone()) < 1e-3);
    let three = cm
        .sample_multistep(&student, cond.clone(), &views, &[10.0, 1.0], &mut rng)
        .unwrap();
    assert_eq!(three.nfe, 3);
    assert!(max_abs_diff(three.x, x0.clone()) < 1e-3);
    assert!(
        cm.sample_multistep(&student, cond, &views, &[1.0, 10.0], &mut rng)
            .is_err()
    );
}

#[test]
fn distillation_gradients_reach_only_the_student() {
    let ad = Device::flex().autodiff();
    let student = random_unet(&ad);
    let teacher = random_unet(&Device::flex());
    let target = random_unet(&Device::flex());
    let edm = EdmConfig::new();
    let cm = ConsistencyConfig::new().with_steps(5);
    let x0 = binary(2, 16, 19, &ad);
    let cond = binary(2, 16, 20, &ad);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let loss = cm
        .distillation_loss(
            &edm,
            &teacher,
            &student,
            &target,
            x0,
            cond,
            &[0, 2],
            &mut rng,
        )
        .unwrap();
    let grads = loss.backward();
    let g = student
        .out_conv
        .weight
        .grad(&grads)
        .expect("student gradient");
    assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
}
