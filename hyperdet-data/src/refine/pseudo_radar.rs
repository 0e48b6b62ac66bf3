//! LiDAR-guided pseudo-radar targets (paper Sec. 3.4, ALGORITHMS.md section 3).
//!
//! Keyframe LiDAR of every channel, in the keyframe ego frame -> Patchwork++ nonground (per
//! channel, seen from the sensor's position with ego-aligned axes, a fresh estimator per frame
//! so keyframes are independent and parallel) -> points inside the annotated boxes (optionally
//! enlarged) = foreground geometry -> each foreground point gets the mean RCS and mean `v_d`
//! of the refined returns near it and the sweep (source radar) of its nearest refined return:
//! the pseudo-radar set `F~`. The target is `P_tar = P~ (+) F~` (background returns untouched).
//!
//! Attribute transfer, in order of preference (our reading; the paper gives the principle):
//! 1. the `k` nearest refined returns inside the same (enlarged) box;
//! 2. else the refined returns within `radius` of the point;
//! 3. else the box's own motion: `v_d = u . (v_box - v_s)` seen from the source radar, with
//!    `v_box` the annotated velocity (0 when unknown) and `v_s` that radar's velocity, and the
//!    mean RCS of the frame's in-box returns of the same class, else of all in-box returns, else
//!    `fallback_rcs`.

use super::grid::XyGrid;
use crate::box_index::BoxIndex;
use crate::cloud::{HyperCloud, HyperPoint, Origin};
use crate::dataset::{Annotation, Frame};
use crate::geometry::Box3;
use crate::ground::{GroundError, GroundLabel, Patchwork, PatchworkParams};
use crate::metrics::PointIndex;
use std::collections::HashMap;

/// Patchwork++'s sensor height for a LiDAR whose calibration puts it at or below the ego
/// origin, i.e. whose points are given in the ego frame with an identity calibration
/// (OmniHD-Scenes' `lidar_top_compensation`, whose mount the dataset does not publish): the
/// points are seen from a virtual sensor this far above the ground under the ego origin, metres
/// (the roof height of the synthetic OmniHD rig, docs/omnihd.md).
pub const EGO_FRAME_LIDAR_HEIGHT_M: f64 = 1.9;

/// Parameters of target building.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TargetConfig {
    /// Run ground removal before cropping (off only for ablations).
    pub ground_removal: bool,
    pub ground: PatchworkParams,
    /// Height of the ego frame's origin above the ground, metres: each LiDAR's Patchwork++
    /// `sensor_height` is its mounting height minus this (TruckScenes' ego origin is on the
    /// ground).
    pub ego_origin_height: f64,
    /// Box growth for cropping LiDAR foreground, metres added to width, length and height.
    pub box_margin: f64,
    /// Box growth for finding the refined returns that belong to a box, metres.
    pub transfer_margin: f64,
    /// Nearest in-box refined returns averaged per foreground point.
    pub k: usize,
    /// Neighbourhood of the second rule, metres.
    pub radius: f32,
    /// RCS when nothing else is known, dBsm.
    pub fallback_rcs: f32,
    /// General categories never used as foreground (e.g. `vehicle.ego_trailer`).
    pub exclude_categories: Vec<String>,
    /// Factor taking the files' LiDAR intensity to the [0, 1] scale that Patchwork++'s
    /// reflected-noise removal expects (`ground.rnr_intensity_thr` is 0.2 on that scale).
    /// TruckScenes and the synthetic world write intensity in 0-255, hence 1/255; set 1 for
    /// data already in [0, 1].
    pub lidar_intensity_scale: f32,
}

impl Default for TargetConfig {
    fn default() -> Self {
        Self {
            ground_removal: true,
            ground: PatchworkParams::default(),
            ego_origin_height: 0.0,
            box_margin: 0.0,
            transfer_margin: 0.5,
            k: 3,
            radius: 2.0,
            fallback_rcs: 0.0,
            exclude_categories: Vec::new(),
            lidar_intensity_scale: 1.0 / 255.0,
        }
    }
}

impl TargetConfig {
    /// Checks the values; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        for (v, k) in [
            (self.ego_origin_height, "ego_origin_height"),
            (self.box_margin, "box_margin"),
            (self.transfer_margin, "transfer_margin"),
            (f64::from(self.radius), "radius"),
            (f64::from(self.fallback_rcs), "fallback_rcs"),
        ] {
            if !v.is_finite() {
                return Err(format!("targets.{k} must be finite, got {v}"));
            }
        }
        if self.box_margin < 0.0 || self.transfer_margin < 0.0 || self.radius <= 0.0 {
            return Err("targets.box_margin and transfer_margin must be >= 0, radius > 0".into());
        }
        if self.k == 0 {
            return Err("targets.k must be at least 1".into());
        }
        let scale = self.lidar_intensity_scale;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(format!(
                "targets.lidar_intensity_scale must be a positive number, got {scale}"
            ));
        }
        self.ground
            .validate()
            .map_err(|e| format!("targets.ground: {e}"))
    }
}

/// How the attributes of the pseudo points were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct TargetStats {
    pub lidar_points: usize,
    pub nonground_points: usize,
    pub foreground_points: usize,
    pub from_box_returns: usize,
    pub from_nearby_returns: usize,
    pub from_box_motion: usize,
    pub boxes_with_foreground: usize,
}

/// The keyframe LiDAR in the keyframe ego frame, with a nonground flag per point.
pub struct LidarKey {
    pub xyz: Vec<[f32; 3]>,
    pub nonground: Vec<bool>,
}

/// Merges the frame's keyframe LiDAR into the ego frame and removes the ground per channel.
pub fn lidar_nonground(frame: &Frame, cfg: &TargetConfig) -> Result<LidarKey, GroundError> {
    let mut out = LidarKey {
        xyz: Vec::new(),
        nonground: Vec::new(),
    };
    for sweep in &frame.lidar {
        let key_from_sensor = sweep.meta.key_from_sensor(&frame.global_from_ego);
        let m = super::accumulate::affine_f32(&key_from_sensor);
        let xyz: Vec<[f32; 3]> = sweep
            .cloud
            .xyz
            .iter()
            .map(|p| super::accumulate::apply(&m, *p))
            .collect();
        let flags = if cfg.ground_removal {
            let s = key_from_sensor.translation.vector;
            let mut sensor = [s.x as f32, s.y as f32, s.z as f32];
            let mut height = s.z - cfg.ego_origin_height;
            if height <= 0.0 {
                // A LiDAR "at" the ego origin: its points come in the ego frame already (an
                // identity calibration, OmniHD-Scenes' `lidar_top_compensation`), the mount is
                // unknown; they are seen from a virtual roof sensor.
                height = EGO_FRAME_LIDAR_HEIGHT_M;
                sensor[2] = (cfg.ego_origin_height + height) as f32;
            }
            let params = PatchworkParams {
                sensor_height: height,
                ..cfg.ground.clone()
            };
            let mut pw = Patchwork::new(params)?;
            let intensity = patchwork_intensity(&sweep.cloud.intensity, cfg.lidar_intensity_scale);
            let seg = pw.estimate_from(&xyz, Some(&intensity), sensor)?;
            seg.labels
                .iter()
                .map(|l| *l == GroundLabel::Nonground)
                .collect()
        } else {
            vec![true; xyz.len()]
        };
        out.xyz.extend(xyz);
        out.nonground.extend(flags);
    }
    Ok(out)
}

/// The files' LiDAR intensities on Patchwork++'s [0, 1] scale.
fn patchwork_intensity(raw: &[f32], scale: f32) -> Vec<f32> {
    raw.iter().map(|i| i * scale).collect()
}

fn grown(b: &Box3, margin: f64) -> Box3 {
    let mut g = *b;
    g.wlh += nalgebra::Vector3::repeat(margin);
    g
}

/// Builds `P_tar = P~ (+) F~` for one frame from its refined cloud.
pub fn build_targets(
    frame: &Frame,
    refined: &HyperCloud,
    cfg: &TargetConfig,
) -> Result<(HyperCloud, TargetStats), GroundError> {
    let lidar = lidar_nonground(frame, cfg)?;
    Ok(targets_from_lidar(frame, refined, &lidar, cfg))
}

/// [`build_targets`] after ground removal.
pub fn targets_from_lidar(
    frame: &Frame,
    refined: &HyperCloud,
    lidar: &LidarKey,
    cfg: &TargetConfig,
) -> (HyperCloud, TargetStats) {
    let anns: Vec<&Annotation> = frame
        .annotations
        .iter()
        .filter(|a| a.class.is_some() && !cfg.exclude_categories.contains(&a.category))
        .collect();
    let mut stats = TargetStats {
        lidar_points: lidar.xyz.len(),
        nonground_points: lidar.nonground.iter().filter(|f| **f).count(),
        ..Default::default()
    };
    let mut target = refined.clone();
    let measured: Vec<usize> = (0..refined.points.len())
        .filter(|&i| refined.points[i].origin == Origin::Measured)
        .collect();
    if anns.is_empty() || measured.is_empty() {
        return (target, stats);
    }
    let radar_xyz: Vec<[f32; 3]> = measured.iter().map(|&i| refined.points[i].xyz).collect();
    let radar_index = PointIndex::new(&radar_xyz);
    let radar_grid = XyGrid::new(&radar_xyz, cfg.radius);
    // Refined returns per box (enlarged by the transfer margin).
    let transfer = BoxIndex::new(
        anns.iter()
            .map(|a| grown(&a.box_ego, cfg.transfer_margin))
            .collect(),
    );
    let mut box_returns: Vec<Vec<u32>> = vec![Vec::new(); anns.len()];
    for (k, p) in radar_xyz.iter().enumerate() {
        transfer.for_each_containing(p.map(f64::from), |b| box_returns[b].push(k as u32));
    }
    // Mean RCS of in-box returns per class, and overall, for the last fallback.
    let mut class_rcs: HashMap<&str, (f64, usize)> = HashMap::new();
    let mut all_rcs = (0.0f64, 0usize);
    for (b, rets) in box_returns.iter().enumerate() {
        let cls = anns[b].class.unwrap_or("");
        for &k in rets {
            let r = f64::from(refined.points[measured[k as usize]].rcs);
            let e = class_rcs.entry(cls).or_default();
            e.0 += r;
            e.1 += 1;
            all_rcs.0 += r;
            all_rcs.1 += 1;
        }
    }
    let rcs_for = |cls: &str| -> f32 {
        match class_rcs.get(cls) {
            Some((s, n)) if *n > 0 => (s / *n as f64) as f32,
            _ if all_rcs.1 > 0 => (all_rcs.0 / all_rcs.1 as f64) as f32,
            _ => cfg.fallback_rcs,
        }
    };
    // LiDAR foreground: nonground points inside a (grown) box; the first containing box wins.
    let crop = BoxIndex::new(
        anns.iter()
            .map(|a| grown(&a.box_ego, cfg.box_margin))
            .collect(),
    );
    let mut fg_boxes = vec![false; anns.len()];
    let mut near = Vec::new();
    for (i, p) in lidar.xyz.iter().enumerate() {
        if !lidar.nonground[i] {
            continue;
        }
        let mut owner = None;
        crop.for_each_containing(p.map(f64::from), |b| {
            owner.get_or_insert(b);
        });
        let Some(b) = owner else { continue };
        fg_boxes[b] = true;
        stats.foreground_points += 1;
        let Some((nearest, _)) = radar_index.nearest(*p) else {
            continue;
        };
        let sweep = refined.points[measured[nearest]].sweep;
        let (rcs, v_d) = if !box_returns[b].is_empty() {
            stats.from_box_returns += 1;
            mean_of_k_nearest(p, &box_returns[b], &radar_xyz, cfg.k, |k| {
                let q = &refined.points[measured[k]];
                (q.rcs, q.v_d)
            })
        } else {
            near.clear();
            radar_grid.within(*p, cfg.radius, &mut near);
            if !near.is_empty() {
                stats.from_nearby_returns += 1;
                let n = near.len() as f32;
                let (r, v) = near.iter().fold((0.0, 0.0), |acc, &k| {
                    let q = &refined.points[measured[k as usize]];
                    (acc.0 + q.rcs, acc.1 + q.v_d)
                });
                (r / n, v / n)
            } else {
                stats.from_box_motion += 1;
                let s = &refined.sweeps[sweep as usize];
                let pos = s.position();
                let d = [p[0] - pos[0], p[1] - pos[1], p[2] - pos[2]];
                let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
                let vb = anns[b].box_ego.velocity;
                let vb = if vb.iter().all(|v| v.is_finite()) {
                    [vb.x, vb.y]
                } else {
                    [0.0, 0.0]
                };
                let rel = [vb[0] - s.velocity[0], vb[1] - s.velocity[1], -s.velocity[2]];
                let v_d = (f64::from(d[0]) * rel[0]
                    + f64::from(d[1]) * rel[1]
                    + f64::from(d[2]) * rel[2])
                    / f64::from(norm);
                (rcs_for(anns[b].class.unwrap_or("")), v_d as f32)
            }
        };
        target.points.push(HyperPoint {
            xyz: *p,
            rcs,
            v_d,
            dt: 0.0,
            sweep,
            origin: Origin::Pseudo,
        });
    }
    stats.boxes_with_foreground = fg_boxes.iter().filter(|f| **f).count();
    (target, stats)
}

/// Mean (rcs, v_d) of the `k` candidates nearest to `p` (ties by index).
fn mean_of_k_nearest(
    p: &[f32; 3],
    candidates: &[u32],
    xyz: &[[f32; 3]],
    k: usize,
    attr: impl Fn(usize) -> (f32, f32),
) -> (f32, f32) {
    let mut d: Vec<(f32, u32)> = candidates
        .iter()
        .map(|&c| {
            let q = xyz[c as usize];
            (
                (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2),
                c,
            )
        })
        .collect();
    let k = k.min(d.len());
    if k < d.len() {
        d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    }
    let (r, v) = d[..k].iter().fold((0.0, 0.0), |acc, &(_, c)| {
        let (r, v) = attr(c as usize);
        (acc.0 + r, acc.1 + v)
    });
    (r / k as f32, v / k as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lidar_intensity_is_scaled_to_patchworks_range_before_ground_removal() {
        let cfg = TargetConfig::default();
        assert_eq!(cfg.lidar_intensity_scale, 1.0 / 255.0);
        assert!(cfg.check().is_ok());
        for bad in [0.0, -1.0, f32::NAN] {
            let c = TargetConfig {
                lidar_intensity_scale: bad,
                ..TargetConfig::default()
            };
            assert!(c.check().is_err(), "{bad}");
        }
        // A flat road 1.723 m below the sensor, rings like a spinning LiDAR, intensity 0-255.
        let h = 1.723f32;
        let mut pts = Vec::new();
        let mut r = 3.0f32;
        while r < 20.0 {
            let n = ((2.0 * std::f32::consts::PI * r / 0.25) as usize).max(64);
            for k in 0..n {
                let a = 2.0 * std::f32::consts::PI * (k as f32 + 0.5) / n as f32;
                pts.push([r * a.cos(), r * a.sin(), -h]);
            }
            r += 0.3 + 0.01 * r;
        }
        let mut raw = vec![128.0f32; pts.len()];
        // A weak (13 of 255) return steeply 1 m below the road: a reflection, RNR noise.
        pts.push([4.0, 0.3, -(h + 1.0)]);
        raw.push(13.0);
        let i_noise = pts.len() - 1;
        let label = |scale: f32| {
            let mut pw = Patchwork::new(PatchworkParams::default()).unwrap();
            let seg = pw
                .estimate(&pts, Some(&patchwork_intensity(&raw, scale)))
                .unwrap();
            seg.labels[i_noise]
        };
        // Scaled, 13 / 255 = 0.05 < 0.2: recognised as reflected noise (not ground).
        assert_eq!(label(cfg.lidar_intensity_scale), GroundLabel::Nonground);
        // Raw 13 > 0.2: RNR never fires and R-GPF keeps the point below the plane as ground.
        assert_eq!(label(1.0), GroundLabel::Ground);
    }
}
