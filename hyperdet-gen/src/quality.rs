//! Foreground generation quality, the metrics of the paper's Table 3, left (Sec. 4.1 protocol
//! (2), Sec. 4.2, Sec. 4.3 "Enhancement Target, Resolution"; ALGORITHMS.md section 8): the
//! generated foreground against the LiDAR-guided pseudo-radar target foreground, per keyframe,
//! then averaged over keyframes.
//!
//! Convention (state it next to every number):
//! - foreground of a cloud = its points inside at least one of the keyframe's annotated boxes
//!   (boundary included; [`BoxIndex`] over [`Box3::contains`], the project's one point-in-box
//!   test), with the boxes grown by [`QualityConfig::box_margin`] (keep it equal to the target
//!   building's `box_margin`, default 0, so the target's pseudo points all count), and, with
//!   [`QualityConfig::within_extent`] (default), inside the views' extent: the generator
//!   cannot place points beyond it, and target foreground out there (TruckScenes' boxes reach
//!   far past 50 m) would only measure the extent, not the generation;
//! - prediction `P` = foreground of `P^ = P~ + F^` (measured and generated points), and, scored
//!   apart, the generated foreground `F^` alone (its generated points inside the boxes);
//! - target `G` = foreground of `P_tar` under [`QualityConfig::target`] (default measured and
//!   pseudo points, the paper's final target);
//! - the "condition alone" sanity figure: `P` = foreground of `P~` (the target cloud's
//!   measured returns) against the same `G`, i.e. what the refined radar has before generation;
//! - metrics from [`hyperdet_data::metrics::set_metrics`]: `CD = mean_g d(g, P) + mean_p d(p, G)`
//!   (unsquared, summed), `CD-L2 = mean_g d(g, P)^2 + mean_p d(p, G)^2` (squared, summed; m^2),
//!   `HD = max(max_g d(g, P), max_p d(p, G))`, F-score at `tau` (precision on `P`, recall on
//!   `G`, inclusive) and at 0.25, 0.5 and 1 m ([`hyperdet_data::metrics::F_TAUS`]), metres;
//! - averaging: keyframes whose target foreground is empty have nothing to compare and are
//!   left out (counted); CD and HD are averaged over the keyframes where they are defined (an
//!   empty prediction against a non-empty target has none: counted), precision, recall and F
//!   over every compared keyframe (an empty prediction scores 0).

use crate::views::{TargetSetting, ViewConfig};
use hyperdet_data::box_index::BoxIndex;
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::geometry::Box3;
use hyperdet_data::metrics::{MetricsError, SetMetrics, set_metrics};

/// Parameters of the Table 3 metrics.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QualityConfig {
    /// F-score threshold, metres. The paper does not give its value ("a fixed matching
    /// threshold", Sec. 4.1); 0.5 m is our choice: about two BEV cells at the paper's 512 px
    /// over 100 m (0.195 m), a third of a cell at 64 px.
    pub tau: f32,
    /// Growth of every box (width, length and height), metres; target building's default is 0.
    pub box_margin: f64,
    /// Which points of `P_tar` are the target. Keep the default (the paper's final target) to
    /// compare rows trained under different target settings against the same reference.
    pub target: TargetSetting,
    /// Count only points inside the views' extent ([`ViewConfig`]) as foreground.
    pub within_extent: bool,
}

impl Default for QualityConfig {
    fn default() -> Self {
        Self {
            tau: 0.5,
            box_margin: 0.0,
            target: TargetSetting::FgPlusRadar,
            within_extent: true,
        }
    }
}

/// Why the metrics could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QualityError {
    #[error("quality config: {key}: {reason}")]
    Config { key: &'static str, reason: String },
    #[error(transparent)]
    Views(#[from] crate::views::ViewError),
    #[error("{cloud} cloud: {source}")]
    Metrics {
        cloud: &'static str,
        #[source]
        source: MetricsError,
    },
}

impl QualityConfig {
    /// Checks the values; the error names the key (relative to this struct).
    pub fn check(&self) -> Result<(), QualityError> {
        if !(self.tau.is_finite() && self.tau > 0.0) {
            return Err(QualityError::Config {
                key: "tau",
                reason: format!("{} must be a positive number of metres", self.tau),
            });
        }
        if !(self.box_margin.is_finite() && self.box_margin >= 0.0) {
            return Err(QualityError::Config {
                key: "box_margin",
                reason: format!(
                    "{} must be a non-negative number of metres",
                    self.box_margin
                ),
            });
        }
        Ok(())
    }
}

/// The points of `cloud` whose origin `select` accepts, that lie inside a box of `boxes` and,
/// when `extent` is given, inside that view extent.
pub fn foreground(
    cloud: &HyperCloud,
    boxes: &BoxIndex,
    extent: Option<&ViewConfig>,
    select: impl Fn(Origin) -> bool,
) -> Vec<[f32; 3]> {
    cloud
        .points
        .iter()
        .filter(|p| {
            select(p.origin)
                && extent.is_none_or(|e| e.cell(p.xyz).is_some())
                && boxes.any_contains(p.xyz.map(f64::from))
        })
        .map(|p| p.xyz)
        .collect()
}

/// The metrics of one keyframe.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameQuality {
    /// Target foreground points `|G|`.
    pub target_points: usize,
    /// Prediction foreground points `|P|` (measured + generated inside boxes).
    pub predicted_points: usize,
    /// Of those, generated.
    pub generated_points: usize,
    /// Condition foreground points (measured inside boxes).
    pub condition_points: usize,
    /// Foreground of `P^ = P~ + F^` against `G`.
    pub generated: SetMetrics,
    /// The generated foreground `F^` alone against `G`.
    pub generated_only: SetMetrics,
    /// Foreground of `P~` against `G`.
    pub condition: SetMetrics,
}

/// Table 3 metrics of one keyframe: `hyper` is `P^` (from recovery), `target` the keyframe's
/// `P_tar` (refine cache), `boxes` its annotated boxes in the ego frame (those the target was
/// built from: the annotations with a class, without the excluded categories), `views` the
/// extent the generator worked in.
pub fn frame_quality(
    hyper: &HyperCloud,
    target: &HyperCloud,
    boxes: &[Box3],
    views: &ViewConfig,
    cfg: &QualityConfig,
) -> Result<FrameQuality, QualityError> {
    cfg.check()?;
    views.check()?;
    let extent = cfg.within_extent.then_some(views);
    let boxes = BoxIndex::new(
        boxes
            .iter()
            .map(|b| {
                let mut g = *b;
                g.wlh.add_scalar_mut(cfg.box_margin);
                g
            })
            .collect(),
    );
    let g = foreground(target, &boxes, extent, |o| cfg.target.includes(o));
    let p = foreground(hyper, &boxes, extent, |o| {
        matches!(o, Origin::Measured | Origin::Generated)
    });
    let c = foreground(target, &boxes, extent, |o| o == Origin::Measured);
    let f = foreground(hyper, &boxes, extent, |o| o == Origin::Generated);
    let err = |cloud| move |source| QualityError::Metrics { cloud, source };
    Ok(FrameQuality {
        target_points: g.len(),
        predicted_points: p.len(),
        generated_points: f.len(),
        condition_points: c.len(),
        generated: set_metrics(&g, &p, cfg.tau).map_err(err("hyper"))?,
        generated_only: set_metrics(&g, &f, cfg.tau).map_err(err("generated"))?,
        condition: set_metrics(&g, &c, cfg.tau).map_err(err("target"))?,
    })
}

/// Metrics averaged over keyframes (module docs for which keyframes count).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MeanMetrics {
    /// Mean CD over `defined` keyframes, `None` when there is none.
    pub chamfer: Option<f64>,
    /// Mean CD-L2 (squared distances) over `defined` keyframes.
    pub chamfer_l2: Option<f64>,
    /// Mean HD over `defined` keyframes.
    pub hausdorff: Option<f64>,
    /// Keyframes where CD and HD are defined (non-empty prediction).
    pub defined: usize,
    pub precision: f64,
    pub recall: f64,
    /// Mean of the per-keyframe F-scores (not the F of the mean precision and recall).
    pub f_score: f64,
    pub tau: f32,
    /// Mean per-keyframe F-scores at 0.25, 0.5 and 1 m ([`hyperdet_data::metrics::F_TAUS`]).
    pub f_at: [f64; 3],
}

/// Table 3 over a split.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct QualitySummary {
    /// Keyframes compared (non-empty target foreground).
    pub frames: usize,
    /// Keyframes left out because their target foreground is empty.
    pub empty_target: usize,
    /// Foreground of `P^ = P~ + F^` against the target.
    pub generated: MeanMetrics,
    /// The generated foreground `F^` alone against the target.
    pub generated_only: MeanMetrics,
    /// Foreground of `P~` against the target (what generation starts from).
    pub condition: MeanMetrics,
}

fn mean_of<'a>(ms: impl Iterator<Item = &'a SetMetrics> + Clone, tau: f32) -> MeanMetrics {
    let n = ms.clone().count();
    let defined: Vec<(f64, f64, f64)> = ms
        .clone()
        .filter_map(|m| Some((m.chamfer?, m.hausdorff?, m.chamfer_l2?)))
        .collect();
    let avg =
        |it: &mut dyn Iterator<Item = f64>, n: usize| (n > 0).then(|| it.sum::<f64>() / n as f64);
    let d = defined.len();
    MeanMetrics {
        chamfer: avg(&mut defined.iter().map(|x| x.0), d),
        chamfer_l2: avg(&mut defined.iter().map(|x| x.2), d),
        hausdorff: avg(&mut defined.iter().map(|x| x.1), d),
        defined: d,
        precision: avg(&mut ms.clone().map(|m| m.precision), n).unwrap_or(0.0),
        recall: avg(&mut ms.clone().map(|m| m.recall), n).unwrap_or(0.0),
        f_score: avg(&mut ms.clone().map(|m| m.f_score), n).unwrap_or(0.0),
        tau,
        f_at: [0, 1, 2].map(|k| avg(&mut ms.clone().map(|m| m.f_at[k]), n).unwrap_or(0.0)),
    }
}

/// Averages per-keyframe metrics computed at `tau`.
pub fn summarize(frames: &[FrameQuality], tau: f32) -> QualitySummary {
    let kept: Vec<&FrameQuality> = frames.iter().filter(|f| f.target_points > 0).collect();
    QualitySummary {
        frames: kept.len(),
        empty_target: frames.len() - kept.len(),
        generated: mean_of(kept.iter().map(|f| &f.generated), tau),
        generated_only: mean_of(kept.iter().map(|f| &f.generated_only), tau),
        condition: mean_of(kept.iter().map(|f| &f.condition), tau),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hyperdet_data::cloud::HyperPoint;

    fn pt(xyz: [f32; 3], origin: Origin) -> HyperPoint {
        HyperPoint {
            xyz,
            origin,
            ..Default::default()
        }
    }

    fn cloud(points: Vec<HyperPoint>) -> HyperCloud {
        HyperCloud {
            points,
            ..Default::default()
        }
    }

    /// [`frame_quality`] in the default views.
    fn fq(
        h: &HyperCloud,
        t: &HyperCloud,
        b: &[Box3],
        cfg: &QualityConfig,
    ) -> Result<FrameQuality, QualityError> {
        frame_quality(h, t, b, &ViewConfig::default(), cfg)
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-6
    }

    /// x in [8, 12], y in [-1, 1], z in [0, 2].
    fn boxes() -> Vec<Box3> {
        vec![Box3::new([10.0, 0.0, 1.0], [2.0, 4.0, 2.0], 0.0)]
    }

    fn target() -> HyperCloud {
        cloud(vec![
            pt([10.0, 0.0, 1.0], Origin::Measured),
            pt([30.0, 0.0, 0.0], Origin::Measured),
            pt([11.0, 0.0, 1.0], Origin::Pseudo),
            pt([9.0, 0.0, 1.0], Origin::Pseudo),
        ])
    }

    fn hyper() -> HyperCloud {
        cloud(vec![
            pt([10.0, 0.0, 1.0], Origin::Measured),
            pt([30.0, 0.0, 0.0], Origin::Measured),
            pt([11.0, 0.0, 1.0], Origin::Generated),
            pt([9.0, 0.0, 1.5], Origin::Generated),
            pt([50.0, 0.0, 0.0], Origin::Generated),
        ])
    }

    #[test]
    fn hand_computed_frame() {
        let cfg = QualityConfig::default();
        assert_eq!(cfg.tau, 0.5);
        let q = fq(&hyper(), &target(), &boxes(), &cfg).unwrap();
        // G = {(10,0,1), (11,0,1), (9,0,1)}, P = {(10,0,1), (11,0,1), (9,0,1.5)}.
        assert_eq!(
            (
                q.target_points,
                q.predicted_points,
                q.generated_points,
                q.condition_points
            ),
            (3, 3, 2, 1)
        );
        // d(g, P) = 0, 0, 0.5 and d(p, G) = 0, 0, 0.5: CD = 1/6 + 1/6, HD = 0.5.
        let m = q.generated;
        assert!(close(m.chamfer.unwrap(), 1.0 / 3.0));
        assert!(close(m.hausdorff.unwrap(), 0.5));
        // squared: (0 + 0 + 0.25) / 3 twice
        assert!(close(m.chamfer_l2.unwrap(), 0.5 / 3.0));
        // tau = 0.5 is inclusive: everything matches.
        assert_eq!((m.precision, m.recall, m.f_score), (1.0, 1.0, 1.0));
        // at 0.25 the raised point matches neither way: P = R = 2/3; at 0.5 and 1 all match.
        assert!(close(m.f_at[0], 2.0 / 3.0) && m.f_at[1] == 1.0 && m.f_at[2] == 1.0);
        // F^ alone = {(11,0,1), (9,0,1.5)}: d(g, F) = 1, 0, 0.5; d(f, G) = 0, 0.5.
        let o = q.generated_only;
        assert!(close(o.chamfer.unwrap(), 1.5 / 3.0 + 0.25));
        assert!(close(o.chamfer_l2.unwrap(), 1.25 / 3.0 + 0.125));
        assert!(close(o.hausdorff.unwrap(), 1.0));
        assert!(close(o.precision, 1.0) && close(o.recall, 2.0 / 3.0));
        // Condition C = {(10,0,1)}: d(g, C) = 0, 1, 1; d(c, G) = 0.
        let c = q.condition;
        assert!(close(c.chamfer.unwrap(), 2.0 / 3.0));
        assert!(close(c.hausdorff.unwrap(), 1.0));
        assert!(close(c.precision, 1.0) && close(c.recall, 1.0 / 3.0));
        assert!(close(c.f_score, 0.5));
        // A tighter tau: the raised point no longer matches either way.
        let tight = QualityConfig {
            tau: 0.4,
            ..Default::default()
        };
        let m = fq(&hyper(), &target(), &boxes(), &tight).unwrap().generated;
        assert!(close(m.precision, 2.0 / 3.0) && close(m.recall, 2.0 / 3.0));
        assert!(close(m.f_score, 2.0 / 3.0));
        // LiDAR foreground only as the reference: G = {(11,0,1), (9,0,1)}.
        let lidar = QualityConfig {
            target: crate::views::TargetSetting::LidarFgOnly,
            ..Default::default()
        };
        let q = fq(&hyper(), &target(), &boxes(), &lidar).unwrap();
        assert_eq!(q.target_points, 2);
        // d(g, P) = 0, 0.5; d(p, G) = 1, 0, 0.5: CD = 0.25 + 0.5.
        assert!(close(q.generated.chamfer.unwrap(), 0.75));
        assert!(close(q.generated.hausdorff.unwrap(), 1.0));
    }

    #[test]
    fn box_margin_and_summary() {
        // A pseudo point 0.2 m beyond the box's front face counts only with a margin.
        let mut t = target();
        t.points.push(pt([12.2, 0.0, 1.0], Origin::Pseudo));
        let grown = QualityConfig {
            box_margin: 0.5,
            ..Default::default()
        };
        let q0 = fq(&hyper(), &t, &boxes(), &QualityConfig::default()).unwrap();
        let q1 = fq(&hyper(), &t, &boxes(), &grown).unwrap();
        assert_eq!((q0.target_points, q1.target_points), (3, 4));
        // Three frames: the hand one, one without boxes (no target: left out), and one whose
        // prediction has no foreground (CD/HD undefined, F = 0).
        let f1 = fq(&hyper(), &target(), &boxes(), &QualityConfig::default()).unwrap();
        let f2 = fq(&hyper(), &target(), &[], &QualityConfig::default()).unwrap();
        let f3 = fq(
            &cloud(vec![pt([30.0, 0.0, 0.0], Origin::Measured)]),
            &cloud(vec![pt([10.0, 0.0, 1.0], Origin::Pseudo)]),
            &boxes(),
            &QualityConfig::default(),
        )
        .unwrap();
        assert_eq!((f2.target_points, f3.predicted_points), (0, 0));
        assert_eq!(f3.generated.chamfer, None);
        let s = summarize(&[f1, f2, f3], 0.5);
        assert_eq!((s.frames, s.empty_target), (2, 1));
        assert_eq!(s.generated.defined, 1);
        assert!(close(s.generated.chamfer.unwrap(), 1.0 / 3.0));
        assert!(close(s.generated.hausdorff.unwrap(), 0.5));
        assert!(close(s.generated.f_score, 0.5));
        // Condition: frame 1 F = 0.5, frame 3 has no measured foreground: F = 0.
        assert!(close(s.condition.f_score, 0.25));
        assert!(close(s.condition.recall, 1.0 / 6.0));
        assert_eq!(s.condition.defined, 1);
        let none = summarize(&[], 0.5);
        assert_eq!(
            (none.frames, none.generated.chamfer, none.generated.f_score),
            (0, None, 0.0)
        );
    }

    #[test]
    fn foreground_beyond_the_extent_is_left_out() {
        // A second box at x = 70 m, beyond the views' 50 m, with a pseudo point in it.
        let mut b = boxes();
        b.push(Box3::new([70.0, 0.0, 1.0], [2.0, 4.0, 2.0], 0.0));
        let mut t = target();
        t.points.push(pt([70.0, 0.0, 1.0], Origin::Pseudo));
        let inside = fq(&hyper(), &t, &b, &QualityConfig::default()).unwrap();
        assert_eq!(inside.target_points, 3);
        assert!(close(inside.generated.chamfer.unwrap(), 1.0 / 3.0));
        let all = QualityConfig {
            within_extent: false,
            ..Default::default()
        };
        let q = fq(&hyper(), &t, &b, &all).unwrap();
        assert_eq!(q.target_points, 4);
        // The far point is 59 m from the prediction: HD and CD see it.
        assert!(close(q.generated.hausdorff.unwrap(), 59.0));
        assert!(close(
            q.generated.chamfer.unwrap(),
            (0.5 + 59.0) / 4.0 + 0.5 / 3.0
        ));
    }

    #[test]
    fn bad_configs_and_points() {
        let key = |c: QualityConfig| match c.check() {
            Err(QualityError::Config { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        let d = QualityConfig::default;
        assert_eq!(key(QualityConfig { tau: 0.0, ..d() }), "tau");
        assert_eq!(
            key(QualityConfig {
                tau: f32::NAN,
                ..d()
            }),
            "tau"
        );
        assert_eq!(
            key(QualityConfig {
                box_margin: -1.0,
                ..d()
            }),
            "box_margin"
        );
        // A non-finite point inside no box is not foreground; one cannot be inside a box
        // either (the containment test is false for NaN), so the metrics see finite sets.
        let mut h = hyper();
        h.points.push(pt([f32::NAN, 0.0, 1.0], Origin::Generated));
        assert!(fq(&h, &target(), &boxes(), &d()).is_ok());
        assert!(toml::from_str::<QualityConfig>("tua = 0.5").is_err());
    }
}
