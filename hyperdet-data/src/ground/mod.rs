//! Ground removal: a port of Patchwork++ (Lee et al., IROS 2022), following the reference
//! implementation `url-kaist/patchwork-plusplus` as shipped in PyPI `pypatchworkpp` 1.4.1
//! (ALGORITHMS.md section 2).
//!
//! Steps, in the reference's order: reflected noise removal (RNR: steep downward rays far
//! below the ground with a low intensity), concentric-zone binning (4 zones of rings x
//! sectors between `min_range` and `max_range`), and per patch with at least `num_min_pts`
//! points: sort by z, lowest-point-representative seeds (zone 0 skips points below
//! `adaptive_seed_selection_margin x sensor_height`), PCA plane fit, region-wise vertical plane
//! fitting in zone 0 (R-VPF), iterative ground plane fitting (R-GPF), ground likelihood
//! estimation (uprightness, elevation, flatness, heading), temporal ground revert (TGR) per
//! ring, and at the end of the frame the adaptive elevation and flatness thresholds and the
//! sensor height. The adaptive state carries across frames as in the reference
//! ([`TemporalMode::Sequence`]) or is reset for every frame ([`TemporalMode::PerFrame`]).
//!
//! **Input frame.** Points relative to the LiDAR: origin at the sensor, z up, the ground near
//! `z = -sensor_height`; ranges and azimuths are taken around the sensor's vertical axis.
//! Intensities on the reference's [0, 1] scale for RNR (`rnr_intensity_thr` 0.2). A cloud in
//! the ego frame (origin on the ground) is seen from a virtual sensor at
//! `(0, 0, sensor_height)`: [`Patchwork::estimate_from`].
//!
//! **Output.** A [`GroundLabel`] per input point, in input order: the reference returns a
//! ground and a nonground cloud; a point's label says which one it lands in. Points the
//! reference drops before binning land where the reference puts them: RNR noise and points
//! outside `(min_range, max_range]` are nonground, as are the points of patches too sparse to
//! fit. Points with `z == f32::MIN_POSITIVE` are in neither cloud of the reference (its
//! marker for removed noise) and are [`GroundLabel::Skipped`]; so are non-finite points when
//! [`PatchworkParams::non_finite`] is `drop` (the default rejects them with an error).
//!
//! **Exactness.** The arithmetic follows the reference operation for operation (f32 where it
//! uses f32, f64 where it uses f64, Eigen 3.4's closed-form 3x3 eigen-solver ported in
//! `plane.rs`), so that labels agree with the reference's on real-valued data, not merely
//! approximately. Patches are independent within a frame and are fitted in parallel (rayon);
//! the ring-by-ring decisions and threshold updates run afterwards in the reference's order,
//! so the result does not depend on the number of threads.

mod params;
mod patchwork;
mod plane;
pub mod testkit;

pub use params::{GroundError, PatchworkParams, RINGS_OF_INTEREST_MAX, TemporalMode, ZONES};
pub use patchwork::{AdaptiveState, GroundLabel, GroundSegmentation, PatchFit, Patchwork};

#[cfg(test)]
mod tests;
