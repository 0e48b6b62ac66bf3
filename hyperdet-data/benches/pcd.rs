//! PCD decoding speed on a TruckScenes-sized LiDAR file (240k points, `x y z intensity
//! timestamp`), this crate's reader against `pcd-rs` (the crate DESIGN.md preferred), for the
//! three encodings. Run: `cargo bench -p hyperdet-data --bench pcd`.

use criterion::{Criterion, criterion_group, criterion_main};
use hyperdet_data::pcd::{DataEncoding, LidarCloud, NonFinite, encode_pcd, parse_pcd};
use std::hint::black_box;

fn lidar(n: usize) -> LidarCloud {
    let mut s = 0x9e37_79b9_u32;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        (s as f32 / u32::MAX as f32) * 2.0 - 1.0
    };
    let xyz = (0..n)
        .map(|_| [rnd() * 80.0, rnd() * 80.0, rnd() * 3.0])
        .collect();
    LidarCloud {
        xyz,
        intensity: (0..n).map(|i| (i % 256) as f32).collect(),
        timestamp: (0..n).map(|i| 1_695_000_000_000_000 + i as u64).collect(),
    }
}

fn bench(c: &mut Criterion) {
    let cloud = lidar(240_000);
    let table = cloud.to_table();
    let mut g = c.benchmark_group("pcd_lidar_240k");
    g.sample_size(10);
    for enc in [
        DataEncoding::BinaryCompressed,
        DataEncoding::Binary,
        DataEncoding::Ascii,
    ] {
        let bytes = encode_pcd(&table, enc).unwrap();
        g.bench_function(format!("hyperdet/{}", enc.keyword()), |b| {
            b.iter(|| {
                let t = parse_pcd(black_box(&bytes)).unwrap();
                black_box(LidarCloud::from_table(&t, NonFinite::Reject).unwrap())
            })
        });
        g.bench_function(format!("pcd-rs/{}", enc.keyword()), |b| {
            b.iter(|| {
                let r = pcd_rs::DynReader::from_bytes(black_box(&bytes)).unwrap();
                let recs: Vec<pcd_rs::DynRecord> = r.collect::<Result<_, _>>().unwrap();
                black_box(recs)
            })
        });
        g.bench_function(format!("hyperdet-write/{}", enc.keyword()), |b| {
            b.iter(|| black_box(encode_pcd(black_box(&table), enc).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
