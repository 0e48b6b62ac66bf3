//! End to end: a 16 px UNet learns, with EDM and with flow matching, to generate a handful of
//! fixed {-1, 1} occupancy patterns from a shifted and sparsified copy of each (the shape of the
//! paper's task: a sparse radar view conditions a denser target view). After a few hundred Adam
//! steps the samples must match the targets (IoU of the occupied pixels > 0.8); the untrained
//! net's samples must not (so the assertion can fail).

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_gen::edm::EdmConfig;
use hyperdet_gen::flow::FlowConfig;
use hyperdet_gen::unet::{UNet, UNetConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const R: usize = 16;

/// Four targets: a box, a bar, an L and two blobs, as occupancy in {0, 1}.
fn patterns() -> Vec<Vec<bool>> {
    let mut out = Vec::new();
    let grid = |f: &dyn Fn(usize, usize) -> bool| {
        (0..R * R).map(|i| f(i / R, i % R)).collect::<Vec<bool>>()
    };
    out.push(grid(&|r, c| (3..8).contains(&r) && (4..10).contains(&c)));
    out.push(grid(&|r, c| (10..13).contains(&r) && (2..14).contains(&c)));
    out.push(grid(&|r, c| {
        ((2..13).contains(&r) && (3..6).contains(&c))
            || ((10..13).contains(&r) && (3..12).contains(&c))
    }));
    out.push(grid(&|r, c| {
        let d1 = (r as i32 - 4).pow(2) + (c as i32 - 11).pow(2);
        let d2 = (r as i32 - 11).pow(2) + (c as i32 - 5).pow(2);
        d1 <= 6 || d2 <= 8
    }));
    out
}

/// The condition: the target shifted one pixel right and down, keeping every other occupied
/// pixel (a sparse, displaced observation).
fn condition(p: &[bool]) -> Vec<bool> {
    let mut out = vec![false; R * R];
    let mut k = 0;
    for r in 0..R - 1 {
        for c in 0..R - 1 {
            if p[r * R + c] {
                if k % 2 == 0 {
                    out[(r + 1) * R + c + 1] = true;
                }
                k += 1;
            }
        }
    }
    out
}

fn to_tensor(ps: &[Vec<bool>], d: &Device) -> Tensor<4> {
    let v: Vec<f32> = ps
        .iter()
        .flatten()
        .map(|&o| if o { 1.0 } else { -1.0 })
        .collect();
    Tensor::from_data(TensorData::new(v, [ps.len(), 1, R, R]), d)
}

/// Mean over the batch of IoU(sample > 0, target).
fn iou(sample: Tensor<4>, targets: &[Vec<bool>]) -> f64 {
    let v = sample.into_data().try_to_vec::<f32>().unwrap();
    let mut total = 0.0;
    for (b, t) in targets.iter().enumerate() {
        let (mut inter, mut union) = (0, 0);
        for i in 0..R * R {
            let s = v[b * R * R + i] > 0.0;
            inter += (s && t[i]) as usize;
            union += (s || t[i]) as usize;
        }
        total += inter as f64 / union.max(1) as f64;
    }
    total / targets.len() as f64
}

fn net_config() -> UNetConfig {
    UNetConfig::new()
        .with_base_channels(32)
        .with_channel_mult(vec![1, 2])
        .with_res_blocks(1)
        .with_attention_levels(vec![])
        .with_mid_attention(false)
        .with_groups(8)
}

enum Formulation {
    Edm(EdmConfig),
    Flow(FlowConfig),
}

fn train_and_sample(f: &Formulation, steps: usize) -> (f64, f64) {
    let ad = Device::flex().autodiff();
    let targets = patterns();
    let conds: Vec<Vec<bool>> = targets.iter().map(|p| condition(p)).collect();
    // Each pattern twice per batch (two noise draws), views 0, 1, 2, 0 cycling.
    let views = [0usize, 1, 2, 0, 0, 1, 2, 0];
    let twice = |v: &[Vec<bool>]| [v, v].concat();
    let (x0, c) = (
        to_tensor(&twice(&targets), &ad),
        to_tensor(&twice(&conds), &ad),
    );
    let mut net: UNet = net_config().init(&ad).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let sample = |net: &UNet, rng: &mut ChaCha8Rng| {
        let v = net.valid();
        let cond = to_tensor(&conds, &Device::flex());
        let out = match f {
            Formulation::Edm(e) => e.sample(&v, cond, &views[..4], rng).unwrap(),
            Formulation::Flow(fl) => fl.sample(&v, cond, &views[..4], rng).unwrap(),
        };
        iou(out.x, &targets)
    };
    let before = sample(&net, &mut rng);
    let mut opt = AdamConfig::new().init();
    for step in 0..steps {
        let loss = match f {
            Formulation::Edm(e) => e.loss(&net, x0.clone(), c.clone(), &views, &mut rng),
            Formulation::Flow(fl) => fl.loss(&net, x0.clone(), c.clone(), &views, &mut rng),
        }
        .unwrap();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        // Constant 2e-3, then a short linear decay over the last quarter.
        let tail = (steps - step) as f64 / (steps as f64 / 4.0);
        net = opt.step(2e-3 * tail.min(1.0), net, grads);
    }
    (before, sample(&net, &mut rng))
}

#[test]
fn edm_learns_conditional_patterns() {
    let t = std::time::Instant::now();
    let edm = EdmConfig::new().with_steps(18);
    let (before, after) = train_and_sample(&Formulation::Edm(edm), 300);
    eprintln!(
        "EDM: IoU {before:.3} untrained -> {after:.3} trained ({:.1} s)",
        t.elapsed().as_secs_f64()
    );
    assert!(before < 0.5, "untrained IoU {before}");
    assert!(after > 0.8, "trained IoU {after}");
}

#[test]
fn flow_matching_learns_conditional_patterns() {
    let t = std::time::Instant::now();
    let flow = FlowConfig::new().with_steps(20);
    let (before, after) = train_and_sample(&Formulation::Flow(flow), 300);
    eprintln!(
        "flow: IoU {before:.3} untrained -> {after:.3} trained ({:.1} s)",
        t.elapsed().as_secs_f64()
    );
    assert!(before < 0.5, "untrained IoU {before}");
    assert!(after > 0.8, "trained IoU {after}");
}
