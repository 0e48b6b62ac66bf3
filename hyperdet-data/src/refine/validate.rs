//! Cross-sensor validation (paper Sec. 3.3; the rule is our reading of the missing appendix,
//! ALGORITHMS.md section 1). A return p of radar i is kept when
//! (a) p lies inside the field of view of some other radar j and a return of radar j (any sweep
//!     of the window) lies within `tau_d` of p, or
//! (b) at least `k` other returns of radar i's own stream lie within `radius` of p.
//! Returns in no other radar's field of view can only pass by (b). Clutter, ghosts and false
//! alarms seen by one radar alone fail both; a dense object seen by one radar passes (b).

use super::grid::GroupGrid;
use crate::cloud::HyperCloud;
use crate::geometry::Pose;

/// A radar's field of view as used by the validation test.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FovConfig {
    /// Full horizontal opening, degrees (ARS 548: 120, i.e. +-60 deg; all six TruckScenes radars are ARS 548s).
    pub azimuth_deg: f64,
    /// Full horizontal opening of the channels in `rear_channels`, degrees. TruckScenes' rear
    /// radars see 120 deg; the paper restricts them to 100 deg for validation (Sec. 3.3).
    pub rear_azimuth_deg: f64,
    pub rear_channels: Vec<String>,
    /// Full vertical opening, degrees (ARS 548: 28).
    pub elevation_deg: f64,
    /// Maximum range, metres.
    pub max_range: f64,
}

impl Default for FovConfig {
    fn default() -> Self {
        Self {
            azimuth_deg: 120.0,
            rear_azimuth_deg: 100.0,
            rear_channels: vec!["RADAR_LEFT_BACK".into(), "RADAR_RIGHT_BACK".into()],
            elevation_deg: 28.0,
            max_range: 190.0,
        }
    }
}

/// Parameters of cross-sensor validation (defaults: paper Sec. 3.3).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidateConfig {
    /// Cross-sensor support distance tau_d, metres (paper: 10).
    pub tau_d: f32,
    /// Self-support radius r, metres (paper: 1).
    pub radius: f32,
    /// Self-support count k (paper: 3).
    pub k: usize,
    pub fov: FovConfig,
}

impl Default for ValidateConfig {
    fn default() -> Self {
        Self {
            tau_d: 10.0,
            radius: 1.0,
            k: 3,
            fov: FovConfig::default(),
        }
    }
}

impl ValidateConfig {
    /// Checks the values; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        let pos = |v: f64, k: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("validate.{k} must be a positive number, got {v}"))
            }
        };
        pos(f64::from(self.tau_d), "tau_d")?;
        pos(f64::from(self.radius), "radius")?;
        pos(self.fov.max_range, "fov.max_range")?;
        for (v, k) in [
            (self.fov.azimuth_deg, "fov.azimuth_deg"),
            (self.fov.rear_azimuth_deg, "fov.rear_azimuth_deg"),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 360.0) {
                return Err(format!("validate.{k} must be in (0, 360], got {v}"));
            }
        }
        let e = self.fov.elevation_deg;
        if !(e.is_finite() && e > 0.0 && e < 180.0) {
            return Err(format!(
                "validate.fov.elevation_deg must be in (0, 180), got {e}"
            ));
        }
        if self.k == 0 {
            return Err("validate.k must be at least 1".into());
        }
        Ok(())
    }
}

/// What validation did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct ValidateStats {
    pub input: usize,
    /// Kept by cross-sensor support (a).
    pub cross_supported: usize,
    /// Kept by self support (b) only.
    pub self_supported: usize,
    pub removed: usize,
}

/// One radar's field of view in the keyframe frame as validation tests it (at the radar's
/// newest sweep of the window), without trigonometry: `|azimuth| <= a` as `q_x >= cos(a) h`
/// (h the horizontal range), `|elevation| <= e` as `|q_z| <= tan(e) h`.
#[derive(Debug, Clone)]
pub struct ChannelFov {
    sensor_from_key: [[f32; 4]; 3],
    cos_half_az: f32,
    tan_half_el: f32,
    max_range2: f32,
}

/// Which parts of a field-of-view test a point passes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FovTest {
    pub range: bool,
    pub azimuth: bool,
    pub elevation: bool,
}

impl FovTest {
    pub fn inside(&self) -> bool {
        self.range && self.azimuth && self.elevation
    }
}

impl ChannelFov {
    /// Channel `c`'s field of view under `cfg`; `None` when the cloud has no sweep of it.
    pub fn of_channel(cloud: &HyperCloud, cfg: &FovConfig, c: usize) -> Option<Self> {
        let newest = cloud
            .sweeps
            .iter()
            .filter(|s| s.channel as usize == c)
            .min_by(|a, b| a.dt.total_cmp(&b.dt))?;
        let az = if cfg.rear_channels.contains(&cloud.channels[c]) {
            cfg.rear_azimuth_deg
        } else {
            cfg.azimuth_deg
        };
        Some(Self {
            sensor_from_key: super::accumulate::affine_f32(&Pose::inverse(&newest.key_from_sensor)),
            cos_half_az: (az * 0.5).to_radians().cos() as f32,
            tan_half_el: (cfg.elevation_deg * 0.5).to_radians().tan() as f32,
            max_range2: (cfg.max_range * cfg.max_range) as f32,
        })
    }

    /// The three tests for keyframe-frame point `p`.
    pub fn test(&self, p: [f32; 3]) -> FovTest {
        let q = super::accumulate::apply(&self.sensor_from_key, p);
        let h2 = q[0] * q[0] + q[1] * q[1];
        let h = h2.sqrt();
        FovTest {
            range: h2 + q[2] * q[2] <= self.max_range2,
            azimuth: q[0] >= self.cos_half_az * h,
            elevation: q[2].abs() <= self.tan_half_el * h,
        }
    }

    /// `test(p).inside()`, stopping at the first failed test (the hot path of [`validate`]).
    pub fn contains(&self, p: [f32; 3]) -> bool {
        let q = super::accumulate::apply(&self.sensor_from_key, p);
        let h2 = q[0] * q[0] + q[1] * q[1];
        if h2 + q[2] * q[2] > self.max_range2 {
            return false;
        }
        let h = h2.sqrt();
        q[0] >= self.cos_half_az * h && q[2].abs() <= self.tan_half_el * h
    }
}

/// The keep mask of cross-sensor validation over an accumulated cloud.
///
/// One [`GroupGrid`] of all returns bucketed by source radar, built once per keyframe (cells of
/// `tau_d / 2` for the cross-sensor test, split into sub-cells of `r` for self support; the
/// former code built and sorted two hashed grids per radar). A return first asks the grid
/// which other radars have returns within `tau_d` of its cell at all, tests only those
/// radars' fields of view, and scans only their buckets, its own cell first, stopping at the
/// first supporting return; self support is counted only for the returns that fails, up to
/// `k`. Returns are visited in the grid's cell order, so the scans touch memory coherently.
/// The distances are the f32 expressions of a plain scan and the grid misses no candidate,
/// so the mask is the brute force's (`tests/refine.rs` checks it on random clouds).
pub fn validate(cloud: &HyperCloud, cfg: &ValidateConfig) -> (Vec<bool>, ValidateStats) {
    let n_ch = cloud.channels.len();
    let xyz = cloud.xyz();
    let channel_of: Vec<u8> = cloud
        .points
        .iter()
        .map(|p| cloud.sweeps[p.sweep as usize].channel)
        .collect();
    // Per channel, its field of view at the newest sweep.
    let fovs: Vec<Option<ChannelFov>> = (0..n_ch)
        .map(|c| ChannelFov::of_channel(cloud, &cfg.fov, c))
        .collect();
    let grid = GroupGrid::new(
        &xyz,
        &channel_of,
        n_ch,
        0.5 * cfg.tau_d,
        cfg.radius,
        Some(cfg.tau_d),
    );
    let mut stats = ValidateStats {
        input: xyz.len(),
        ..Default::default()
    };
    // (a) for every return, then (b) for those (a) left out. Non-finite returns are in no
    // grid and removed; the others are visited cell by cell.
    let mut keep = vec![false; xyz.len()];
    for &i in grid.order() {
        let i = i as usize;
        let p = xyz[i];
        let c = channel_of[i];
        let mut others = grid.groups_near(p);
        if usize::from(c) < 64 {
            others &= !(1u64 << c);
        }
        keep[i] = (0..n_ch).any(|j| {
            (j >= 64 || others & (1u64 << j) != 0)
                && j != usize::from(c)
                && fovs[j].as_ref().is_some_and(|f| f.contains(p))
                && grid.any_group_within(p, cfg.tau_d, j as u8)
        });
    }
    stats.cross_supported = keep.iter().filter(|k| **k).count();
    for &i in grid.order() {
        let i = i as usize;
        if !keep[i]
            && grid.count_group_within(xyz[i], cfg.radius, channel_of[i], Some(i as u32), cfg.k)
                >= cfg.k
        {
            keep[i] = true;
            stats.self_supported += 1;
        }
    }
    stats.removed = xyz.len() - stats.cross_supported - stats.self_supported;
    (keep, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn fov_contains_is_the_three_tests() {
        // Sensor frame = keyframe frame; 120 x 28 deg, 50 m.
        let f = ChannelFov {
            sensor_from_key: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
            cos_half_az: 60f32.to_radians().cos(),
            tan_half_el: 14f32.to_radians().tan(),
            max_range2: 2500.0,
        };
        // Closed form: az 59 / 61 deg, el 13 / 15 deg, range 49 / 51 m.
        let at = |r: f32, az: f32, el: f32| {
            let (az, el) = (az.to_radians(), el.to_radians());
            [
                r * el.cos() * az.cos(),
                r * el.cos() * az.sin(),
                r * el.sin(),
            ]
        };
        assert!(f.contains(at(30.0, 59.0, 13.0)));
        let t = f.test(at(30.0, 61.0, 13.0));
        assert!(!t.azimuth && t.elevation && t.range && !f.contains(at(30.0, 61.0, 13.0)));
        let t = f.test(at(30.0, -59.0, -15.0));
        assert!(t.azimuth && !t.elevation && !f.contains(at(30.0, -59.0, -15.0)));
        let t = f.test(at(51.0, 0.0, 0.0));
        assert!(!t.range && t.azimuth && !f.contains(at(51.0, 0.0, 0.0)));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..10_000 {
            let p = [0; 3].map(|_| rng.random_range(-60.0f32..60.0));
            assert_eq!(f.contains(p), f.test(p).inside(), "{p:?}");
        }
    }
}
