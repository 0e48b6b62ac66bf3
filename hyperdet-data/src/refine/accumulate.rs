//! Spatio-temporal accumulation (paper Sec. 3.3, ALGORITHMS.md section 1): every radar's sweeps
//! of the window, moved into the keyframe ego frame through the global frame,
//! `x_t = T_{key <- ego(tau)} T_{ego <- radar i} x`, composed in f64 from the ego poses at the
//! sweep's and the keyframe's timestamps. Each point keeps `[x, y, z, rcs, v_d]`, `dt`, its
//! sweep (source radar, its pose and velocity at acquisition) and the `Measured` flag.

use crate::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use crate::dataset::{Frame, RadarSweep};
use crate::geometry::Pose;
use nalgebra::Vector3;

/// How the source radar's velocity at acquisition is obtained (the static-Doppler reference of
/// motion compensation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorVelocitySource {
    /// The chassis ego-motion table: linear velocity plus angular rate x lever arm of the mount,
    /// falling back to `poses` when the dataset has no ego motion.
    #[default]
    EgoMotion,
    /// Finite differences of the sensor's global position between the channel's own sweeps.
    Poses,
}

/// Accumulates the frame's radar sweeps. Sweeps older than `window_s` before the keyframe are
/// left out (the frame normally holds exactly the window already).
pub fn accumulate(frame: &Frame, window_s: f64, velocity: SensorVelocitySource) -> HyperCloud {
    let global_from_key = frame.global_from_ego;
    let key_from_global = global_from_key.inverse();
    let mut cloud = HyperCloud {
        timestamp: frame.timestamp,
        ..HyperCloud::default()
    };
    let use_motion = velocity == SensorVelocitySource::EgoMotion && !frame.ego_motion.is_empty();
    let total: usize = frame.radar.iter().map(|s| s.cloud.points.len()).sum();
    cloud.points.reserve(total);
    for (si, sweep) in frame.radar.iter().enumerate() {
        let dt = sweep.meta.dt(frame.timestamp);
        if dt > window_s + 1e-6 {
            continue;
        }
        let channel = match cloud.channels.iter().position(|c| *c == sweep.meta.channel) {
            Some(c) => c,
            None => {
                cloud.channels.push(sweep.meta.channel.clone());
                cloud.channels.len() - 1
            }
        } as u8;
        let key_from_sensor = sweep.meta.key_from_sensor(&global_from_key);
        let v_global = if use_motion {
            sensor_velocity_from_motion(frame, sweep)
        } else {
            sensor_velocity_from_poses(frame, si)
        };
        let v_key = key_from_global.rotation * v_global;
        let sweep_index = cloud.sweeps.len() as u32;
        cloud.sweeps.push(SweepInfo {
            channel,
            timestamp: sweep.meta.timestamp,
            dt: dt as f32,
            key_from_sensor,
            velocity: [v_key.x, v_key.y, v_key.z],
        });
        let m = affine_f32(&key_from_sensor);
        cloud
            .points
            .extend(sweep.cloud.points.iter().map(|p| HyperPoint {
                xyz: apply(&m, p.xyz),
                rcs: p.rcs,
                v_d: p.doppler(),
                dt: dt as f32,
                sweep: sweep_index,
                origin: Origin::Measured,
            }));
    }
    cloud
}

/// The sensor's velocity over ground in the global frame from the chassis ego motion at the
/// sweep time: `v_ego + omega x r_mount` in the body frame, rotated by the sweep's ego pose.
fn sensor_velocity_from_motion(frame: &Frame, sweep: &RadarSweep) -> Vector3<f64> {
    let Some(m) = frame.ego_motion.at(sweep.meta.timestamp) else {
        return Vector3::zeros();
    };
    let v = Vector3::from(m.velocity);
    // rates = (yaw, pitch, roll) rates about z, y, x of the body frame.
    let omega = Vector3::new(m.rates[2], m.rates[1], m.rates[0]);
    let lever = sweep.meta.ego_from_sensor.translation.vector;
    sweep.meta.global_from_ego.rotation * (v + omega.cross(&lever))
}

/// The sensor's velocity in the global frame by differencing its global position between the
/// closest sweeps of the same channel (central where both neighbours exist).
fn sensor_velocity_from_poses(frame: &Frame, index: usize) -> Vector3<f64> {
    let me = &frame.radar[index].meta;
    let pos = |s: &RadarSweep| {
        (s.meta.global_from_ego * s.meta.ego_from_sensor)
            .translation
            .vector
    };
    let same: Vec<&RadarSweep> = frame
        .radar
        .iter()
        .filter(|s| s.meta.channel == me.channel)
        .collect();
    let before = same
        .iter()
        .filter(|s| s.meta.timestamp < me.timestamp)
        .max_by_key(|s| s.meta.timestamp);
    let after = same
        .iter()
        .filter(|s| s.meta.timestamp > me.timestamp)
        .min_by_key(|s| s.meta.timestamp);
    let (a, b) = match (before, after) {
        (Some(a), Some(b)) => (*a, *b),
        (Some(a), None) => (*a, &frame.radar[index]),
        (None, Some(b)) => (&frame.radar[index], *b),
        (None, None) => return Vector3::zeros(),
    };
    let span = (b.meta.timestamp - a.meta.timestamp) as f64 * 1e-6;
    if span <= 0.0 {
        return Vector3::zeros();
    }
    (pos(b) - pos(a)) / span
}

/// A pose as a row-major 3x4 f32 matrix, for transforming many points.
pub(crate) fn affine_f32(t: &Pose) -> [[f32; 4]; 3] {
    let r = t.rotation.to_rotation_matrix();
    let m = r.matrix();
    let p = t.translation.vector;
    [0, 1, 2].map(|i| {
        [
            m[(i, 0)] as f32,
            m[(i, 1)] as f32,
            m[(i, 2)] as f32,
            p[i] as f32,
        ]
    })
}

pub(crate) fn apply(m: &[[f32; 4]; 3], p: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
}
