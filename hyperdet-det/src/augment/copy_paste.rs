//! Copy-paste with relocation and Doppler reprojection (paper Sec. 3.5, ALGORITHMS.md
//! section 6). A stored object is rotated about the ego origin by a random azimuth (its range,
//! and so its radar density, stays realistic), placed only where its box overlaps no other box
//! in bird's-eye view, the scene's points inside it are removed, and each pasted point's
//! Doppler is reprojected onto its new line of sight from the same radar:
//! `v_d' = v_d (u' . u)`, `u = (x - s)/|x - s|`, `u' = (x' - s')/|x' - s'|`; RCS is kept.

use super::bev_overlap;
use super::gt_database::{GtDatabase, GtObject, from_box, rotate_z};
use crate::sample::{DetSample, GtBox};
use hyperdet_data::cloud::{HyperPoint, SweepInfo};
use hyperdet_data::geometry::{Box3, Pose};
use rand::Rng;

/// Parameters of copy-paste.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CopyPasteConfig {
    /// Objects pasted per class per sample (index = training class).
    pub per_class: Vec<usize>,
    /// Largest relocation azimuth, degrees (uniform in +-).
    pub max_azimuth_deg: f64,
    /// Placement attempts per object.
    pub max_tries: usize,
}

impl Default for CopyPasteConfig {
    fn default() -> Self {
        Self {
            per_class: Vec::new(),
            max_azimuth_deg: 180.0,
            max_tries: 10,
        }
    }
}

fn unit(d: [f64; 3]) -> [f64; 3] {
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    if n <= 1e-9 {
        [0.0; 3]
    } else {
        d.map(|v| v / n)
    }
}

/// The object's box rotated by `angle` about the ego origin.
pub fn relocated(b: &Box3, angle: f64) -> Box3 {
    let c = rotate_z(angle, [b.center.x, b.center.y, b.center.z]);
    let v = rotate_z(angle, [b.velocity.x, b.velocity.y, 0.0]);
    let mut out = *b;
    out.center = c.into();
    out.yaw = hyperdet_data::geometry::wrap_angle(b.yaw + angle);
    out.velocity = nalgebra::Vector2::new(v[0], v[1]);
    out
}

/// Pastes `obj` with box `target` into `s`: removes the scene points inside `target`, adds the
/// reprojected points and the box. Returns the number of points added.
pub fn paste(s: &mut DetSample, obj: &GtObject, target: &Box3) -> usize {
    s.cloud
        .points
        .retain(|p| !target.contains(p.xyz.map(f64::from)));
    let mut added = 0;
    for op in &obj.points {
        let x = from_box(&obj.bbox, op.xyz.map(f64::from));
        let sensor = from_box(&obj.bbox, op.sensor.map(f64::from));
        let x_new = from_box(target, op.xyz.map(f64::from));
        // The same radar in this sample: its sweep closest in time, or a new sweep record.
        let ch = match s.cloud.channels.iter().position(|c| *c == op.channel) {
            Some(c) => c,
            None => {
                s.cloud.channels.push(op.channel.clone());
                s.cloud.channels.len() - 1
            }
        } as u8;
        let sweep = s
            .cloud
            .sweeps
            .iter()
            .enumerate()
            .filter(|(_, w)| w.channel == ch)
            .min_by(|a, b| (a.1.dt - op.dt).abs().total_cmp(&(b.1.dt - op.dt).abs()))
            .map(|(i, _)| i as u32);
        let sweep = match sweep {
            Some(i) => i,
            None => {
                s.cloud.sweeps.push(SweepInfo {
                    channel: ch,
                    timestamp: s.cloud.timestamp - (f64::from(op.dt) * 1e6) as i64,
                    dt: op.dt,
                    key_from_sensor: Pose::translation(sensor[0], sensor[1], sensor[2]),
                    velocity: rotate_z(obj.bbox.yaw, op.sensor_velocity),
                });
                (s.cloud.sweeps.len() - 1) as u32
            }
        };
        let s_new = s.cloud.sweeps[sweep as usize].position().map(f64::from);
        let u = unit([x[0] - sensor[0], x[1] - sensor[1], x[2] - sensor[2]]);
        let u_new = unit([
            x_new[0] - s_new[0],
            x_new[1] - s_new[1],
            x_new[2] - s_new[2],
        ]);
        let cos = u[0] * u_new[0] + u[1] * u_new[1] + u[2] * u_new[2];
        s.cloud.points.push(HyperPoint {
            xyz: x_new.map(|v| v as f32),
            rcs: op.rcs,
            v_d: (f64::from(op.v_d) * cos) as f32,
            dt: op.dt,
            sweep,
            origin: op.origin,
        });
        added += 1;
    }
    s.boxes.push(GtBox {
        bbox: *target,
        class: obj.class,
    });
    added
}

/// Pastes objects from `db` into `s` per `cfg`; returns the number of objects pasted.
pub fn copy_paste(
    s: &mut DetSample,
    db: &GtDatabase,
    cfg: &CopyPasteConfig,
    rng: &mut impl Rng,
) -> usize {
    let mut pasted = 0;
    for (class, &n) in cfg.per_class.iter().enumerate() {
        let Some(pool) = db.by_class.get(class) else {
            continue;
        };
        let pool: Vec<&GtObject> = pool
            .iter()
            .filter(|o| o.sample_token != s.sample_token)
            .collect();
        if pool.is_empty() {
            continue;
        }
        for _ in 0..n {
            let obj = pool[rng.random_range(0..pool.len())];
            for _ in 0..cfg.max_tries.max(1) {
                let a = cfg.max_azimuth_deg.to_radians();
                let angle = if a > 0.0 {
                    rng.random_range(-a..=a)
                } else {
                    0.0
                };
                let target = relocated(&obj.bbox, angle);
                if s.boxes.iter().all(|b| !bev_overlap(&b.bbox, &target)) {
                    paste(s, obj, &target);
                    pasted += 1;
                    break;
                }
            }
        }
    }
    pasted
}
