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

/// Points bucketed by dense xy cell and by group (a small integer such as the source radar),
/// for many queries over one cloud (cross-sensor validation, [`super::validate`]). Where
/// [`XyGrid`] answers "is there a point within r", this answers "is there a point of group g
/// within r" (or "how many"), and, with a mask radius, "which groups have points near p" in one
/// look-up. A counting sort over the cloud's bounding box replaces a comparison sort and a hash
/// map: each (cell, group) is a contiguous run, and inside a run the points are ordered by a
/// finer sub-cell, so that one grid serves a large radius (whole cells) and a small one (a few
/// sub-cells, found by binary search) alike. Cells are slightly larger than asked (a relative
/// 1e-4) so that a query of the asked radius visits `3 x 3` (sub-)cells; a query visits every
/// (sub-)cell that a point within its f32 distance can lie in, so results are exact.
pub struct GroupGrid {
    /// Sub-cell size and its inverse, metres; a cell is `sub x sub` sub-cells.
    fine: f64,
    inv_fine: f64,
    sub: usize,
    x0: f64,
    y0: f64,
    /// Sub-cells along x and y.
    fnx: usize,
    fny: usize,
    /// Cells along x.
    nx: usize,
    groups: usize,
    /// Run of bucket `(cy * nx + cx) * groups + g` is `start[b]..start[b + 1]`.
    start: Vec<u32>,
    /// Per cell: bit g set when group g may have a point within `mask_radius` of a point of the
    /// cell (a superset; all ones for 64 groups or more). Empty without a mask radius.
    near_mask: Vec<u64>,
    /// Point indices in bucket order.
    order: Vec<u32>,
    /// The points in bucket order.
    sorted: Vec<[f32; 3]>,
    /// Their sub-cell in the cell, `sy << 4 | sx` (ascending within a run).
    sorted_sub: Vec<u8>,
}

/// The query reach of radius `r`: points within `r` by the f32 distance lie within
/// `r (1 + 1e-5)` exactly (the f32 differences of nearby coordinates are exact or off by
/// half an ulp of the difference).
fn reach(r: f32) -> f64 {
    f64::from(r) * (1.0 + 1e-5) + 1e-6
}

/// A cell size with the margin that lets a query of radius `r` stay within `3 x 3` cells.
fn with_margin(cell: f32) -> f64 {
    let c = if cell.is_finite() && cell > 0.0 {
        f64::from(cell)
    } else {
        1.0
    };
    c * (1.0 + 1e-4) + 1e-5
}

impl GroupGrid {
    /// The most buckets (cells x groups) a grid allocates per point, beyond a floor of 2^16:
    /// a cloud spread wider gets larger cells, which keeps queries exact and only makes them
    /// scan more.
    const BUCKETS_PER_POINT: usize = 8;
    /// Runs this short are scanned whole rather than searched for sub-cells.
    const SHORT_RUN: usize = 64;

    /// Buckets `points` with `group[i] < groups` into cells of at least `cell` metres, each
    /// split into sub-cells of at least `fine` metres (at most 16 x 16; none when `fine` is at
    /// least `cell`); points with a non-finite coordinate are left out. With `mask_radius`,
    /// [`Self::groups_near`] answers for that radius from a per-cell table.
    pub fn new(
        points: &[[f32; 3]],
        group: &[u8],
        groups: usize,
        cell: f32,
        fine: f32,
        mask_radius: Option<f32>,
    ) -> Self {
        assert_eq!(points.len(), group.len(), "one group per point");
        let groups = groups.max(1);
        let finite = |p: &[f32; 3]| p.iter().all(|v| v.is_finite());
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points.iter().filter(|p| finite(p)) {
            for a in 0..2 {
                lo[a] = lo[a].min(f64::from(p[a]));
                hi[a] = hi[a].max(f64::from(p[a]));
            }
        }
        if lo[0] > hi[0] {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let (w, h) = (hi[0] - lo[0], hi[1] - lo[1]);
        let mut c = with_margin(cell);
        let cap = ((points.len() * Self::BUCKETS_PER_POINT).max(1 << 16) / groups).max(1) as f64;
        if (w / c + 1.0) * (h / c + 1.0) > cap {
            // About the smallest square cell with at most `cap` cells over the box.
            c = c.max(((w * h / cap).sqrt()).max((w + h) / cap) * 1.5);
        }
        let sub = ((c / with_margin(fine)).floor() as usize).clamp(1, 16);
        let fine = c / sub as f64;
        let inv_fine = 1.0 / fine;
        let fnx = (w * inv_fine) as usize + 1;
        let fny = (h * inv_fine) as usize + 1;
        let (nx, ny) = (fnx.div_ceil(sub), fny.div_ceil(sub));
        let nb = nx * ny * groups;
        let mut grid = Self {
            fine,
            inv_fine,
            sub,
            x0: lo[0],
            y0: lo[1],
            fnx,
            fny,
            nx,
            groups,
            start: vec![0; nb + 1],
            near_mask: Vec::new(),
            order: Vec::new(),
            sorted: Vec::new(),
            sorted_sub: Vec::new(),
        };
        let mut cell_mask = if mask_radius.is_some() {
            vec![0u64; nx * ny]
        } else {
            Vec::new()
        };
        // Bucket and sub-cell of every point (u32::MAX: left out).
        let mut bucket = vec![u32::MAX; points.len()];
        let mut subcell = vec![0u8; points.len()];
        let mut sub_count = [0u32; 256];
        for (i, (p, &g)) in points.iter().zip(group).enumerate() {
            if !finite(p) {
                continue;
            }
            let (fx, fy) = grid.fine_of(p);
            let cell = (fy / sub) * nx + fx / sub;
            let g = usize::from(g).min(groups - 1);
            if let Some(m) = cell_mask.get_mut(cell) {
                *m |= if groups < 64 { 1u64 << g } else { u64::MAX };
            }
            bucket[i] = (cell * groups + g) as u32;
            let s = ((fy % sub) << 4 | (fx % sub)) as u8;
            subcell[i] = s;
            sub_count[usize::from(s)] += 1;
            grid.start[cell * groups + g] += 1;
        }
        // Two stable counting sorts: by sub-cell, then by bucket, giving (bucket, sub-cell)
        // order. Bucket starts: inclusive prefix sums (ends), then a backward scatter leaves
        // each at its start. (The sums run in a register: summing in place through memory
        // serialises on store-to-load forwarding.)
        let mut acc = 0u32;
        for e in sub_count.iter_mut() {
            let n = *e;
            *e = acc;
            acc += n;
        }
        let total = acc as usize;
        let mut by_sub = vec![0u32; total];
        for (i, &b) in bucket.iter().enumerate() {
            if b != u32::MAX {
                let e = &mut sub_count[usize::from(subcell[i])];
                by_sub[*e as usize] = i as u32;
                *e += 1;
            }
        }
        let mut acc = 0u32;
        for e in &mut grid.start[..nb] {
            acc += *e;
            *e = acc;
        }
        grid.start[nb] = acc;
        grid.order = vec![0; total];
        grid.sorted = vec![[0.0; 3]; total];
        grid.sorted_sub = vec![0; total];
        for &i in by_sub.iter().rev() {
            let i = i as usize;
            let e = &mut grid.start[bucket[i] as usize];
            *e -= 1;
            let k = *e as usize;
            grid.order[k] = i as u32;
            grid.sorted[k] = points[i];
            grid.sorted_sub[k] = subcell[i];
        }
        if let Some(r) = mask_radius {
            // A query of radius r from anywhere in a cell reaches at most `s` cells to each
            // side; dilate the occupancy masks by s along x, then along y.
            let s = ((reach(r) / c).ceil() as usize).min(nx.max(ny));
            let mut row = vec![0u64; nx * ny];
            for iy in 0..ny {
                for ix in 0..nx {
                    let mut m = 0;
                    for jx in ix.saturating_sub(s)..=(ix + s).min(nx - 1) {
                        m |= cell_mask[iy * nx + jx];
                    }
                    row[iy * nx + ix] = m;
                }
            }
            for iy in 0..ny {
                for ix in 0..nx {
                    let mut m = 0;
                    for jy in iy.saturating_sub(s)..=(iy + s).min(ny - 1) {
                        m |= row[jy * nx + ix];
                    }
                    cell_mask[iy * nx + ix] = m;
                }
            }
            grid.near_mask = cell_mask;
        }
        grid
    }

    /// The cell size in use, metres (at least the one asked for).
    pub fn cell(&self) -> f32 {
        (self.fine * self.sub as f64) as f32
    }

    /// The sub-cell size in use, metres.
    pub fn fine(&self) -> f32 {
        self.fine as f32
    }

    /// The indices of the bucketed points in bucket order (cell by cell): queries made in this
    /// order touch the grid's memory coherently.
    pub fn order(&self) -> &[u32] {
        &self.order
    }

    /// The sub-cell of `p`, clamped to the grid (`as usize` floors non-negative values and
    /// saturates negative ones at 0, without a libm `floor` call).
    fn fine_of(&self, p: &[f32; 3]) -> (usize, usize) {
        let fx = (f64::from(p[0]) - self.x0) * self.inv_fine;
        let fy = (f64::from(p[1]) - self.y0) * self.inv_fine;
        (
            (fx as usize).min(self.fnx - 1),
            (fy as usize).min(self.fny - 1),
        )
    }

    /// The sub-cells a query of radius `r` around `p` must visit, as inclusive index ranges,
    /// or `None` when none holds a point.
    fn span(&self, p: [f32; 3], r: f32) -> Option<([usize; 2], [usize; 2])> {
        if !(p.iter().all(|v| v.is_finite()) && r.is_finite() && r >= 0.0) {
            return None;
        }
        let reach = reach(r);
        let axis = |v: f32, v0: f64, n: usize| -> Option<[usize; 2]> {
            let a = (f64::from(v) - reach - v0) * self.inv_fine;
            let b = (f64::from(v) + reach - v0) * self.inv_fine;
            // `as usize` floors the non-negative and maps the negative to 0.
            if b < 0.0 || a as usize >= n {
                return None;
            }
            Some([a as usize, (b as usize).min(n - 1)])
        };
        Some((
            axis(p[0], self.x0, self.fnx)?,
            axis(p[1], self.y0, self.fny)?,
        ))
    }

    /// A superset of the groups with a point within the mask radius of `p`, as a bit mask;
    /// all ones without a mask radius, for 64 groups or more, or for `p` outside the box.
    pub fn groups_near(&self, p: [f32; 3]) -> u64 {
        if self.near_mask.is_empty() {
            return u64::MAX;
        }
        if !p.iter().all(|v| v.is_finite()) {
            return 0;
        }
        let inside = |v: f32, v0: f64, n: usize| {
            let t = (f64::from(v) - v0) * self.inv_fine;
            (0.0..n as f64).contains(&t)
        };
        if !(inside(p[0], self.x0, self.fnx) && inside(p[1], self.y0, self.fny)) {
            return u64::MAX;
        }
        let (fx, fy) = self.fine_of(&p);
        self.near_mask[(fy / self.sub) * self.nx + fx / self.sub]
    }

    /// Calls `f(index, squared distance)` for every point of group `g` within `r` of `p` (3D
    /// distance) until `f` returns `false`, the query's own cell first. Returns whether the
    /// visit ran to the end.
    pub fn visit_group_within(
        &self,
        p: [f32; 3],
        r: f32,
        g: u8,
        mut f: impl FnMut(u32, f32) -> bool,
    ) -> bool {
        let Some((xs, ys)) = self.span(p, r) else {
            return true;
        };
        if usize::from(g) >= self.groups {
            return true;
        }
        let sub = self.sub;
        let r2 = r * r;
        let mut scan = |k0: usize, k1: usize| -> bool {
            for k in k0..k1 {
                let q = self.sorted[k];
                let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2);
                if d2 <= r2 && !f(self.order[k], d2) {
                    return false;
                }
            }
            true
        };
        // One cell: its whole run, or the rows of sub-cells the query covers.
        let mut visit = |cx: usize, cy: usize| -> bool {
            let b = (cy * self.nx + cx) * self.groups + usize::from(g);
            let (a, e) = (self.start[b] as usize, self.start[b + 1] as usize);
            if a == e {
                return true;
            }
            let (bx, by) = (cx * sub, cy * sub);
            let lx = [xs[0].max(bx) - bx, xs[1].min(bx + sub - 1) - bx];
            let ly = [ys[0].max(by) - by, ys[1].min(by + sub - 1) - by];
            if lx == [0, sub - 1] && ly == [0, sub - 1] {
                return scan(a, e);
            }
            let subs = &self.sorted_sub[a..e];
            if e - a <= Self::SHORT_RUN {
                for (k, &s) in subs.iter().enumerate() {
                    let (sx, sy) = (usize::from(s & 15), usize::from(s >> 4));
                    if (lx[0]..=lx[1]).contains(&sx)
                        && (ly[0]..=ly[1]).contains(&sy)
                        && !scan(a + k, a + k + 1)
                    {
                        return false;
                    }
                }
                return true;
            }
            for sy in ly[0]..=ly[1] {
                let (s0, s1) = ((sy << 4 | lx[0]) as u8, (sy << 4 | lx[1]) as u8);
                let k0 = subs.partition_point(|&s| s < s0);
                let k1 = k0 + subs[k0..].partition_point(|&s| s <= s1);
                if !scan(a + k0, a + k1) {
                    return false;
                }
            }
            true
        };
        let (cxs, cys) = ([xs[0] / sub, xs[1] / sub], [ys[0] / sub, ys[1] / sub]);
        let (ox, oy) = self.fine_of(&p);
        let own = (ox / sub, oy / sub);
        let own_inside = (cxs[0]..=cxs[1]).contains(&own.0) && (cys[0]..=cys[1]).contains(&own.1);
        if own_inside && !visit(own.0, own.1) {
            return false;
        }
        for cy in cys[0]..=cys[1] {
            for cx in cxs[0]..=cxs[1] {
                if (!own_inside || (cx, cy) != own) && !visit(cx, cy) {
                    return false;
                }
            }
        }
        true
    }

    /// Whether some point of group `g` lies within `r` of `p`.
    ///
    /// The points of `g` in `p`'s own cell are tried first, straight from the cell's run (when
    /// one of them is close enough, as is usual for a radius of a cell or more, no search
    /// region is set up at all).
    pub fn any_group_within(&self, p: [f32; 3], r: f32, g: u8) -> bool {
        if usize::from(g) >= self.groups
            || !(p.iter().all(|v| v.is_finite()) && r.is_finite() && r >= 0.0)
        {
            return false;
        }
        let (ox, oy) = self.fine_of(&p);
        let b = ((oy / self.sub) * self.nx + ox / self.sub) * self.groups + usize::from(g);
        let (a, e) = (self.start[b] as usize, self.start[b + 1] as usize);
        let r2 = r * r;
        let near = |q: &[f32; 3]| {
            (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2) <= r2
        };
        if self.sorted[a..e].iter().any(near) {
            return true;
        }
        !self.visit_group_within(p, r, g, |_, _| false)
    }

    /// The number of points of group `g` within `r` of `p`, not counting index `exclude`,
    /// counted up to `cap`.
    pub fn count_group_within(
        &self,
        p: [f32; 3],
        r: f32,
        g: u8,
        exclude: Option<u32>,
        cap: usize,
    ) -> usize {
        let mut n = 0;
        self.visit_group_within(p, r, g, |i, _| {
            if Some(i) != exclude {
                n += 1;
            }
            n < cap
        });
        n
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
    fn group_grid_matches_brute_force() {
        let points: Vec<[f32; 3]> = (0..3000)
            .map(|i| {
                let a = i as f32 * 0.618_034;
                let r = (i % 89) as f32 * 0.9;
                [
                    r * (a * std::f32::consts::TAU).cos() + 35.0,
                    r * (a * std::f32::consts::TAU).sin() - 7.0,
                    (i % 7) as f32 * 0.4,
                ]
            })
            .collect();
        let group: Vec<u8> = (0..points.len()).map(|i| (i * 7 % 5) as u8).collect();
        for (cell, fine) in [(5.0f32, 1.0f32), (2.0, 2.0), (0.7, 0.1), (10.0, 0.5)] {
            let g = GroupGrid::new(&points, &group, 5, cell, fine, Some(2.0 * cell));
            assert!(g.cell() >= cell && g.fine() >= fine.min(g.cell()));
            for (qi, r) in [
                (0usize, 1.0f32),
                (17, 2.5),
                (555, 0.2),
                (1999, 7.0),
                (2999, 12.0),
            ] {
                // From a cloud point and from just outside the cloud's box.
                for p in [points[qi], [points[qi][0] + 80.0, points[qi][1], 0.0]] {
                    for grp in 0..5u8 {
                        let mut got = Vec::new();
                        g.visit_group_within(p, r, grp, |i, _| {
                            got.push(i);
                            true
                        });
                        got.sort_unstable();
                        let want: Vec<u32> = brute(&points, p, r)
                            .into_iter()
                            .filter(|&i| group[i as usize] == grp)
                            .collect();
                        assert_eq!(got, want, "cell {cell} fine {fine} r {r} group {grp}");
                        assert_eq!(g.any_group_within(p, r, grp), !want.is_empty());
                        if !want.is_empty() && r <= 2.0 * cell {
                            assert!(g.groups_near(p) & (1 << grp) != 0);
                        }
                    }
                }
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
        // The own-cell shortcut of `any_group_within` answers as the full query does for
        // radii that the query refuses and for non-finite points.
        let g = GroupGrid::new(
            &[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]],
            &[0, 1],
            2,
            5.0,
            1.0,
            None,
        );
        for r in [f32::INFINITY, f32::NAN, -1.0] {
            assert!(!g.any_group_within([0.0, 0.0, 0.0], r, 1), "r {r}");
        }
        assert!(!g.any_group_within([f32::NAN, 0.0, 0.0], 1.0, 1));
        assert!(g.any_group_within([0.0, 0.0, 0.0], 0.5, 1));
        assert!(!g.any_group_within([0.0, 0.0, 0.0], 0.4, 1));
        assert!(!g.any_group_within([0.0, 0.0, 0.0], 1.0, 2));
    }
}
