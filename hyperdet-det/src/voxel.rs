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
use crate::sparse::hash::site_map_with_capacity;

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
        // key -> voxel index within this frame
        let mut map = site_map_with_capacity(points.len());
        let mut sums: Vec<([f64; POINT_FEATURES], u32, [i32; 3])> = Vec::new();
        for p in points.iter() {
            if p.iter().any(|v| !v.is_finite()) {
                dropped += 1;
                continue;
            }
            let Some(c) = grid.cell_with([p[0], p[1], p[2]], n) else {
                dropped += 1;
                continue;
            };
            let key = ((c[2] as u64) << 32) | ((c[1] as u64) << 16) | c[0] as u64;
            let i = *map.entry(key).or_insert_with(|| {
                sums.push(([0.0; POINT_FEATURES], 0, c));
                (sums.len() - 1) as u32
            });
            let s = &mut sums[i as usize];
            if s.1 < cap {
                for (acc, v) in s.0.iter_mut().zip(p) {
                    *acc += f64::from(*v);
                }
                s.1 += 1;
            }
        }
        // Sites are unique and their packed key orders as (z, y, x) (each axis < 2^16).
        sums.sort_unstable_by_key(|s| {
            ((s.2[2] as u64) << 32) | ((s.2[1] as u64) << 16) | s.2[0] as u64
        });
        for (sum, n, c) in sums {
            rows.push([b as i32, c[2], c[1], c[0]]);
            features.extend(sum.iter().map(|v| (v / f64::from(n)) as f32));
            counts.push(n);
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
}
