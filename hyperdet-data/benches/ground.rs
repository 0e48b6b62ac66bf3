//! Patchwork++ ground removal on the ray-cast LiDAR frames of the parity fixtures
//! (`ground::testkit`, 5 consecutive frames of ~110k points, 64 beams x 1800 columns), one
//! frame after the other as in a sequence, on one thread and on all threads. The reference's
//! time on the same frames comes from `tools/fixtures/patchwork_fixtures.py`.
//! Run: `cargo bench -p hyperdet-data --bench ground`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use hyperdet_data::ground::testkit::{LidarSceneSpec, lidar_sequence};
use hyperdet_data::ground::{Patchwork, PatchworkParams};
use hyperdet_data::stats::median;
use std::hint::black_box;
use std::time::Instant;

fn bench(c: &mut Criterion) {
    let spec = LidarSceneSpec::default();
    let frames = lidar_sequence(&spec);
    let points: usize = frames.iter().map(|f| f.xyz.len()).sum();
    let params = PatchworkParams {
        sensor_height: spec.sensor_height,
        ..Default::default()
    };
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let all = rayon::ThreadPoolBuilder::new().build().unwrap();

    // Plain medians as well, in ms per 100k points, for the notes: wall time, and the
    // thread's on-CPU time (less disturbed by other processes on a shared machine; compare
    // with the reference's `time.thread_time()` in tools/fixtures/patchwork_fixtures.py).
    for (name, pool) in [("1 thread", &one), ("all threads", &all)] {
        let (mut wall, mut cpu) = (Vec::new(), Vec::new());
        pool.install(|| {
            let mut pw = Patchwork::new(params.clone()).unwrap();
            for _ in 0..9 {
                for f in &frames {
                    let (t, c) = (Instant::now(), thread_cpu_ns());
                    black_box(pw.estimate(&f.xyz, Some(&f.intensity)).unwrap());
                    let per100k = 1e5 / f.xyz.len() as f64;
                    wall.push(t.elapsed().as_secs_f64() * 1e3 * per100k);
                    if let (Some(c0), Some(c1)) = (c, thread_cpu_ns()) {
                        cpu.push((c1 - c0) as f64 * 1e-6 * per100k);
                    }
                }
            }
        });
        let mean = wall.iter().sum::<f64>() / wall.len() as f64;
        eprintln!(
            "patchwork ({name}, {} threads): {:.2} ms per 100k points wall (median; mean {mean:.2}){}",
            pool.current_num_threads(),
            median(&wall),
            if cpu.is_empty() || pool.current_num_threads() > 1 {
                String::new()
            } else {
                format!(", {:.2} ms on-CPU (median)", median(&cpu))
            }
        );
    }

    let mut g = c.benchmark_group("patchwork_5_frames");
    g.sample_size(20);
    g.throughput(Throughput::Elements(points as u64));
    for (name, pool) in [("sequence_1_thread", &one), ("sequence_all_threads", &all)] {
        g.bench_function(name, |b| {
            let mut pw = Patchwork::new(params.clone()).unwrap();
            b.iter(|| {
                pool.install(|| {
                    for f in &frames {
                        black_box(pw.estimate(black_box(&f.xyz), Some(&f.intensity)).unwrap());
                    }
                })
            })
        });
    }
    g.finish();
}

/// Nanoseconds this thread has run on a CPU (Linux `/proc/thread-self/schedstat`).
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

criterion_group!(benches, bench);
criterion_main!(benches);
