//! Exponential moving average of a module's float tensors, `theta_ema <- mu theta_ema +
//! (1 - mu) theta`, applied tensor by tensor in module visiting order (parameters and
//! batch-norm running statistics alike, as timm's `ModelEmaV2` averages the whole state).
//! The generator (EDM's EMA weights) and the distillation loop (the EMA target) use it.
//!
//! The EMA copy is a module of the same architecture; make it by cloning a module whose
//! parameters are materialised ([`super::seed::seeded_init`] does that): burn 0.22 shares the
//! state of unmaterialised parameters between clones (DESIGN.md). The average is computed
//! without autodiff and the copy keeps each tensor's device, autodiff association and
//! `require_grad` flag.

use anyhow::{Result, bail};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;

struct Gather {
    tensors: Vec<(Vec<usize>, Tensor<1>)>,
}

impl ModuleVisitor for Gather {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().inner();
        let shape = t.dims().to_vec();
        let n: usize = shape.iter().product();
        self.tensors.push((shape, t.reshape([n])));
    }
}

struct Blend {
    source: Vec<(Vec<usize>, Tensor<1>)>,
    mu: f64,
    index: usize,
    error: Option<String>,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let i = self.index;
        self.index += 1;
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims();
        let Some((s, theta)) = self.source.get(i) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        if s.as_slice() != shape.as_slice() {
            if self.error.is_none() {
                self.error = Some(format!(
                    "tensor {i}: the EMA copy has shape {shape:?}, the model {s:?}"
                ));
            }
            return Param::from_mapped_value(id, tensor, mapper);
        }
        let autodiff = tensor.is_autodiff();
        let require_grad = tensor.is_require_grad();
        let e = tensor.inner();
        let mut t = match host_blend(&e, theta, self.mu) {
            Some(t) => t.reshape(shape),
            None => {
                let theta: Tensor<D> = theta.clone().to_device(&e.device()).reshape(shape);
                e.mul_scalar(self.mu) + theta.mul_scalar(1.0 - self.mu)
            }
        };
        if autodiff {
            t = t.autodiff();
        }
        if require_grad {
            t = t.require_grad();
        }
        Param::from_mapped_value(id, t, mapper)
    }
}

/// `e mu + theta (1 - mu)` on host buffers where both live on the CPU backend as `f32`: the
/// same `f32` operations as the tensor path (the scalars rounded to `f32` as burn's CPU backend
/// rounds them), so the same bits, without three tensor operations per parameter. `None`
/// elsewhere.
fn host_blend<const D: usize>(e: &Tensor<D>, theta: &Tensor<1>, mu: f64) -> Option<Tensor<1>> {
    use burn::backend::Flex;
    use burn::tensor::DType;
    use hyperdet_kernels::autodiff::host_f32;
    if e.dtype() != DType::F32 || theta.dtype() != DType::F32 {
        return None;
    }
    let ep = e.clone().try_into_primitive::<Flex>().ok()?;
    let tp = theta.clone().try_into_primitive::<Flex>().ok()?;
    let (ev, tv) = (host_f32(&ep), host_f32(&tp));
    if ev.len() != tv.len() {
        return None;
    }
    let (a, b) = (mu as f32, (1.0 - mu) as f32);
    let out: Vec<f32> = ev
        .iter()
        .zip(tv.iter())
        .map(|(&x, &y)| x * a + y * b)
        .collect();
    let n = out.len();
    Some(Tensor::from_data(
        burn::tensor::TensorData::new(out, [n]),
        &e.device(),
    ))
}

/// One EMA step: `ema <- mu ema + (1 - mu) model`, tensor by tensor. `mu` in `[0, 1]`;
/// an error (and `ema` unchanged in meaning) when the two architectures differ.
pub fn update<M: Module>(ema: M, model: &M, mu: f64) -> Result<M> {
    if !(0.0..=1.0).contains(&mu) {
        bail!("EMA decay mu must be in [0, 1], got {mu}");
    }
    // `valid()` folds burn's pending per-thread batch-norm running-stat updates into the
    // values (a plain visit reads them one step stale).
    let mut g = Gather {
        tensors: Vec::new(),
    };
    model.valid().visit(&mut g);
    let n = g.tensors.len();
    let mut b = Blend {
        source: g.tensors,
        mu,
        index: 0,
        error: None,
    };
    let ema = ema.map(&mut b);
    if let Some(e) = b.error {
        bail!("EMA copy does not fit the model: {e}");
    }
    if b.index != n {
        bail!(
            "EMA copy does not fit the model: it has {} tensors, the model {n}",
            b.index
        );
    }
    Ok(ema)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::checkpoint::module_tensors;
    use crate::run::seed::seeded_init;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    fn linear(seed: u64, d_in: usize, d_out: usize, device: &Device) -> Linear {
        seeded_init(device, seed, || {
            Ok::<_, ()>(LinearConfig::new(d_in, d_out).init(device))
        })
        .unwrap()
    }

    fn values(m: &Linear) -> Vec<Vec<f64>> {
        module_tensors(m)
            .into_iter()
            .map(|f| f.data.into_iter().map(f64::from).collect())
            .collect()
    }

    /// With a fixed model, k steps give `mu^k e0 + (1 - mu^k) theta`; with models theta_1,
    /// theta_2 in turn, `mu^2 e0 + mu (1 - mu) theta_1 + (1 - mu) theta_2`.
    #[test]
    fn matches_the_closed_form() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let e0 = linear(1, 4, 3, &device);
            let th1 = linear(2, 4, 3, &device);
            let th2 = linear(3, 4, 3, &device);
            let (v0, v1, v2) = (values(&e0), values(&th1), values(&th2));
            assert_ne!(v0, v1);
            let mu = 0.9f64;
            let mut ema = e0.clone();
            for _ in 0..3 {
                ema = update(ema, &th1, mu).unwrap();
            }
            let k = mu.powi(3);
            for ((e, a), b) in values(&ema).iter().zip(&v0).zip(&v1) {
                for ((x, a), b) in e.iter().zip(a).zip(b) {
                    let want = k * a + (1.0 - k) * b;
                    assert!((x - want).abs() < 1e-5, "{x} vs {want}");
                }
            }
            let ema = update(update(e0.clone(), &th1, mu).unwrap(), &th2, mu).unwrap();
            for (((e, a), b), c) in values(&ema).iter().zip(&v0).zip(&v1).zip(&v2) {
                for (((x, a), b), c) in e.iter().zip(a).zip(b).zip(c) {
                    let want = mu * mu * a + mu * (1.0 - mu) * b + (1.0 - mu) * c;
                    assert!((x - want).abs() < 1e-5, "{x} vs {want}");
                }
            }
            // The EMA step leaves the copy it was given untouched (no shared state).
            assert_eq!(values(&e0), v0);
            // mu = 1 keeps the copy, mu = 0 takes the model.
            assert_eq!(values(&update(e0.clone(), &th1, 1.0).unwrap()), v0);
            assert_eq!(values(&update(e0.clone(), &th1, 0.0).unwrap()), v1);
        }
    }

    #[test]
    fn other_architectures_and_bad_decay_are_errors() {
        let d = Device::flex();
        let a = linear(1, 4, 3, &d);
        let b = linear(1, 3, 4, &d);
        let e = update(a.clone(), &b, 0.9).unwrap_err().to_string();
        assert!(e.contains("does not fit"), "{e}");
        assert!(update(a.clone(), &a, 1.5).is_err());
        assert!(update(a.clone(), &a, f64::NAN).is_err());
    }
}
