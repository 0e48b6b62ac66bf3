//! Point-set metrics (ALGORITHMS.md section 8), shared by the input-quality metrics of the
//! refinement (Table 2) and the generative metrics.
//!
//! - [`PointIndex`]: the project's one nearest-neighbour search (a `kiddo` k-d tree over
//!   `f32` points): nearest, k nearest, within a radius, counts, and parallel batch queries,
//!   answering `(input index, squared distance)`. Everything else that needs neighbours
//!   builds one of these (or, for many fixed-radius queries, a voxel grid).
//! - [`SetComparison`] (and its summary [`set_metrics`]): predicted points `P` against target
//!   points `G`, with
//!   `d(a, B) = min_b |a - b|` (Euclidean, unsquared): Chamfer
//!   `CD = mean_g d(g, P) + mean_p d(p, G)`, Hausdorff
//!   `HD = max(max_g d(g, P), max_p d(p, G))`, and the F-score at a threshold `tau`
//!   (precision on `P`: the fraction of `p` with `d(p, G) <= tau`; recall on `G`: the fraction
//!   of `g` with `d(g, P) <= tau`; their harmonic mean).
//! - [`input_quality`]: radar against LiDAR at `delta`: the unsupported ratio (fraction of
//!   radar returns with no LiDAR point within `delta`) and the radar-LiDAR F-score
//!   (precision = radar returns near LiDAR, recall = LiDAR points near radar).
//!
//! Empty sets never panic; their values are documented where they are computed: with both
//! sets empty, CD = HD = 0 and precision = recall = F = 1; with exactly one empty, CD and HD
//! are undefined (`None`) and precision = recall = F = 0. Distance thresholds are inclusive
//! (`<=`). Distances are computed in `f32` (as the points are stored) and averaged in `f64`.

mod index;
mod quality;
mod sets;

pub use index::PointIndex;
pub use quality::{InputQuality, input_quality};
pub use sets::{FScore, SetComparison, SetMetrics, set_metrics};

/// Errors of the metrics: non-finite input points (a [`PointIndex`] leaves them out; a metric
/// refuses them rather than silently compute over fewer points).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("{set}: point {index} has a non-finite coordinate ({value:?})")]
    NonFinite {
        set: &'static str,
        index: usize,
        value: [f32; 3],
    },
}
