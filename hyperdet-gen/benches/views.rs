//! Speed of the multi-view occupancy path (paper Sec. 3.4): projecting one realistic keyframe
//! into the condition and target views, recovering `P^` from predicted views with a realistic
//! positive density, and building a training batch of 8 keyframes, at R = 64, 128 and 512.
//!
//! The keyframe is a pseudo-radar target cloud `P_tar` (measured + pseudo points): with
//! `HYPERDET_VIEWS_BENCH_CLOUD=FILE` a cloud file of the refine cache (e.g. from
//! `hyperdet synth --preset smoke` then `hyperdet refine`), else a generated one of 40k points
//! (36k returns over 100 m, 4k pseudo points in 40 boxes within 50 m). The predicted views of
//! the recovery bench are the target views of that cloud (what a perfect generator outputs).
//! Run: `cargo bench -p hyperdet-gen --bench views`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use hyperdet_data::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use hyperdet_data::geometry::Pose;
use hyperdet_gen::recovery::{RecoveryConfig, recover};
use hyperdet_gen::views::{
    TargetSetting, ViewConfig, condition_views, target_views, training_batch,
};
use std::hint::black_box;

fn generated_keyframe(seed: u64) -> HyperCloud {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut unit = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut points = Vec::with_capacity(40_000);
    for i in 0..36_000u32 {
        // Range uniform in [2, 100] m (a third within 50 m, as TruckScenes), heights 0-3 m.
        let r = 2.0 + 98.0 * unit();
        let a = unit() * std::f32::consts::TAU;
        points.push(HyperPoint {
            xyz: [r * a.cos(), r * a.sin(), 3.0 * unit()],
            rcs: 10.0 * unit(),
            v_d: unit() - 0.5,
            dt: 0.05 * (i % 10) as f32,
            sweep: i % 60,
            origin: Origin::Measured,
        });
    }
    for _ in 0..40 {
        let c = [unit() * 90.0 - 45.0, unit() * 90.0 - 45.0];
        for _ in 0..100 {
            points.push(HyperPoint {
                xyz: [
                    c[0] + 4.0 * unit() - 2.0,
                    c[1] + 2.0 * unit() - 1.0,
                    2.0 * unit(),
                ],
                sweep: 0,
                origin: Origin::Pseudo,
                ..Default::default()
            });
        }
    }
    HyperCloud {
        timestamp: 0,
        channels: vec!["RADAR".into()],
        sweeps: (0..60)
            .map(|k| SweepInfo {
                channel: 0,
                timestamp: k,
                dt: 0.0,
                key_from_sensor: Pose::identity(),
                velocity: [0.0; 3],
            })
            .collect(),
        points,
    }
}

fn keyframes() -> Vec<HyperCloud> {
    match std::env::var("HYPERDET_VIEWS_BENCH_CLOUD") {
        Ok(path) => {
            let (c, _) = hyperdet_data::cloud_file::read(std::path::Path::new(&path))
                .unwrap_or_else(|e| panic!("bench views: {e}"));
            vec![c; 8]
        }
        Err(_) => (0..8).map(generated_keyframe).collect(),
    }
}

fn bench(c: &mut Criterion) {
    let clouds = keyframes();
    let one = &clouds[0];
    let mut g = c.benchmark_group(format!("views_{}pts", one.len()));
    g.sample_size(20);
    for r in [64usize, 128, 512] {
        let cfg = ViewConfig {
            resolution: r,
            ..Default::default()
        };
        g.bench_with_input(BenchmarkId::new("project_condition", r), &cfg, |b, cfg| {
            b.iter(|| condition_views(black_box(one), cfg).unwrap())
        });
        g.bench_with_input(BenchmarkId::new("project_target", r), &cfg, |b, cfg| {
            b.iter(|| target_views(black_box(one), TargetSetting::FgPlusRadar, cfg).unwrap())
        });
        let pred = target_views(one, TargetSetting::FgPlusRadar, &cfg)
            .unwrap()
            .0
            .to_f32();
        for (name, rc) in [
            ("recover_all_three", RecoveryConfig::default()),
            (
                "recover_skip_explained",
                RecoveryConfig {
                    skip_explained: true,
                    ..Default::default()
                },
            ),
        ] {
            g.bench_with_input(BenchmarkId::new(name, r), &cfg, |b, cfg| {
                b.iter(|| recover(black_box(&pred), one, cfg, &rc).unwrap())
            });
        }
        g.bench_with_input(BenchmarkId::new("training_batch_8", r), &cfg, |b, cfg| {
            b.iter(|| training_batch(black_box(&clouds), TargetSetting::FgPlusRadar, cfg).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
