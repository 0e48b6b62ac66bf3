//! A uniform xy cell hash for fixed-radius queries (DESIGN.md: "a voxel hash where a
//! fixed-radius query is cheaper" than a k-d tree). Cells are `cell` metres square; a query of
//! radius `r` visits the `(2 ceil(r / cell) + 1)^2` cells around it and tests the 3D distance.
//! Nearest-neighbour search lives in [`crate::metrics`]; this answers only "is there / how many
//! within r", which is what validation and clustering ask, with an early exit.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A multiplicative hash for the packed cell key (the std SipHash costs more than the query).
#[derive(Default)]
pub struct CellHasher(u64);

impl Hasher for CellHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 =
                (self.0.rotate_left(5) ^ u64::from(*b)).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

type CellMap = HashMap<u64, (u32, u32), BuildHasherDefault<CellHasher>>;

fn pack(ix: i32, iy: i32) -> u64 {
    (u64::from(ix as u32) << 32) | u64::from(iy as u32)
}

/// Points bucketed by xy cell. Query results are indices into the slice it was built from.
pub struct XyGrid {
    inv_cell: f32,
    cell: f32,
    map: CellMap,
    /// Point indices sorted by cell.
    order: Vec<u32>,
    /// The points in `order`.
    sorted: Vec<[f32; 3]>,
}

impl XyGrid {
    /// Buckets `points` (finite coordinates; others are left out) into cells of `cell` metres.
    pub fn new(points: &[[f32; 3]], cell: f32) -> Self {
        let cell = if cell.is_finite() && cell > 0.0 {
            cell
        } else {
            1.0
        };
        let inv_cell = 1.0 / cell;
        let mut keyed: Vec<(u64, u32)> = points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.iter().all(|v| v.is_finite()))
            .map(|(i, p)| {
                let (ix, iy) = cell_of(p, inv_cell);
                (pack(ix, iy), i as u32)
            })
            .collect();
        keyed.sort_unstable();
        let mut map = CellMap::with_capacity_and_hasher(keyed.len() / 2 + 1, Default::default());
        let mut start = 0usize;
        while start < keyed.len() {
            let key = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == key {
                end += 1;
            }
            map.insert(key, (start as u32, end as u32));
            start = end;
        }
        let order: Vec<u32> = keyed.iter().map(|k| k.1).collect();
        let sorted = order.iter().map(|&i| points[i as usize]).collect();
        Self {
            inv_cell,
            cell,
            map,
            order,
            sorted,
        }
    }

    /// The cell size, metres.
    pub fn cell(&self) -> f32 {
        self.cell
    }

    /// Calls `f(index, squared distance)` for every point within `r` of `p` (3D distance) until
    /// `f` returns `false`. Returns whether the visit ran to the end.
    pub fn visit_within(&self, p: [f32; 3], r: f32, mut f: impl FnMut(u32, f32) -> bool) -> bool {
        if !(p.iter().all(|v| v.is_finite()) && r.is_finite() && r >= 0.0) {
            return true;
        }
        let r2 = r * r;
        let span = (r * self.inv_cell).ceil() as i32;
        let (cx, cy) = cell_of(&p, self.inv_cell);
        // The query's own cell first: an early-exit query usually ends there.
        let mut visit = |ix: i32, iy: i32| -> bool {
            let Some(&(a, b)) = self.map.get(&pack(ix, iy)) else {
                return true;
            };
            for k in a as usize..b as usize {
                let q = self.sorted[k];
                let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
                if d2 <= r2 && !f(self.order[k], d2) {
                    return false;
                }
            }
            true
        };
        if !visit(cx, cy) {
            return false;
        }
        for ix in cx - span..=cx + span {
            for iy in cy - span..=cy + span {
                if (ix, iy) != (cx, cy) && !visit(ix, iy) {
                    return false;
                }
            }
        }
        true
    }

    /// Whether some point lies within `r` of `p`.
    pub fn any_within(&self, p: [f32; 3], r: f32) -> bool {
        !self.visit_within(p, r, |_, _| false)
    }

    /// The number of points within `r` of `p`, not counting index `exclude`, counted up to `cap`.
    pub fn count_within(&self, p: [f32; 3], r: f32, exclude: Option<u32>, cap: usize) -> usize {
        let mut n = 0;
        self.visit_within(p, r, |i, _| {
            if Some(i) != exclude {
                n += 1;
            }
            n < cap
        });
        n
    }

    /// Appends the indices of all points within `r` of `p` to `out`.
    pub fn within(&self, p: [f32; 3], r: f32, out: &mut Vec<u32>) {
        self.visit_within(p, r, |i, _| {
            out.push(i);
            true
        });
    }
}

fn cell_of(p: &[f32; 3], inv_cell: f32) -> (i32, i32) {
    (
        (p[0] * inv_cell).floor() as i32,
        (p[1] * inv_cell).floor() as i32,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[[f32; 3]], p: [f32; 3], r: f32) -> Vec<u32> {
        let mut v: Vec<u32> = points
            .iter()
            .enumerate()
            .filter(|(_, q)| {
                (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2) <= r * r
            })
            .map(|(i, _)| i as u32)
            .collect();
        v.sort_unstable();
        v
    }

    #[test]
    fn matches_brute_force_for_radii_above_and_below_the_cell() {
        // A deterministic scatter with negative coordinates and clusters.
        let points: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let a = i as f32 * 0.618_034;
                let r = (i % 97) as f32 * 0.7;
                [
                    r * (a * std::f32::consts::TAU).cos() - 20.0,
                    r * (a * std::f32::consts::TAU).sin(),
                    (i % 5) as f32 * 0.3,
                ]
            })
            .collect();
        for cell in [0.5f32, 1.0, 3.0] {
            let g = XyGrid::new(&points, cell);
            for (qi, r) in [(0usize, 1.0f32), (17, 2.5), (555, 0.2), (1999, 7.0)] {
                let p = points[qi];
                let mut got = Vec::new();
                g.within(p, r, &mut got);
                got.sort_unstable();
                assert_eq!(got, brute(&points, p, r), "cell {cell} r {r}");
                assert_eq!(
                    g.count_within(p, r, Some(qi as u32), usize::MAX),
                    got.len() - 1
                );
                assert!(g.any_within(p, r));
            }
        }
    }

    #[test]
    fn empty_grid_and_non_finite_queries() {
        let g = XyGrid::new(&[[f32::NAN, 0.0, 0.0]], 1.0);
        assert!(!g.any_within([0.0, 0.0, 0.0], 5.0));
        let g = XyGrid::new(&[[0.0, 0.0, 0.0]], 1.0);
        assert!(!g.any_within([f32::NAN, 0.0, 0.0], 5.0));
        assert_eq!(g.count_within([0.0, 0.0, 0.0], 0.0, None, 10), 1);
    }
}
