//! The ground-truth database: the radar points inside each training box, stored in the box's
//! own frame together with each point's source-sensor position (also in the box frame), so an
//! object can be pasted elsewhere and its Doppler reprojected (ALGORITHMS.md section 6).

use crate::sample::{DetSample, GtBox};
use hyperdet_data::cloud::Origin;
use hyperdet_data::geometry::Box3;

/// One point of a stored object, box frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPoint {
    pub xyz: [f32; 3],
    pub rcs: f32,
    pub v_d: f32,
    pub dt: f32,
    pub origin: Origin,
    /// Where its radar was, box frame.
    pub sensor: [f32; 3],
    /// That radar's channel name.
    pub channel: String,
    /// That radar's velocity over ground, box axes.
    pub sensor_velocity: [f64; 3],
}

/// One stored object.
#[derive(Debug, Clone, PartialEq)]
pub struct GtObject {
    pub class: usize,
    /// The box as it was (its frame's ego coordinates).
    pub bbox: Box3,
    pub points: Vec<ObjectPoint>,
    pub sample_token: String,
}

/// Objects per class.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GtDatabase {
    pub by_class: Vec<Vec<GtObject>>,
}

/// Box frame <- ego frame for a point.
pub fn to_box(b: &Box3, p: [f64; 3]) -> [f64; 3] {
    let (s, c) = b.yaw.sin_cos();
    let d = [p[0] - b.center.x, p[1] - b.center.y, p[2] - b.center.z];
    [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
}

/// Ego frame <- box frame for a point.
pub fn from_box(b: &Box3, q: [f64; 3]) -> [f64; 3] {
    let (s, c) = b.yaw.sin_cos();
    [
        b.center.x + c * q[0] - s * q[1],
        b.center.y + s * q[0] + c * q[1],
        b.center.z + q[2],
    ]
}

pub(crate) fn rotate(yaw: f64, v: [f64; 3]) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

impl GtDatabase {
    /// Collects the objects of `samples` with at least `min_points` points (per class).
    pub fn build(samples: &[DetSample], classes: usize, min_points: usize) -> Self {
        let mut db = GtDatabase {
            by_class: vec![Vec::new(); classes],
        };
        for s in samples {
            for GtBox { bbox, class } in &s.boxes {
                if *class >= classes {
                    continue;
                }
                let points: Vec<ObjectPoint> = s
                    .cloud
                    .points
                    .iter()
                    .filter(|p| bbox.contains(p.xyz.map(f64::from)))
                    .map(|p| {
                        let sw = &s.cloud.sweeps[p.sweep as usize];
                        let q = to_box(bbox, p.xyz.map(f64::from));
                        let sp = to_box(bbox, sw.position().map(f64::from));
                        ObjectPoint {
                            xyz: q.map(|v| v as f32),
                            rcs: p.rcs,
                            v_d: p.v_d,
                            dt: p.dt,
                            origin: p.origin,
                            sensor: sp.map(|v| v as f32),
                            channel: s.cloud.channels[sw.channel as usize].clone(),
                            sensor_velocity: rotate(-bbox.yaw, sw.velocity),
                        }
                    })
                    .collect();
                if points.len() >= min_points.max(1) {
                    db.by_class[*class].push(GtObject {
                        class: *class,
                        bbox: *bbox,
                        points,
                        sample_token: s.sample_token.clone(),
                    });
                }
            }
        }
        db
    }

    pub fn len(&self) -> usize {
        self.by_class.iter().map(Vec::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub(crate) use rotate as rotate_z;
