//! Cross-sensor validation and the pipeline's ground removal (`pseudo_radar::lidar_nonground`, one
//! Patchwork++ per LiDAR channel) on the keyframes of a synthetic world, one thread, medians
//! over keyframes of per-keyframe medians; then Patchwork++ alone on each channel's cloud of
//! the first keyframe, for comparison with the pipeline figure. Run:
//! `HYPERDET_BENCH_ROOT=DIR cargo bench -p hyperdet-data --bench refine` with DIR from
//! `hyperdet synth --preset smoke --out DIR` (skips when the variable is unset).
//! `HYPERDET_BENCH_PROFILE=1` instead runs validation on the first keyframe in a loop and
//! prints its on-CPU time (for `perf record`).

use hyperdet_data::Dataset;
use hyperdet_data::ground::{Patchwork, PatchworkParams};
use hyperdet_data::refine::pseudo_radar::lidar_nonground;
use hyperdet_data::refine::{
    RefineConfig, SensorVelocitySource, TargetConfig, accumulate, validate,
};
use hyperdet_data::stats::median;
use std::hint::black_box;
use std::time::Instant;

/// This thread's on-CPU time, ns (less disturbed by other processes on a shared machine).
fn thread_cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let Ok(root) = std::env::var("HYPERDET_BENCH_ROOT") else {
        eprintln!("bench refine: set HYPERDET_BENCH_ROOT to a synthetic world; skipped");
        return;
    };
    let repeat: usize = std::env::var("HYPERDET_BENCH_REPEAT")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    let ds = Dataset::open(std::path::Path::new(&root)).expect("open world");
    let keys: Vec<&str> = ds.keyframes().into_iter().take(12).collect();
    let cfg = RefineConfig::default();
    let tcfg = TargetConfig::default();
    let opts = cfg.frame_options(true);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    if std::env::var("HYPERDET_BENCH_PROFILE").is_ok() {
        let f = ds.frame(keys[0], &opts).expect("frame");
        let cloud = accumulate(&f, cfg.window_s, SensorVelocitySource::EgoMotion);
        let mut t = Vec::new();
        for _ in 0..60 {
            let c0 = thread_cpu_ns();
            for _ in 0..5 {
                black_box(validate(&cloud, &cfg.validate));
            }
            t.push((thread_cpu_ns() - c0) as f64 * 1e-6 / 5.0);
        }
        eprintln!(
            "validate, {} returns: on-CPU {:.3} ms per call (median of 60 x 5)",
            cloud.len(),
            median(&t)
        );
        return;
    }
    pool.install(|| {
        let (mut val, mut gnd, mut n_pts, mut n_lidar) = (Vec::new(), Vec::new(), 0, 0);
        for k in &keys {
            let f = ds.frame(k, &opts).expect("frame");
            let cloud = accumulate(&f, cfg.window_s, SensorVelocitySource::EgoMotion);
            n_pts += cloud.len();
            let (mut v1, mut g1) = (Vec::new(), Vec::new());
            for _ in 0..repeat {
                let t = Instant::now();
                black_box(validate(&cloud, &cfg.validate));
                v1.push(t.elapsed().as_secs_f64() * 1e3);
                let t = Instant::now();
                let lk = lidar_nonground(&f, &tcfg).unwrap();
                let ms = t.elapsed().as_secs_f64() * 1e3;
                n_lidar += lk.xyz.len();
                g1.push(ms * 1e5 / lk.xyz.len().max(1) as f64);
            }
            val.push(median(&v1));
            gnd.push(median(&g1));
        }
        eprintln!(
            "bench refine: {} keyframes, {:.0} returns and {:.0} LiDAR points per keyframe; validate {:.3} ms/keyframe, ground removal (pipeline) {:.3} ms/100k",
            keys.len(),
            n_pts as f64 / keys.len() as f64,
            n_lidar as f64 / (keys.len() * repeat) as f64,
            median(&val),
            median(&gnd)
        );
        let f = ds.frame(keys[0], &opts).expect("frame");
        for sweep in &f.lidar {
            let s = sweep
                .meta
                .key_from_sensor(&f.global_from_ego)
                .translation
                .vector;
            let params = PatchworkParams {
                sensor_height: s.z - tcfg.ego_origin_height,
                ..tcfg.ground.clone()
            };
            let mut t = Vec::new();
            for _ in 0..repeat {
                let c = Instant::now();
                let mut pw = Patchwork::new(params.clone()).unwrap();
                black_box(pw.estimate_cloud(&sweep.cloud).unwrap());
                t.push(c.elapsed().as_secs_f64() * 1e3);
            }
            let n = sweep.cloud.xyz.len();
            let m = median(&t);
            eprintln!(
                "  Patchwork++ alone on {} ({n} points, sensor frame): {m:.3} ms, {:.2} ms/100k",
                sweep.meta.channel,
                m * 1e5 / n.max(1) as f64
            );
        }
    });
}
