//! Speed of the generator on CPU (paper Sec. 4.5: the 40-step teacher takes 5009 ms per
//! keyframe on an RTX 4090 at 512 px): with the smoke network (`UNetConfig::cpu_smoke`) at
//! 32 px and 64 px and a batch of three views (one keyframe),
//! - `eval`: one denoiser evaluation (`EdmConfig::denoise`, inference device);
//! - `train_step`: one EDM training step (loss, backward, Adam);
//! - `edm_sample_40`: EDM Heun sampling with 40 steps (NFE 79) per keyframe;
//! - `flow_sample_40`: flow-matching Euler sampling with 40 steps (NFE 40) per keyframe.
//!
//! Run: `cargo bench -p hyperdet-gen --bench unet` (figures in docs/generation.md).

use std::hint::black_box;
use std::time::Duration;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use hyperdet_gen::edm::EdmConfig;
use hyperdet_gen::flow::FlowConfig;
use hyperdet_gen::noise;
use hyperdet_gen::unet::UNetConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const VIEWS: [usize; 3] = [0, 1, 2];

fn views(r: usize, d: &Device, seed: u64) -> (Tensor<4>, Tensor<4>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x0 = noise::normal([3, 1, r, r], &mut rng, d).sign();
    let c = noise::normal([3, 1, r, r], &mut rng, d).sign();
    (x0, c)
}

fn bench(c: &mut Criterion) {
    let cfg = UNetConfig::cpu_smoke();
    let edm = EdmConfig::new();
    let flow = FlowConfig::new().with_steps(40);
    for r in [32usize, 64] {
        let mut g = c.benchmark_group(format!("unet_smoke_{r}px"));
        g.sample_size(10);
        g.warm_up_time(Duration::from_secs(1));
        g.measurement_time(Duration::from_secs(if r == 64 { 20 } else { 8 }));

        let plain = Device::flex();
        let net = cfg.init(&plain).unwrap();
        let (x0, cond) = views(r, &plain, 1);
        g.bench_function("eval", |b| {
            b.iter(|| {
                let y = edm
                    .denoise(&net, x0.clone(), &[1.0; 3], cond.clone(), &VIEWS)
                    .unwrap();
                black_box(y.into_data())
            })
        });

        let ad = Device::flex().autodiff();
        let mut tnet = cfg.init(&ad).unwrap();
        let (tx0, tcond) = views(r, &ad, 2);
        let mut opt = AdamConfig::new().init();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        g.bench_function("train_step", |b| {
            b.iter(|| {
                let loss = edm
                    .loss(&tnet, tx0.clone(), tcond.clone(), &VIEWS, &mut rng)
                    .unwrap();
                let grads = GradientsParams::from_grads(loss.backward(), &tnet);
                tnet = opt.step(1e-4, tnet.clone(), grads);
            })
        });

        let vnet = tnet.valid();
        g.bench_function("edm_sample_40", |b| {
            b.iter(|| {
                let s = edm.sample(&vnet, cond.clone(), &VIEWS, &mut rng).unwrap();
                assert_eq!(s.nfe, 79);
                black_box(s.x.into_data())
            })
        });
        g.bench_function("flow_sample_40", |b| {
            b.iter(|| {
                let s = flow.sample(&vnet, cond.clone(), &VIEWS, &mut rng).unwrap();
                black_box(s.x.into_data())
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
