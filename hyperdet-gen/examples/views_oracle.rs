//! Occupancy statistics and oracle recovery on a synthetic world's refine cache (a sanity
//! check of the views and recovery, `docs/views-recovery.md`): for R = 64, 128, 256, 512, the mean
//! occupied pixels per view of the condition `Proj(P~)` and the target `Proj(P_tar)`, then
//! "oracle" recovery: the predicted views are the target views themselves (a perfect
//! generator), recovered under two fusion rules with and without skipping explained cells,
//! scored with the Table 3 metrics (`P~ + F^` and `F^` alone against the foreground of
//! `P_tar`: CD, CD-L2, HD, F at 0.25 / 0.5 / 1 m).
//! `cargo run --release -p hyperdet-gen --example views_oracle -- ROOT CACHE [N_KEYFRAMES]`

use hyperdet_data::cloud::Origin;
use hyperdet_data::geometry::Box3;
use hyperdet_data::{Dataset, FrameOptions};
use hyperdet_gen::quality::{QualityConfig, frame_quality, summarize};
use hyperdet_gen::recovery::{Filling, FusionRule, RecoveryConfig, recover};
use hyperdet_gen::views::{TargetSetting, ViewConfig, ViewKind, condition_views, target_views};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ds = Dataset::open(Path::new(&args[1])).unwrap();
    let cache = Path::new(&args[2]);
    let n: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(20);
    let keys = ds.keyframes();
    let step = (keys.len() / n).max(1);
    let opts = FrameOptions {
        load_lidar: false,
        ..FrameOptions::default()
    };
    let mut frames = Vec::new();
    for k in keys.iter().step_by(step).take(n) {
        let (cloud, _) = hyperdet_data::cloud_file::read(&cache.join(format!("{k}.hdcl"))).unwrap();
        let frame = ds.frame(k, &opts).unwrap();
        let boxes: Vec<Box3> = frame
            .annotations
            .iter()
            .filter(|a| a.class.is_some())
            .map(|a| a.box_ego)
            .collect();
        frames.push((cloud, boxes));
    }
    let count = |o: Origin| {
        frames
            .iter()
            .map(|(c, _)| c.points.iter().filter(|p| p.origin == o).count())
            .sum::<usize>() as f64
            / frames.len() as f64
    };
    println!(
        "{} keyframes; mean measured {:.0}, pseudo {:.0} points",
        frames.len(),
        count(Origin::Measured),
        count(Origin::Pseudo)
    );
    let q = QualityConfig::default();
    for r in [64usize, 128, 256, 512] {
        let vc = ViewConfig {
            resolution: r,
            ..Default::default()
        };
        let mut occ = [[0f64; 3]; 3];
        let mut outside = [0f64; 2];
        let mut preds = Vec::new();
        for (c, _) in &frames {
            let (cv, cs) = condition_views(c, &vc).unwrap();
            let (tv, ts) = target_views(c, TargetSetting::FgPlusRadar, &vc).unwrap();
            let (lv, _) = target_views(c, TargetSetting::LidarFgOnly, &vc).unwrap();
            for (i, v) in ViewKind::ALL.iter().enumerate() {
                occ[0][i] += cv.occupied(*v) as f64;
                occ[1][i] += tv.occupied(*v) as f64;
                occ[2][i] += lv.occupied(*v) as f64;
            }
            outside[0] += cs.outside as f64 / cs.selected.max(1) as f64;
            outside[1] += ts.outside as f64 / ts.selected.max(1) as f64;
            preds.push(tv.to_f32());
        }
        let nf = frames.len() as f64;
        let px = (r * r) as f64;
        for (name, o) in [
            ("condition", occ[0]),
            ("target fg+radar", occ[1]),
            ("target lidar-fg", occ[2]),
        ] {
            println!(
                "R {r}: {name:16} occupied px bev {:.0} ({:.2}%), front {:.0} ({:.2}%), side {:.0} ({:.2}%)",
                o[0] / nf,
                100.0 * o[0] / nf / px,
                o[1] / nf,
                100.0 * o[1] / nf / px,
                o[2] / nf,
                100.0 * o[2] / nf / px
            );
        }
        println!(
            "R {r}: outside the extent: condition {:.1}%, target {:.1}%",
            100.0 * outside[0] / nf,
            100.0 * outside[1] / nf
        );
        let c = |v: Option<f64>| v.unwrap_or(f64::NAN);
        let line = |what: &str, m: &hyperdet_gen::quality::MeanMetrics| {
            format!(
                "{what}: CD {:.4} CD-L2 {:.4} HD {:.4} P {:.4} R {:.4} F@0.25 {:.4} F@0.5 {:.4} F@1 {:.4}",
                c(m.chamfer),
                c(m.chamfer_l2),
                c(m.hausdorff),
                m.precision,
                m.recall,
                m.f_at[0],
                m.f_at[1],
                m.f_at[2]
            )
        };
        for rule in [FusionRule::AllThree, FusionRule::BevArgmaxZ] {
            for skip in [false, true] {
                for filling in [Filling::None, Filling::ZRun] {
                    if filling == Filling::ZRun && (skip || rule != FusionRule::AllThree) {
                        continue;
                    }
                    let rc = RecoveryConfig {
                        rule,
                        skip_explained: skip,
                        filling,
                        ..Default::default()
                    };
                    let mut fq = Vec::new();
                    let mut generated = 0usize;
                    for ((c, boxes), p) in frames.iter().zip(&preds) {
                        let rec = recover(p, c, &vc, &rc).unwrap();
                        generated += rec.stats.generated;
                        fq.push(frame_quality(&rec.cloud, c, boxes, &vc, &q).unwrap());
                    }
                    let s = summarize(&fq, q.tau);
                    let fg_gen: f64 =
                        fq.iter().map(|f| f.generated_points as f64).sum::<f64>() / nf;
                    let head = format!(
                        "R {r}: oracle {rule:?} skip_explained {skip} {filling:?}: generated {:.0}/kf ({fg_gen:.0} in boxes), {} kf",
                        generated as f64 / nf,
                        s.frames
                    );
                    println!("{head}");
                    println!("  {}", line("P~ + F^", &s.generated));
                    println!("  {}", line("F^ alone", &s.generated_only));
                    if rule == FusionRule::AllThree && !skip && filling == Filling::None {
                        println!("  {}", line("condition alone P~", &s.condition));
                    }
                }
            }
        }
    }
}
