//! Patchwork++ parameters with the reference implementation's defaults
//! (`patchwork::Params` of `url-kaist/patchwork-plusplus`, as shipped in PyPI `pypatchworkpp`
//! 1.4.1; ALGORITHMS.md section 2), and their validation.
//!
//! Names are the reference's, in lower snake case (`enable_RNR` -> `enable_rnr`,
//! `RNR_ver_angle_thr` -> `rnr_ver_angle_thr`). Left out: `verbose` (we log with `tracing`)
//! and `intensity_thr` (declared by the reference, never read, and left uninitialised).
//! Added: [`PatchworkParams::rnr_height_margin`] (a literal `0.8` in the reference),
//! [`PatchworkParams::temporal`] and [`PatchworkParams::non_finite`].

use crate::pcd::NonFinite;
use serde::{Deserialize, Serialize};

/// Whether the adaptive state (sensor height, elevation and flatness thresholds and their
/// sample stores) carries from one frame to the next.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TemporalMode {
    /// As the reference: one estimator fed consecutive frames of one LiDAR; the thresholds
    /// computed at the end of a frame are used for the next one.
    #[default]
    Sequence,
    /// Every frame starts from the configured initial state, as a fresh reference estimator
    /// would (unordered frames, frames of different sensors).
    PerFrame,
}

/// Everything Patchwork++ needs; `Default` is the reference's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PatchworkParams {
    /// Height of the LiDAR above the ground, metres: the ground is expected near
    /// `z = -sensor_height` in the sensor frame. Initial value only: the reference replaces it
    /// at the end of every frame by minus the mean ground elevation of the first ring.
    pub sensor_height: f64,
    /// Iterations of region-wise vertical and ground plane fitting.
    pub num_iter: usize,
    /// Lowest points whose mean height is the lowest point representative (LPR).
    pub num_lpr: usize,
    /// Patches with fewer points are nonground without a fit.
    pub num_min_pts: usize,
    /// Zones of the concentric zone model; the reference's binning is written for exactly 4.
    pub num_zones: usize,
    /// Sectors per zone.
    pub num_sectors_each_zone: Vec<usize>,
    /// Rings per zone.
    pub num_rings_each_zone: Vec<usize>,
    /// Rings (counted outwards over all zones) checked against the adaptive elevation and
    /// flatness thresholds; farther rings' upright planes are ground.
    pub num_rings_of_interest: usize,
    /// Seed threshold above the LPR for ground plane fitting, metres.
    pub th_seeds: f64,
    /// Ground thickness: points closer to the plane than this (signed) are ground, metres.
    pub th_dist: f64,
    /// Seed threshold above the LPR for vertical plane fitting, metres.
    pub th_seeds_v: f64,
    /// Vertical structure thickness, metres.
    pub th_dist_v: f64,
    /// Outer edge of the concentric zone model (horizontal range), metres.
    pub max_range: f64,
    /// Inner edge of the concentric zone model, metres.
    pub min_range: f64,
    /// `n_z` above which a patch's plane is upright (ground-like).
    pub uprightness_thr: f64,
    /// In zone 0, points lower than `margin * sensor_height` are skipped when computing the
    /// LPR (they are reflection noise below the road).
    pub adaptive_seed_selection_margin: f64,
    /// Reflected noise removal.
    pub enable_rnr: bool,
    /// Region-wise vertical plane fitting (zone 0).
    pub enable_rvpf: bool,
    /// Temporal ground revert.
    pub enable_tgr: bool,
    /// RNR: rays steeper downwards than this (degrees) are suspects.
    pub rnr_ver_angle_thr: f64,
    /// RNR: suspects with an intensity below this are noise (the reference expects
    /// intensities scaled to [0, 1]).
    pub rnr_intensity_thr: f64,
    /// RNR: suspects lower than `-(sensor_height + rnr_height_margin)` are noise, metres.
    pub rnr_height_margin: f64,
    /// Elevation samples kept per ring of interest across frames.
    pub max_elevation_storage: usize,
    /// Flatness samples kept per ring of interest across frames.
    pub max_flatness_storage: usize,
    /// Initial elevation thresholds of the rings of interest (adapted every frame), metres.
    pub elevation_thr: Vec<f64>,
    /// Initial flatness thresholds of the rings of interest (adapted every frame).
    pub flatness_thr: Vec<f64>,
    /// Whether the adaptive state carries across frames.
    pub temporal: TemporalMode,
    /// NaN or infinite coordinates or intensities: an error (default), or the point is
    /// skipped and labelled [`super::GroundLabel::Skipped`].
    pub non_finite: NonFinite,
}

impl Default for PatchworkParams {
    fn default() -> Self {
        Self {
            sensor_height: 1.723,
            num_iter: 3,
            num_lpr: 20,
            num_min_pts: 10,
            num_zones: 4,
            num_sectors_each_zone: vec![16, 32, 54, 32],
            num_rings_each_zone: vec![2, 4, 4, 4],
            num_rings_of_interest: 4,
            th_seeds: 0.125,
            th_dist: 0.125,
            th_seeds_v: 0.25,
            th_dist_v: 0.1,
            max_range: 80.0,
            min_range: 2.7,
            uprightness_thr: 0.707,
            adaptive_seed_selection_margin: -1.2,
            enable_rnr: true,
            enable_rvpf: true,
            enable_tgr: true,
            rnr_ver_angle_thr: -15.0,
            rnr_intensity_thr: 0.2,
            rnr_height_margin: 0.8,
            max_elevation_storage: 1000,
            max_flatness_storage: 1000,
            elevation_thr: vec![0.0; RINGS_OF_INTEREST_MAX],
            flatness_thr: vec![0.0; RINGS_OF_INTEREST_MAX],
            temporal: TemporalMode::Sequence,
            non_finite: NonFinite::Reject,
        }
    }
}

/// The reference keeps thresholds and sample stores for 4 rings (`update_elevation_[4]`).
pub const RINGS_OF_INTEREST_MAX: usize = 4;
/// The reference's binning (`pc2czm`) is written out for 4 zones.
pub const ZONES: usize = 4;

/// Errors of ground removal.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GroundError {
    #[error("ground removal parameter {key}: {reason}")]
    Param { key: &'static str, reason: String },
    #[error("ground removal input: {field} has {got} values for {points} points")]
    Length {
        field: &'static str,
        got: usize,
        points: usize,
    },
    #[error("ground removal input: point {index} has a non-finite {field} ({value})")]
    NonFinite {
        index: usize,
        field: &'static str,
        value: f32,
    },
    #[error("ground removal input: {points} points, more than the {max} the reference indexes")]
    TooManyPoints { points: usize, max: usize },
}

fn param(key: &'static str, reason: impl Into<String>) -> GroundError {
    GroundError::Param {
        key,
        reason: reason.into(),
    }
}

fn positive(key: &'static str, v: f64) -> Result<(), GroundError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(param(key, format!("must be finite and > 0, got {v}")))
    }
}

fn finite(key: &'static str, v: f64) -> Result<(), GroundError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(param(key, format!("must be finite, got {v}")))
    }
}

fn at_least_one(key: &'static str, v: usize) -> Result<(), GroundError> {
    if v >= 1 {
        Ok(())
    } else {
        Err(param(key, "must be at least 1"))
    }
}

impl PatchworkParams {
    /// Checks every value the reference would misbehave on (index out of bounds, a patch
    /// with nothing to fit, a division by zero), naming the key.
    pub fn validate(&self) -> Result<(), GroundError> {
        positive("sensor_height", self.sensor_height)?;
        at_least_one("num_iter", self.num_iter)?;
        at_least_one("num_lpr", self.num_lpr)?;
        // With 0, an empty patch would be "fitted" and read the previous patch's plane.
        at_least_one("num_min_pts", self.num_min_pts)?;
        if self.num_zones != ZONES {
            return Err(param(
                "num_zones",
                format!(
                    "the reference's concentric zone model has exactly {ZONES} zones, got {}",
                    self.num_zones
                ),
            ));
        }
        for (key, v) in [
            ("num_sectors_each_zone", &self.num_sectors_each_zone),
            ("num_rings_each_zone", &self.num_rings_each_zone),
        ] {
            if v.len() != ZONES {
                return Err(param(
                    key,
                    format!("needs one value per zone ({ZONES}), got {}", v.len()),
                ));
            }
            if v.iter().any(|&n| n == 0 || n > 1 << 16) {
                return Err(param(
                    key,
                    format!("values must be in 1..=65536, got {v:?}"),
                ));
            }
        }
        if self.num_rings_of_interest > RINGS_OF_INTEREST_MAX {
            return Err(param(
                "num_rings_of_interest",
                format!(
                    "at most {RINGS_OF_INTEREST_MAX} (the reference's threshold arrays), got {}",
                    self.num_rings_of_interest
                ),
            ));
        }
        // > 0 guarantees a non-empty seed set in every fitted patch.
        positive("th_seeds", self.th_seeds)?;
        positive("th_dist", self.th_dist)?;
        positive("th_seeds_v", self.th_seeds_v)?;
        positive("th_dist_v", self.th_dist_v)?;
        if !(self.min_range.is_finite() && self.min_range >= 0.0) {
            return Err(param(
                "min_range",
                format!("must be finite and >= 0, got {}", self.min_range),
            ));
        }
        if !(self.max_range.is_finite() && self.max_range > self.min_range) {
            return Err(param(
                "max_range",
                format!(
                    "must be finite and > min_range ({}), got {}",
                    self.min_range, self.max_range
                ),
            ));
        }
        if !(self.uprightness_thr.is_finite() && (0.0..=1.0).contains(&self.uprightness_thr)) {
            return Err(param(
                "uprightness_thr",
                format!("must be in [0, 1], got {}", self.uprightness_thr),
            ));
        }
        finite(
            "adaptive_seed_selection_margin",
            self.adaptive_seed_selection_margin,
        )?;
        if !(self.rnr_ver_angle_thr.is_finite() && self.rnr_ver_angle_thr.abs() <= 90.0) {
            return Err(param(
                "rnr_ver_angle_thr",
                format!(
                    "must be in [-90, 90] degrees, got {}",
                    self.rnr_ver_angle_thr
                ),
            ));
        }
        finite("rnr_intensity_thr", self.rnr_intensity_thr)?;
        finite("rnr_height_margin", self.rnr_height_margin)?;
        for (key, v) in [
            ("elevation_thr", &self.elevation_thr),
            ("flatness_thr", &self.flatness_thr),
        ] {
            if v.len() != RINGS_OF_INTEREST_MAX {
                return Err(param(
                    key,
                    format!(
                        "needs {RINGS_OF_INTEREST_MAX} values (one per ring of interest slot), got {}",
                        v.len()
                    ),
                ));
            }
            if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                return Err(param(key, format!("values must be finite, got {bad}")));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_reference_defaults_and_valid() {
        let p = PatchworkParams::default();
        p.validate().unwrap();
        assert_eq!(p.sensor_height, 1.723);
        assert_eq!(p.num_sectors_each_zone, [16, 32, 54, 32]);
        assert_eq!(p.num_rings_each_zone, [2, 4, 4, 4]);
        assert_eq!((p.num_iter, p.num_lpr, p.num_min_pts), (3, 20, 10));
        assert_eq!(
            (p.th_seeds, p.th_dist, p.th_seeds_v, p.th_dist_v),
            (0.125, 0.125, 0.25, 0.1)
        );
        assert_eq!(
            (p.min_range, p.max_range, p.uprightness_thr),
            (2.7, 80.0, 0.707)
        );
        assert_eq!(p.adaptive_seed_selection_margin, -1.2);
        assert_eq!((p.rnr_ver_angle_thr, p.rnr_intensity_thr), (-15.0, 0.2));
        assert!(p.enable_rnr && p.enable_rvpf && p.enable_tgr);
    }

    #[test]
    fn impossible_values_name_their_key() {
        type Edit = Box<dyn Fn(&mut PatchworkParams)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("sensor_height", Box::new(|p| p.sensor_height = f64::NAN)),
            ("sensor_height", Box::new(|p| p.sensor_height = -1.0)),
            ("num_iter", Box::new(|p| p.num_iter = 0)),
            ("num_min_pts", Box::new(|p| p.num_min_pts = 0)),
            ("num_zones", Box::new(|p| p.num_zones = 3)),
            (
                "num_sectors_each_zone",
                Box::new(|p| p.num_sectors_each_zone = vec![16, 32, 54]),
            ),
            (
                "num_rings_each_zone",
                Box::new(|p| p.num_rings_each_zone[2] = 0),
            ),
            (
                "num_rings_of_interest",
                Box::new(|p| p.num_rings_of_interest = 5),
            ),
            ("th_dist", Box::new(|p| p.th_dist = 0.0)),
            ("min_range", Box::new(|p| p.min_range = -1.0)),
            ("max_range", Box::new(|p| p.max_range = 2.0)),
            ("uprightness_thr", Box::new(|p| p.uprightness_thr = 1.5)),
            (
                "rnr_ver_angle_thr",
                Box::new(|p| p.rnr_ver_angle_thr = -100.0),
            ),
            (
                "elevation_thr",
                Box::new(|p| p.elevation_thr = vec![0.0; 3]),
            ),
            (
                "flatness_thr",
                Box::new(|p| p.flatness_thr[1] = f64::INFINITY),
            ),
        ];
        for (key, f) in cases {
            let mut p = PatchworkParams::default();
            f(&mut p);
            match p.validate() {
                Err(GroundError::Param { key: k, .. }) => assert_eq!(k, key),
                other => panic!("{key}: expected a Param error, got {other:?}"),
            }
        }
    }

    #[test]
    fn serde_rejects_unknown_keys_and_fills_defaults() {
        let p: PatchworkParams =
            serde_json::from_str(r#"{"sensor_height": 2.0, "temporal": "per_frame"}"#).unwrap();
        assert_eq!(p.sensor_height, 2.0);
        assert_eq!(p.temporal, TemporalMode::PerFrame);
        assert_eq!(p.num_lpr, 20);
        let e = serde_json::from_str::<PatchworkParams>(r#"{"sensor_hieght": 2.0}"#).unwrap_err();
        assert!(e.to_string().contains("sensor_hieght"), "{e}");
    }
}
