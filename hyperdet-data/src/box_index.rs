//! Which boxes contain which points, for many points against many boxes, without the
//! O(points x boxes) scan: boxes are binned by their bird's-eye-view bounding rectangle into a
//! uniform hash grid, and each point is tested (with [`Box3::contains`], the one point-in-box
//! test of the project) only against the boxes of its cell.
//!
//! Used wherever point counts per annotated box are needed: the synthetic world's
//! `num_lidar_pts` / `num_radar_pts`, and the dataset statistics.

use crate::geometry::Box3;
use std::collections::HashMap;

/// Boxes binned on a BEV grid.
#[derive(Debug, Clone)]
pub struct BoxIndex {
    boxes: Vec<Box3>,
    cell: f64,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl BoxIndex {
    /// Default grid cell, metres: about one car length, so a cell holds few boxes.
    pub const DEFAULT_CELL_M: f64 = 4.0;

    /// Indexes `boxes` (any frame; points must be given in the same frame).
    pub fn new(boxes: Vec<Box3>) -> Self {
        Self::with_cell(boxes, Self::DEFAULT_CELL_M)
    }

    /// Indexes `boxes` with grid cells of `cell` metres.
    pub fn with_cell(boxes: Vec<Box3>, cell: f64) -> Self {
        let cell = if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            Self::DEFAULT_CELL_M
        };
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, b) in boxes.iter().enumerate() {
            let corners = b.bev_corners();
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for [x, y] in corners {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
            if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
                continue;
            }
            let (cx0, cy0) = ((x0 / cell).floor() as i64, (y0 / cell).floor() as i64);
            let (cx1, cy1) = ((x1 / cell).floor() as i64, (y1 / cell).floor() as i64);
            for cx in cx0..=cx1 {
                for cy in cy0..=cy1 {
                    cells.entry((cx, cy)).or_default().push(i as u32);
                }
            }
        }
        Self { boxes, cell, cells }
    }

    /// The indexed boxes, in the order given.
    pub fn boxes(&self) -> &[Box3] {
        &self.boxes
    }

    /// Calls `f(box_index)` for every box containing `p` (boundary included).
    pub fn for_each_containing(&self, p: [f64; 3], mut f: impl FnMut(usize)) {
        if !(p[0].is_finite() && p[1].is_finite()) {
            return;
        }
        let key = (
            (p[0] / self.cell).floor() as i64,
            (p[1] / self.cell).floor() as i64,
        );
        if let Some(ids) = self.cells.get(&key) {
            for &i in ids {
                if self.boxes[i as usize].contains(p) {
                    f(i as usize);
                }
            }
        }
    }

    /// Whether any box contains `p`.
    pub fn any_contains(&self, p: [f64; 3]) -> bool {
        let mut hit = false;
        self.for_each_containing(p, |_| hit = true);
        hit
    }

    /// Counts, for each box, the points inside it; also returns how many points lie inside at
    /// least one box.
    pub fn count<I: IntoIterator<Item = [f64; 3]>>(&self, points: I) -> (Vec<usize>, usize) {
        let mut per_box = vec![0usize; self.boxes.len()];
        let mut inside_any = 0usize;
        for p in points {
            let mut hit = false;
            self.for_each_containing(p, |i| {
                per_box[i] += 1;
                hit = true;
            });
            inside_any += usize::from(hit);
        }
        (per_box, inside_any)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_counts_equal_brute_force() {
        let boxes: Vec<Box3> = (0..40)
            .map(|i| {
                let f = i as f64;
                Box3::new(
                    [f * 3.1 - 50.0, (f * 1.7).sin() * 20.0, 1.0],
                    [1.0 + (i % 3) as f64, 2.0 + (i % 5) as f64, 2.0],
                    f * 0.37,
                )
            })
            .collect();
        let idx = BoxIndex::new(boxes.clone());
        let pts: Vec<[f64; 3]> = (0..20000)
            .map(|i| {
                let f = i as f64;
                [
                    (f * 0.618_034).fract() * 140.0 - 60.0,
                    (f * 0.414_214).fract() * 50.0 - 25.0,
                    (f * 0.732_051).fract() * 3.0,
                ]
            })
            .collect();
        let (per_box, any) = idx.count(pts.iter().copied());
        for (b, &n) in boxes.iter().zip(&per_box) {
            assert_eq!(n, pts.iter().filter(|p| b.contains(**p)).count());
        }
        let brute_any = pts
            .iter()
            .filter(|p| boxes.iter().any(|b| b.contains(**p)))
            .count();
        assert_eq!(any, brute_any);
        assert!(any > 100, "{any}");
    }
}
