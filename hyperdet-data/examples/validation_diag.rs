//! Which returns cross-sensor validation removes and which it keeps, by what they lie near
//! (a diagnostic for the Table 2 analog, README "Input quality"): inside a GT box; moving
//! (static Doppler residual above 0.5 m/s) outside boxes; static near a nonground LiDAR point
//! (within 1 m); near a ground LiDAR point only; no LiDAR within 1 m. Returns within 50 m of
//! N keyframes spread over the dataset.
//! `cargo run --release -p hyperdet-data --example validation_diag -- ROOT [N_KEYFRAMES]`

use hyperdet_data::Dataset;
use hyperdet_data::box_index::BoxIndex;
use hyperdet_data::metrics::PointIndex;
use hyperdet_data::refine::compensate::static_residuals;
use hyperdet_data::refine::pseudo_radar::lidar_nonground;
use hyperdet_data::refine::{
    ChannelFov, RefineConfig, SensorVelocitySource, TargetConfig, accumulate, validate,
};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ds = Dataset::open(std::path::Path::new(&args[1])).unwrap();
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(40);
    let keys = ds.keyframes();
    let step = (keys.len() / n).max(1);
    let cfg = RefineConfig::default();
    let opts = cfg.frame_options(true);
    // [kept, removed] x categories
    let names = [
        "in GT box",
        "moving (|r|>0.5)",
        "near nonground LiDAR",
        "near ground LiDAR only",
        "no LiDAR within 1 m",
    ];
    let mut tab = [[0usize; 5]; 2];
    let mut tot = [0usize; 2];
    // Removed returns near nonground LiDAR, by source channel.
    let mut removed_near_by_channel = std::collections::BTreeMap::<String, usize>::new();
    // Nonground LiDAR within 50 m that radar covered (a return within 1 m) before validation and
    // not after, by where it is.
    let lost_names = [
        "in a GT box",
        "z < 0.5 m",
        "z 0.5-2 m",
        "z 2-4 m",
        "z > 4 m",
        "range < 15 m",
        "range 15-30 m",
        "range 30-50 m",
        "azimuth front (|a| < 45)",
        "azimuth left (45..135)",
        "azimuth right",
        "azimuth back (|a| > 135)",
    ];
    let mut lost = [0usize; 12];
    // Removed returns near nonground LiDAR: [other radar's return within tau_d: no, yes] x
    // [own-stream neighbours within r: 0, 1, 2]; and by range band and z band.
    let mut why = [[0usize; 3]; 2];
    let mut removed_near_range = [0usize; 3];
    let mut removed_near_z = [0usize; 4];
    // Removed returns near nonground LiDAR: why no other radar's field of view holds them
    // (azimuth only, elevation only, both; over the other radars, the least-failing one).
    let mut fov_fail = [0usize; 4];
    let (mut covered, mut lidar_total) = (0usize, 0usize);
    for k in keys.iter().step_by(step).take(n) {
        let f = ds.frame(k, &opts).unwrap();
        let cloud = accumulate(&f, 0.5, SensorVelocitySource::EgoMotion);
        let (keep, _) = validate(&cloud, &cfg.validate);
        let lk = lidar_nonground(&f, &TargetConfig::default()).unwrap();
        let ng: Vec<[f32; 3]> = lk
            .xyz
            .iter()
            .zip(&lk.nonground)
            .filter(|(_, g)| **g)
            .map(|(p, _)| *p)
            .collect();
        let gr: Vec<[f32; 3]> = lk
            .xyz
            .iter()
            .zip(&lk.nonground)
            .filter(|(_, g)| !**g)
            .map(|(p, _)| *p)
            .collect();
        let (ing, igr) = (PointIndex::new(&ng), PointIndex::new(&gr));
        let boxes = BoxIndex::new(
            f.annotations
                .iter()
                .filter(|a| a.class.is_some())
                .map(|a| a.box_ego)
                .collect(),
        );
        let res = static_residuals(&cloud);
        let ch_of = |i: usize| cloud.sweeps[cloud.points[i].sweep as usize].channel;
        let per_ch: Vec<(Vec<usize>, PointIndex)> = (0..cloud.channels.len())
            .map(|c| {
                let idx: Vec<usize> = (0..cloud.points.len())
                    .filter(|&i| usize::from(ch_of(i)) == c)
                    .collect();
                let pts: Vec<[f32; 3]> = idx.iter().map(|&i| cloud.points[i].xyz).collect();
                (idx, PointIndex::new(&pts))
            })
            .collect();
        {
            let all: Vec<[f32; 3]> = cloud.points.iter().map(|p| p.xyz).collect();
            let kept: Vec<[f32; 3]> = cloud
                .points
                .iter()
                .zip(&keep)
                .filter(|(_, k)| **k)
                .map(|(p, _)| p.xyz)
                .collect();
            let (iall, ikept) = (PointIndex::new(&all), PointIndex::new(&kept));
            for q in &ng {
                let range = q[0].hypot(q[1]);
                if range > 50.0 {
                    continue;
                }
                lidar_total += 1;
                let hit = |i: &PointIndex| i.nearest(*q).is_some_and(|(_, d2)| d2 <= 1.0);
                if !hit(&iall) {
                    continue;
                }
                covered += 1;
                if hit(&ikept) {
                    continue;
                }
                let mut inbox = false;
                boxes.for_each_containing(q.map(f64::from), |_| inbox = true);
                if inbox {
                    lost[0] += 1;
                }
                lost[1 + [0.5, 2.0, 4.0].iter().filter(|&&z| q[2] >= z).count()] += 1;
                lost[5 + [15.0, 30.0].iter().filter(|&&r| range >= r).count()] += 1;
                let a = q[1].atan2(q[0]).to_degrees();
                lost[if a.abs() < 45.0 {
                    8
                } else if (45.0..135.0).contains(&a) {
                    9
                } else if (-135.0..-45.0).contains(&a) {
                    10
                } else {
                    11
                }] += 1;
            }
        }
        let near = |i: &PointIndex, p: [f32; 3]| i.nearest(p).is_some_and(|(_, d2)| d2 <= 1.0);
        for (i, p) in cloud.points.iter().enumerate() {
            if p.xyz[0].hypot(p.xyz[1]) > 50.0 {
                continue;
            }
            let s = usize::from(!keep[i]);
            tot[s] += 1;
            let mut inbox = false;
            boxes.for_each_containing(p.xyz.map(f64::from), |_| inbox = true);
            let cat = if inbox {
                0
            } else if res[i].0.abs() > 0.5 {
                1
            } else if near(&ing, p.xyz) {
                2
            } else if near(&igr, p.xyz) {
                3
            } else {
                4
            };
            tab[s][cat] += 1;
            if s == 1 && cat == 2 {
                let c = usize::from(ch_of(i));
                let other = (0..cloud.channels.len())
                    .any(|j| j != c && per_ch[j].1.has_within(p.xyz, cfg.validate.tau_d));
                let own = per_ch[c].1.count_within(p.xyz, cfg.validate.radius) - 1;
                why[usize::from(other)][own.min(2)] += 1;
                // The library's field-of-view test of every other radar (the range test
                // passes within 50 m).
                let best = (0..cloud.channels.len())
                    .filter(|&j| j != c)
                    .filter_map(|j| ChannelFov::of_channel(&cloud, &cfg.validate.fov, j))
                    .map(|f| match f.test(p.xyz) {
                        t if t.inside() => 0,
                        t if t.azimuth => 1,
                        t if t.elevation => 2,
                        _ => 3,
                    })
                    .min()
                    .unwrap_or(3);
                fov_fail[best] += 1;
                let range = p.xyz[0].hypot(p.xyz[1]);
                removed_near_range[[15.0, 30.0].iter().filter(|&&r| range >= r).count()] += 1;
                removed_near_z[[0.5, 2.0, 4.0].iter().filter(|&&z| p.xyz[2] >= z).count()] += 1;
                let ch = &cloud.channels[usize::from(cloud.sweeps[p.sweep as usize].channel)];
                *removed_near_by_channel.entry(ch.clone()).or_default() += 1;
            }
        }
    }
    println!("returns within 50 m: kept {} removed {}", tot[0], tot[1]);
    for (c, name) in names.iter().enumerate() {
        println!(
            "{name:<24} kept {:>7} ({:.3})  removed {:>6} ({:.3})",
            tab[0][c],
            tab[0][c] as f64 / tot[0] as f64,
            tab[1][c],
            tab[1][c] as f64 / tot[1] as f64
        );
    }
    println!("removed returns near nonground LiDAR by channel: {removed_near_by_channel:?}");
    println!(
        "  of those: no other radar within tau_d, own neighbours 0/1/2: {:?}; another radar \
         within tau_d (so outside its FoV): {:?}",
        why[0], why[1]
    );
    println!(
        "  by range <15 / 15-30 / 30-50 m: {removed_near_range:?}; by z <0.5 / 0.5-2 / 2-4 / >4 m: {removed_near_z:?}"
    );
    println!(
        "  outside every other radar's FoV [inside one (no return of it within tau_d), azimuth ok but elevation out, elevation ok but azimuth out, both out] (best other radar): {fov_fail:?}"
    );
    let n_lost: usize = lost[1..5].iter().sum();
    println!(
        "nonground LiDAR within 50 m: {lidar_total}, covered by radar {covered} ({:.3}), \
         lost by validation {n_lost} ({:.3} of covered)",
        covered as f64 / lidar_total.max(1) as f64,
        n_lost as f64 / covered.max(1) as f64
    );
    for (name, n) in lost_names.iter().zip(lost) {
        println!(
            "  lost {name:<26} {n:>7} ({:.3})",
            n as f64 / n_lost.max(1) as f64
        );
    }
}
