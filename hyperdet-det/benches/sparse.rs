//! Speed of the sparse convolution formulations (ALGORITHMS.md section 7: (a) rule book per
//! offset on host buffers (`rulebook`; for forward + backward one autodiff operation) and as
//! burn tensor ops (`rulebook_ops`), (a) batched, (b) neighbour table) at radar layer sizes, forward (inference device)
//! and forward + backward (autodiff device), plus the rule-book build
//! (`cargo bench -p hyperdet-det --bench sparse`; the resulting default is explained on
//! `Formulation::default`).
//!
//! The input is a synthetic refined radar keyframe voxelized on VoxelNeXt's grid at 0.2 m:
//! `[40, 512, 512]` (z 8 m, x and y 102.4 m), ~20k active voxels: 300 objects of ~45 voxels
//! each (Gaussian blobs, 0.6 m in xy, 0.4 m in z) and uniform clutter within 50 m. The layers
//! are the VoxelNeXt backbone's: the stride-1 submanifold (16 ch), the first downsampling
//! (k3 s2, 16 -> 32), and submanifold layers at stride 4 (64 ch) and stride 8 (128 ch) on the
//! sites those downsamplings produce. Rules are built once (an indice key over the same input),
//! so the conv figures exclude them; `rules/*` times the builds.
//!
//! Run: `cargo bench -p hyperdet-det --bench sparse` (`-- NAME` to filter).

use std::collections::HashSet;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Duration;

use burn::tensor::{Device, Tensor, TensorData};
use criterion::{Criterion, criterion_group, criterion_main};
use hyperdet_det::sparse::{
    ConvGeometry, ConvKind, Formulation, RuleBook, Sites, SparseConvConfig, SparseTensor,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SHAPE: [usize; 3] = [40, 512, 512];

/// The synthetic keyframe's voxel sites.
fn radar_sites(seed: u64) -> Arc<Sites<3>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut seen = HashSet::new();
    let mut coords = Vec::new();
    let mut push = |c: [i32; 3], coords: &mut Vec<[i32; 3]>| {
        let inside = c
            .iter()
            .zip(SHAPE)
            .all(|(&v, n)| v >= 0 && (v as usize) < n);
        if inside && seen.insert(c) {
            coords.push(c);
        }
    };
    let normal = |rng: &mut ChaCha8Rng| {
        // Box-Muller.
        let u: f64 = rng.random_range(1e-12..1.0);
        let v: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        (-2.0 * u.ln()).sqrt() * v.cos()
    };
    for _ in 0..300 {
        let cx = rng.random_range(16.0..496.0);
        let cy = rng.random_range(16.0..496.0);
        let cz = rng.random_range(4.0..12.0);
        for _ in 0..50 {
            let c = [
                (cz + 2.0 * normal(&mut rng)).round() as i32,
                (cy + 3.0 * normal(&mut rng)).round() as i32,
                (cx + 3.0 * normal(&mut rng)).round() as i32,
            ];
            push(c, &mut coords);
        }
    }
    while coords.len() < 20_000 {
        let r = rng.random_range(0.0..250.0f64);
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        let c = [
            rng.random_range(0..20),
            (256.0 + r * a.sin()) as i32,
            (256.0 + r * a.cos()) as i32,
        ];
        push(c, &mut coords);
    }
    Arc::new(Sites::new(vec![0; coords.len()], coords, SHAPE, 1).expect("valid sites"))
}

fn geometry(kind: ConvKind) -> ConvGeometry<3> {
    match kind {
        ConvKind::Submanifold => {
            ConvGeometry::resolve(kind, &[3], &[1], &[1], &[1]).expect("geometry")
        }
        ConvKind::Regular => ConvGeometry::resolve(kind, &[3], &[2], &[1], &[1]).expect("geometry"),
    }
}

/// The sites after `n` k3 s2 p1 downsamplings.
fn downsampled(sites: &Arc<Sites<3>>, n: usize) -> Arc<Sites<3>> {
    let mut s = Arc::clone(sites);
    for _ in 0..n {
        s = Arc::clone(
            RuleBook::build(&s, geometry(ConvKind::Regular))
                .expect("rules")
                .out_sites(),
        );
    }
    s
}

fn features(n: usize, c: usize, dev: &Device) -> Tensor<2> {
    let mut rng = ChaCha8Rng::seed_from_u64(n as u64 + c as u64);
    let v: Vec<f32> = (0..n * c).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_data(TensorData::new(v, [n, c]), dev)
}

struct Layer {
    name: &'static str,
    sites: Arc<Sites<3>>,
    config: SparseConvConfig,
}

fn layers() -> Vec<Layer> {
    let s1 = radar_sites(6);
    let s4 = downsampled(&s1, 2);
    let s8 = downsampled(&s4, 1);
    for (name, s) in [("stride 1", &s1), ("stride 4", &s4), ("stride 8", &s8)] {
        let book = RuleBook::build(s, geometry(ConvKind::Submanifold)).expect("rules");
        eprintln!(
            "{name}: {} sites, {:.2} active neighbours per site in 3x3x3 (centre included)",
            s.len(),
            book.num_pairs() as f64 / s.len() as f64
        );
    }
    let down = RuleBook::build(&s1, geometry(ConvKind::Regular)).expect("rules");
    eprintln!(
        "k3 s2 from stride 1: {} -> {} sites, {:.2} pairs per output",
        s1.len(),
        down.out_len(),
        down.num_pairs() as f64 / down.out_len() as f64
    );
    vec![
        Layer {
            name: "subm3_c16_s1",
            sites: Arc::clone(&s1),
            config: SparseConvConfig::submanifold(16, 16, 3),
        },
        Layer {
            name: "down3s2_c16to32_s1",
            sites: s1,
            config: SparseConvConfig::regular(16, 32, 3, 2, 1),
        },
        Layer {
            name: "subm3_c64_s4",
            sites: s4,
            config: SparseConvConfig::submanifold(64, 64, 3),
        },
        Layer {
            name: "subm3_c128_s8",
            sites: s8,
            config: SparseConvConfig::submanifold(128, 128, 3),
        },
    ]
}

const FORMULATIONS: [(Formulation, &str); 4] = [
    (Formulation::NeighbourTable, "table"),
    (Formulation::RuleBook, "rulebook"),
    (Formulation::RuleBookOps, "rulebook_ops"),
    (Formulation::RuleBookBatched, "batched"),
];

fn bench_convs(c: &mut Criterion) {
    let plain = Device::flex();
    let autodiff = Device::flex().autodiff();
    for layer in layers() {
        let cin = layer.config.in_channels;
        let config = layer.config.clone().with_indice_key(Some("bench".into()));
        // One input per device: its cache keeps the rules between iterations.
        let x = SparseTensor::new(
            features(layer.sites.len(), cin, &plain),
            Arc::clone(&layer.sites),
        )
        .expect("input");
        let leaf = features(layer.sites.len(), cin, &autodiff).require_grad();
        let xa = SparseTensor::new(leaf.clone(), Arc::clone(&layer.sites)).expect("input");
        let conv = config.init::<3>(&plain).expect("layer");
        let conv_ad = config.init::<3>(&autodiff).expect("layer");
        // The floor: one matmul over all (input, output) pairs, what any rule-book scheme
        // must multiply.
        let pairs = RuleBook::build(&layer.sites, conv.geometry::<3>().expect("geometry"))
            .expect("rules")
            .num_pairs();
        let a = features(pairs, cin, &plain);
        let w = features(cin, layer.config.out_channels, &plain);
        c.bench_function(&format!("{}/floor_matmul/forward", layer.name), |b| {
            b.iter(|| black_box(a.clone().matmul(w.clone()).into_data()))
        });
        for (f, fname) in FORMULATIONS {
            c.bench_function(&format!("{}/{fname}/forward", layer.name), |b| {
                b.iter(|| {
                    let y = conv.forward_with(&x, f).expect("forward");
                    black_box(y.into_features().into_data())
                })
            });
            c.bench_function(&format!("{}/{fname}/forward_backward", layer.name), |b| {
                b.iter(|| {
                    let y = conv_ad.forward_with(&xa, f).expect("forward");
                    let grads = y.into_features().sum().backward();
                    black_box(leaf.grad(&grads).map(|g| g.into_data()))
                })
            });
        }
    }
}

fn bench_rules(c: &mut Criterion) {
    let s1 = radar_sites(6);
    c.bench_function("rules/subm3_s1", |b| {
        b.iter(|| black_box(RuleBook::build(&s1, geometry(ConvKind::Submanifold)).expect("rules")))
    });
    c.bench_function("rules/down3s2_s1", |b| {
        b.iter(|| black_box(RuleBook::build(&s1, geometry(ConvKind::Regular)).expect("rules")))
    });
}

fn config() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4))
}

criterion_group! {
    name = benches;
    config = config();
    targets = bench_rules, bench_convs
}
criterion_main!(benches);
