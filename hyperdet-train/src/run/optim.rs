//! OpenPCDet's `adam_onecycle`, written out: Adam with decoupled ("true") weight decay, a
//! one-cycle schedule of the learning rate and of Adam's beta1, and global gradient-norm
//! clipping (PyTorch `clip_grad_norm_`; burn's built-in clip is per tensor).
//!
//! Schedule (fastai `OneCycle` as OpenPCDet ships it), `t` = step / total steps:
//! - warm-up `t < pct_start`: lr cosine from `lr / div_factor` to `lr`, beta1 from `moms[0]` to
//!   `moms[1]`;
//! - then lr cosine from `lr` to `lr / div_factor / 1e4`, beta1 from `moms[1]` back to `moms[0]`.
//!
//! Update per parameter `p` with gradient `g` (after clipping), step count `k`:
//! `p <- p (1 - lr wd)`, `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - lr (m / (1 - b1^k)) / (sqrt(v / (1 - b2^k)) + eps)`.
//!
//! The state is kept per float tensor in module visiting order (running statistics included,
//! they simply have no gradient), so a checkpoint stores it as plain vectors.
//!
//! Generic over any burn `Module`: the detector loop and the generator loops use it alike,
//! each with its own [`AdamOneCycle`] (the detector's comes from its `[train]` section).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// The optimiser's hyper-parameters (OpenPCDet `OPTIMIZATION` names in brackets).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamOneCycle {
    /// Peak learning rate (`LR`).
    pub lr: f64,
    /// Decoupled weight decay (`WEIGHT_DECAY`).
    pub weight_decay: f64,
    /// Start and end learning rate divisor (`DIV_FACTOR`).
    pub div_factor: f64,
    /// Fraction of the run spent warming up (`PCT_START`).
    pub pct_start: f64,
    /// Adam beta1 range (`MOMS`): `[at the ends, at the peak]`.
    pub moms: [f64; 2],
    /// Adam beta2.
    pub beta2: f64,
    /// Global gradient-norm limit (`GRAD_NORM_CLIP`).
    pub grad_clip: f64,
}

/// `end + (start - end) / 2 (cos(pi t) + 1)`.
fn annealing_cos(start: f64, end: f64, t: f64) -> f64 {
    end + (start - end) / 2.0 * ((std::f64::consts::PI * t).cos() + 1.0)
}

/// Learning rate and beta1 at `step` of `total`.
pub fn one_cycle(cfg: &AdamOneCycle, step: usize, total: usize) -> (f64, f64) {
    let total = total.max(1) as f64;
    let t = step as f64 / total;
    let warm = cfg.pct_start;
    let low = cfg.lr / cfg.div_factor;
    if t < warm {
        let u = t / warm;
        (
            annealing_cos(low, cfg.lr, u),
            annealing_cos(cfg.moms[0], cfg.moms[1], u),
        )
    } else {
        let u = ((t - warm) / (1.0 - warm)).min(1.0);
        (
            annealing_cos(cfg.lr, low / 1e4, u),
            annealing_cos(cfg.moms[1], cfg.moms[0], u),
        )
    }
}

/// Adam moments of one tensor, flattened.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

/// The optimiser's state.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AdamState {
    /// Steps taken.
    pub step: usize,
    /// Per float tensor in visiting order (`None`: no gradient seen yet).
    pub moments: Vec<Option<Moments>>,
}

struct GradNorm<'a> {
    grads: &'a GradientsParams,
    sum_sq: f64,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g.powf_scalar(2.0).sum().into_data().convert::<f64>();
            if let Ok(v) = s.try_to_vec::<f64>() {
                self.sum_sq += v[0];
            }
        }
    }
}

/// The global L2 norm of all gradients.
pub fn grad_norm<M: Module>(model: &M, grads: &GradientsParams) -> f64 {
    let mut v = GradNorm { grads, sum_sq: 0.0 };
    model.visit(&mut v);
    v.sum_sq.sqrt()
}

struct Step<'a> {
    grads: &'a mut GradientsParams,
    state: &'a mut AdamState,
    index: usize,
    lr: f64,
    beta1: f64,
    beta2: f64,
    wd: f64,
    clip: f64,
    /// Take the host-buffer path where it applies (off only in the test that holds it
    /// against the tensor path).
    host: bool,
}

const EPS: f64 = 1e-8;

impl ModuleMapper for Step<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let i = self.index;
        self.index += 1;
        if self.state.moments.len() <= i {
            self.state.moments.resize(i + 1, None);
        }
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let shape = tensor.dims();
        let n: usize = shape.iter().product();
        let require_grad = tensor.is_require_grad();
        let p = tensor.inner().reshape([n]);
        let device = p.device();
        if let Some(p) = self
            .host
            .then(|| self.host(i, &p, &grad.clone().reshape([n])))
            .flatten()
        {
            let mut t = Tensor::from_inner(p.reshape(shape));
            if require_grad {
                t = t.require_grad();
            }
            return Param::from_mapped_value(id, t, mapper);
        }
        let g = grad.reshape([n]).mul_scalar(self.clip);
        let (m, v) = match self.state.moments[i].take() {
            Some(mo) if mo.m.len() == n => (
                Tensor::<1>::from_data(burn::tensor::TensorData::new(mo.m, [n]), &device),
                Tensor::<1>::from_data(burn::tensor::TensorData::new(mo.v, [n]), &device),
            ),
            _ => (Tensor::zeros([n], &device), Tensor::zeros([n], &device)),
        };
        let m = m.mul_scalar(self.beta1) + g.clone().mul_scalar(1.0 - self.beta1);
        let v = v.mul_scalar(self.beta2) + g.powf_scalar(2.0).mul_scalar(1.0 - self.beta2);
        let k = self.state.step as i32;
        let bc1 = 1.0 - self.beta1.powi(k);
        let bc2 = 1.0 - self.beta2.powi(k);
        let denom = v.clone().div_scalar(bc2).sqrt().add_scalar(EPS);
        let update = m.clone().div_scalar(bc1) / denom;
        let p = p.mul_scalar(1.0 - self.lr * self.wd) - update.mul_scalar(self.lr);
        self.state.moments[i] = Some(Moments {
            m: m.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap_or_default(),
            v: v.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .unwrap_or_default(),
        });
        let mut t = Tensor::from_inner(p.reshape(shape));
        if require_grad {
            t = t.require_grad();
        }
        Param::from_mapped_value(id, t, mapper)
    }
}

impl Step<'_> {
    /// The update of tensor `i` on host buffers where parameter and gradient live on the CPU
    /// backend as `f32`: the moments stay the host vectors of [`AdamState`] (no tensors made
    /// of them and read back), and each value goes through the same `f32` operations in the
    /// same order as the tensor path below (scalars rounded to `f32` as burn's CPU backend
    /// rounds them; no fused multiply-add), so both give the same bits. `None` elsewhere.
    fn host(&mut self, i: usize, p: &Tensor<1>, g: &Tensor<1>) -> Option<Tensor<1>> {
        use burn::backend::Flex;
        use burn::tensor::DType;
        use hyperdet_kernels::autodiff::host_f32;
        if p.dtype() != DType::F32 || g.dtype() != DType::F32 {
            return None;
        }
        let pp = p.clone().try_into_primitive::<Flex>().ok()?;
        let gp = g.clone().try_into_primitive::<Flex>().ok()?;
        let (pv, gv) = (host_f32(&pp), host_f32(&gp));
        let n = pv.len();
        let mut mo = match self.state.moments[i].take() {
            Some(mo) if mo.m.len() == n && mo.v.len() == n => mo,
            _ => Moments {
                m: vec![0.0; n],
                v: vec![0.0; n],
            },
        };
        let k = self.state.step as i32;
        let f = |x: f64| x as f32;
        let (clip, b1, nb1) = (f(self.clip), f(self.beta1), f(1.0 - self.beta1));
        let (b2, nb2) = (f(self.beta2), f(1.0 - self.beta2));
        let (bc1, bc2) = (f(1.0 - self.beta1.powi(k)), f(1.0 - self.beta2.powi(k)));
        let (decay, lr, eps) = (f(1.0 - self.lr * self.wd), f(self.lr), f(EPS));
        let mut out = Vec::with_capacity(n);
        for (((&p, &g), m), v) in pv.iter().zip(gv.iter()).zip(&mut mo.m).zip(&mut mo.v) {
            let g = g * clip;
            *m = *m * b1 + g * nb1;
            *v = *v * b2 + (g * g) * nb2;
            let denom = (*v / bc2).sqrt() + eps;
            let update = (*m / bc1) / denom;
            out.push(p * decay - update * lr);
        }
        self.state.moments[i] = Some(mo);
        Some(Tensor::from_data(
            burn::tensor::TensorData::new(out, [n]),
            &p.device(),
        ))
    }
}

/// One optimiser step; returns `(lr, beta1, gradient norm before clipping)`.
pub fn step<M: Module>(
    model: M,
    grads: GradientsParams,
    state: &mut AdamState,
    cfg: &AdamOneCycle,
    total_steps: usize,
) -> (M, f64, f64, f64) {
    step_on(model, grads, state, cfg, total_steps, true)
}

/// [`step`], with the host-buffer path on or off.
fn step_on<M: Module>(
    model: M,
    mut grads: GradientsParams,
    state: &mut AdamState,
    cfg: &AdamOneCycle,
    total_steps: usize,
    host: bool,
) -> (M, f64, f64, f64) {
    let (lr, beta1) = one_cycle(cfg, state.step, total_steps);
    let norm = grad_norm(&model, &grads);
    let clip = if norm.is_finite() && norm > cfg.grad_clip {
        cfg.grad_clip / (norm + 1e-6)
    } else {
        1.0
    };
    state.step += 1;
    let mut s = Step {
        grads: &mut grads,
        state,
        index: 0,
        lr,
        beta1,
        beta2: cfg.beta2,
        wd: cfg.weight_decay,
        clip,
        host,
    };
    let model = model.map(&mut s);
    (model, lr, beta1, norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> AdamOneCycle {
        AdamOneCycle {
            lr: 1e-3,
            weight_decay: 0.01,
            div_factor: 10.0,
            pct_start: 0.4,
            moms: [0.95, 0.85],
            beta2: 0.99,
            grad_clip: 10.0,
        }
    }

    #[test]
    fn one_cycle_closed_form() {
        let c = cfg();
        let (lr0, b0) = one_cycle(&c, 0, 100);
        assert!((lr0 - 1e-4).abs() < 1e-12 && (b0 - 0.95).abs() < 1e-12);
        let (lr, b) = one_cycle(&c, 40, 100);
        assert!((lr - 1e-3).abs() < 1e-12 && (b - 0.85).abs() < 1e-12);
        // half-way through warm-up: the cosine's midpoint
        let (lr, b) = one_cycle(&c, 20, 100);
        assert!((lr - 5.5e-4).abs() < 1e-12 && (b - 0.90).abs() < 1e-12);
        let (lr, b) = one_cycle(&c, 100, 100);
        assert!((lr - 1e-8).abs() < 1e-15 && (b - 0.95).abs() < 1e-12);
    }

    use crate::run::checkpoint::module_tensors;
    use crate::run::seed::seeded_init;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, TensorData};

    fn values(m: &Linear) -> Vec<Vec<f32>> {
        module_tensors(m).into_iter().map(|f| f.data).collect()
    }

    /// Five steps of a linear layer on a fixed batch, loss `sum((W x + b)^2)`, with the
    /// host-buffer path on or off; returns the parameters after each step.
    fn run(host: bool, c: &AdamOneCycle) -> Vec<Vec<Vec<f32>>> {
        let device = Device::flex().autodiff();
        let mut m: Linear = seeded_init(&device, 7, || {
            Ok::<_, ()>(LinearConfig::new(5, 3).init(&device))
        })
        .unwrap();
        let x: Vec<f32> = (0..20)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let x = Tensor::<2>::from_data(TensorData::new(x, [4, 5]), &device);
        let mut state = AdamState::default();
        let mut out = Vec::new();
        for _ in 0..5 {
            let y = m.forward(x.clone());
            let loss = (y.clone() * y).sum();
            let grads = GradientsParams::from_grads(loss.backward(), &m);
            m = step_on(m, grads, &mut state, c, 10, host).0;
            out.push(values(&m));
        }
        out
    }

    /// The host path gives the tensor path's bits, step for step (both clipped and not).
    #[test]
    fn host_path_matches_the_tensor_path_bit_for_bit() {
        for clip in [10.0, 0.05] {
            let c = AdamOneCycle {
                grad_clip: clip,
                ..cfg()
            };
            let (a, b) = (run(true, &c), run(false, &c));
            assert_eq!(a, b, "clip {clip}");
            // the steps moved the parameters
            assert_ne!(a[0], a[4]);
        }
    }

    /// The first step against the update written out in f64: with m = v = 0 and k = 1 the
    /// bias-corrected ratio is g / (|g| + eps), so each parameter moves by about lr sign(g)
    /// after the decay.
    #[test]
    fn first_step_is_the_written_out_update() {
        let c = cfg();
        let device = Device::flex().autodiff();
        let m: Linear = seeded_init(&device, 7, || {
            Ok::<_, ()>(LinearConfig::new(5, 3).init(&device))
        })
        .unwrap();
        let before = values(&m);
        let x: Vec<f32> = (0..20)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let x = Tensor::<2>::from_data(TensorData::new(x, [4, 5]), &device);
        let y = m.forward(x);
        let grads = GradientsParams::from_grads((y.clone() * y).sum().backward(), &m);
        let gw: Vec<f32> = grads
            .get::<2>(m.weight.id)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let norm = grad_norm(&m, &grads);
        let clip = if norm > c.grad_clip {
            c.grad_clip / (norm + 1e-6)
        } else {
            1.0
        };
        let mut state = AdamState::default();
        let after = values(&step(m, grads, &mut state, &c, 10).0);
        let (lr, b1) = one_cycle(&c, 0, 10);
        // module_tensors lists the weight first (burn stores it [d_in, d_out], as is the gradient)
        for (i, (&p, &g)) in before[0].iter().zip(&gw).enumerate() {
            let g = g as f64 * clip;
            let m1 = (1.0 - b1) * g;
            let v1 = (1.0 - c.beta2) * g * g;
            let upd = (m1 / (1.0 - b1)) / ((v1 / (1.0 - c.beta2)).sqrt() + EPS);
            let want = p as f64 * (1.0 - lr * c.weight_decay) - lr * upd;
            let got = after[0][i] as f64;
            assert!((got - want).abs() < 1e-6, "weight {i}: {got} vs {want}");
        }
    }
}
