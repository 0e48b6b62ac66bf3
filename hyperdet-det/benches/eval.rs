//! Speed of the TruckScenes evaluation on a mini-sized dataset with 500 predictions per sample,
//! phase by phase, for comparison with the official devkit on the same files
//! (`tools/fixtures/eval_devkit_timing.py`; figures in the README's Evaluation section).
//!
//! The dataset is the closed-form testkit world, 10 scenes x 40 keyframes (tables only, version
//! `v1.2-trainval`, its `splits.json` rewritten so that `val` holds all ten scenes), written once
//! with the predictions into `$HYPERDET_EVAL_BENCH_DIR` (default: the system temp directory's
//! `hyperdet-eval-bench-v1`). Predictions, 500 per sample (200,000 in all): a noisy copy of
//! about 90 % of the ground truth, 20 boxes of random classes near ground truth, the rest random
//! within 80 m of the ego vehicle; every class present; scores rounded to 1e-3 so that ties are
//! common.
//!
//! Run: `cargo bench --workspace --bench eval` (`HYPERDET_EVAL_BENCH_WRITE_ONLY=1` only
//! writes the files). Phases, as the devkit's: `open` (the tables), `load_and_filter`
//! (submission read, ground truth built, distances and filters), `evaluate` (matching,
//! curves, metrics), and `end_to_end` (all three), each as `hyperdet eval` runs it.

#[path = "support/eval_data.rs"]
mod eval_data;

use criterion::{Criterion, criterion_group, criterion_main};
use eval_data::{WorldSpec, write_world_and_predictions};
use hyperdet_data::Dataset;
use hyperdet_data::truckscenes::OpenOptions;
use hyperdet_det::eval::{
    DetectionConfig, Submission, evaluate, evaluate_truckscenes_owned, prepare_truckscenes,
    prepare_truckscenes_owned,
};
use std::hint::black_box;
use std::path::{Path, PathBuf};

const SPLIT: &str = "val";

/// Writes the world and the predictions unless already there; returns the predictions path.
fn write_bench_files(dir: &Path) -> PathBuf {
    let pred_path = dir.join("predictions_500.json");
    if !pred_path.exists() {
        let spec = WorldSpec {
            scenes: 10,
            keyframes_per_scene: 40,
            version: "v1.2-trainval".into(),
            split: SPLIT.into(),
            per_sample: 500,
            seed: 5,
        };
        write_world_and_predictions(dir, &spec, &pred_path).expect("write the bench data");
    }
    pred_path
}

fn bench_dir() -> PathBuf {
    std::env::var_os("HYPERDET_EVAL_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("hyperdet-eval-bench-v1"))
}

/// The dataset as `hyperdet eval` opens it (no ego-motion tables).
fn open(dir: &Path) -> Dataset {
    Dataset::open_with(dir, None, OpenOptions::annotations_only()).unwrap()
}

fn bench(c: &mut Criterion) {
    let dir = bench_dir();
    let pred_path = write_bench_files(&dir);
    if std::env::var_os("HYPERDET_EVAL_BENCH_WRITE_ONLY").is_some() {
        eprintln!("wrote {}", dir.display());
        return;
    }
    let ds = open(&dir);
    let sub = Submission::read(&pred_path).unwrap();
    let cfg = DetectionConfig::truckscenes_cvpr_2024();
    let (gt, pred) = prepare_truckscenes(&ds, SPLIT, &sub, &cfg).unwrap();
    let summary = evaluate(&gt, &pred, &cfg);
    eprintln!(
        "eval bench: {} samples, {} predictions ({} after filters), {} GT after filters; \
         mAP {:.6} NDS {:.6}; rayon threads {}",
        sub.results.len(),
        sub.results.num_boxes(),
        pred.num_boxes(),
        gt.num_boxes(),
        summary.mean_ap,
        summary.score,
        rayon::current_num_threads()
    );
    std::fs::write(dir.join("ours_cvpr_2024.json"), summary.to_json_pretty()).unwrap();

    let mut g = c.benchmark_group("eval_mini_500");
    g.sample_size(10);
    g.bench_function("open", |b| b.iter(|| black_box(open(black_box(&dir)))));
    g.bench_function("load_and_filter", |b| {
        b.iter(|| {
            let sub = Submission::read(black_box(&pred_path)).unwrap();
            black_box(prepare_truckscenes_owned(&ds, SPLIT, sub.results, &cfg).unwrap())
        })
    });
    g.bench_function("evaluate", |b| {
        b.iter(|| black_box(evaluate(black_box(&gt), black_box(&pred), &cfg)))
    });
    g.bench_function("end_to_end", |b| {
        b.iter(|| {
            let ds = open(black_box(&dir));
            let sub = Submission::read(&pred_path).unwrap();
            black_box(evaluate_truckscenes_owned(&ds, SPLIT, sub.results, &cfg).unwrap())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
