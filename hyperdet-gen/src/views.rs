//! Multi-view occupancy projection (paper Sec. 3.4 "Multi-View Generative Training",
//! ALGORITHMS.md section 4): a [`HyperCloud`] becomes three orthogonal binary `R x R` maps,
//! BEV (x, y), front (y, z) and side (x, z). The condition is `c = Proj(P~)` (the cloud's
//! [`Origin::Measured`] points) and the target `x0 = Proj(P_tar)` (measured and / or pseudo
//! points, [`TargetSetting`]).
//!
//! # Convention (shared with [`crate::recovery`], so a roundtrip is exact)
//! The extent is a box `[x_min, x_max) x [y_min, y_max) x [z_min, z_max)` in the keyframe ego
//! frame (half-open: a point exactly on a maximum is outside), cut into `R` cells per axis:
//! cell `i_a = floor((a - a_min) / (a_max - a_min) * R)` (computed in f64), voxel centre
//! `a_min + (i_a + 0.5) * (a_max - a_min) / R`. A view over axes `(a, b)` stores cell
//! `(i_a, i_b)` at row `i_a`, column `i_b`, flat index `i_a * R + i_b` (row-major):
//! BEV `(i_x, i_y)`, front `(i_y, i_z)`, side `(i_x, i_z)`. Row 0 / column 0 is the minimum of
//! its axis (BEV row 0 is `x = x_min`, behind the ego; an image viewer shows it at the top, so
//! rendering "forward up" flips the rows). Points outside the extent are dropped and counted;
//! a non-finite coordinate is an error ([`ViewError::NonFinite`]), since it means a stage
//! upstream is broken and silently dropping it would hide that.
//!
//! # Tensor layout
//! [`Views::write_f32`] writes `[3 views, 1 channel, R, R]` in the order BEV, front, side, with
//! occupied = 1 and empty = -1 (the generative models work on maps in `{-1, 1}`, Sec. 3.4).
//! [`condition_batch`], [`target_batch`] and [`training_batch`] build one contiguous
//! `[B * 3, 1, R, R]` buffer over many keyframes in parallel (rayon), with one view id per
//! image ([`ViewKind::id`]); the trainer wraps it in its tensor type, so this hot path does not
//! depend on the tensor framework.

use hyperdet_data::cloud::{HyperCloud, Origin};
use rayon::prelude::*;
use std::borrow::Borrow;

/// The extent and resolution of the three views.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewConfig {
    /// Cells per axis `R` (each view is `R x R`). Paper Sec. 4.1: 512.
    pub resolution: usize,
    /// `[min, max)` of x (forward), metres. Paper Sec. 4.1: [-50, 50].
    pub x_range: [f32; 2],
    /// `[min, max)` of y (left), metres. Paper Sec. 4.1: [-50, 50].
    pub y_range: [f32; 2],
    /// `[min, max)` of z (up, TruckScenes' ego origin is on the ground), metres: the vertical
    /// axis of the front and side views. The paper gives only the horizontal extent (Sec. 4.1);
    /// our default [-2, 6] covers the annotated objects of TruckScenes (the tallest classes,
    /// trucks, buses and trailers, are about 4-4.5 m high) standing on a road up to 2 m below
    /// or 1.5 m above the ego origin over 50 m (a 4 % grade), while spending the map's `R` rows
    /// on the height band where objects are rather than on the empty sky of [-50, 50].
    pub z_range: [f32; 2],
}

impl Default for ViewConfig {
    fn default() -> Self {
        Self {
            resolution: 512,
            x_range: [-50.0, 50.0],
            y_range: [-50.0, 50.0],
            z_range: [-2.0, 6.0],
        }
    }
}

/// Why views could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ViewError {
    #[error("view config: {key}: {reason}")]
    Config { key: &'static str, reason: String },
    #[error("point {index} has a non-finite coordinate ({value:?})")]
    NonFinite { index: usize, value: [f32; 3] },
    #[error("view buffer holds {found} values, expected 3 * R * R = {expected}")]
    BufferSize { expected: usize, found: usize },
    #[error("keyframe {keyframe} of the batch: {source}")]
    InBatch {
        keyframe: usize,
        #[source]
        source: Box<ViewError>,
    },
}

impl ViewConfig {
    /// Checks the values; the error names the key (relative to this struct).
    pub fn check(&self) -> Result<(), ViewError> {
        let bad = |key, reason: String| Err(ViewError::Config { key, reason });
        if self.resolution == 0 {
            return bad("resolution", "must be at least 1".into());
        }
        // Cell indices are stored as u32 and views as R * R buffers.
        if self.resolution > 1 << 15 {
            return bad(
                "resolution",
                format!("{} is above the limit 32768", self.resolution),
            );
        }
        for (key, [lo, hi]) in [
            ("x_range", self.x_range),
            ("y_range", self.y_range),
            ("z_range", self.z_range),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return bad(key, format!("[{lo}, {hi}] must be finite with min < max"));
            }
        }
        Ok(())
    }

    /// Pixels of one view, `R * R`.
    pub fn pixels(&self) -> usize {
        self.resolution * self.resolution
    }

    /// Cell edge along x, y, z, metres.
    pub fn voxel_size(&self) -> [f32; 3] {
        let r = self.resolution as f64;
        [self.x_range, self.y_range, self.z_range]
            .map(|[lo, hi]| ((f64::from(hi) - f64::from(lo)) / r) as f32)
    }

    /// The cell `(i_x, i_y, i_z)` holding `p`, `None` outside the extent (or not finite).
    #[inline]
    pub fn cell(&self, p: [f32; 3]) -> Option<[u32; 3]> {
        let r = self.resolution as f64;
        let axis = |v: f32, [lo, hi]: [f32; 2]| -> Option<u32> {
            let t = (f64::from(v) - f64::from(lo)) / (f64::from(hi) - f64::from(lo)) * r;
            // `t >= 0` is false for NaN.
            (t >= 0.0 && t < r).then(|| (t.floor() as u32).min(self.resolution as u32 - 1))
        };
        Some([
            axis(p[0], self.x_range)?,
            axis(p[1], self.y_range)?,
            axis(p[2], self.z_range)?,
        ])
    }

    /// The centre of cell `c`, metres.
    #[inline]
    pub fn voxel_centre(&self, c: [u32; 3]) -> [f32; 3] {
        let r = self.resolution as f64;
        let axis = |i: u32, [lo, hi]: [f32; 2]| -> f32 {
            let (lo, hi) = (f64::from(lo), f64::from(hi));
            (lo + (f64::from(i) + 0.5) * (hi - lo) / r) as f32
        };
        [
            axis(c[0], self.x_range),
            axis(c[1], self.y_range),
            axis(c[2], self.z_range),
        ]
    }
}

/// One of the three views, in tensor order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ViewKind {
    /// Bird's-eye view, rows x, columns y.
    Bev = 0,
    /// Front view, rows y, columns z.
    Front = 1,
    /// Side view, rows x, columns z.
    Side = 2,
}

impl ViewKind {
    /// The views in tensor order.
    pub const ALL: [ViewKind; 3] = [ViewKind::Bev, ViewKind::Front, ViewKind::Side];

    /// The view id fed to the network's view embedding (0 BEV, 1 front, 2 side), which is
    /// also the view's position within a keyframe's `[3, 1, R, R]` block.
    pub fn id(self) -> u32 {
        self as u32
    }

    /// The view's name.
    pub fn name(self) -> &'static str {
        match self {
            ViewKind::Bev => "bev",
            ViewKind::Front => "front",
            ViewKind::Side => "side",
        }
    }

    /// The `(row, column)` of cell `c` in this view.
    #[inline]
    pub fn pixel(self, c: [u32; 3]) -> (usize, usize) {
        let [x, y, z] = c.map(|v| v as usize);
        match self {
            ViewKind::Bev => (x, y),
            ViewKind::Front => (y, z),
            ViewKind::Side => (x, z),
        }
    }
}

/// Three binary occupancy maps of one keyframe, each `R x R`, row-major (module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Views {
    resolution: usize,
    maps: [Vec<bool>; 3],
}

impl Views {
    /// Three empty maps.
    pub fn empty(resolution: usize) -> Self {
        let n = resolution * resolution;
        Self {
            resolution,
            maps: [vec![false; n], vec![false; n], vec![false; n]],
        }
    }

    /// Maps from their flags (each `R * R`, row-major); `None` when a length is wrong.
    pub fn from_maps(resolution: usize, maps: [Vec<bool>; 3]) -> Option<Self> {
        let n = resolution * resolution;
        maps.iter()
            .all(|m| m.len() == n)
            .then_some(Self { resolution, maps })
    }

    /// `R`.
    pub fn resolution(&self) -> usize {
        self.resolution
    }

    /// One view's flags, row-major.
    pub fn map(&self, v: ViewKind) -> &[bool] {
        &self.maps[v as usize]
    }

    /// Whether pixel `(row, col)` of view `v` is occupied.
    pub fn get(&self, v: ViewKind, row: usize, col: usize) -> bool {
        self.maps[v as usize][row * self.resolution + col]
    }

    /// Occupied pixels of view `v`.
    pub fn occupied(&self, v: ViewKind) -> usize {
        self.maps[v as usize].iter().filter(|b| **b).count()
    }

    /// Marks cell `c` in all three views.
    #[inline]
    pub fn mark(&mut self, c: [u32; 3]) {
        for v in ViewKind::ALL {
            let (a, b) = v.pixel(c);
            self.maps[v as usize][a * self.resolution + b] = true;
        }
    }

    /// Writes `[3, 1, R, R]` (BEV, front, side) with occupied = 1, empty = -1 into `out`, which
    /// must hold `3 * R * R` values.
    pub fn write_f32(&self, out: &mut [f32]) -> Result<(), ViewError> {
        let n = self.resolution * self.resolution;
        if out.len() != 3 * n {
            return Err(ViewError::BufferSize {
                expected: 3 * n,
                found: out.len(),
            });
        }
        for (chunk, map) in out.chunks_exact_mut(n).zip(&self.maps) {
            for (o, m) in chunk.iter_mut().zip(map) {
                *o = if *m { 1.0 } else { -1.0 };
            }
        }
        Ok(())
    }

    /// [`Views::write_f32`] into a new buffer.
    pub fn to_f32(&self) -> Vec<f32> {
        self.maps
            .iter()
            .flatten()
            .map(|m| if *m { 1.0 } else { -1.0 })
            .collect()
    }
}

/// What a projection did with the points it was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct ProjectionStats {
    /// Points selected for this projection (e.g. the measured ones for the condition).
    pub selected: usize,
    /// Of those, inside the extent (marked).
    pub projected: usize,
    /// Of those, outside the extent (dropped).
    pub outside: usize,
}

/// Which points of the pseudo-radar target cloud make the target views (paper Table 3, left).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetSetting {
    /// `P_tar = P~ (+) F~`: measured returns and pseudo-radar foreground (the paper's final
    /// setting, Sec. 3.4).
    #[default]
    FgPlusRadar,
    /// The LiDAR-derived pseudo-radar foreground `F~` alone (the paper's weaker setting).
    LidarFgOnly,
}

impl TargetSetting {
    /// Whether points of origin `o` belong to the target.
    pub fn includes(self, o: Origin) -> bool {
        match self {
            TargetSetting::FgPlusRadar => matches!(o, Origin::Measured | Origin::Pseudo),
            TargetSetting::LidarFgOnly => o == Origin::Pseudo,
        }
    }
}

/// Calls `mark` with the cell of every selected point inside the extent.
fn for_each_cell(
    cloud: &HyperCloud,
    cfg: &ViewConfig,
    select: impl Fn(Origin) -> bool,
    mut mark: impl FnMut([u32; 3]),
) -> Result<ProjectionStats, ViewError> {
    let mut s = ProjectionStats::default();
    for (index, p) in cloud.points.iter().enumerate() {
        if !select(p.origin) {
            continue;
        }
        if !p.xyz.iter().all(|v| v.is_finite()) {
            return Err(ViewError::NonFinite {
                index,
                value: p.xyz,
            });
        }
        s.selected += 1;
        match cfg.cell(p.xyz) {
            Some(c) => {
                s.projected += 1;
                mark(c);
            }
            None => s.outside += 1,
        }
    }
    Ok(s)
}

/// The views of the points of `cloud` whose origin `select` accepts.
pub fn project_where(
    cloud: &HyperCloud,
    cfg: &ViewConfig,
    select: impl Fn(Origin) -> bool,
) -> Result<(Views, ProjectionStats), ViewError> {
    cfg.check()?;
    let mut views = Views::empty(cfg.resolution);
    let stats = for_each_cell(cloud, cfg, select, |c| views.mark(c))?;
    Ok((views, stats))
}

/// The views of every point of `cloud`, whatever its origin.
pub fn project(
    cloud: &HyperCloud,
    cfg: &ViewConfig,
) -> Result<(Views, ProjectionStats), ViewError> {
    project_where(cloud, cfg, |_| true)
}

/// The condition `c = Proj(P~)`: the views of the cloud's measured returns.
pub fn condition_views(
    cloud: &HyperCloud,
    cfg: &ViewConfig,
) -> Result<(Views, ProjectionStats), ViewError> {
    project_where(cloud, cfg, |o| o == Origin::Measured)
}

/// The target `x0 = Proj(P_tar)` of a pseudo-radar target cloud under `setting`.
pub fn target_views(
    cloud: &HyperCloud,
    setting: TargetSetting,
    cfg: &ViewConfig,
) -> Result<(Views, ProjectionStats), ViewError> {
    project_where(cloud, cfg, |o| setting.includes(o))
}

/// Projects the selected points straight into a `[3, 1, R, R]` block in `{-1, 1}` (the batch
/// hot path: no intermediate flag maps).
fn project_into_f32(
    cloud: &HyperCloud,
    cfg: &ViewConfig,
    select: impl Fn(Origin) -> bool,
    out: &mut [f32],
) -> Result<ProjectionStats, ViewError> {
    let r = cfg.resolution;
    let n = r * r;
    out.fill(-1.0);
    let (bev, rest) = out.split_at_mut(n);
    let (front, side) = rest.split_at_mut(n);
    for_each_cell(cloud, cfg, select, |c| {
        let [x, y, z] = c.map(|v| v as usize);
        bev[x * r + y] = 1.0;
        front[y * r + z] = 1.0;
        side[x * r + z] = 1.0;
    })
}

/// Views of many keyframes as one contiguous buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewBatch {
    /// `[B * 3, 1, R, R]` row-major, keyframe-major then BEV, front, side; values in `{-1, 1}`.
    pub data: Vec<f32>,
    /// `[B * 3, 1, R, R]`.
    pub shape: [usize; 4],
    /// One [`ViewKind::id`] per image (`B * 3`): 0, 1, 2, 0, 1, 2, ...
    pub view_ids: Vec<u32>,
    /// Per keyframe.
    pub stats: Vec<ProjectionStats>,
}

impl ViewBatch {
    /// Keyframes in the batch.
    pub fn keyframes(&self) -> usize {
        self.shape[0] / 3
    }

    /// The `[3, 1, R, R]` block of keyframe `k`.
    pub fn keyframe(&self, k: usize) -> &[f32] {
        let block = 3 * self.shape[2] * self.shape[3];
        &self.data[k * block..(k + 1) * block]
    }
}

fn batch<C: Borrow<HyperCloud> + Sync>(
    clouds: &[C],
    cfg: &ViewConfig,
    select: impl Fn(Origin) -> bool + Sync,
) -> Result<ViewBatch, ViewError> {
    cfg.check()?;
    let r = cfg.resolution;
    let block = 3 * r * r;
    let mut data = vec![0.0f32; clouds.len() * block];
    let stats = data
        .par_chunks_mut(block.max(1))
        .zip(clouds.par_iter())
        .enumerate()
        .map(|(keyframe, (out, cloud))| {
            project_into_f32(cloud.borrow(), cfg, &select, out).map_err(|e| ViewError::InBatch {
                keyframe,
                source: Box::new(e),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(ViewBatch {
        data,
        shape: [clouds.len() * 3, 1, r, r],
        view_ids: (0..clouds.len() * 3).map(|i| (i % 3) as u32).collect(),
        stats,
    })
}

/// Condition views `Proj(P~)` of every keyframe (inference input).
pub fn condition_batch<C: Borrow<HyperCloud> + Sync>(
    clouds: &[C],
    cfg: &ViewConfig,
) -> Result<ViewBatch, ViewError> {
    batch(clouds, cfg, |o| o == Origin::Measured)
}

/// Target views `Proj(P_tar)` of every keyframe under `setting`.
pub fn target_batch<C: Borrow<HyperCloud> + Sync>(
    clouds: &[C],
    setting: TargetSetting,
    cfg: &ViewConfig,
) -> Result<ViewBatch, ViewError> {
    batch(clouds, cfg, |o| setting.includes(o))
}

/// Condition and target of the same keyframes, for one training step.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingBatch {
    pub condition: ViewBatch,
    pub target: ViewBatch,
}

/// [`condition_batch`] and [`target_batch`] of pseudo-radar target clouds (the refine cache
/// stores `P_tar`, whose measured points are `P~`).
pub fn training_batch<C: Borrow<HyperCloud> + Sync>(
    clouds: &[C],
    setting: TargetSetting,
    cfg: &ViewConfig,
) -> Result<TrainingBatch, ViewError> {
    let (condition, target) = rayon::join(
        || condition_batch(clouds, cfg),
        || target_batch(clouds, setting, cfg),
    );
    Ok(TrainingBatch {
        condition: condition?,
        target: target?,
    })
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

    fn cfg(r: usize) -> ViewConfig {
        ViewConfig {
            resolution: r,
            ..Default::default()
        }
    }

    #[test]
    fn defaults_are_the_papers_and_checked() {
        let d = ViewConfig::default();
        assert_eq!(d.resolution, 512);
        assert_eq!((d.x_range, d.y_range), ([-50.0, 50.0], [-50.0, 50.0]));
        assert_eq!(d.z_range, [-2.0, 6.0]);
        assert!(d.check().is_ok());
        // 100 m / 512 = 0.1953125 m exactly; 8 m / 512 = 1/64 m.
        assert_eq!(d.voxel_size(), [0.1953125, 0.1953125, 0.015625]);
        let key = |c: ViewConfig| match c.check() {
            Err(ViewError::Config { key, .. }) => key,
            other => panic!("{other:?}"),
        };
        assert_eq!(key(cfg(0)), "resolution");
        assert_eq!(key(cfg(40_000)), "resolution");
        let mut c = cfg(64);
        c.z_range = [6.0, -2.0];
        assert_eq!(key(c.clone()), "z_range");
        c.z_range = [-2.0, f32::NAN];
        assert_eq!(key(c), "z_range");
        let mut c = cfg(64);
        c.x_range = [1.0, 1.0];
        assert_eq!(key(c), "x_range");
        // Typed configs: unknown keys are refused, missing ones take the defaults.
        let t: ViewConfig = toml::from_str("resolution = 64").unwrap();
        assert_eq!(t, cfg(64));
        let e = toml::from_str::<ViewConfig>("resolutoin = 64").unwrap_err();
        assert!(e.to_string().contains("resolutoin"), "{e}");
        let s: TargetSetting = serde_json::from_str("\"lidar_fg_only\"").unwrap();
        assert_eq!(s, TargetSetting::LidarFgOnly);
    }

    #[test]
    fn cells_by_hand_and_centre_roundtrip() {
        // R = 4 over [-50, 50): 25 m cells; z over [-2, 6): 2 m cells.
        let c = cfg(4);
        assert_eq!(c.cell([-50.0, -50.0, -2.0]), Some([0, 0, 0]));
        assert_eq!(c.cell([-25.0, 0.0, 0.0]), Some([1, 2, 1]));
        assert_eq!(c.cell([-25.001, 49.999, 5.999]), Some([0, 3, 3]));
        // Half-open extent.
        assert_eq!(c.cell([50.0, 0.0, 0.0]), None);
        assert_eq!(c.cell([0.0, -50.001, 0.0]), None);
        assert_eq!(c.cell([0.0, 0.0, 6.0]), None);
        assert_eq!(c.cell([f32::NAN, 0.0, 0.0]), None);
        assert_eq!(c.voxel_centre([0, 3, 1]), [-37.5, 37.5, 1.0]);
        // Every cell's centre lies in that cell, at every resolution we use.
        for r in [1usize, 7, 64, 128, 512] {
            let c = cfg(r);
            let step = (r / 37).max(1);
            for i in (0..r).step_by(step).chain([r - 1]) {
                for j in [0, r / 2, r - 1] {
                    let cell = [i as u32, j as u32, ((i + j) % r) as u32];
                    assert_eq!(c.cell(c.voxel_centre(cell)), Some(cell), "R {r} {cell:?}");
                }
            }
        }
    }

    #[test]
    fn views_of_a_hand_cloud() {
        let c = cfg(4);
        let cl = cloud(vec![
            // Cell (2, 0, 1).
            pt([0.1, -30.0, 1.0], Origin::Measured),
            // Cell (3, 3, 3).
            pt([40.0, 40.0, 5.0], Origin::Measured),
            // Outside in x and in z: dropped, counted.
            pt([60.0, 0.0, 0.0], Origin::Measured),
            pt([0.0, 0.0, 7.0], Origin::Measured),
        ]);
        let (v, s) = project(&cl, &c).unwrap();
        assert_eq!(
            s,
            ProjectionStats {
                selected: 4,
                projected: 2,
                outside: 2
            }
        );
        let on = |k: ViewKind| -> Vec<(usize, usize)> {
            (0..4)
                .flat_map(|a| (0..4).map(move |b| (a, b)))
                .filter(|&(a, b)| v.get(k, a, b))
                .collect()
        };
        assert_eq!(on(ViewKind::Bev), [(2, 0), (3, 3)]);
        assert_eq!(on(ViewKind::Front), [(0, 1), (3, 3)]);
        assert_eq!(on(ViewKind::Side), [(2, 1), (3, 3)]);
        // Flat layout: [3, 1, R, R], BEV then front then side, +1 occupied, -1 empty.
        let f = v.to_f32();
        assert_eq!(f.len(), 48);
        let ones: Vec<usize> = (0..48).filter(|&i| f[i] == 1.0).collect();
        assert_eq!(
            ones,
            [2 * 4, 3 * 4 + 3, 16 + 1, 16 + 15, 32 + 2 * 4 + 1, 32 + 15]
        );
        assert!(f.iter().all(|x| *x == 1.0 || *x == -1.0));
        let mut buf = vec![0.0; 47];
        assert!(matches!(
            v.write_f32(&mut buf),
            Err(ViewError::BufferSize {
                expected: 48,
                found: 47
            })
        ));
    }

    #[test]
    fn condition_and_target_select_by_origin() {
        let c = cfg(8);
        // Three points in three different cells of every view.
        let m = [-40.0, -40.0, -1.0];
        let p = [0.0, 10.0, 2.0];
        let g = [30.0, -20.0, 4.0];
        let cl = cloud(vec![
            pt(m, Origin::Measured),
            pt(p, Origin::Pseudo),
            pt(g, Origin::Generated),
        ]);
        let only = |pts: &[[f32; 3]]| {
            let mut v = Views::empty(8);
            pts.iter().for_each(|q| v.mark(c.cell(*q).unwrap()));
            v
        };
        assert_eq!(condition_views(&cl, &c).unwrap().0, only(&[m]));
        let (t, s) = target_views(&cl, TargetSetting::FgPlusRadar, &c).unwrap();
        assert_eq!((t, s.selected), (only(&[m, p]), 2));
        let (t, s) = target_views(&cl, TargetSetting::LidarFgOnly, &c).unwrap();
        assert_eq!((t, s.selected), (only(&[p]), 1));
        assert_eq!(project(&cl, &c).unwrap().0, only(&[m, p, g]));
    }

    #[test]
    fn batches_match_single_keyframes() {
        let c = cfg(16);
        let mut s = 1u64;
        let mut unit = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        let clouds: Vec<HyperCloud> = (0..5)
            .map(|k| {
                cloud(
                    (0..40 * k)
                        .map(|i| {
                            let o = if i % 3 == 0 {
                                Origin::Pseudo
                            } else {
                                Origin::Measured
                            };
                            pt(
                                [
                                    unit() * 120.0 - 60.0,
                                    unit() * 120.0 - 60.0,
                                    unit() * 10.0 - 3.0,
                                ],
                                o,
                            )
                        })
                        .collect(),
                )
            })
            .collect();
        let tb = training_batch(&clouds, TargetSetting::FgPlusRadar, &c).unwrap();
        for b in [&tb.condition, &tb.target] {
            assert_eq!(b.shape, [15, 1, 16, 16]);
            assert_eq!(b.keyframes(), 5);
            assert_eq!(b.view_ids, [0, 1, 2].repeat(5));
        }
        for (k, cl) in clouds.iter().enumerate() {
            let (cv, cs) = condition_views(cl, &c).unwrap();
            assert_eq!(tb.condition.keyframe(k), cv.to_f32(), "keyframe {k}");
            assert_eq!(tb.condition.stats[k], cs);
            let (tv, ts) = target_views(cl, TargetSetting::FgPlusRadar, &c).unwrap();
            assert_eq!(tb.target.keyframe(k), tv.to_f32());
            assert_eq!(tb.target.stats[k], ts);
            assert_eq!(ts.selected, cl.len());
            assert!(ts.outside > 0 || cl.is_empty());
        }
        // By reference as well as by value.
        let refs: Vec<&HyperCloud> = clouds.iter().collect();
        assert_eq!(condition_batch(&refs, &c).unwrap(), tb.condition);
        let empty = condition_batch::<HyperCloud>(&[], &c).unwrap();
        assert_eq!((empty.data.len(), empty.shape), (0, [0, 1, 16, 16]));
    }

    #[test]
    fn empty_and_non_finite_clouds() {
        let c = cfg(8);
        let (v, s) = project(&HyperCloud::default(), &c).unwrap();
        assert_eq!(v, Views::empty(8));
        assert_eq!(s, ProjectionStats::default());
        assert!(v.to_f32().iter().all(|x| *x == -1.0));
        let bad = cloud(vec![
            pt([0.0; 3], Origin::Measured),
            pt([1.0, f32::NAN, 0.0], Origin::Measured),
        ]);
        assert!(matches!(
            project(&bad, &c),
            Err(ViewError::NonFinite { index: 1, .. })
        ));
        // A non-finite point that the projection does not select is not looked at.
        let mut pseudo_bad = bad.clone();
        pseudo_bad.points[1].origin = Origin::Pseudo;
        assert!(condition_views(&pseudo_bad, &c).is_ok());
        let e = condition_batch(&[HyperCloud::default(), bad], &c).unwrap_err();
        assert!(matches!(e, ViewError::InBatch { keyframe: 1, .. }), "{e}");
        assert!(e.to_string().contains("point 1"), "{e}");
    }
}
