//! What an evaluation measures: classes and their ranges, matching thresholds, the TP metrics and
//! the composite score. One [`DetectionConfig`] drives both protocols (FORMATS.md sections 2-3):
//! the TruckScenes presets follow truckscenes-devkit 1.2.0 (`detection_cvpr_2024.json` and the
//! exclusions hard-coded in its `evaluate.py`), the OmniHD preset follows the OmniHD-Scenes
//! devkit (`detection_newsc_config_final.json`).

use super::error::EvalError;
use hyperdet_data::truckscenes::categories::{ATTRIBUTE_NAMES, DETECTION_CLASSES};
use serde::{Deserialize, Serialize};

/// A true-positive error measured on matched boxes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TpMetric {
    /// Planar centre distance, m.
    #[serde(rename = "trans_err")]
    Translation,
    /// 1 - IoU of the boxes aligned at a common centre and heading.
    #[serde(rename = "scale_err")]
    Scale,
    /// Smallest yaw difference, rad (period pi for the classes in
    /// [`DetectionConfig::half_period_classes`]).
    #[serde(rename = "orient_err")]
    Orientation,
    /// Planar velocity difference, m/s.
    #[serde(rename = "vel_err")]
    Velocity,
    /// 1 - attribute accuracy (ground truth without attribute is ignored).
    #[serde(rename = "attr_err")]
    Attribute,
}

impl TpMetric {
    /// The devkit's `TP_METRICS` order.
    pub const ALL: [TpMetric; 5] = [
        TpMetric::Translation,
        TpMetric::Scale,
        TpMetric::Orientation,
        TpMetric::Velocity,
        TpMetric::Attribute,
    ];

    /// The devkit's key, e.g. `trans_err`.
    pub fn key(self) -> &'static str {
        match self {
            TpMetric::Translation => "trans_err",
            TpMetric::Scale => "scale_err",
            TpMetric::Orientation => "orient_err",
            TpMetric::Velocity => "vel_err",
            TpMetric::Attribute => "attr_err",
        }
    }

    /// The per-class column name, e.g. `ATE`.
    pub fn short(self) -> &'static str {
        match self {
            TpMetric::Translation => "ATE",
            TpMetric::Scale => "ASE",
            TpMetric::Orientation => "AOE",
            TpMetric::Velocity => "AVE",
            TpMetric::Attribute => "AAE",
        }
    }

    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

/// Which boxes of a class are evaluated, by where their centre lies relative to the ego vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ClassRange {
    /// TruckScenes: planar distance from the ego pose strictly below the radius, m.
    Radius(f64),
    /// OmniHD: `|x| <= x_max` and `|y| <= y_max` in the ego frame (bounds included), m.
    Region([f64; 2]),
}

impl ClassRange {
    /// Whether a box centred at `ego_translation` is inside.
    pub fn contains(&self, ego_translation: [f64; 3]) -> bool {
        match *self {
            ClassRange::Radius(r) => {
                let [x, y, _] = ego_translation;
                (x * x + y * y).sqrt() < r
            }
            ClassRange::Region([xm, ym]) => {
                ego_translation[0].abs() <= xm && ego_translation[1].abs() <= ym
            }
        }
    }
}

/// The evaluation settings (the devkit's `DetectionConfig` plus what its code hard-codes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectionConfig {
    /// Evaluated classes, in order, with their range.
    #[serde(with = "super::ordered_map")]
    pub class_range: Vec<(String, ClassRange)>,
    /// Centre-distance matching thresholds, m (a match needs distance < threshold).
    pub dist_ths: Vec<f64>,
    /// The threshold whose matches give the TP errors; must be one of `dist_ths`.
    pub dist_th_tp: f64,
    /// Recalls up to this are ignored by AP and the TP errors.
    pub min_recall: f64,
    /// Precision below this counts as 0 in AP.
    pub min_precision: f64,
    /// Most predictions a sample may have.
    pub max_boxes_per_sample: usize,
    /// Weight of mAP in the composite score.
    pub mean_ap_weight: f64,
    /// TP errors that enter the composite score, in order.
    pub tp_metrics: Vec<TpMetric>,
    /// Classes whose orientation is only defined up to 180 degrees.
    #[serde(default)]
    pub half_period_classes: Vec<String>,
    /// TP errors that are undefined for a class (reported as NaN, left out of the means).
    #[serde(default, with = "super::ordered_map")]
    pub tp_exclusions: Vec<(String, Vec<TpMetric>)>,
    /// Attribute names a prediction may carry besides "".
    #[serde(default)]
    pub attribute_names: Vec<String>,
    /// Name of the composite score (`NDS`, `ODS`).
    pub score_name: String,
}

impl DetectionConfig {
    /// truckscenes-devkit 1.2.0 `detection_cvpr_2024`: 150 m for car, truck, bus, trailer and
    /// other_vehicle, 75 m for the other classes; thresholds 0.5, 1, 2, 4 m; TP errors at 2 m;
    /// NDS with mAP weight 5.
    pub fn truckscenes_cvpr_2024() -> Self {
        let range = |c: &str| match c {
            "car" | "truck" | "bus" | "trailer" | "other_vehicle" => 150.0,
            _ => 75.0,
        };
        Self {
            class_range: DETECTION_CLASSES
                .iter()
                .map(|c| (c.to_string(), ClassRange::Radius(range(c))))
                .collect(),
            dist_ths: vec![0.5, 1.0, 2.0, 4.0],
            dist_th_tp: 2.0,
            min_recall: 0.1,
            min_precision: 0.1,
            max_boxes_per_sample: 500,
            mean_ap_weight: 5.0,
            tp_metrics: TpMetric::ALL.to_vec(),
            half_period_classes: vec!["barrier".into(), "traffic_sign".into()],
            tp_exclusions: vec![
                (
                    "traffic_cone".into(),
                    vec![
                        TpMetric::Attribute,
                        TpMetric::Velocity,
                        TpMetric::Orientation,
                    ],
                ),
                (
                    "barrier".into(),
                    vec![TpMetric::Attribute, TpMetric::Velocity],
                ),
                ("animal".into(), vec![TpMetric::Attribute]),
                ("traffic_sign".into(), vec![TpMetric::Velocity]),
            ],
            attribute_names: ATTRIBUTE_NAMES.iter().map(|a| a.to_string()).collect(),
            score_name: "NDS".into(),
        }
    }

    /// The paper's TruckScenes protocol: the official one with every class range 50 m.
    pub fn truckscenes_within_50m() -> Self {
        let mut c = Self::truckscenes_cvpr_2024();
        for (_, r) in &mut c.class_range {
            *r = ClassRange::Radius(50.0);
        }
        c
    }

    /// OmniHD-Scenes ODS (the devkit's "NOS"): car, pedestrian, rider, large_vehicle in
    /// |x| <= 60 m, |y| <= 40 m of the ego frame; thresholds 1, 2, 3, 4 m; TP errors at 3 m;
    /// translation, scale, orientation (period 2 pi) and velocity; mAP weight 4.
    pub fn omnihd() -> Self {
        Self {
            class_range: ["car", "pedestrian", "rider", "large_vehicle"]
                .iter()
                .map(|c| (c.to_string(), ClassRange::Region([60.0, 40.0])))
                .collect(),
            dist_ths: vec![1.0, 2.0, 3.0, 4.0],
            dist_th_tp: 3.0,
            min_recall: 0.1,
            min_precision: 0.1,
            max_boxes_per_sample: 500,
            mean_ap_weight: 4.0,
            tp_metrics: vec![
                TpMetric::Translation,
                TpMetric::Scale,
                TpMetric::Orientation,
                TpMetric::Velocity,
            ],
            half_period_classes: Vec::new(),
            tp_exclusions: Vec::new(),
            attribute_names: Vec::new(),
            score_name: "ODS".into(),
        }
    }

    /// A preset by name: `detection_cvpr_2024` (alias `truckscenes`), `truckscenes_50m`,
    /// `omnihd`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "detection_cvpr_2024" | "truckscenes" => Some(Self::truckscenes_cvpr_2024()),
            "truckscenes_50m" => Some(Self::truckscenes_within_50m()),
            "omnihd" => Some(Self::omnihd()),
            _ => None,
        }
    }

    /// Class names in order.
    pub fn class_names(&self) -> impl Iterator<Item = &str> {
        self.class_range.iter().map(|(c, _)| c.as_str())
    }

    pub(crate) fn class_index(&self, name: &str) -> Option<usize> {
        self.class_range.iter().position(|(c, _)| c == name)
    }

    /// Whether `metric` is undefined for `class`.
    pub fn is_excluded(&self, class: &str, metric: TpMetric) -> bool {
        self.tp_exclusions
            .iter()
            .any(|(c, ms)| c == class && ms.contains(&metric))
    }

    /// Checks what the devkit asserts and what the computation needs, naming the field.
    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |field: &str, reason: String| {
            Err(EvalError::Config {
                field: field.into(),
                reason,
            })
        };
        if self.class_range.is_empty() {
            return bad("class_range", "no classes".into());
        }
        for (i, (c, r)) in self.class_range.iter().enumerate() {
            if self.class_range[..i].iter().any(|(d, _)| d == c) {
                return bad("class_range", format!("class {c:?} appears twice"));
            }
            let ok = match r {
                ClassRange::Radius(v) => !v.is_nan() && *v >= 0.0,
                ClassRange::Region([x, y]) => !x.is_nan() && !y.is_nan() && *x >= 0.0 && *y >= 0.0,
            };
            if !ok {
                return bad(
                    &format!("class_range.{c}"),
                    format!("{r:?} is not a non-negative range"),
                );
            }
        }
        if self.dist_ths.is_empty() {
            return bad("dist_ths", "no thresholds".into());
        }
        if let Some(t) = self.dist_ths.iter().find(|t| !(t.is_finite() && **t > 0.0)) {
            return bad("dist_ths", format!("{t} is not a positive distance"));
        }
        if !self.dist_ths.contains(&self.dist_th_tp) {
            return bad(
                "dist_th_tp",
                format!(
                    "{} is not one of dist_ths {:?}",
                    self.dist_th_tp, self.dist_ths
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.min_recall) {
            return bad(
                "min_recall",
                format!("{} is not in [0, 1]", self.min_recall),
            );
        }
        if !(self.min_precision >= 0.0 && self.min_precision < 1.0) {
            return bad(
                "min_precision",
                format!("{} is not in [0, 1)", self.min_precision),
            );
        }
        if !(self.mean_ap_weight.is_finite() && self.mean_ap_weight >= 0.0) {
            return bad(
                "mean_ap_weight",
                format!("{} is not a non-negative weight", self.mean_ap_weight),
            );
        }
        for (i, m) in self.tp_metrics.iter().enumerate() {
            if self.tp_metrics[..i].contains(m) {
                return bad("tp_metrics", format!("{} appears twice", m.key()));
            }
        }
        // Naming a class that is not evaluated is harmless (the devkit's hard-coded lists name
        // classes of other datasets too).
        if self
            .half_period_classes
            .iter()
            .chain(self.tp_exclusions.iter().map(|(c, _)| c))
            .any(|c| c.is_empty())
        {
            return bad(
                "half_period_classes / tp_exclusions",
                "empty class name".into(),
            );
        }
        if self.score_name.is_empty() {
            return bad("score_name", "empty".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_devkit_configs() {
        let c = DetectionConfig::truckscenes_cvpr_2024();
        c.validate().unwrap();
        let names: Vec<&str> = c.class_names().collect();
        assert_eq!(names, DETECTION_CLASSES);
        assert_eq!(c.class_range[0].1, ClassRange::Radius(150.0));
        assert_eq!(c.class_range[4].1, ClassRange::Radius(150.0));
        assert_eq!(c.class_range[5].1, ClassRange::Radius(75.0));
        assert_eq!(c.dist_ths, [0.5, 1.0, 2.0, 4.0]);
        assert!(c.is_excluded("traffic_cone", TpMetric::Orientation));
        assert!(!c.is_excluded("traffic_sign", TpMetric::Orientation));
        let f = DetectionConfig::truckscenes_within_50m();
        assert!(
            f.class_range
                .iter()
                .all(|(_, r)| *r == ClassRange::Radius(50.0))
        );
        let o = DetectionConfig::omnihd();
        o.validate().unwrap();
        assert_eq!(o.tp_metrics.len(), 4);
        assert!(o.class_range[0].1.contains([60.0, -40.0, 3.0]));
        assert!(!o.class_range[0].1.contains([60.01, 0.0, 0.0]));
        assert!(!ClassRange::Radius(50.0).contains([50.0, 0.0, 0.0]));
    }

    #[test]
    fn config_round_trips_through_json_in_order() {
        let c = DetectionConfig::truckscenes_cvpr_2024();
        let s = serde_json::to_string(&c).unwrap();
        assert!(
            s.starts_with(r#"{"class_range":{"car":150.0,"truck":150.0"#),
            "{s}"
        );
        let back: DetectionConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        let o = serde_json::to_string(&DetectionConfig::omnihd()).unwrap();
        assert!(o.contains(r#""car":[60.0,40.0]"#), "{o}");
    }

    #[test]
    fn invalid_configs_name_the_field() {
        let mut c = DetectionConfig::truckscenes_cvpr_2024();
        c.dist_th_tp = 3.0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("dist_th_tp"), "{e}");
        let mut c = DetectionConfig::truckscenes_cvpr_2024();
        c.min_precision = 1.0;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("min_precision")
        );
    }
}
