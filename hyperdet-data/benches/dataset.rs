//! Dataset open time and frame build time (6 radars x 10-11 sweeps + 6 LiDARs) on a
//! mini-sized dataset (10 scenes x 40 keyframes of tables, ~500 radar returns per sweep,
//! ~240k LiDAR points per keyframe). The dataset is the closed-form testkit world, generated
//! once into the system temp directory. Run: `cargo bench -p hyperdet-data --bench dataset`.

use criterion::{Criterion, criterion_group, criterion_main};
use hyperdet_data::dataset::{Dataset, FrameOptions};
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let root = std::env::temp_dir().join("hyperdet-bench-mini-v1");
    let spec = TinySpec {
        scenes: 10,
        keyframes_per_scene: 40,
        landmarks: 3000,
        lidar_ground_points: 39_000,
        point_scenes: 1,
        lidar_sweeps: false,
        ..TinySpec::default()
    };
    if !root.join("v1.2-mini/sample.json").exists() {
        write_tiny(&root, &spec).expect("generate bench dataset");
    }
    let ds = Dataset::open(&root).unwrap();
    let keys = ds.scene_keyframes(0);
    let f = ds.frame(keys[20], &FrameOptions::default()).unwrap();
    let radar_pts: usize = f.radar.iter().map(|s| s.cloud.points.len()).sum();
    let lidar_pts: usize = f.lidar.iter().map(|s| s.cloud.len()).sum();
    eprintln!(
        "bench dataset: {} sample_data, {} ego poses; frame: {} radar sweeps, {:.0} returns/sweep, {} lidar points",
        ds.db().tables.sample_data.len(),
        ds.db().tables.ego_pose.len(),
        f.radar.len(),
        radar_pts as f64 / f.radar.len() as f64,
        lidar_pts
    );
    let mut g = c.benchmark_group("dataset_mini");
    g.sample_size(10);
    g.bench_function("open", |b| {
        b.iter(|| black_box(Dataset::open(black_box(&root)).unwrap()))
    });
    let opts = FrameOptions::default();
    g.bench_function("frame_radar_and_lidar", |b| {
        b.iter(|| black_box(ds.frame(black_box(keys[20]), &opts).unwrap()))
    });
    let radar_only = FrameOptions {
        load_lidar: false,
        ..FrameOptions::default()
    };
    g.bench_function("frame_radar_only", |b| {
        b.iter(|| black_box(ds.frame(black_box(keys[20]), &radar_only).unwrap()))
    });
    g.bench_function("frames_40_parallel", |b| {
        b.iter(|| black_box(ds.frames(black_box(&keys), &opts)))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
