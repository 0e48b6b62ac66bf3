//! The evaluation's result: per-class AP at every threshold, per-class TP errors, their means
//! and the composite score (the devkit's `DetectionMetrics`), as JSON and as a readable table.
//!
//! JSON has the devkit's `metrics_summary.json` shape (`label_aps`, `mean_dist_aps`, `mean_ap`,
//! `label_tp_errors`, `tp_errors`, `tp_scores`, the score under the devkit's key (`nd_score`
//! or `NOS`) and as `score` beside `score_name`, `eval_time`, `cfg`) with keys in configuration
//! order; NaN, which JSON cannot hold, is written as `null`.

use super::accumulate::{MetricData, calc_ap, calc_tp};
use super::config::{DetectionConfig, TpMetric};
use super::numpy_compat::{mean, nanmean, sum};
use super::ordered_map::Ordered;
use serde::ser::SerializeMap;
use serde::{Serialize, Serializer};
use std::fmt::Write;

/// The results of one class.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassSummary {
    pub name: String,
    /// (distance threshold, AP), in the config's threshold order.
    pub ap: Vec<(f64, f64)>,
    /// Mean AP over the thresholds.
    pub mean_ap: f64,
    /// (metric, error) for the config's TP metrics; NaN where the metric is excluded.
    pub tp_errors: Vec<(TpMetric, f64)>,
}

/// The metrics of one evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// `NDS` or `ODS`.
    pub score_name: String,
    /// Mean over classes of the per-class mean AP.
    pub mean_ap: f64,
    /// `(w mAP + sum over TP metrics of max(0, 1 - err)) / (w + number of TP metrics)`.
    pub score: f64,
    /// Per class, in config order.
    pub classes: Vec<ClassSummary>,
    /// NaN-mean over classes of each TP error (NaN when every class is NaN).
    pub tp_errors: Vec<(TpMetric, f64)>,
    /// `max(0, 1 - err)` of each mean TP error (0 for NaN, as Python's `max(0.0, nan)`).
    pub tp_scores: Vec<(TpMetric, f64)>,
    /// Seconds spent in accumulation and metric computation.
    pub eval_time_s: f64,
    pub cfg: DetectionConfig,
}

impl Summary {
    /// Builds the summary from the accumulated data: `md(class, threshold)` for every class of
    /// `cfg` at every threshold of `cfg.dist_ths` and at `cfg.dist_th_tp`.
    pub(crate) fn from_metric_data<'m>(
        cfg: &DetectionConfig,
        md: impl Fn(usize, f64) -> &'m MetricData,
        eval_time_s: f64,
    ) -> Self {
        let classes: Vec<ClassSummary> = cfg
            .class_names()
            .enumerate()
            .map(|(c, name)| {
                let ap: Vec<(f64, f64)> = cfg
                    .dist_ths
                    .iter()
                    .map(|&t| (t, calc_ap(md(c, t), cfg.min_recall, cfg.min_precision)))
                    .collect();
                let aps: Vec<f64> = ap.iter().map(|a| a.1).collect();
                let tp = md(c, cfg.dist_th_tp);
                let tp_errors = cfg
                    .tp_metrics
                    .iter()
                    .map(|&m| {
                        let e = if cfg.is_excluded(name, m) {
                            f64::NAN
                        } else {
                            calc_tp(tp, cfg.min_recall, m)
                        };
                        (m, e)
                    })
                    .collect();
                ClassSummary {
                    name: name.to_string(),
                    mean_ap: mean(&aps),
                    ap,
                    tp_errors,
                }
            })
            .collect();
        let class_means: Vec<f64> = classes.iter().map(|c| c.mean_ap).collect();
        let mean_ap = mean(&class_means);
        let tp_errors: Vec<(TpMetric, f64)> = cfg
            .tp_metrics
            .iter()
            .enumerate()
            .map(|(k, &m)| {
                let per_class: Vec<f64> = classes.iter().map(|c| c.tp_errors[k].1).collect();
                (m, nanmean(&per_class))
            })
            .collect();
        let tp_scores: Vec<(TpMetric, f64)> = tp_errors
            .iter()
            .map(|&(m, e)| {
                let s = 1.0 - e;
                (m, if s > 0.0 { s } else { 0.0 })
            })
            .collect();
        let scores: Vec<f64> = tp_scores.iter().map(|s| s.1).collect();
        let score = (cfg.mean_ap_weight * mean_ap + sum(&scores))
            / (cfg.mean_ap_weight + tp_scores.len() as f64);
        Summary {
            score_name: cfg.score_name.clone(),
            mean_ap,
            score,
            classes,
            tp_errors,
            tp_scores,
            eval_time_s,
            cfg: cfg.clone(),
        }
    }

    /// The results of class `name`.
    pub fn class(&self, name: &str) -> Option<&ClassSummary> {
        self.classes.iter().find(|c| c.name == name)
    }

    /// AP of `class` at threshold `dist_th`.
    pub fn ap(&self, class: &str, dist_th: f64) -> Option<f64> {
        self.class(class)?
            .ap
            .iter()
            .find(|a| a.0 == dist_th)
            .map(|a| a.1)
    }

    /// TP error `metric` of `class`.
    pub fn tp_error(&self, class: &str, metric: TpMetric) -> Option<f64> {
        self.class(class)?
            .tp_errors
            .iter()
            .find(|e| e.0 == metric)
            .map(|e| e.1)
    }

    /// The class mean of TP error `metric`.
    pub fn mean_tp_error(&self, metric: TpMetric) -> Option<f64> {
        self.tp_errors.iter().find(|e| e.0 == metric).map(|e| e.1)
    }

    /// The key under which the devkit's `metrics_summary.json` holds the composite score:
    /// `nd_score` (TruckScenes, NDS) or `NOS` (the OmniHD devkit's name for ODS).
    pub fn devkit_score_key(&self) -> Option<&'static str> {
        match self.score_name.as_str() {
            "NDS" => Some("nd_score"),
            "ODS" => Some("NOS"),
            _ => None,
        }
    }

    /// The summary as pretty JSON (NaN as `null`).
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).expect("a summary always serialises")
    }

    /// A readable table: the headline numbers, then one row per class with its mean AP, its
    /// AP at every threshold and its TP errors.
    pub fn render(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "mAP: {:.4}", self.mean_ap);
        for (m, e) in &self.tp_errors {
            let _ = writeln!(s, "m{}: {:.4}", m.short(), e);
        }
        let _ = writeln!(s, "{}: {:.4}", self.score_name, self.score);
        let _ = writeln!(s, "Eval time: {:.3}s", self.eval_time_s);
        let _ = writeln!(s);
        let _ = write!(s, "{:<16} {:>6}", "Object Class", "AP");
        for (t, _) in self.classes.first().map(|c| c.ap.as_slice()).unwrap_or(&[]) {
            let _ = write!(s, " {:>7}", format!("AP@{t}"));
        }
        for (m, _) in &self.tp_errors {
            let _ = write!(s, " {:>6}", m.short());
        }
        let _ = writeln!(s);
        for c in &self.classes {
            let _ = write!(s, "{:<16} {:>6.3}", c.name, c.mean_ap);
            for (_, ap) in &c.ap {
                let _ = write!(s, " {ap:>7.3}");
            }
            for (_, e) in &c.tp_errors {
                if e.is_nan() {
                    let _ = write!(s, " {:>6}", "n/a");
                } else {
                    let _ = write!(s, " {e:>6.3}");
                }
            }
            let _ = writeln!(s);
        }
        s
    }
}

/// A float key as Python's `str(float)` writes a threshold (`0.5`, `1.0`).
fn threshold_key(t: f64) -> String {
    format!("{t:?}")
}

impl Serialize for Summary {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let metric_map = |v: &[(TpMetric, f64)]| -> Vec<(String, f64)> {
            v.iter().map(|(m, e)| (m.key().to_string(), *e)).collect()
        };
        let label_aps: Vec<(String, Vec<(String, f64)>)> = self
            .classes
            .iter()
            .map(|c| {
                (
                    c.name.clone(),
                    c.ap.iter().map(|(t, a)| (threshold_key(*t), *a)).collect(),
                )
            })
            .collect();
        let label_aps: Vec<(String, Ordered<f64>)> = label_aps
            .iter()
            .map(|(c, v)| (c.clone(), Ordered(v)))
            .collect();
        let mean_dist_aps: Vec<(String, f64)> = self
            .classes
            .iter()
            .map(|c| (c.name.clone(), c.mean_ap))
            .collect();
        let label_tp: Vec<(String, Vec<(String, f64)>)> = self
            .classes
            .iter()
            .map(|c| (c.name.clone(), metric_map(&c.tp_errors)))
            .collect();
        let label_tp: Vec<(String, Ordered<f64>)> = label_tp
            .iter()
            .map(|(c, v)| (c.clone(), Ordered(v)))
            .collect();
        let tp_errors = metric_map(&self.tp_errors);
        let tp_scores = metric_map(&self.tp_scores);
        let mut m = s.serialize_map(None)?;
        m.serialize_entry("label_aps", &Ordered(&label_aps))?;
        m.serialize_entry("mean_dist_aps", &Ordered(&mean_dist_aps))?;
        m.serialize_entry("mean_ap", &self.mean_ap)?;
        m.serialize_entry("label_tp_errors", &Ordered(&label_tp))?;
        m.serialize_entry("tp_errors", &Ordered(&tp_errors))?;
        m.serialize_entry("tp_scores", &Ordered(&tp_scores))?;
        m.serialize_entry("score_name", &self.score_name)?;
        m.serialize_entry("score", &self.score)?;
        if let Some(key) = self.devkit_score_key() {
            m.serialize_entry(key, &self.score)?;
        }
        m.serialize_entry("eval_time", &self.eval_time_s)?;
        m.serialize_entry("cfg", &self.cfg)?;
        m.end()
    }
}
