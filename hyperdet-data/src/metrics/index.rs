//! [`PointIndex`]: the project's nearest-neighbour search over a fixed set of 3D points.

use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use rayon::prelude::*;
use std::num::NonZero;

/// Leaf size of the tree (kiddo's default).
const BUCKET: usize = 32;
/// Queries per rayon task in batch queries.
const BATCH_MIN_LEN: usize = 256;

type Tree = ImmutableKdTree<f32, u32, 3, BUCKET>;

/// A k-d tree over 3D points (kiddo's immutable tree: balanced, any number of duplicates).
///
/// Results are `(input index, squared distance)` pairs: the index into the slice the tree was
/// built from, the squared Euclidean distance in `f32`. Points with a non-finite coordinate
/// are left out of the tree (indices still refer to the input slice); so are points beyond
/// the 2^32 - 1-th. A query with a non-finite coordinate finds nothing. "Within `r`" means a
/// squared distance of at most `r * r` (inclusive, in `f32`); a negative or NaN radius holds
/// nothing. Among equidistant neighbours, which one comes first is unspecified. Queries take
/// `&self` and are thread-safe; the `*_batch` methods and [`PointIndex::nearest_distances`]
/// run over their queries in parallel (rayon) and answer in query order.
#[derive(Debug)]
pub struct PointIndex {
    tree: Option<Tree>,
    /// Input index of each tree item; `None` when every input point is in the tree.
    ids: Option<Vec<u32>>,
    len: usize,
}

impl PointIndex {
    /// Builds the tree over the finite points of `points`.
    pub fn new(points: &[[f32; 3]]) -> Self {
        let points = &points[..points.len().min(u32::MAX as usize)];
        let finite = |p: &[f32; 3]| p.iter().all(|v| v.is_finite());
        let (tree, ids, len) = if points.iter().all(finite) {
            let tree = (!points.is_empty()).then(|| Tree::new_from_slice(points));
            (tree, None, points.len())
        } else {
            let ids: Vec<u32> = (0..points.len() as u32)
                .filter(|&i| finite(&points[i as usize]))
                .collect();
            let kept: Vec<[f32; 3]> = ids.iter().map(|&i| points[i as usize]).collect();
            let tree = (!kept.is_empty()).then(|| Tree::new_from_slice(&kept));
            let len = ids.len();
            (tree, Some(ids), len)
        };
        Self { tree, ids, len }
    }

    /// Number of indexed (finite) points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    #[inline]
    fn id(&self, item: u32) -> usize {
        match &self.ids {
            Some(ids) => ids[item as usize] as usize,
            None => item as usize,
        }
    }

    #[inline]
    fn pair(&self, n: kiddo::NearestNeighbour<f32, u32>) -> (usize, f32) {
        (self.id(n.item), n.distance)
    }

    #[inline]
    fn tree_for(&self, q: &[f32; 3]) -> Option<&Tree> {
        self.tree
            .as_ref()
            .filter(|_| q.iter().all(|v| v.is_finite()))
    }

    #[inline]
    fn radius_query(&self, q: &[f32; 3], r: f32) -> Option<(&Tree, f32)> {
        if r.is_nan() || r < 0.0 {
            return None;
        }
        Some((self.tree_for(q)?, r * r))
    }

    /// The nearest point: (input index, squared distance); `None` when the index is empty or
    /// `q` is not finite.
    pub fn nearest(&self, q: [f32; 3]) -> Option<(usize, f32)> {
        let t = self.tree_for(&q)?;
        Some(self.pair(t.nearest_one::<SquaredEuclidean>(&q)))
    }

    /// The `k` nearest points, nearest first (fewer when the index holds fewer).
    pub fn k_nearest(&self, q: [f32; 3], k: usize) -> Vec<(usize, f32)> {
        let (Some(t), Some(k)) = (self.tree_for(&q), NonZero::new(k.min(self.len))) else {
            return Vec::new();
        };
        t.nearest_n::<SquaredEuclidean>(&q, k)
            .into_iter()
            .map(|n| self.pair(n))
            .collect()
    }

    /// Every point within `r` of `q`, in no particular order.
    pub fn within(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        match self.radius_query(&q, r) {
            Some((t, r2)) => t
                .within_unsorted::<SquaredEuclidean>(&q, r2)
                .into_iter()
                .map(|n| self.pair(n))
                .collect(),
            None => Vec::new(),
        }
    }

    /// Every point within `r` of `q`, nearest first.
    pub fn within_sorted(&self, q: [f32; 3], r: f32) -> Vec<(usize, f32)> {
        match self.radius_query(&q, r) {
            Some((t, r2)) => t
                .within::<SquaredEuclidean>(&q, r2)
                .into_iter()
                .map(|n| self.pair(n))
                .collect(),
            None => Vec::new(),
        }
    }

    /// At most `k` nearest points within `r` of `q`, nearest first.
    pub fn k_nearest_within(&self, q: [f32; 3], k: usize, r: f32) -> Vec<(usize, f32)> {
        match (self.radius_query(&q, r), NonZero::new(k.min(self.len))) {
            (Some((t, r2)), Some(k)) => t
                .nearest_n_within::<SquaredEuclidean>(&q, r2, k, true)
                .into_iter()
                .map(|n| self.pair(n))
                .collect(),
            _ => Vec::new(),
        }
    }

    /// Number of points within `r` of `q`.
    pub fn count_within(&self, q: [f32; 3], r: f32) -> usize {
        match self.radius_query(&q, r) {
            Some((t, r2)) => t.within_unsorted::<SquaredEuclidean>(&q, r2).len(),
            None => 0,
        }
    }

    /// Whether some point lies within `r` of `q` (one nearest-neighbour query).
    pub fn has_within(&self, q: [f32; 3], r: f32) -> bool {
        match self.radius_query(&q, r) {
            Some((t, r2)) => t.nearest_one::<SquaredEuclidean>(&q).distance <= r2,
            None => false,
        }
    }

    /// [`PointIndex::nearest`] for every query.
    pub fn nearest_batch(&self, queries: &[[f32; 3]]) -> Vec<Option<(usize, f32)>> {
        queries
            .par_iter()
            .with_min_len(BATCH_MIN_LEN)
            .map(|q| self.nearest(*q))
            .collect()
    }

    /// Distance (not squared) from each query to its nearest point; infinite when the index
    /// is empty or the query is not finite.
    pub fn nearest_distances(&self, queries: &[[f32; 3]]) -> Vec<f32> {
        self.nearest_squared_batch(queries)
            .into_iter()
            .map(f32::sqrt)
            .collect()
    }

    /// Squared distance from each query to its nearest point (`INFINITY` when there is none).
    pub fn nearest_squared_batch(&self, queries: &[[f32; 3]]) -> Vec<f32> {
        queries
            .par_iter()
            .with_min_len(BATCH_MIN_LEN)
            .map(|q| self.nearest(*q).map_or(f32::INFINITY, |(_, d2)| d2))
            .collect()
    }

    /// [`PointIndex::k_nearest`] for every query.
    pub fn k_nearest_batch(&self, queries: &[[f32; 3]], k: usize) -> Vec<Vec<(usize, f32)>> {
        queries
            .par_iter()
            .with_min_len(BATCH_MIN_LEN / 4)
            .map(|q| self.k_nearest(*q, k))
            .collect()
    }

    /// [`PointIndex::count_within`] for every query.
    pub fn count_within_batch(&self, queries: &[[f32; 3]], r: f32) -> Vec<usize> {
        queries
            .par_iter()
            .with_min_len(BATCH_MIN_LEN / 4)
            .map(|q| self.count_within(*q, r))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
        // kiddo's SquaredEuclidean: ((0 + dx^2) + dy^2) + dz^2 in f32.
        (0..3).fold(0.0f32, |s, k| s + (a[k] - b[k]) * (a[k] - b[k]))
    }

    struct Lcg(u64);
    impl Lcg {
        fn unit(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
        fn point(&mut self, scale: f32) -> [f32; 3] {
            [
                self.unit() * scale,
                self.unit() * scale,
                self.unit() * scale * 0.2,
            ]
        }
    }

    #[test]
    fn hand_computed_neighbours() {
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [3.0, 4.0, 0.0],
        ];
        let idx = PointIndex::new(&pts);
        assert_eq!(idx.len(), 4);
        let (i, dd) = idx.nearest([0.9, 0.1, 0.0]).unwrap();
        assert_eq!(i, 1);
        assert!((dd - 0.02).abs() < 1e-6);
        let k = idx.k_nearest([0.0, 0.0, 0.0], 3);
        assert_eq!(k, [(0, 0.0), (1, 1.0), (2, 4.0)]);
        assert_eq!(idx.k_nearest([0.0; 3], 10).len(), 4);
        assert!(idx.k_nearest([0.0; 3], 0).is_empty());
        // Inclusive radius: (3, 4, 0) is exactly 5 away.
        assert_eq!(idx.count_within([0.0; 3], 5.0), 4);
        assert_eq!(idx.count_within([0.0; 3], 4.99), 3);
        let w: Vec<usize> = idx
            .within_sorted([0.0; 3], 2.0)
            .iter()
            .map(|n| n.0)
            .collect();
        assert_eq!(w, [0, 1, 2]);
        let mut w: Vec<usize> = idx.within([0.0; 3], 2.0).iter().map(|n| n.0).collect();
        w.sort();
        assert_eq!(w, [0, 1, 2]);
        assert_eq!(idx.k_nearest_within([0.0; 3], 2, 5.0), [(0, 0.0), (1, 1.0)]);
        assert!(idx.has_within([3.0, 4.0, 1.0], 1.0));
        assert!(!idx.has_within([3.0, 4.0, 1.0], 0.99));
        assert_eq!(idx.count_within([0.0; 3], -1.0), 0);
        assert_eq!(idx.count_within([0.0; 3], f32::NAN), 0);
        assert!(idx.nearest([f32::NAN, 0.0, 0.0]).is_none());
        assert_eq!(idx.nearest_distances(&[[6.0, 8.0, 0.0]]), [5.0]);
    }

    #[test]
    fn empty_index_and_non_finite_points() {
        let idx = PointIndex::new(&[]);
        assert!(idx.is_empty());
        assert!(idx.nearest([0.0; 3]).is_none());
        assert_eq!(idx.nearest_distances(&[[0.0; 3]]), [f32::INFINITY]);
        assert!(idx.k_nearest([0.0; 3], 3).is_empty());
        assert_eq!(idx.count_within([0.0; 3], 1.0), 0);
        assert_eq!(idx.nearest_batch(&[[0.0; 3]; 3]), vec![None; 3]);
        // Non-finite points are left out; indices still refer to the input.
        let idx = PointIndex::new(&[
            [f32::NAN, 0.0, 0.0],
            [5.0, 0.0, 0.0],
            [1.0, f32::INFINITY, 0.0],
        ]);
        assert_eq!(idx.len(), 1);
        assert_eq!(idx.nearest([0.0; 3]), Some((1, 25.0)));
        assert_eq!(idx.within([0.0; 3], 100.0), [(1, 25.0)]);
        let idx = PointIndex::new(&[[f32::NAN; 3]]);
        assert!(idx.is_empty() && idx.nearest([0.0; 3]).is_none());
    }

    #[test]
    fn duplicates_do_not_break_the_tree() {
        let mut pts = vec![[1.0f32, 2.0, 3.0]; 10_000];
        pts.push([5.0, 5.0, 5.0]);
        let idx = PointIndex::new(&pts);
        assert_eq!(idx.count_within([1.0, 2.0, 3.0], 0.0), 10_000);
        assert_eq!(idx.nearest([5.0, 5.0, 4.9]).unwrap().0, 10_000);
        assert_eq!(idx.k_nearest([1.0, 2.0, 3.0], 50).len(), 50);
    }

    #[test]
    fn matches_brute_force_on_random_sets() {
        let mut rng = Lcg(42);
        for (n, scale) in [
            (1usize, 10.0f32),
            (31, 10.0),
            (33, 1.0),
            (2000, 50.0),
            (20_000, 80.0),
        ] {
            let pts: Vec<[f32; 3]> = (0..n).map(|_| rng.point(scale)).collect();
            let queries: Vec<[f32; 3]> = (0..300).map(|_| rng.point(scale * 1.2)).collect();
            let idx = PointIndex::new(&pts);
            let batch = idx.nearest_batch(&queries);
            let dists = idx.nearest_distances(&queries);
            let radius = scale * 0.05;
            let counts = idx.count_within_batch(&queries, radius);
            let knn = idx.k_nearest_batch(&queries, 5);
            for (qi, q) in queries.iter().enumerate() {
                let mut all: Vec<(f32, usize)> =
                    pts.iter().enumerate().map(|(i, p)| (d2(q, p), i)).collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0));
                // The same f32 squared distances as kiddo computes: exact equality.
                let (i, best) = batch[qi].unwrap();
                assert_eq!(best, all[0].0, "n {n} query {qi}");
                assert_eq!(d2(q, &pts[i]), best);
                assert_eq!(dists[qi], best.sqrt());
                let k: Vec<f32> = knn[qi].iter().map(|n| n.1).collect();
                let bf: Vec<f32> = all.iter().take(5).map(|a| a.0).collect();
                assert_eq!(k, bf, "n {n} query {qi}");
                let r2 = radius * radius;
                let bf_count = all.iter().filter(|a| a.0 <= r2).count();
                assert_eq!(counts[qi], bf_count, "n {n} query {qi}");
                assert_eq!(idx.within(*q, radius).len(), bf_count);
                assert_eq!(idx.has_within(*q, radius), bf_count > 0);
            }
        }
    }
}
