//! Chamfer, Hausdorff and F-score between a predicted set `P` and a target set `G`.

use super::{MetricsError, PointIndex};
use rayon::join;

/// Precision, recall and their harmonic mean at a distance threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FScore {
    /// The threshold, metres (inclusive).
    pub threshold: f32,
    /// Fraction of predicted points within the threshold of the target set.
    pub precision: f64,
    /// Fraction of target points within the threshold of the predicted set.
    pub recall: f64,
    /// `2 P R / (P + R)`, 0 when both are 0.
    pub f_score: f64,
}

impl FScore {
    fn from_pr(threshold: f32, precision: f64, recall: f64) -> Self {
        let f_score = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        };
        Self {
            threshold,
            precision,
            recall,
            f_score,
        }
    }
}

/// Nearest-neighbour distances between a target set `G` and a predicted set `P`, computed
/// once in both directions (two k-d trees, parallel queries); every metric reads them.
#[derive(Debug, Clone, PartialEq)]
pub struct SetComparison {
    /// Squared distance from each target point to `P` (`INFINITY` if `P` is empty).
    g_to_p_sq: Vec<f32>,
    /// Squared distance from each predicted point to `G` (`INFINITY` if `G` is empty).
    p_to_g_sq: Vec<f32>,
}

impl SetComparison {
    /// Compares `predicted` (P) with `target` (G); fails on non-finite points.
    pub fn new(target: &[[f32; 3]], predicted: &[[f32; 3]]) -> Result<Self, MetricsError> {
        check_finite("target", target)?;
        check_finite("predicted", predicted)?;
        let (tg, tp) = join(|| PointIndex::new(target), || PointIndex::new(predicted));
        Ok(Self::from_indices(target, &tg, predicted, &tp))
    }

    /// As [`SetComparison::new`] with indices already built over the same points (non-finite
    /// points, left out of an index, get an infinite distance).
    pub fn from_indices(
        target: &[[f32; 3]],
        target_index: &PointIndex,
        predicted: &[[f32; 3]],
        predicted_index: &PointIndex,
    ) -> Self {
        let (g_to_p_sq, p_to_g_sq) = join(
            || predicted_index.nearest_squared_batch(target),
            || target_index.nearest_squared_batch(predicted),
        );
        Self {
            g_to_p_sq,
            p_to_g_sq,
        }
    }

    /// Number of target points.
    pub fn target_len(&self) -> usize {
        self.g_to_p_sq.len()
    }

    /// Number of predicted points.
    pub fn predicted_len(&self) -> usize {
        self.p_to_g_sq.len()
    }

    /// `d(g, P)` for each target point, in target order (`INFINITY` if `P` is empty).
    pub fn target_distances(&self) -> impl Iterator<Item = f64> + '_ {
        self.g_to_p_sq.iter().map(|d| (*d as f64).sqrt())
    }

    /// `d(p, G)` for each predicted point, in predicted order (`INFINITY` if `G` is empty).
    pub fn predicted_distances(&self) -> impl Iterator<Item = f64> + '_ {
        self.p_to_g_sq.iter().map(|d| (*d as f64).sqrt())
    }

    fn both_empty(&self) -> bool {
        self.g_to_p_sq.is_empty() && self.p_to_g_sq.is_empty()
    }

    fn one_empty(&self) -> bool {
        self.g_to_p_sq.is_empty() != self.p_to_g_sq.is_empty()
    }

    /// Chamfer distance `mean_g d(g, P) + mean_p d(p, G)` (unsquared distances, the two means
    /// summed). 0 for two empty sets, `None` when exactly one is empty.
    pub fn chamfer(&self) -> Option<f64> {
        if self.both_empty() {
            return Some(0.0);
        }
        if self.one_empty() {
            return None;
        }
        let mean = |v: &[f32]| v.iter().map(|d| (*d as f64).sqrt()).sum::<f64>() / v.len() as f64;
        Some(mean(&self.g_to_p_sq) + mean(&self.p_to_g_sq))
    }

    /// Chamfer distance over squared distances, `mean_g d(g, P)^2 + mean_p d(p, G)^2` (the
    /// point-completion literature's CD-L2, the two means summed as in [`Self::chamfer`]; half
    /// of it is the form that averages the two directions). 0 for two empty sets, `None` when
    /// exactly one is empty.
    pub fn chamfer_squared(&self) -> Option<f64> {
        if self.both_empty() {
            return Some(0.0);
        }
        if self.one_empty() {
            return None;
        }
        let mean = |v: &[f32]| v.iter().map(|d| *d as f64).sum::<f64>() / v.len() as f64;
        Some(mean(&self.g_to_p_sq) + mean(&self.p_to_g_sq))
    }

    /// Hausdorff distance `max(max_g d(g, P), max_p d(p, G))`. 0 for two empty sets, `None`
    /// when exactly one is empty.
    pub fn hausdorff(&self) -> Option<f64> {
        if self.both_empty() {
            return Some(0.0);
        }
        if self.one_empty() {
            return None;
        }
        let max = self
            .g_to_p_sq
            .iter()
            .chain(&self.p_to_g_sq)
            .fold(0.0f32, |a, d| a.max(*d));
        Some((max as f64).sqrt())
    }

    /// F-score at `tau` (inclusive; precision on P, recall on G). Two empty sets: all 1;
    /// exactly one empty: all 0. A negative or NaN `tau` holds nothing.
    pub fn f_score(&self, tau: f32) -> FScore {
        if self.both_empty() {
            return FScore::from_pr(tau, 1.0, 1.0);
        }
        if self.one_empty() {
            return FScore::from_pr(tau, 0.0, 0.0);
        }
        let precision = fraction_within(&self.p_to_g_sq, tau);
        let recall = fraction_within(&self.g_to_p_sq, tau);
        FScore::from_pr(tau, precision, recall)
    }

    /// Number of predicted points with a target point within `radius` (inclusive).
    pub fn predicted_within(&self, radius: f32) -> usize {
        count_within(&self.p_to_g_sq, radius)
    }

    /// Number of target points with a predicted point within `radius` (inclusive).
    pub fn target_within(&self, radius: f32) -> usize {
        count_within(&self.g_to_p_sq, radius)
    }
}

/// The three metrics of one pair of sets, e.g. one frame's generated foreground against its
/// target (per frame, then averaged by the caller).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SetMetrics {
    /// [`SetComparison::chamfer`]; `None` when exactly one set is empty.
    pub chamfer: Option<f64>,
    /// [`SetComparison::chamfer_squared`] (CD-L2); `None` when exactly one set is empty.
    pub chamfer_l2: Option<f64>,
    /// [`SetComparison::hausdorff`]; `None` when exactly one set is empty.
    pub hausdorff: Option<f64>,
    /// [`SetComparison::f_score`] at `tau`.
    pub tau: f32,
    pub precision: f64,
    pub recall: f64,
    pub f_score: f64,
    /// F-scores at the fixed thresholds [`F_TAUS`] (0.25, 0.5 and 1 m), whatever `tau` is.
    pub f_at: [f64; 3],
}

/// The F-score thresholds every [`SetMetrics`] also reports, metres.
pub const F_TAUS: [f32; 3] = [0.25, 0.5, 1.0];

/// Chamfer (as mean distance and as mean squared distance), Hausdorff and F-score at `tau`
/// (and at [`F_TAUS`]) of `predicted` (P) against `target` (G).
pub fn set_metrics(
    target: &[[f32; 3]],
    predicted: &[[f32; 3]],
    tau: f32,
) -> Result<SetMetrics, MetricsError> {
    let c = SetComparison::new(target, predicted)?;
    let f = c.f_score(tau);
    Ok(SetMetrics {
        chamfer: c.chamfer(),
        chamfer_l2: c.chamfer_squared(),
        hausdorff: c.hausdorff(),
        tau,
        precision: f.precision,
        recall: f.recall,
        f_score: f.f_score,
        f_at: F_TAUS.map(|t| c.f_score(t).f_score),
    })
}

/// Metric inputs must be finite: a point left out would silently change the result.
pub(crate) fn check_finite(set: &'static str, points: &[[f32; 3]]) -> Result<(), MetricsError> {
    match points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        Some(index) => Err(MetricsError::NonFinite {
            set,
            index,
            value: points[index],
        }),
        None => Ok(()),
    }
}

fn count_within(d_sq: &[f32], radius: f32) -> usize {
    if radius.is_nan() || radius < 0.0 {
        return 0;
    }
    let r2 = radius * radius;
    d_sq.iter().filter(|d| **d <= r2).count()
}

fn fraction_within(d_sq: &[f32], radius: f32) -> f64 {
    count_within(d_sq, radius) as f64 / d_sq.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-6 * (1.0 + b.abs())
    }

    #[test]
    fn hand_computed_sets() {
        // G on the x axis at 0, 1, 2; P at 0 and 5.
        let g = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let p = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let c = SetComparison::new(&g, &p).unwrap();
        // d(g, P) = 0, 1, 2 -> mean 1; d(p, G) = 0, 3 -> mean 1.5.
        assert!(close(c.chamfer().unwrap(), 2.5));
        // squared: (0 + 1 + 4) / 3 + (0 + 9) / 2
        assert!(close(c.chamfer_squared().unwrap(), 5.0 / 3.0 + 4.5));
        assert!(close(c.hausdorff().unwrap(), 3.0));
        let f = c.f_score(1.0);
        // Precision: p within 1 of G: {0} -> 1/2; recall: g within 1 of P: {0, 1} -> 2/3.
        assert!(close(f.precision, 0.5) && close(f.recall, 2.0 / 3.0));
        assert!(close(
            f.f_score,
            2.0 * 0.5 * (2.0 / 3.0) / (0.5 + 2.0 / 3.0)
        ));
        // Inclusive threshold: at exactly 3, every point of P is near G.
        assert_eq!(c.f_score(3.0).precision, 1.0);
        assert_eq!(c.predicted_within(2.99), 1);
        assert_eq!(c.target_within(2.0), 3);
        // Symmetric metrics; F-score swaps precision and recall.
        let r = SetComparison::new(&p, &g).unwrap();
        assert!(close(r.chamfer().unwrap(), 2.5));
        assert!(close(r.f_score(1.0).precision, 2.0 / 3.0));
        // Identical sets.
        let m = set_metrics(&g, &p, 1.0).unwrap();
        assert_eq!((m.chamfer, m.hausdorff), (c.chamfer(), c.hausdorff()));
        assert_eq!(m.chamfer_l2, c.chamfer_squared());
        // F at 0.25 and 0.5: only the shared origin matches, P = 1/2, R = 1/3 -> F = 0.4;
        // at 1: P = 1/2, R = 2/3.
        assert!(close(m.f_at[0], 0.4) && close(m.f_at[1], 0.4));
        assert!(close(m.f_at[2], f.f_score));
        assert_eq!(
            (m.precision, m.recall, m.f_score),
            (f.precision, f.recall, f.f_score)
        );
        let same = SetComparison::new(&g, &g).unwrap();
        assert_eq!(same.chamfer(), Some(0.0));
        assert_eq!(same.hausdorff(), Some(0.0));
        assert_eq!(same.f_score(0.0).f_score, 1.0);
    }

    #[test]
    fn empty_sets_have_documented_values() {
        let g = [[0.0, 0.0, 0.0]];
        let both = SetComparison::new(&[], &[]).unwrap();
        assert_eq!((both.chamfer(), both.hausdorff()), (Some(0.0), Some(0.0)));
        assert_eq!(both.f_score(0.1).f_score, 1.0);
        for c in [
            SetComparison::new(&g, &[]).unwrap(),
            SetComparison::new(&[], &g).unwrap(),
        ] {
            assert_eq!((c.chamfer(), c.hausdorff()), (None, None));
            let f = c.f_score(0.1);
            assert_eq!((f.precision, f.recall, f.f_score), (0.0, 0.0, 0.0));
        }
        let disjoint = SetComparison::new(&g, &[[10.0, 0.0, 0.0]]).unwrap();
        assert_eq!(disjoint.f_score(1.0).f_score, 0.0);
        assert!(SetComparison::new(&[[f32::NAN, 0.0, 0.0]], &g).is_err());
    }

    #[test]
    fn matches_brute_force_on_random_sets() {
        let mut s = 7u64;
        let mut unit = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        for (ng, np) in [(1usize, 1usize), (50, 3), (700, 900), (3000, 2500)] {
            let g: Vec<[f32; 3]> = (0..ng)
                .map(|_| [unit() * 20.0, unit() * 20.0, unit()])
                .collect();
            let p: Vec<[f32; 3]> = (0..np)
                .map(|_| [unit() * 20.0, unit() * 20.0, unit() * 2.0])
                .collect();
            let c = SetComparison::new(&g, &p).unwrap();
            let d = |a: &[f32; 3], b: &[f32; 3]| {
                ((a[0] - b[0]) as f64)
                    .hypot((a[1] - b[1]) as f64)
                    .hypot((a[2] - b[2]) as f64)
            };
            let dmin = |a: &[f32; 3], set: &[[f32; 3]]| {
                set.iter().map(|b| d(a, b)).fold(f64::INFINITY, f64::min)
            };
            let dg: Vec<f64> = g.iter().map(|x| dmin(x, &p)).collect();
            let dp: Vec<f64> = p.iter().map(|x| dmin(x, &g)).collect();
            let cd = dg.iter().sum::<f64>() / ng as f64 + dp.iter().sum::<f64>() / np as f64;
            let hd = dg.iter().chain(&dp).cloned().fold(0.0, f64::max);
            assert!(
                (c.chamfer().unwrap() - cd).abs() < 1e-5 * (1.0 + cd),
                "{ng}/{np}"
            );
            assert!((c.hausdorff().unwrap() - hd).abs() < 1e-5 * (1.0 + hd));
            let tau = 0.5f32;
            let prec = dp.iter().filter(|x| **x <= tau as f64).count() as f64 / np as f64;
            let rec = dg.iter().filter(|x| **x <= tau as f64).count() as f64 / ng as f64;
            let f = c.f_score(tau);
            // Equal unless a distance sits within rounding of tau.
            let edge = dg.iter().chain(&dp).any(|x| (x - tau as f64).abs() < 1e-5);
            if !edge {
                assert_eq!((f.precision, f.recall), (prec, rec), "{ng}/{np}");
            }
        }
    }
}
