//! Input-quality metrics of a radar cloud against the keyframe's LiDAR and boxes (paper
//! Table 2, ALGORITHMS.md section 8):
//! - unsupported ratio: the share of radar returns with no LiDAR point within `delta`;
//! - radar-LiDAR F-score at `delta`: precision = returns with a LiDAR point within `delta`,
//!   recall = LiDAR points with a return within `delta`, harmonic mean;
//! - FG/Box: mean number of returns inside a GT box;
//! - FG ratio: the share of returns inside GT boxes.
//!
//! Conventions (ours; the paper does not state them): radar is the prediction, so precision =
//! 1 - unsupported ratio and recall is on the LiDAR side (the paper's Table 2 decomposes
//! consistently: P = 0.565 -> 0.588 with R = 0.807 -> 0.800); counts are pooled over all frames
//! before dividing; the reference LiDAR is the Patchwork++ nonground keyframe LiDAR of every
//! channel ([`LidarReference::Nonground`], the default: radar ground clutter is not counted as
//! LiDAR-supported, and the recall is not dominated by road points), or every LiDAR point
//! ([`LidarReference::All`]); boxes are those the evaluator keeps (detection class, at least one
//! LiDAR or radar point). By default every return, LiDAR point and box counts, at any range
//! (`max_range = None`): Table 2 measures the refinement's input, not the detector's 50 m
//! evaluation range, and only at full range do the synthetic world's accumulated-cloud figures
//! land near the paper's (README "Input quality"). `delta` defaults to 2 m: at the median
//! range of real returns (~75 m, FORMATS.md) a 1 deg elevation error alone is 1.3 m.

use crate::box_index::BoxIndex;
use crate::cloud::{HyperCloud, Origin};
use crate::dataset::Frame;
use crate::metrics::PointIndex;

/// Which keyframe LiDAR points the radar is referenced to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LidarReference {
    /// Every LiDAR point within range, ground included.
    All,
    /// The Patchwork++ nonground points within range (the targets' ground removal).
    #[default]
    Nonground,
}

/// Parameters of the input-quality metrics.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QualityConfig {
    /// Support distance, metres.
    pub delta: f32,
    /// Horizontal range from the ego considered, metres; `None` (the default): everything.
    pub max_range: Option<f32>,
    pub lidar_reference: LidarReference,
}

impl Default for QualityConfig {
    fn default() -> Self {
        Self {
            delta: 2.0,
            max_range: None,
            lidar_reference: LidarReference::default(),
        }
    }
}

/// Counts of one frame (or pooled over many).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct QualityCounts {
    pub returns: usize,
    pub supported_returns: usize,
    pub lidar_points: usize,
    pub covered_lidar_points: usize,
    pub boxes: usize,
    pub returns_in_boxes: usize,
    /// Sum over boxes of the returns inside each (a return in two boxes counts twice).
    pub box_return_sum: usize,
}

impl std::ops::AddAssign for QualityCounts {
    fn add_assign(&mut self, o: Self) {
        self.returns += o.returns;
        self.supported_returns += o.supported_returns;
        self.lidar_points += o.lidar_points;
        self.covered_lidar_points += o.covered_lidar_points;
        self.boxes += o.boxes;
        self.returns_in_boxes += o.returns_in_boxes;
        self.box_return_sum += o.box_return_sum;
    }
}

/// The four figures of Table 2, and the two terms of the F-score.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Quality {
    pub unsupported_ratio: f64,
    pub f_score: f64,
    /// Returns with a LiDAR point within delta (= 1 - unsupported ratio).
    pub precision: f64,
    /// LiDAR points with a return within delta.
    pub recall: f64,
    pub fg_per_box: f64,
    pub fg_ratio: f64,
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

impl QualityCounts {
    pub fn quality(&self) -> Quality {
        let p = ratio(self.supported_returns, self.returns);
        let r = ratio(self.covered_lidar_points, self.lidar_points);
        Quality {
            unsupported_ratio: if self.returns == 0 { 0.0 } else { 1.0 - p },
            f_score: if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            },
            precision: p,
            recall: r,
            fg_per_box: ratio(self.box_return_sum, self.boxes),
            fg_ratio: ratio(self.returns_in_boxes, self.returns),
        }
    }
}

fn within(p: &[f32; 3], r: Option<f32>) -> bool {
    r.is_none_or(|r| p[0] * p[0] + p[1] * p[1] <= r * r)
}

/// The keyframe LiDAR within range, in the ego frame.
pub fn lidar_in_range(frame: &Frame, max_range: Option<f32>) -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    for s in &frame.lidar {
        let m = super::accumulate::affine_f32(&s.meta.key_from_sensor(&frame.global_from_ego));
        out.extend(
            s.cloud
                .xyz
                .iter()
                .map(|p| super::accumulate::apply(&m, *p))
                .filter(|p| within(p, max_range)),
        );
    }
    out
}

/// The reference LiDAR of `cfg.lidar_reference` within range, in the ego frame; the ground
/// removal (for [`LidarReference::Nonground`]) is the targets' (`targets` gives its parameters).
pub fn lidar_reference(
    frame: &Frame,
    cfg: &QualityConfig,
    targets: &super::TargetConfig,
) -> Result<Vec<[f32; 3]>, crate::ground::GroundError> {
    Ok(match cfg.lidar_reference {
        LidarReference::All => lidar_in_range(frame, cfg.max_range),
        LidarReference::Nonground => {
            let t = super::TargetConfig {
                ground_removal: true,
                ..targets.clone()
            };
            let lk = super::pseudo_radar::lidar_nonground(frame, &t)?;
            lk.xyz
                .iter()
                .zip(&lk.nonground)
                .filter(|(p, ng)| **ng && within(p, cfg.max_range))
                .map(|(p, _)| *p)
                .collect()
        }
    })
}

/// Counts for one frame's measured returns (pseudo and generated points are ignored) against
/// its LiDAR (`lidar`, from [`lidar_in_range`]) and annotations.
pub fn frame_counts(
    frame: &Frame,
    cloud: &HyperCloud,
    lidar: &[[f32; 3]],
    cfg: &QualityConfig,
) -> QualityCounts {
    let radar: Vec<[f32; 3]> = cloud
        .points
        .iter()
        .filter(|p| p.origin == Origin::Measured && within(&p.xyz, cfg.max_range))
        .map(|p| p.xyz)
        .collect();
    let lidar_index = PointIndex::new(lidar);
    let radar_index = PointIndex::new(&radar);
    let d2 = cfg.delta * cfg.delta;
    let near =
        |idx: &PointIndex, p: &[f32; 3]| idx.nearest(*p).is_some_and(|(_, dist2)| dist2 <= d2);
    let supported = radar.iter().filter(|p| near(&lidar_index, p)).count();
    let covered = lidar.iter().filter(|p| near(&radar_index, p)).count();
    let boxes: Vec<_> = frame
        .annotations
        .iter()
        .filter(|a| {
            a.class.is_some()
                && a.num_lidar_pts + a.num_radar_pts > 0
                && cfg
                    .max_range
                    .is_none_or(|r| a.box_ego.center.x.hypot(a.box_ego.center.y) <= f64::from(r))
        })
        .map(|a| a.box_ego)
        .collect();
    let n_boxes = boxes.len();
    let index = BoxIndex::new(boxes);
    let mut in_boxes = 0;
    let mut sum = 0;
    for p in &radar {
        let mut n = 0;
        index.for_each_containing(p.map(f64::from), |_| n += 1);
        sum += n;
        in_boxes += usize::from(n > 0);
    }
    QualityCounts {
        returns: radar.len(),
        supported_returns: supported,
        lidar_points: lidar.len(),
        covered_lidar_points: covered,
        boxes: n_boxes,
        returns_in_boxes: in_boxes,
        box_return_sum: sum,
    }
}
