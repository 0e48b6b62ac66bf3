//! The wgpu backend against the CPU one (Flex): a sparse block (a strided regular sparse conv,
//! a sparse batch norm, ReLU, a submanifold conv with bias) and a small conditional UNet
//! (hyperdet-gen's ADM ResBlocks with scale-shift norm, self-attention, down- and upsampling),
//! forward and backward, from the same weights and inputs on both devices.
//!
//! Tolerance: every tensor compared as `max |wgpu - cpu| / max(|cpu|, 1e-6)` over the tensor
//! (outputs, and the gradients of `sum(out * R)` for a fixed random `R` with respect to the input
//! features and every parameter); the bounds are in [`FORWARD_TOL`] and [`GRAD_TOL`]. On the CPU
//! the sparse convs take the host rule-book operation ([`Formulation::RuleBook`]); on wgpu the
//! same formulation runs as tensor ops on the device ([`hyperdet_det::sparse::conv::on_host`]
//! is false there), as do the other formulations, which are checked too.
//!
//! Compiled with the `wgpu` feature only; it needs a wgpu adapter (CI: Mesa's llvmpipe,
//! `apt-get install mesa-vulkan-drivers libvulkan1`):
//! `cargo test --release --workspace --features hyperdet-train/wgpu --test wgpu_parity`.
#![cfg(feature = "wgpu")]

use std::sync::Arc;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Distribution, Gradients, Tensor, TensorData};
use hyperdet_det::sparse::conv::on_host;
use hyperdet_det::sparse::{
    Formulation, Sites, SparseBatchNormConfig, SparseConvConfig, SparseTensor,
};
use hyperdet_gen::unet::{ConditionalNet, UNetConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Bound on the relative difference of an output.
const FORWARD_TOL: f32 = 1e-4;
/// Bound on the relative difference of a gradient.
const GRAD_TOL: f32 = 1e-3;

/// The default wgpu adapter (the runtime is initialised once per process).
fn wgpu() -> Device {
    static DEVICE: std::sync::OnceLock<Device> = std::sync::OnceLock::new();
    DEVICE
        .get_or_init(|| {
            let d = Device::wgpu_options()
                .init()
                .expect("a wgpu adapter (apt-get install mesa-vulkan-drivers libvulkan1)");
            eprintln!("wgpu adapter: {:?}", d.identity().map(|i| i.name));
            d
        })
        .clone()
}

fn rnd(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

/// `max |a - b| / max |b|`.
fn rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(1e-6);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
        / scale
}

#[track_caller]
fn agree(what: &str, gpu: &[f32], cpu: &[f32], tol: f32) -> f32 {
    assert!(gpu.iter().all(|x| x.is_finite()), "{what}: non-finite");
    assert!(cpu.iter().any(|x| *x != 0.0), "{what}: all zero on the CPU");
    let r = rel(gpu, cpu);
    eprintln!("{what}: relative difference {r:.2e} ({} values)", cpu.len());
    assert!(r < tol, "{what}: relative difference {r} >= {tol}");
    r
}

/// Random distinct 3D sites over two batch entries.
fn sites(rng: &mut ChaCha8Rng) -> Arc<Sites<3>> {
    let shape = [6usize, 10, 10];
    let mut batch = Vec::new();
    let mut coords = Vec::new();
    for b in 0..2u32 {
        for z in 0..shape[0] as i32 {
            for y in 0..shape[1] as i32 {
                for x in 0..shape[2] as i32 {
                    if rng.random_bool(0.15) {
                        batch.push(b);
                        coords.push([z, y, x]);
                    }
                }
            }
        }
    }
    Arc::new(Sites::new(batch, coords, shape, 2).unwrap())
}

struct SparseCase {
    sites: Arc<Sites<3>>,
    x: Vec<f32>,
    w1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    r: Vec<f32>,
}

const CIN: usize = 4;
const C1: usize = 8;
const C2: usize = 6;

/// The block on `device` (autodiff or not) with formulation `f`: output features and, on an
/// autodiff device, the gradients of `sum(out * R)` for x, w1, w2, b2.
fn sparse_block(case: &SparseCase, device: &Device, f: Formulation) -> Vec<Vec<f32>> {
    let n = case.sites.len();
    let mut x = Tensor::<2>::from_data(TensorData::new(case.x.clone(), [n, CIN]), device);
    let w = |v: &Vec<f32>, shape: [usize; 3]| {
        let t = Tensor::<3>::from_data(TensorData::new(v.clone(), shape), device);
        if device.is_autodiff() {
            t.require_grad()
        } else {
            t
        }
    };
    let w1 = w(&case.w1, [27, CIN, C1]);
    let w2 = w(&case.w2, [27, C1, C2]);
    let mut b2 = Tensor::<1>::from_data(TensorData::new(case.b2.clone(), [C2]), device);
    if device.is_autodiff() {
        x = x.require_grad();
        b2 = b2.require_grad();
    }
    let down = SparseConvConfig::regular(CIN, C1, 3, 2, 1)
        .with_formulation(f)
        .init_with::<3>(w1.clone(), None)
        .unwrap();
    let sub = SparseConvConfig::submanifold(C1, C2, 3)
        .with_bias(true)
        .with_indice_key(Some("subm".into()))
        .with_formulation(f)
        .init_with::<3>(w2.clone(), Some(b2.clone()))
        .unwrap();
    let bn = SparseBatchNormConfig::new(C1).init(device).unwrap();
    let input = SparseTensor::new(x.clone(), Arc::clone(&case.sites)).unwrap();
    assert_eq!(on_host(input.features()), *device == Device::flex());
    let h = down.forward(&input).unwrap();
    let h = bn.forward(h).unwrap().relu();
    let out = sub.forward(&h).unwrap().into_features();
    let mut got = vec![host(out.clone())];
    if device.is_autodiff() {
        let [m, c] = out.dims();
        assert!(case.r.len() >= m * c);
        let r = Tensor::<2>::from_data(TensorData::new(case.r[..m * c].to_vec(), [m, c]), device);
        let grads = (out * r).sum().backward();
        got.push(host(x.grad(&grads).unwrap()));
        got.push(host(w1.grad(&grads).unwrap()));
        got.push(host(w2.grad(&grads).unwrap()));
        got.push(host(b2.grad(&grads).unwrap()));
    }
    got
}

#[test]
fn sparse_block_forward_and_backward_agree_with_the_cpu() {
    let gpu = wgpu();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let sites = sites(&mut rng);
    let n = sites.len();
    let case = SparseCase {
        x: rnd(n * CIN, &mut rng),
        w1: rnd(27 * CIN * C1, &mut rng)
            .iter()
            .map(|v| v * 0.3)
            .collect(),
        w2: rnd(27 * C1 * C2, &mut rng)
            .iter()
            .map(|v| v * 0.3)
            .collect(),
        b2: rnd(C2, &mut rng),
        r: rnd(n * 8 * C2, &mut rng),
        sites,
    };
    let names = [
        "output",
        "d x",
        "d w1 (regular)",
        "d w2 (submanifold)",
        "d b2",
    ];
    // The CPU reference: the training path (host rule-book operation on Flex autodiff).
    let cpu = sparse_block(&case, &Device::flex().autodiff(), Formulation::RuleBook);
    // Inference path (no autodiff: the batch norm uses its running statistics) against the
    // CPU's host forward, then every formulation's training path.
    let cpu_plain = sparse_block(&case, &Device::flex(), Formulation::RuleBook);
    let plain = sparse_block(&case, &gpu, Formulation::RuleBook);
    agree(
        "sparse inference output",
        &plain[0],
        &cpu_plain[0],
        FORWARD_TOL,
    );
    for f in [
        Formulation::RuleBook,
        Formulation::RuleBookOps,
        Formulation::NeighbourTable,
        Formulation::RuleBookBatched,
    ] {
        let got = sparse_block(&case, &gpu.clone().autodiff(), f);
        assert_eq!(got.len(), 5);
        for (i, name) in names.iter().enumerate() {
            let tol = if i == 0 { FORWARD_TOL } else { GRAD_TOL };
            agree(&format!("sparse {f:?} {name}"), &got[i], &cpu[i], tol);
        }
    }
}

/// Every float parameter moved onto `device` (gradients on when it is an autodiff device).
struct CopyTo<'a>(&'a Device);

impl ModuleMapper for CopyTo<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, t, mapper) = param.consume();
        let mut n = Tensor::<D>::from_data(t.into_data(), self.0);
        if self.0.is_autodiff() {
            n = n.require_grad();
        }
        Param::from_mapped_value(id, n, mapper)
    }
}

/// Every float parameter redrawn from N(0, 0.2^2): the zero-initialised convs of the ResBlocks
/// would otherwise hide most of the network from the output.
struct Randomise<'a>(&'a Device);

impl ModuleMapper for Randomise<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, t, mapper) = param.consume();
        let r = Tensor::random(t.dims(), Distribution::Normal(0.0, 0.2), self.0);
        Param::from_mapped_value(id, r, mapper)
    }
}

struct Grads<'a>(&'a Gradients, Vec<Vec<f32>>);

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let g = param
            .val()
            .grad(self.0)
            .expect("every parameter has a gradient");
        self.1.push(host(g));
    }
}

#[test]
fn unet_forward_and_backward_agree_with_the_cpu() {
    let gpu = wgpu();
    let cfg = UNetConfig::new()
        .with_base_channels(8)
        .with_channel_mult(vec![1, 2])
        .with_res_blocks(1)
        .with_attention_levels(vec![1])
        .with_groups(4);
    let flex = Device::flex();
    flex.seed(5);
    let net = cfg.init(&flex).unwrap().map(&mut Randomise(&flex));
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (b, res) = (2, 16);
    let x = rnd(b * res * res, &mut rng);
    let c: Vec<f32> = rnd(b * res * res, &mut rng)
        .iter()
        .map(|v| v.signum())
        .collect();
    let noise = rnd(b, &mut rng);
    let r = rnd(b * res * res, &mut rng);
    let run = |device: &Device| {
        let net = net.clone().map(&mut CopyTo(device));
        let t4 = |v: &Vec<f32>| {
            Tensor::<4>::from_data(TensorData::new(v.clone(), [b, 1, res, res]), device)
        };
        let xt = t4(&x).require_grad();
        let out = net
            .forward_net(
                xt.clone(),
                t4(&c),
                Tensor::<1>::from_data(TensorData::new(noise.clone(), [b]), device),
                &[0, 1],
            )
            .unwrap();
        let grads = (out.clone() * t4(&r)).sum().backward();
        let mut g = Grads(&grads, vec![host(out), host(xt.grad(&grads).unwrap())]);
        net.visit(&mut g);
        g.1
    };
    let cpu = run(&flex.clone().autodiff());
    let got = run(&gpu.autodiff());
    assert_eq!(cpu.len(), got.len());
    assert!(cpu.len() > 20, "{} tensors", cpu.len());
    agree("unet output", &got[0], &cpu[0], FORWARD_TOL);
    agree("unet d x", &got[1], &cpu[1], GRAD_TOL);
    let mut worst = 0.0f32;
    for (i, (g, c)) in got.iter().zip(&cpu).enumerate().skip(2) {
        worst = worst.max(agree(&format!("unet d param {}", i - 2), g, c, GRAD_TOL));
    }
    eprintln!("unet: worst parameter gradient difference {worst:.2e}");
}
