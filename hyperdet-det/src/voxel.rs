//! Voxelization with a mean VFE (OpenPCDet's `transform_points_to_voxels` + `MeanVFE`,
//! ALGORITHMS.md section 7): points `[x, y, z, rcs, v_d, dt]` ([`crate::sample`]) are binned into a regular grid
//! over `range`; each occupied voxel's feature is the mean of its first `max_points_per_voxel`
//! points (spconv's voxel generator keeps the first points it meets, in input order).
//!
//! Points outside the range, or with any non-finite feature, are dropped (counted in
//! [`Voxels::dropped`]). Voxels are ordered by `(batch, z, y, x)` so that a frame always gives
//! the same sites in the same order.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::sample::{POINT_FEATURES, PointFeatures};
use rayon::prelude::*;

/// A voxel grid that cannot be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum VoxelError {
    #[error("voxel grid: range {range:?} must have min < max on every axis, all finite")]
    Range { range: [f64; 6] },
    #[error("voxel grid: voxel size {size:?} must be positive and finite")]
    Size { size: [f64; 3] },
    #[error(
        "voxel grid: range {range:?} / voxel size {size:?} is not a whole number of voxels on axis {axis} ({cells:.4})"
    )]
    NotWhole {
        range: [f64; 6],
        size: [f64; 3],
        axis: usize,
        cells: f64,
    },
    #[error("voxel grid: {cells} cells on axis {axis}, more than {max}")]
    TooLarge {
        axis: usize,
        cells: usize,
        max: usize,
    },
    #[error("voxel grid: max_points_per_voxel must be at least 1")]
    MaxPoints,
}

/// The grid: range `[x_min, y_min, z_min, x_max, y_max, z_max]` (ego frame, m) and voxel size
/// `[x, y, z]` (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoxelGrid {
    pub range: [f64; 6],
    pub voxel_size: [f64; 3],
    /// Points averaged per voxel at most (OpenPCDet `MAX_POINTS_PER_VOXEL`).
    #[serde(default = "default_max_points")]
    pub max_points_per_voxel: usize,
}

fn default_max_points() -> usize {
    10
}

impl Default for VoxelGrid {
    /// A radar grid: +-51.2 m around the ego (the paper's 50 m evaluation range), -3..5 m in z,
    /// 0.2 x 0.2 x 0.25 m voxels (512 x 512 x 32 cells).
    fn default() -> Self {
        Self {
            range: [-51.2, -51.2, -3.0, 51.2, 51.2, 5.0],
            voxel_size: [0.2, 0.2, 0.25],
            max_points_per_voxel: 10,
        }
    }
}

impl VoxelGrid {
    /// Checks the grid and returns its shape `[z, y, x]` in cells.
    pub fn shape(&self) -> Result<[usize; 3], VoxelError> {
        let r = self.range;
        if r.iter().any(|v| !v.is_finite()) || (0..3).any(|a| r[a] >= r[a + 3]) {
            return Err(VoxelError::Range { range: r });
        }
        let s = self.voxel_size;
        if s.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(VoxelError::Size { size: s });
        }
        if self.max_points_per_voxel == 0 {
            return Err(VoxelError::MaxPoints);
        }
        let mut cells = [0usize; 3];
        for a in 0..3 {
            let c = (r[a + 3] - r[a]) / s[a];
            if (c - c.round()).abs() > 1e-4 {
                return Err(VoxelError::NotWhole {
                    range: r,
                    size: s,
                    axis: a,
                    cells: c,
                });
            }
            let c = c.round() as usize;
            if c > 1 << 15 {
                return Err(VoxelError::TooLarge {
                    axis: a,
                    cells: c,
                    max: 1 << 15,
                });
            }
            cells[a] = c;
        }
        Ok([cells[2], cells[1], cells[0]])
    }

    /// The voxel `[x, y, z]` of a point, or `None` outside the range.
    pub fn cell_of(&self, p: [f32; 3]) -> Option<[i32; 3]> {
        self.cell_with(p, self.cells_per_axis())
    }

    /// Cells along x, y, z (`range / voxel_size`, rounded).
    fn cells_per_axis(&self) -> [i64; 3] {
        [0, 1, 2].map(|a| ((self.range[a + 3] - self.range[a]) / self.voxel_size[a]).round() as i64)
    }

    /// [`VoxelGrid::cell_of`] with the cells per axis computed once.
    #[inline]
    fn cell_with(&self, p: [f32; 3], n: [i64; 3]) -> Option<[i32; 3]> {
        let mut c = [0i32; 3];
        for a in 0..3 {
            let v = f64::from(p[a]);
            if !(v >= self.range[a] && v < self.range[a + 3]) {
                return None;
            }
            let i = ((v - self.range[a]) / self.voxel_size[a]).floor() as i64;
            if i < 0 || i >= n[a] {
                return None;
            }
            c[a] = i as i32;
        }
        Some(c)
    }
}

/// Voxelized frames of one batch.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Voxels {
    /// `[batch, z, y, x]` per voxel.
    pub rows: Vec<[i32; 4]>,
    /// Mean features, `POINT_FEATURES` per voxel.
    pub features: Vec<f32>,
    /// Points averaged into each voxel.
    pub counts: Vec<u32>,
    /// Points dropped (outside the range or non-finite).
    pub dropped: usize,
    /// Grid shape `[z, y, x]`.
    pub shape: [usize; 3],
    pub batch_size: usize,
}

impl Voxels {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

/// Voxelizes the frames of a batch (frame `b` is batch index `b`).
pub fn voxelize(grid: &VoxelGrid, frames: &[&[PointFeatures]]) -> Result<Voxels, VoxelError> {
    let shape = grid.shape()?;
    let cap = grid.max_points_per_voxel as u32;
    let n = grid.cells_per_axis();
    let mut rows = Vec::new();
    let mut features = Vec::new();
    let mut counts = Vec::new();
    let mut dropped = 0;
    for (b, points) in frames.iter().enumerate() {
        // (cell key, point index) of every kept point, sorted: each voxel's points are then
        // adjacent and in input order, and the keys order as (z, y, x) (each axis < 2^16).
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .with_min_len(1 << 12)
            .enumerate()
            .filter_map(|(i, p)| {
                if p.iter().any(|v| !v.is_finite()) {
                    return None;
                }
                let c = grid.cell_with([p[0], p[1], p[2]], n)?;
                let key = ((c[2] as u64) << 32) | ((c[1] as u64) << 16) | c[0] as u64;
                Some((key, i as u32))
            })
            .collect();
        dropped += points.len() - keyed.len();
        if keyed.len() >= 1 << 14 {
            keyed.par_sort_unstable();
        } else {
            keyed.sort_unstable();
        }
        let mut at = 0;
        while at < keyed.len() {
            let key = keyed[at].0;
            let mut end = at + 1;
            while end < keyed.len() && keyed[end].0 == key {
                end += 1;
            }
            let mut sum = [0.0f64; POINT_FEATURES];
            let used = (end - at).min(cap as usize);
            for &(_, i) in &keyed[at..at + used] {
                for (acc, v) in sum.iter_mut().zip(&points[i as usize]) {
                    *acc += f64::from(*v);
                }
            }
            let (z, y, x) = (
                (key >> 32) as i32,
                ((key >> 16) & 0xffff) as i32,
                (key & 0xffff) as i32,
            );
            rows.push([b as i32, z, y, x]);
            features.extend(sum.iter().map(|v| (v / used as f64) as f32));
            counts.push(used as u32);
            at = end;
        }
    }
    Ok(Voxels {
        rows,
        features,
        counts,
        dropped,
        shape,
        batch_size: frames.len().max(1),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> VoxelGrid {
        VoxelGrid {
            range: [0.0, 0.0, 0.0, 4.0, 2.0, 1.0],
            voxel_size: [1.0, 1.0, 0.5],
            max_points_per_voxel: 2,
        }
    }

    #[test]
    fn shape_and_bad_grids() {
        assert_eq!(grid().shape().unwrap(), [2, 2, 4]);
        let mut g = grid();
        g.voxel_size[0] = 0.0;
        assert!(matches!(g.shape(), Err(VoxelError::Size { .. })));
        let mut g = grid();
        g.voxel_size[0] = 0.3;
        assert!(matches!(g.shape(), Err(VoxelError::NotWhole { .. })));
        let mut g = grid();
        g.range[3] = f64::NAN;
        assert!(matches!(g.shape(), Err(VoxelError::Range { .. })));
        let mut g = grid();
        g.max_points_per_voxel = 0;
        assert!(matches!(g.shape(), Err(VoxelError::MaxPoints)));
    }

    #[test]
    fn mean_of_first_points_sorted_sites() {
        let a = [
            [3.5, 1.5, 0.7, 1.0, 2.0, 0.0],
            [0.2, 0.2, 0.2, 3.0, 0.0, 0.1],
            [0.4, 0.6, 0.1, 5.0, 2.0, 0.3],
            [0.9, 0.9, 0.4, 100.0, 100.0, 100.0], // third point of the voxel: not averaged
            [4.0, 0.5, 0.5, 0.0, 0.0, 0.0],       // x == max: outside
            [f32::NAN, 0.5, 0.5, 0.0, 0.0, 0.0],
        ];
        let b = [[1.5, 0.5, 0.2, -1.0, 0.0, 0.0]];
        let v = voxelize(&grid(), &[&a, &b]).unwrap();
        assert_eq!(v.rows, vec![[0, 0, 0, 0], [0, 1, 1, 3], [1, 0, 0, 1]]);
        assert_eq!(v.counts, vec![2, 1, 1]);
        assert_eq!(v.dropped, 2);
        let f0 = &v.features[0..6];
        let want = [0.3, 0.4, 0.15, 4.0, 1.0, 0.2];
        for (x, w) in f0.iter().zip(want) {
            assert!((x - w).abs() < 1e-6, "{f0:?}");
        }
        assert_eq!(&v.features[12..18], &b[0]);
    }

    /// Many points (the parallel paths) against a map of cells in input order.
    #[test]
    fn many_points_match_a_map_of_first_points() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let grid = VoxelGrid {
            range: [-8.0, -8.0, -1.0, 8.0, 8.0, 1.0],
            voxel_size: [0.5, 0.5, 0.25],
            max_points_per_voxel: 3,
        };
        let points: Vec<PointFeatures> = (0..60_000)
            .map(|i| {
                let mut p = [0.0f32; POINT_FEATURES];
                for (a, v) in p.iter_mut().enumerate() {
                    *v = match a {
                        0 | 1 => rng.random_range(-9.0..9.0),
                        2 => rng.random_range(-1.2..1.2),
                        _ => rng.random_range(-5.0..5.0),
                    };
                }
                if i % 997 == 0 {
                    p[4] = f32::NAN;
                }
                p
            })
            .collect();
        let v = voxelize(&grid, &[&points[..], &points[..1000]]).unwrap();
        // The reference: every frame's points in input order into a BTreeMap of (z, y, x).
        let mut want: Vec<([i32; 4], Vec<f32>, u32)> = Vec::new();
        let mut dropped = 0;
        for (b, frame) in [&points[..], &points[..1000]].iter().enumerate() {
            let mut cells: std::collections::BTreeMap<[i32; 3], Vec<&PointFeatures>> =
                Default::default();
            for p in frame.iter() {
                match grid.cell_of([p[0], p[1], p[2]]) {
                    Some(c) if p.iter().all(|x| x.is_finite()) => {
                        cells.entry([c[2], c[1], c[0]]).or_default().push(p)
                    }
                    _ => dropped += 1,
                }
            }
            for (c, ps) in cells {
                let used = &ps[..ps.len().min(3)];
                let mean = (0..POINT_FEATURES)
                    .map(|a| {
                        (used.iter().map(|p| f64::from(p[a])).sum::<f64>() / used.len() as f64)
                            as f32
                    })
                    .collect();
                want.push(([b as i32, c[0], c[1], c[2]], mean, used.len() as u32));
            }
        }
        assert_eq!(v.dropped, dropped);
        assert_eq!(v.len(), want.len());
        assert!(v.len() > 8000, "{}", v.len());
        for (i, (row, mean, n)) in want.iter().enumerate() {
            assert_eq!(&v.rows[i], row, "voxel {i}");
            assert_eq!(v.counts[i], *n, "voxel {i}");
            assert_eq!(
                &v.features[i * POINT_FEATURES..(i + 1) * POINT_FEATURES],
                &mean[..]
            );
        }
    }
}
