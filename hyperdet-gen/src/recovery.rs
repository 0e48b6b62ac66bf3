//! Point recovery from predicted views (paper Sec. 3.4 "Inference and Point Cloud Recovery",
//! Sec. 4.3 for the threshold; ALGORITHMS.md section 4): threshold the three predicted maps,
//! fuse them into voxels, put a point at each voxel centre, give it the attributes of its
//! nearest refined return, and append the result to the refined cloud: `P^ = P~ (+) F^`.
//!
//! The pixel <-> voxel mapping is the one of [`crate::views`] (same [`ViewConfig`]), so the
//! views of a cloud whose points sit at voxel centres recover those voxels exactly.
//!
//! - **Threshold** (Sec. 4.3): a predicted value `x` in `[-1, 1]` is the pixel
//!   `(x + 1) / 2 * 255` on the 0-255 scale; it is occupied when that is `> threshold`
//!   (default 60, computed in f64). A non-finite prediction is an error, not "empty".
//! - **Fusion** ([`FusionRule`], swappable; the paper defers the details to its appendix, which
//!   we do not have): for each occupied BEV cell `(x, y)` (never the whole `R^3` volume), which
//!   heights `z` become voxels. Default: all three views agree (ALGORITHMS.md section 4).
//! - **Explained cells** ([`RecoveryConfig::skip_explained`], on by default): a BEV cell is
//!   explained when the condition's BEV pixel is occupied, i.e. a measured return of `P~` lies
//!   in that column; such cells yield no generated points, so `F^` is the generated
//!   *foreground* the paper recovers beside the measured radar (Sec. 3.4: "an enhanced
//!   foreground point set F^", the measured background kept). Off, every occupied cell is
//!   recovered again, background included (the ablation row).
//! - **Attributes**: `(rcs, v_d, sweep, dt)` of the nearest measured return of `P~` (the
//!   project's [`PointIndex`], one parallel batch query); the sweep names the source radar.
//!   Origin [`Origin::Generated`]. A keyframe without any measured return has no attributes to
//!   inherit: its recovered points are dropped and counted ([`RecoveryStats::without_source`]).
//! - **Filling** ([`Filling`], an ablation: the paper found it harmful, Sec. 4.3 and Table 3
//!   right). Our reading of "filling": densify the recovered cells, either by closing each
//!   recovered BEV column's vertical gaps ([`Filling::ZRun`]) or by adding jittered points
//!   inside each voxel ([`Filling::Jitter`]).
//!
//! Bad input (a NaN prediction, a non-finite refined return, a buffer of the wrong length) is
//! an error naming what is wrong, never a panic.

use crate::views::{ViewConfig, ViewError, ViewKind, Views, condition_views};
use hyperdet_data::cloud::{HyperCloud, HyperPoint, Origin};
use hyperdet_data::metrics::PointIndex;
use rayon::prelude::*;
use std::borrow::Borrow;

/// Which heights of an occupied BEV cell `(x, y)` become voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionRule {
    /// `(x, y, z)` where BEV(x, y), front(y, z) and side(x, z) are all occupied (the visual
    /// hull of the three views; ALGORITHMS.md section 4).
    #[default]
    AllThree,
    /// BEV(x, y) and at least one of front(y, z), side(x, z).
    BevAndEither,
    /// One voxel per occupied BEV cell, at the height where the predicted front and side values
    /// are largest: `argmax_z front(y, z) + side(x, z)` on the raw predictions (lowest z on a
    /// tie), whether or not those pixels pass the threshold.
    BevArgmaxZ,
}

/// Densification of the recovered cells (ablation; off in the paper's final setting).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Filling {
    /// Direct extraction: one point per fused voxel (the paper's best, Sec. 4.3).
    #[default]
    None,
    /// Each recovered BEV column is filled from its lowest to its highest voxel, where the
    /// heights considered are the rule's voxels together with the column's vertical support
    /// (front and side both occupied for [`FusionRule::AllThree`], either for the others).
    ZRun,
    /// Each fused voxel gets [`RecoveryConfig::jitter_points`] extra points, uniform inside the
    /// voxel (seeded, deterministic per voxel), besides its centre.
    Jitter,
}

/// Parameters of recovery.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoveryConfig {
    /// Occupied when `(x + 1) / 2 * 255 > threshold`. Paper Sec. 4.3: 60.
    pub threshold: f32,
    /// Default: all three views agree (ALGORITHMS.md section 4).
    pub rule: FusionRule,
    /// Skip BEV cells already explained by a measured return (default on: `F^` holds only
    /// what the condition lacks, Sec. 3.4; off re-creates the measured background as
    /// generated points, kept as an ablation).
    pub skip_explained: bool,
    /// Default: none (the paper found filling harmful, Sec. 4.3).
    pub filling: Filling,
    /// Extra points per voxel for [`Filling::Jitter`].
    pub jitter_points: usize,
    /// Seed of [`Filling::Jitter`].
    pub seed: u64,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        Self {
            threshold: 60.0,
            rule: FusionRule::AllThree,
            skip_explained: true,
            filling: Filling::None,
            jitter_points: 3,
            seed: 0,
        }
    }
}

/// Why recovery failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecoveryError {
    #[error("recovery config: {key}: {reason}")]
    Config { key: &'static str, reason: String },
    #[error("predicted views hold {found} values, expected {expected} ({keyframes} x 3 x R x R)")]
    PredictionSize {
        expected: usize,
        found: usize,
        keyframes: usize,
    },
    #[error("predicted {view} view, pixel ({row}, {col}): non-finite value {value}")]
    NonFinitePrediction {
        view: &'static str,
        row: usize,
        col: usize,
        value: f32,
    },
    #[error("refined cloud: {0}")]
    Views(#[from] ViewError),
    #[error("keyframe {keyframe} of the batch: {source}")]
    InBatch {
        keyframe: usize,
        #[source]
        source: Box<RecoveryError>,
    },
}

impl RecoveryConfig {
    /// Checks the values; the error names the key (relative to this struct).
    pub fn check(&self) -> Result<(), RecoveryError> {
        let bad = |key, reason: String| Err(RecoveryError::Config { key, reason });
        if !(self.threshold.is_finite() && (0.0..=255.0).contains(&self.threshold)) {
            return bad(
                "threshold",
                format!(
                    "{} is not in [0, 255] (the 0-255 pixel scale)",
                    self.threshold
                ),
            );
        }
        if self.filling == Filling::Jitter && !(1..=1000).contains(&self.jitter_points) {
            return bad(
                "jitter_points",
                format!(
                    "{} is not in [1, 1000] with filling = \"jitter\"",
                    self.jitter_points
                ),
            );
        }
        Ok(())
    }
}

/// Whether a predicted value is occupied at `threshold` on the 0-255 scale.
#[inline]
pub fn occupied(x: f32, threshold: f32) -> bool {
    (f64::from(x) + 1.0) * 127.5 > f64::from(threshold)
}

/// What recovery found in one keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RecoveryStats {
    /// Occupied pixels of the thresholded BEV, front and side views.
    pub bev_occupied: usize,
    pub front_occupied: usize,
    pub side_occupied: usize,
    /// Occupied BEV cells skipped because a measured return explains them.
    pub explained_skipped: usize,
    /// Occupied BEV cells that gave at least one voxel.
    pub columns: usize,
    /// Fused voxels (after [`Filling::ZRun`], if on).
    pub voxels: usize,
    /// Generated points appended to `P~`.
    pub generated: usize,
    /// Recovered points dropped because `P~` has no measured return to inherit from.
    pub without_source: usize,
}

/// Fused voxels of one keyframe, ordered by `(x, y, z)` cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    pub voxels: Vec<[u32; 3]>,
    pub stats: RecoveryStats,
}

/// The predicted views thresholded: `pred` is `[3, 1, R, R]` (BEV, front, side), values as the
/// model outputs them (in `[-1, 1]` after clamping).
pub fn threshold_views(
    pred: &[f32],
    resolution: usize,
    threshold: f32,
) -> Result<Views, RecoveryError> {
    let n = resolution * resolution;
    check_prediction(pred, resolution, 1)?;
    let map = |v: ViewKind| -> Vec<bool> {
        pred[v as usize * n..(v as usize + 1) * n]
            .iter()
            .map(|x| occupied(*x, threshold))
            .collect()
    };
    Ok(Views::from_maps(resolution, ViewKind::ALL.map(map)).expect("lengths checked"))
}

fn check_prediction(pred: &[f32], r: usize, keyframes: usize) -> Result<(), RecoveryError> {
    let n = r * r;
    if pred.len() != keyframes * 3 * n {
        return Err(RecoveryError::PredictionSize {
            expected: keyframes * 3 * n,
            found: pred.len(),
            keyframes,
        });
    }
    if let Some(i) = pred.iter().position(|x| !x.is_finite()) {
        let within = i % (3 * n);
        return Err(RecoveryError::NonFinitePrediction {
            view: ViewKind::ALL[within / n].name(),
            row: (within % n) / r,
            col: within % r,
            value: pred[i],
        });
    }
    Ok(())
}

/// Fuses one keyframe's predicted views (`[3, 1, R, R]`) into voxels under `cfg`'s rule and
/// filling; `explained` (the condition's BEV map, `R * R`) marks cells to skip when
/// `cfg.skip_explained` is on. Iterates the occupied BEV cells and, for each, the `R` heights
/// of its column: `O(R^2 + occupied BEV cells x R)`, parallel over BEV rows.
pub fn fuse(
    pred: &[f32],
    view_cfg: &ViewConfig,
    cfg: &RecoveryConfig,
    explained: Option<&[bool]>,
) -> Result<Fused, RecoveryError> {
    view_cfg.check()?;
    cfg.check()?;
    let views = threshold_views(pred, view_cfg.resolution, cfg.threshold)?;
    let r = view_cfg.resolution;
    let n = r * r;
    let explained = explained.filter(|_| cfg.skip_explained);
    if let Some(e) = explained
        && e.len() != n
    {
        return Err(RecoveryError::PredictionSize {
            expected: n,
            found: e.len(),
            keyframes: 1,
        });
    }
    let (bev, front, side) = (
        views.map(ViewKind::Bev),
        views.map(ViewKind::Front),
        views.map(ViewKind::Side),
    );
    let (pred_front, pred_side) = (&pred[n..2 * n], &pred[2 * n..3 * n]);
    let rows: Vec<(Vec<[u32; 3]>, usize, usize)> = (0..r)
        .into_par_iter()
        .map(|ix| {
            let mut out = Vec::new();
            let (mut skipped, mut columns) = (0, 0);
            let side_row = &side[ix * r..(ix + 1) * r];
            for iy in 0..r {
                if !bev[ix * r + iy] {
                    continue;
                }
                if explained.is_some_and(|e| e[ix * r + iy]) {
                    skipped += 1;
                    continue;
                }
                let front_row = &front[iy * r..(iy + 1) * r];
                let before = out.len();
                let cell = |iz: usize| [ix as u32, iy as u32, iz as u32];
                let both = |iz: usize| front_row[iz] && side_row[iz];
                let either = |iz: usize| front_row[iz] || side_row[iz];
                // The rule's heights, and (for z-run filling) the column's vertical support.
                let (mut lo, mut hi) = (usize::MAX, 0usize);
                let mut support = |iz: usize| {
                    lo = lo.min(iz);
                    hi = hi.max(iz);
                };
                match cfg.rule {
                    FusionRule::AllThree => {
                        for iz in (0..r).filter(|&iz| both(iz)) {
                            out.push(cell(iz));
                            support(iz);
                        }
                    }
                    FusionRule::BevAndEither => {
                        for iz in (0..r).filter(|&iz| either(iz)) {
                            out.push(cell(iz));
                            support(iz);
                        }
                    }
                    FusionRule::BevArgmaxZ => {
                        let pf = &pred_front[iy * r..(iy + 1) * r];
                        let ps = &pred_side[ix * r..(ix + 1) * r];
                        let mut best = 0;
                        for iz in 1..r {
                            if pf[iz] + ps[iz] > pf[best] + ps[best] {
                                best = iz;
                            }
                        }
                        out.push(cell(best));
                        support(best);
                        (0..r).filter(|&iz| either(iz)).for_each(&mut support);
                    }
                }
                if cfg.filling == Filling::ZRun && lo <= hi {
                    out.truncate(before);
                    out.extend((lo..=hi).map(cell));
                }
                columns += usize::from(out.len() > before);
            }
            (out, skipped, columns)
        })
        .collect();
    let mut stats = RecoveryStats {
        bev_occupied: views.occupied(ViewKind::Bev),
        front_occupied: views.occupied(ViewKind::Front),
        side_occupied: views.occupied(ViewKind::Side),
        ..Default::default()
    };
    let mut voxels = Vec::with_capacity(rows.iter().map(|r| r.0.len()).sum());
    for (v, skipped, columns) in rows {
        voxels.extend(v);
        stats.explained_skipped += skipped;
        stats.columns += columns;
    }
    stats.voxels = voxels.len();
    Ok(Fused { voxels, stats })
}

/// SplitMix64: a stateless hash for the per-voxel jitter.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The recovered point positions of `voxels`: the centres, plus the jittered points of
/// [`Filling::Jitter`].
pub fn voxel_points(
    voxels: &[[u32; 3]],
    view_cfg: &ViewConfig,
    cfg: &RecoveryConfig,
) -> Vec<[f32; 3]> {
    let extra = if cfg.filling == Filling::Jitter {
        cfg.jitter_points
    } else {
        0
    };
    let size = view_cfg.voxel_size();
    let r = view_cfg.resolution as u64;
    let mut out = Vec::with_capacity(voxels.len() * (1 + extra));
    for &v in voxels {
        let c = view_cfg.voxel_centre(v);
        out.push(c);
        let key = (u64::from(v[0]) * r + u64::from(v[1])) * r + u64::from(v[2]);
        for k in 0..extra as u64 {
            let mut h = splitmix(cfg.seed ^ splitmix(key.wrapping_mul(1031).wrapping_add(k)));
            let mut p = c;
            for (a, s) in p.iter_mut().zip(size) {
                h = splitmix(h);
                // 24 random bits -> [0, 1), then [-0.5, 0.5) of the voxel edge.
                let u = (h >> 40) as f32 / (1u64 << 24) as f32;
                *a += (u - 0.5) * s;
            }
            out.push(p);
        }
    }
    out
}

/// `P^` of one keyframe and what recovery did.
#[derive(Debug, Clone, PartialEq)]
pub struct Recovery {
    /// `P^ = P~ (+) F^`: the measured returns of the input cloud (in order), then the generated
    /// points; timestamp, channels and sweeps of the input.
    pub cloud: HyperCloud,
    pub stats: RecoveryStats,
}

/// Recovers `P^` from one keyframe's predicted views `pred` (`[3, 1, R, R]`, BEV, front, side)
/// and its refined cloud; only the refined cloud's [`Origin::Measured`] points are `P~` (pseudo
/// or generated points of the input are left out, so the refine cache's `P_tar` may be given).
pub fn recover(
    pred: &[f32],
    refined: &HyperCloud,
    view_cfg: &ViewConfig,
    cfg: &RecoveryConfig,
) -> Result<Recovery, RecoveryError> {
    view_cfg.check()?;
    cfg.check()?;
    let measured: Vec<HyperPoint> = refined
        .points
        .iter()
        .filter(|p| p.origin == Origin::Measured)
        .copied()
        .collect();
    // The condition's BEV, when explained cells are skipped; it also rejects non-finite
    // returns, which the neighbour index would otherwise silently leave out.
    let condition = condition_views(refined, view_cfg)?.0;
    let explained = cfg.skip_explained.then(|| condition.map(ViewKind::Bev));
    let fused = fuse(pred, view_cfg, cfg, explained)?;
    let positions = voxel_points(&fused.voxels, view_cfg, cfg);
    let mut stats = fused.stats;
    let xyz: Vec<[f32; 3]> = measured.iter().map(|p| p.xyz).collect();
    let index = PointIndex::new(&xyz);
    let mut points = measured;
    if index.is_empty() {
        stats.without_source = positions.len();
    } else {
        let nearest = index.nearest_batch(&positions);
        points.reserve(positions.len());
        for (p, n) in positions.iter().zip(nearest) {
            let (i, _) = n.expect("finite query against a non-empty index");
            let src = &points[i];
            points.push(HyperPoint {
                xyz: *p,
                rcs: src.rcs,
                v_d: src.v_d,
                dt: src.dt,
                sweep: src.sweep,
                origin: Origin::Generated,
            });
        }
        stats.generated = positions.len();
    }
    Ok(Recovery {
        cloud: HyperCloud {
            timestamp: refined.timestamp,
            channels: refined.channels.clone(),
            sweeps: refined.sweeps.clone(),
            points,
        },
        stats,
    })
}

/// [`recover`] for many keyframes in parallel: `pred` is `[B * 3, 1, R, R]` in the layout of
/// [`crate::views::ViewBatch`], `clouds` the `B` refined clouds in the same order.
pub fn recover_batch<C: Borrow<HyperCloud> + Sync>(
    pred: &[f32],
    clouds: &[C],
    view_cfg: &ViewConfig,
    cfg: &RecoveryConfig,
) -> Result<Vec<Recovery>, RecoveryError> {
    view_cfg.check()?;
    cfg.check()?;
    let block = 3 * view_cfg.pixels();
    if pred.len() != clouds.len() * block {
        return Err(RecoveryError::PredictionSize {
            expected: clouds.len() * block,
            found: pred.len(),
            keyframes: clouds.len(),
        });
    }
    pred.par_chunks(block.max(1))
        .zip(clouds.par_iter())
        .enumerate()
        .map(|(keyframe, (p, c))| {
            recover(p, c.borrow(), view_cfg, cfg).map_err(|e| RecoveryError::InBatch {
                keyframe,
                source: Box::new(e),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::views::project;
    use hyperdet_data::cloud::SweepInfo;
    use hyperdet_data::geometry::Pose;
    use std::collections::BTreeSet;

    struct Lcg(u64);
    impl Lcg {
        fn unit(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    fn vcfg(r: usize) -> ViewConfig {
        ViewConfig {
            resolution: r,
            ..Default::default()
        }
    }

    fn measured(xyz: [f32; 3], k: u32) -> HyperPoint {
        HyperPoint {
            xyz,
            rcs: k as f32 + 0.25,
            v_d: -(k as f32) - 0.5,
            dt: 0.05 * k as f32,
            sweep: k,
            origin: Origin::Measured,
        }
    }

    fn cloud_of(points: Vec<HyperPoint>) -> HyperCloud {
        let sweeps = (0..points.len().max(1))
            .map(|k| SweepInfo {
                channel: (k % 2) as u8,
                timestamp: 1000 + k as i64,
                dt: 0.05 * k as f32,
                key_from_sensor: Pose::identity(),
                velocity: [0.0; 3],
            })
            .collect();
        HyperCloud {
            timestamp: 7,
            channels: vec!["RADAR_LEFT_FRONT".into(), "RADAR_RIGHT_FRONT".into()],
            sweeps,
            points,
        }
    }

    /// Every voxel centre of the cell box `lo..=hi`.
    fn cuboid(c: &ViewConfig, lo: [u32; 3], hi: [u32; 3]) -> Vec<[f32; 3]> {
        let mut out = Vec::new();
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    out.push(c.voxel_centre([x, y, z]));
                }
            }
        }
        out
    }

    fn views_f32(c: &ViewConfig, pts: &[[f32; 3]]) -> Vec<f32> {
        let cl = HyperCloud {
            points: pts.iter().map(|p| measured(*p, 0)).collect(),
            ..Default::default()
        };
        project(&cl, c).unwrap().0.to_f32()
    }

    fn cells(c: &ViewConfig, pts: impl IntoIterator<Item = [f32; 3]>) -> BTreeSet<[u32; 3]> {
        pts.into_iter().map(|p| c.cell(p).unwrap()).collect()
    }

    fn generated(r: &Recovery) -> Vec<HyperPoint> {
        r.cloud
            .points
            .iter()
            .filter(|p| p.origin == Origin::Generated)
            .copied()
            .collect()
    }

    #[test]
    fn views_of_a_known_cloud_recover_its_voxels_and_nearest_attributes() {
        let c = vcfg(32);
        // Three solid objects whose x and y cell ranges are pairwise disjoint, so the visual
        // hull of their views is exactly their union (no ghost intersections).
        let dense: Vec<[f32; 3]> = [
            ([3, 20, 8], [5, 22, 14]),
            ([10, 4, 9], [13, 5, 20]),
            ([25, 28, 10], [25, 30, 11]),
        ]
        .iter()
        .flat_map(|(lo, hi)| cuboid(&c, *lo, *hi))
        .collect();
        let pred = views_f32(&c, &dense);
        // The refined cloud: a few returns off the voxel centres, with distinct attributes.
        let mut rng = Lcg(3);
        let sparse: Vec<HyperPoint> = (0..25)
            .map(|k| {
                let p = [
                    rng.unit() * 100.0 - 50.0,
                    rng.unit() * 100.0 - 50.0,
                    rng.unit() * 8.0 - 2.0,
                ];
                measured(p, k)
            })
            .collect();
        let refined = cloud_of(sparse.clone());
        let rec = recover(&pred, &refined, &c, &RecoveryConfig::default()).unwrap();
        let g = generated(&rec);
        assert_eq!(g.len(), dense.len());
        assert_eq!(
            cells(&c, g.iter().map(|p| p.xyz)),
            cells(&c, dense.iter().copied())
        );
        // Each recovered point sits at its voxel centre.
        for p in &g {
            assert_eq!(p.xyz, c.voxel_centre(c.cell(p.xyz).unwrap()));
        }
        assert_eq!(rec.stats.generated, dense.len());
        assert_eq!(rec.stats.voxels, dense.len());
        assert_eq!(rec.stats.columns, 3 * 3 + 4 * 2 + 3);
        assert_eq!(rec.stats.without_source, 0);
        // Attributes from the nearest return (brute force, f64).
        for p in &g {
            let d = |q: &HyperPoint| {
                (0..3)
                    .map(|k| (f64::from(p.xyz[k]) - f64::from(q.xyz[k])).powi(2))
                    .sum::<f64>()
            };
            let best = sparse.iter().min_by(|a, b| d(a).total_cmp(&d(b))).unwrap();
            assert_eq!(
                (p.rcs, p.v_d, p.dt, p.sweep),
                (best.rcs, best.v_d, best.dt, best.sweep)
            );
        }
        // P^ = P~ (+) F^: the measured returns first, in order; the input's metadata kept.
        assert_eq!(&rec.cloud.points[..sparse.len()], &sparse[..]);
        assert_eq!(rec.cloud.points.len(), sparse.len() + dense.len());
        assert_eq!(
            (rec.cloud.timestamp, &rec.cloud.channels, &rec.cloud.sweeps),
            (refined.timestamp, &refined.channels, &refined.sweeps)
        );
    }

    #[test]
    fn pseudo_points_of_the_input_are_not_part_of_p_hat() {
        let c = vcfg(8);
        let mut refined = cloud_of(vec![measured([1.0, 1.0, 1.0], 0)]);
        refined.points.push(HyperPoint {
            origin: Origin::Pseudo,
            rcs: 99.0,
            ..measured([-30.0, -30.0, 0.0], 1)
        });
        let pred = views_f32(&c, &[[-30.0, -30.0, 0.0]]);
        let rec = recover(&pred, &refined, &c, &RecoveryConfig::default()).unwrap();
        assert_eq!(rec.cloud.points.len(), 2);
        assert_eq!(rec.cloud.points[0], refined.points[0]);
        // Its attributes come from the measured return, not the (nearer) pseudo point.
        assert_eq!(rec.cloud.points[1].origin, Origin::Generated);
        assert_eq!(rec.cloud.points[1].rcs, 0.25);
    }

    /// The rules written over the whole volume, as ALGORITHMS.md states them.
    fn reference(pred: &[f32], r: usize, cfg: &RecoveryConfig) -> Vec<[u32; 3]> {
        let n = r * r;
        let on = |v: usize, a: usize, b: usize| occupied(pred[v * n + a * r + b], cfg.threshold);
        let mut out = Vec::new();
        for x in 0..r {
            for y in 0..r {
                if !on(0, x, y) {
                    continue;
                }
                let f = |z| on(1, y, z);
                let s = |z| on(2, x, z);
                let mut col: Vec<usize> = match cfg.rule {
                    FusionRule::AllThree => (0..r).filter(|&z| f(z) && s(z)).collect(),
                    FusionRule::BevAndEither => (0..r).filter(|&z| f(z) || s(z)).collect(),
                    FusionRule::BevArgmaxZ => {
                        let score = |z: usize| pred[n + y * r + z] + pred[2 * n + x * r + z];
                        let best = (0..r).fold(0, |b, z| if score(z) > score(b) { z } else { b });
                        vec![best]
                    }
                };
                if cfg.filling == Filling::ZRun {
                    let mut sup = col.clone();
                    if cfg.rule == FusionRule::BevArgmaxZ {
                        sup.extend((0..r).filter(|&z| f(z) || s(z)));
                    }
                    if let (Some(lo), Some(hi)) = (sup.iter().min(), sup.iter().max()) {
                        col = (*lo..=*hi).collect();
                    }
                }
                out.extend(col.into_iter().map(|z| [x as u32, y as u32, z as u32]));
            }
        }
        out
    }

    #[test]
    fn fusion_rules_match_the_volume_reference() {
        let r = 12;
        let c = vcfg(r);
        let mut rng = Lcg(11);
        for trial in 0..6 {
            // Values spread over [-1, 1], denser occupancy in later trials.
            let bias = trial as f32 * 0.15;
            let pred: Vec<f32> = (0..3 * r * r)
                .map(|_| (rng.unit() * 2.0 - 1.0 + bias).clamp(-1.0, 1.0))
                .collect();
            for rule in [
                FusionRule::AllThree,
                FusionRule::BevAndEither,
                FusionRule::BevArgmaxZ,
            ] {
                for filling in [Filling::None, Filling::ZRun] {
                    for threshold in [40.0, 60.0, 100.0] {
                        let cfg = RecoveryConfig {
                            rule,
                            filling,
                            threshold,
                            ..Default::default()
                        };
                        let f = fuse(&pred, &c, &cfg, None).unwrap();
                        let want = reference(&pred, r, &cfg);
                        assert_eq!(f.voxels, want, "{trial} {rule:?} {filling:?} {threshold}");
                        assert_eq!(f.stats.voxels, want.len());
                    }
                }
            }
        }
    }

    #[test]
    fn threshold_boundary_on_the_0_255_scale() {
        let c = vcfg(4);
        let n = 16;
        // x for a pixel value v: v = (x + 1) / 2 * 255.
        let x_of = |v: f32| v / 127.5 - 1.0;
        let mut pred = vec![-1.0f32; 3 * n];
        // BEV (0, 0) at 61 and (1, 1) at 59; front and side fully on.
        pred[0] = x_of(61.0);
        pred[5] = x_of(59.0);
        pred[n..].fill(1.0);
        let cfg = RecoveryConfig::default();
        assert!(occupied(x_of(61.0), 60.0) && !occupied(x_of(59.0), 60.0));
        assert!(occupied(1.0, 254.9) && !occupied(-1.0, 0.0));
        let f = fuse(&pred, &c, &cfg, None).unwrap();
        assert_eq!(f.stats.bev_occupied, 1);
        assert_eq!(f.voxels, (0..4).map(|z| [0, 0, z]).collect::<Vec<_>>());
        // A lower threshold lets the 59 pixel through.
        let low = RecoveryConfig {
            threshold: 40.0,
            ..Default::default()
        };
        assert_eq!(fuse(&pred, &c, &low, None).unwrap().stats.bev_occupied, 2);
        // A front/side pixel at 59 blocks that height under the all-three rule.
        pred[n + 2] = x_of(59.0); // front (y 0, z 2)
        let f = fuse(&pred, &c, &cfg, None).unwrap();
        assert_eq!(f.voxels, [[0, 0, 0], [0, 0, 1], [0, 0, 3]]);
    }

    #[test]
    fn explained_cells_are_skipped_when_configured() {
        let c = vcfg(16);
        let obj_a = cuboid(&c, [2, 2, 4], [2, 3, 6]);
        let obj_b = cuboid(&c, [9, 12, 5], [10, 12, 5]);
        let pred = views_f32(&c, &[obj_a.clone(), obj_b.clone()].concat());
        // One measured return in BEV cell (2, 3) of object a; another far away.
        let inside = c.voxel_centre([2, 3, 0]);
        let refined = cloud_of(vec![measured(inside, 0), measured([-45.0, 45.0, 0.0], 1)]);
        let direct = RecoveryConfig {
            skip_explained: false,
            ..Default::default()
        };
        let all = recover(&pred, &refined, &c, &direct).unwrap();
        assert_eq!(all.stats.generated, obj_a.len() + obj_b.len());
        assert_eq!(all.stats.explained_skipped, 0);
        // The default skips them.
        assert!(RecoveryConfig::default().skip_explained);
        let rec = recover(&pred, &refined, &c, &RecoveryConfig::default()).unwrap();
        assert_eq!(rec.stats.explained_skipped, 1);
        let want: BTreeSet<[u32; 3]> = cells(&c, obj_a.iter().chain(&obj_b).copied())
            .into_iter()
            .filter(|v| v[..2] != [2, 3])
            .collect();
        assert_eq!(cells(&c, generated(&rec).iter().map(|p| p.xyz)), want);
    }

    #[test]
    fn filling_adds_what_the_rule_says() {
        let c = vcfg(16);
        // One column with support at z = 2 and z = 6 only.
        let pts = [c.voxel_centre([4, 5, 2]), c.voxel_centre([4, 5, 6])];
        let pred = views_f32(&c, &pts);
        let refined = cloud_of(vec![measured([0.0; 3], 0)]);
        let direct = recover(&pred, &refined, &c, &RecoveryConfig::default()).unwrap();
        assert_eq!(direct.stats.generated, 2);
        let zrun = RecoveryConfig {
            filling: Filling::ZRun,
            ..Default::default()
        };
        let rec = recover(&pred, &refined, &c, &zrun).unwrap();
        let want: BTreeSet<[u32; 3]> = (2..=6).map(|z| [4, 5, z]).collect();
        assert_eq!(cells(&c, generated(&rec).iter().map(|p| p.xyz)), want);
        assert_eq!(rec.stats.generated, 5);
        // Jitter: the centre plus `jitter_points` points inside each voxel, seeded.
        let jit = RecoveryConfig {
            filling: Filling::Jitter,
            jitter_points: 4,
            seed: 9,
            ..Default::default()
        };
        let rec = recover(&pred, &refined, &c, &jit).unwrap();
        let g = generated(&rec);
        assert_eq!((g.len(), rec.stats.voxels), (2 * 5, 2));
        for chunk in g.chunks(5) {
            let v = c.cell(chunk[0].xyz).unwrap();
            assert_eq!(chunk[0].xyz, c.voxel_centre(v));
            for p in &chunk[1..] {
                assert_eq!(c.cell(p.xyz), Some(v));
                assert_ne!(p.xyz, chunk[0].xyz);
            }
        }
        assert_eq!(recover(&pred, &refined, &c, &jit).unwrap(), rec);
        let other = RecoveryConfig { seed: 10, ..jit };
        assert_ne!(recover(&pred, &refined, &c, &other).unwrap(), rec);
    }

    #[test]
    fn argmax_rule_picks_the_strongest_height() {
        let c = vcfg(8);
        let n = 64;
        let mut pred = vec![-1.0f32; 3 * n];
        pred[3 * 8 + 4] = 1.0; // BEV (3, 4)
        // Front row y = 4: z 1 at 0.9, z 6 at 0.2; side row x = 3: z 6 at 0.8.
        pred[n + 4 * 8 + 1] = 0.9;
        pred[n + 4 * 8 + 6] = 0.2;
        pred[2 * n + 3 * 8 + 6] = 0.8;
        let cfg = RecoveryConfig {
            rule: FusionRule::BevArgmaxZ,
            ..Default::default()
        };
        assert_eq!(fuse(&pred, &c, &cfg, None).unwrap().voxels, [[3, 4, 6]]);
        // All three: only z = 6 has both front and side above 60/255.
        let all = fuse(&pred, &c, &RecoveryConfig::default(), None).unwrap();
        assert_eq!(all.voxels, [[3, 4, 6]]);
        let either = RecoveryConfig {
            rule: FusionRule::BevAndEither,
            ..Default::default()
        };
        assert_eq!(
            fuse(&pred, &c, &either, None).unwrap().voxels,
            [[3, 4, 1], [3, 4, 6]]
        );
    }

    #[test]
    fn points_outside_the_extent_are_not_recovered() {
        let c = vcfg(16);
        let dense = [
            c.voxel_centre([1, 1, 1]),
            [70.0, 0.0, 0.0],
            [0.0, 0.0, -5.0],
        ];
        let cl = HyperCloud {
            points: dense.iter().map(|p| measured(*p, 0)).collect(),
            ..Default::default()
        };
        let (v, s) = project(&cl, &c).unwrap();
        assert_eq!((s.projected, s.outside), (1, 2));
        // A return outside the extent still lends its attributes.
        let refined = cloud_of(vec![measured([-60.0, -60.0, 0.0], 3)]);
        let rec = recover(&v.to_f32(), &refined, &c, &RecoveryConfig::default()).unwrap();
        let g = generated(&rec);
        assert_eq!(g.len(), 1);
        assert_eq!((g[0].xyz, g[0].sweep), (c.voxel_centre([1, 1, 1]), 3));
    }

    #[test]
    fn empty_inputs_and_bad_inputs() {
        let c = vcfg(8);
        let empty_pred = vec![-1.0f32; 3 * 64];
        let none = recover(
            &empty_pred,
            &HyperCloud::default(),
            &c,
            &RecoveryConfig::default(),
        )
        .unwrap();
        assert!(none.cloud.is_empty());
        assert_eq!(none.stats, RecoveryStats::default());
        // Occupied views but no measured return to inherit from: dropped and counted.
        let pred = views_f32(&c, &[[0.0; 3]]);
        let orphan = recover(
            &pred,
            &HyperCloud::default(),
            &c,
            &RecoveryConfig::default(),
        )
        .unwrap();
        assert!(orphan.cloud.is_empty());
        assert_eq!((orphan.stats.voxels, orphan.stats.without_source), (1, 1));
        // Non-finite predictions, returns and wrong sizes are errors naming the cause.
        let mut nan = pred.clone();
        nan[64 + 8 * 3 + 5] = f32::NAN;
        let e = recover(&nan, &HyperCloud::default(), &c, &RecoveryConfig::default()).unwrap_err();
        assert!(
            matches!(
                e,
                RecoveryError::NonFinitePrediction {
                    view: "front",
                    row: 3,
                    col: 5,
                    ..
                }
            ),
            "{e}"
        );
        let bad = cloud_of(vec![measured([0.0, f32::INFINITY, 0.0], 0)]);
        let e = recover(&pred, &bad, &c, &RecoveryConfig::default()).unwrap_err();
        assert!(matches!(
            e,
            RecoveryError::Views(ViewError::NonFinite { index: 0, .. })
        ));
        let e = recover(
            &pred[1..],
            &HyperCloud::default(),
            &c,
            &RecoveryConfig::default(),
        )
        .unwrap_err();
        assert!(matches!(
            e,
            RecoveryError::PredictionSize {
                expected: 192,
                found: 191,
                ..
            }
        ));
        let key = |cfg: RecoveryConfig| match cfg.check() {
            Err(RecoveryError::Config { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            key(RecoveryConfig {
                threshold: 300.0,
                ..Default::default()
            }),
            "threshold"
        );
        assert_eq!(
            key(RecoveryConfig {
                filling: Filling::Jitter,
                jitter_points: 0,
                ..Default::default()
            }),
            "jitter_points"
        );
        let t: RecoveryConfig =
            toml::from_str("rule = \"bev_and_either\"\nfilling = \"z_run\"").unwrap();
        assert_eq!(
            (t.rule, t.filling, t.threshold),
            (FusionRule::BevAndEither, Filling::ZRun, 60.0)
        );
        assert!(toml::from_str::<RecoveryConfig>("treshold = 60").is_err());
    }

    #[test]
    fn batch_matches_single_keyframes() {
        let c = vcfg(16);
        let mut rng = Lcg(5);
        let clouds: Vec<HyperCloud> = (0..4)
            .map(|k| {
                cloud_of(
                    (0..10 + 5 * k)
                        .map(|i| {
                            let p = [
                                rng.unit() * 100.0 - 50.0,
                                rng.unit() * 100.0 - 50.0,
                                rng.unit() * 8.0 - 2.0,
                            ];
                            measured(p, i)
                        })
                        .collect(),
                )
            })
            .collect();
        let pred: Vec<f32> = (0..4 * 3 * 256).map(|_| rng.unit() * 2.0 - 1.0).collect();
        let cfg = RecoveryConfig {
            skip_explained: true,
            ..Default::default()
        };
        let batch = recover_batch(&pred, &clouds, &c, &cfg).unwrap();
        assert_eq!(batch.len(), 4);
        for (k, cl) in clouds.iter().enumerate() {
            let one = recover(&pred[k * 768..(k + 1) * 768], cl, &c, &cfg).unwrap();
            assert_eq!(batch[k], one);
        }
        let mut bad = pred.clone();
        bad[2 * 768 + 1] = f32::NAN;
        let e = recover_batch(&bad, &clouds, &c, &cfg).unwrap_err();
        assert!(
            matches!(e, RecoveryError::InBatch { keyframe: 2, .. }),
            "{e}"
        );
        assert!(recover_batch(&pred[..768], &clouds, &c, &cfg).is_err());
    }
}
