//! Matching and accumulation for one class at one distance threshold (the devkit's
//! `accumulate`), and the two reductions of its result, `calc_ap` and `calc_tp`.
//!
//! Predictions of the class are visited by descending score; equal scores are visited in
//! **descending** order of their position among all predictions of the class (the devkit sorts
//! `(score, index)` pairs ascending and reverses). Each takes the closest untaken ground truth of
//! the class in its sample (strictly closer wins, so the first of equally close boxes in
//! ground-truth order is taken) when that distance is below the threshold.

use super::boxes::{EvalBox, EvalBoxes};
use super::config::{DetectionConfig, TpMetric};
use super::measures::{attr_acc, center_distance, scale_iou, velocity_l2, yaw_diff};
use super::numpy_compat::{cummean, interp, linspace_unit, mean, py_round};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Precision, confidence and running-mean TP errors on the 101 recall points 0, 0.01, ..., 1
/// (the devkit's `DetectionMetricData`).
#[derive(Debug, Clone, PartialEq)]
pub struct MetricData {
    pub recall: Vec<f64>,
    pub precision: Vec<f64>,
    pub confidence: Vec<f64>,
    /// One curve per [`TpMetric`], in [`TpMetric::ALL`] order.
    pub tp_errors: [Vec<f64>; 5],
}

impl MetricData {
    /// Number of recall points.
    pub const NELEM: usize = 101;

    /// The result for a class without ground truth or without any match: precision and
    /// confidence 0, every error 1.
    pub fn no_predictions() -> Self {
        Self {
            recall: linspace_unit(Self::NELEM),
            precision: vec![0.0; Self::NELEM],
            confidence: vec![0.0; Self::NELEM],
            tp_errors: std::array::from_fn(|_| vec![1.0; Self::NELEM]),
        }
    }

    /// The error curve of `metric`.
    pub fn error(&self, metric: TpMetric) -> &[f64] {
        &self.tp_errors[metric.index()]
    }

    /// Index of the last recall point with a non-zero confidence (0 when there is none): the
    /// highest recall reached.
    pub fn max_recall_ind(&self) -> usize {
        self.confidence.iter().rposition(|&c| c != 0.0).unwrap_or(0)
    }
}

/// The inputs of every (class, threshold) accumulation, indexed once.
pub(crate) struct Prepared<'a> {
    gt: Vec<&'a [EvalBox]>,
    /// [class][gt sample] -> indices of that class's boxes in the sample, in order.
    gt_of_class: Vec<Vec<Vec<usize>>>,
    npos: Vec<usize>,
    /// [class] -> (prediction, its ground-truth sample) in `pred.all()` order.
    preds: Vec<Vec<(&'a EvalBox, Option<usize>)>>,
    /// [class] -> visiting order into `preds[class]`.
    order: Vec<Vec<usize>>,
    half_period: Vec<bool>,
}

/// Scores compared as Python compares floats (-0 equals 0), totally ordered (NaN, which
/// validation rejects, sorts by its bits instead of breaking the sort).
fn score_key(s: f64) -> f64 {
    if s == 0.0 { 0.0 } else { s }
}

impl<'a> Prepared<'a> {
    pub(crate) fn new(gt: &'a EvalBoxes, pred: &'a EvalBoxes, cfg: &DetectionConfig) -> Self {
        let nc = cfg.class_range.len();
        let gt_samples: Vec<&[EvalBox]> = gt.iter().map(|(_, b)| b).collect();
        let mut gt_of_class = vec![vec![Vec::new(); gt_samples.len()]; nc];
        let mut npos = vec![0usize; nc];
        for (s, boxes) in gt_samples.iter().enumerate() {
            for (i, b) in boxes.iter().enumerate() {
                if let Some(c) = cfg.class_index(&b.detection_name) {
                    gt_of_class[c][s].push(i);
                    npos[c] += 1;
                }
            }
        }
        let mut preds: Vec<Vec<(&EvalBox, Option<usize>)>> = vec![Vec::new(); nc];
        for (token, boxes) in pred.iter() {
            // As the devkit, a box is matched in the sample its own token names; that is the
            // sample it is listed under once validated, looked up once per sample.
            let listed = gt.position(token);
            for b in boxes {
                if let Some(c) = cfg.class_index(&b.detection_name) {
                    let s = if *b.sample_token == *token {
                        listed
                    } else {
                        gt.position(&b.sample_token)
                    };
                    preds[c].push((b, s));
                }
            }
        }
        // Sorting (score, position) pairs held contiguously: descending score, equal scores by
        // descending position.
        let order = preds
            .par_iter()
            .map(|p| {
                let mut keys: Vec<(f64, usize)> = p
                    .iter()
                    .enumerate()
                    .map(|(i, (b, _))| (score_key(b.detection_score), i))
                    .collect();
                keys.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(b.1.cmp(&a.1)));
                keys.into_iter().map(|(_, i)| i).collect()
            })
            .collect();
        let half_period = cfg
            .class_names()
            .map(|c| cfg.half_period_classes.iter().any(|h| h == c))
            .collect();
        Self {
            gt: gt_samples,
            gt_of_class,
            npos,
            preds,
            order,
            half_period,
        }
    }

    /// The devkit's `accumulate` for class `class` (index into the config's classes).
    pub(crate) fn accumulate(&self, class: usize, dist_th: f64) -> MetricData {
        let npos = self.npos[class];
        if npos == 0 {
            return MetricData::no_predictions();
        }
        let period = if self.half_period[class] {
            PI
        } else {
            2.0 * PI
        };
        let cands = &self.gt_of_class[class];
        let mut taken: Vec<Vec<bool>> = cands.iter().map(|v| vec![false; v.len()]).collect();
        let preds = &self.preds[class];
        let n = preds.len();
        let mut is_tp = Vec::with_capacity(n);
        let mut conf = Vec::with_capacity(n);
        let mut match_conf = Vec::new();
        let mut errs: [Vec<f64>; 5] = Default::default();
        for &k in &self.order[class] {
            let (p, sample) = preds[k];
            let mut best: Option<(usize, usize)> = None;
            let mut min_dist = f64::INFINITY;
            if let Some(s) = sample {
                for (slot, &gi) in cands[s].iter().enumerate() {
                    if taken[s][slot] {
                        continue;
                    }
                    let d = center_distance(&self.gt[s][gi], p);
                    if d < min_dist {
                        min_dist = d;
                        best = Some((s, slot));
                    }
                }
            }
            conf.push(p.detection_score);
            match best {
                Some((s, slot)) if min_dist < dist_th => {
                    taken[s][slot] = true;
                    is_tp.push(true);
                    let g = &self.gt[s][cands[s][slot]];
                    errs[TpMetric::Translation.index()].push(center_distance(g, p));
                    errs[TpMetric::Velocity.index()].push(velocity_l2(g, p));
                    errs[TpMetric::Scale.index()].push(1.0 - scale_iou(g, p));
                    errs[TpMetric::Orientation.index()].push(yaw_diff(g, p, period));
                    errs[TpMetric::Attribute.index()].push(1.0 - attr_acc(g, p));
                    match_conf.push(p.detection_score);
                }
                _ => is_tp.push(false),
            }
        }
        if match_conf.is_empty() {
            return MetricData::no_predictions();
        }

        let (mut tp, mut fp) = (0.0f64, 0.0f64);
        let mut prec = Vec::with_capacity(n);
        let mut rec = Vec::with_capacity(n);
        for &t in &is_tp {
            if t {
                tp += 1.0;
            } else {
                fp += 1.0;
            }
            prec.push(tp / (fp + tp));
            rec.push(tp / npos as f64);
        }
        let recall = linspace_unit(MetricData::NELEM);
        let precision = interp(&recall, &rec, &prec, None, Some(0.0));
        let confidence = interp(&recall, &rec, &conf, None, Some(0.0));

        // Running means over matches (in visiting order) resampled at the confidence of each
        // recall point; reversed because interpolation needs increasing abscissae.
        let conf_rev: Vec<f64> = confidence.iter().rev().copied().collect();
        let match_conf_rev: Vec<f64> = match_conf.iter().rev().copied().collect();
        let tp_errors = errs.map(|e| {
            let tmp_rev: Vec<f64> = cummean(&e).into_iter().rev().collect();
            let mut r = interp(&conf_rev, &match_conf_rev, &tmp_rev, None, None);
            r.reverse();
            r
        });
        MetricData {
            recall,
            precision,
            confidence,
            tp_errors,
        }
    }
}

/// The devkit's `calc_ap`: mean over the recall points above `min_recall` of the precision in
/// excess of `min_precision`, normalised to [0, 1].
pub fn calc_ap(md: &MetricData, min_recall: f64, min_precision: f64) -> f64 {
    let first = (py_round(100.0 * min_recall) + 1).max(0) as usize;
    let clipped: Vec<f64> = md
        .precision
        .get(first..)
        .unwrap_or(&[])
        .iter()
        .map(|&p| {
            let v = p - min_precision;
            if v < 0.0 { 0.0 } else { v }
        })
        .collect();
    mean(&clipped) / (1.0 - min_precision)
}

/// The devkit's `calc_tp`: mean of the error curve from the first recall point above
/// `min_recall` to the highest recall reached; 1 when that recall is not above `min_recall`.
pub fn calc_tp(md: &MetricData, min_recall: f64, metric: TpMetric) -> f64 {
    let first = (py_round(100.0 * min_recall) + 1).max(0) as usize;
    let last = md.max_recall_ind();
    if last < first {
        return 1.0;
    }
    mean(&md.error(metric)[first..=last])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt(s: &str, x: f64, class: &str) -> EvalBox {
        let mut b = EvalBox::new(
            s,
            [x, 0.0, 0.0],
            [2.0, 4.0, 1.5],
            [1.0, 0.0, 0.0, 0.0],
            class,
        );
        b.attribute_name = "vehicle.moving".into();
        b
    }

    fn pred(s: &str, x: f64, score: f64, class: &str) -> EvalBox {
        let mut b = gt(s, x, class);
        b.detection_score = score;
        b
    }

    fn single_class_cfg() -> DetectionConfig {
        let mut c = DetectionConfig::truckscenes_cvpr_2024();
        c.class_range.truncate(1);
        c
    }

    #[test]
    fn equal_scores_visit_later_predictions_first() {
        // Two predictions with equal score compete for one GT: the later one (index 1) is
        // visited first and takes it although the earlier one is closer.
        let mut g = EvalBoxes::new();
        g.add_boxes("a", [gt("a", 0.0, "car")]);
        let mut p = EvalBoxes::new();
        p.add_boxes(
            "a",
            [pred("a", 0.1, 0.5, "car"), pred("a", 0.9, 0.5, "car")],
        );
        let cfg = single_class_cfg();
        let prep = Prepared::new(&g, &p, &cfg);
        assert_eq!(prep.order[0], vec![1, 0]);
        let md = prep.accumulate(0, 2.0);
        // Recall reaches 1 with the first visited box and stays there with the second (a FP):
        // recall 1 repeats, so np.interp takes its last value at recall 1 (precision 0.5) and
        // the first one's (1) below it. The matched translation error is the later box's (0.9).
        // Values confirmed with truckscenes-devkit 1.2.0's `accumulate` on the same boxes.
        assert!(md.precision[..100].iter().all(|&v| v == 1.0));
        assert_eq!(md.precision[100], 0.5);
        // AP = (89 * 0.9 + 0.4) / 90 / 0.9 = 80.5 / 81.
        assert!((calc_ap(&md, 0.1, 0.1) - 80.5 / 81.0).abs() < 1e-12);
        assert!((calc_tp(&md, 0.1, TpMetric::Translation) - 0.9).abs() < 1e-12);
        // -0.0 and 0.0 tie as in Python.
        let mut p2 = EvalBoxes::new();
        p2.add_boxes(
            "a",
            [pred("a", 0.1, 0.0, "car"), pred("a", 0.9, -0.0, "car")],
        );
        assert_eq!(Prepared::new(&g, &p2, &cfg).order[0], vec![1, 0]);
    }

    #[test]
    fn strict_threshold_and_first_minimum() {
        let mut g = EvalBoxes::new();
        g.add_boxes("a", [gt("a", -1.0, "car"), gt("a", 1.0, "car")]);
        let mut p = EvalBoxes::new();
        p.add_boxes("a", [pred("a", 0.0, 0.9, "car")]);
        let cfg = single_class_cfg();
        let prep = Prepared::new(&g, &p, &cfg);
        // Distance exactly 1 is not below a 1 m threshold.
        assert_eq!(prep.accumulate(0, 1.0), MetricData::no_predictions());
        let md = prep.accumulate(0, 2.0);
        // One of two GT found: recall 0.5, precision 1 up to it, 0 after.
        assert_eq!(md.precision[50], 1.0);
        assert_eq!(md.precision[51], 0.0);
        assert_eq!(md.max_recall_ind(), 50);
        // AP = mean over points 11..=100 of max(0, p - 0.1) / 0.9 = 40 * 0.9 / 90 / 0.9.
        assert!((calc_ap(&md, 0.1, 0.1) - 40.0 / 90.0).abs() < 1e-12);
    }

    #[test]
    fn single_tp_closed_forms() {
        // One GT, one prediction 0.3 m away with score 0.8: AP 1, trans error 0.3.
        let mut g = EvalBoxes::new();
        g.add_boxes("a", [gt("a", 0.0, "car")]);
        let mut p = EvalBoxes::new();
        p.add_boxes("a", [pred("a", 0.3, 0.8, "car")]);
        let cfg = single_class_cfg();
        let md = Prepared::new(&g, &p, &cfg).accumulate(0, 0.5);
        // 90 values of 0.9 through NumPy's pairwise mean, over 0.9: 1.0000000000000004 in the
        // devkit too (`np.mean(np.full(90, 0.9)) / 0.9`).
        assert_eq!(calc_ap(&md, 0.1, 0.1), 1.0000000000000004);
        assert!((calc_tp(&md, 0.1, TpMetric::Translation) - 0.3).abs() < 1e-15);
        assert_eq!(calc_tp(&md, 0.1, TpMetric::Scale), 0.0);
        assert_eq!(calc_tp(&md, 0.1, TpMetric::Attribute), 0.0);
        assert!(md.confidence.iter().all(|&c| c == 0.8));
        // A false positive scored higher: precision 0 at recall 0 (the FP alone), 1/2 at
        // recall 1, linear in between (np.interp), so p(r) = r / 2 and
        // AP = sum_{i=21}^{100} (i / 200 - 0.1) / 81 = 16.2 / 81 = 0.2 (devkit: 0.19999999999999998).
        p.add_boxes("a", [pred("a", 30.0, 0.9, "car")]);
        let md = Prepared::new(&g, &p, &cfg).accumulate(0, 0.5);
        for (i, &v) in md.precision.iter().enumerate() {
            assert!((v - i as f64 / 200.0).abs() < 1e-15, "{i}: {v}");
        }
        assert!((calc_ap(&md, 0.1, 0.1) - 0.2).abs() < 1e-15);
    }

    #[test]
    fn gt_without_attribute_gives_nan_accuracy_then_ones() {
        let mut g = EvalBoxes::new();
        let mut b = gt("a", 0.0, "car");
        b.attribute_name = "".into();
        b.velocity = [f64::NAN; 2];
        g.add_boxes("a", [b]);
        let mut p = EvalBoxes::new();
        p.add_boxes("a", [pred("a", 0.0, 0.8, "car")]);
        let cfg = single_class_cfg();
        let md = Prepared::new(&g, &p, &cfg).accumulate(0, 0.5);
        assert_eq!(calc_tp(&md, 0.1, TpMetric::Attribute), 1.0);
        assert_eq!(calc_tp(&md, 0.1, TpMetric::Velocity), 1.0);
    }
}
