//! Detection evaluation: the TruckScenes protocol (mAP / NDS, truckscenes-devkit 1.2.0, in its
//! official ranges and the paper's "within 50 m") and the OmniHD-Scenes protocol (mAP / ODS),
//! FORMATS.md sections 2-3.
//!
//! Both are nuScenes-style and share one implementation: per class and centre-distance
//! threshold, predictions are greedily matched by descending score ([`accumulate`]), precision
//! is resampled on 101 recall points and averaged above the minimum recall and precision
//! (AP), and the matches at the TP threshold give running-mean errors resampled on the same
//! points (translation, scale, orientation, velocity, attribute). The protocols differ only in
//! their [`DetectionConfig`] and in how boxes are loaded and filtered ([`truckscenes`],
//! [`omnihd`]).
//!
//! The code follows the devkit's arithmetic (NumPy's `interp` and pairwise sums, Python's
//! tie rule and float `%`), so its numbers agree with the devkit's to rounding;
//! `tests/eval_parity.rs` holds it to the devkit's own outputs.

pub mod accumulate;
pub mod boxes;
pub mod config;
pub mod error;
pub mod measures;
mod numpy_compat;
pub mod omnihd;
pub mod omnihd_gt;
mod ordered_map;
pub mod protocol;
pub mod submission;
pub mod summary;
pub mod truckscenes;

pub use accumulate::{MetricData, calc_ap, calc_tp};
pub use boxes::{EvalBox, EvalBoxes};
pub use config::{ClassRange, DetectionConfig, TpMetric};
pub use error::EvalError;
pub use omnihd::{
    evaluate_omnihd, evaluate_omnihd_owned, load_gt_truckscenes_ego, prepare_omnihd,
    prepare_omnihd_owned,
};
pub use omnihd_gt::{load_gt_ego, load_gt_omnihd};
pub use protocol::Protocol;
pub use submission::{Meta, Submission, validate_predictions};
pub use summary::{ClassSummary, Summary};
pub use truckscenes::{
    evaluate_truckscenes, evaluate_truckscenes_owned, load_gt, prepare_truckscenes,
    prepare_truckscenes_owned, split_samples,
};

use rayon::prelude::*;
use std::time::Instant;

/// The accumulated data of one (class, threshold) pair.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassThresholdData {
    pub class: String,
    pub dist_th: f64,
    pub data: MetricData,
}

/// Evaluates already loaded and filtered boxes (the devkit's `DetectionEval.evaluate`).
///
/// Every class of `cfg` is evaluated, present or not: a class without ground truth, or
/// without a single match, has AP 0 and TP errors 1 (NaN where `cfg` excludes the metric).
/// Inputs are taken as they are: predictions should have passed [`validate_predictions`]
/// (a NaN score or position gives meaningless, though not panicking, results).
pub fn evaluate(gt: &EvalBoxes, pred: &EvalBoxes, cfg: &DetectionConfig) -> Summary {
    evaluate_with_details(gt, pred, cfg).0
}

/// [`evaluate`], also returning the accumulated curves of every class at every threshold
/// (and at the TP threshold when it is not one of them).
pub fn evaluate_with_details(
    gt: &EvalBoxes,
    pred: &EvalBoxes,
    cfg: &DetectionConfig,
) -> (Summary, Vec<ClassThresholdData>) {
    let start = Instant::now();
    let prep = accumulate::Prepared::new(gt, pred, cfg);
    let mut ths = cfg.dist_ths.clone();
    if !ths.iter().any(|t| t.to_bits() == cfg.dist_th_tp.to_bits()) {
        ths.push(cfg.dist_th_tp);
    }
    let nt = ths.len();
    let nc = cfg.class_range.len();
    let mds: Vec<MetricData> = (0..nc * nt)
        .into_par_iter()
        .map(|k| prep.accumulate(k / nt, ths[k % nt]))
        .collect();
    let at = |c: usize, t: f64| {
        let j = ths
            .iter()
            .position(|x| x.to_bits() == t.to_bits())
            .unwrap_or(0);
        &mds[c * nt + j]
    };
    let mut summary = summary::Summary::from_metric_data(cfg, at, 0.0);
    summary.eval_time_s = start.elapsed().as_secs_f64();
    let names: Vec<&str> = cfg.class_names().collect();
    let details = mds
        .into_iter()
        .enumerate()
        .map(|(k, data)| ClassThresholdData {
            class: names[k / nt].to_string(),
            dist_th: ths[k % nt],
            data,
        })
        .collect();
    (summary, details)
}
