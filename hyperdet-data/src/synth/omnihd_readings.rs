//! The OmniHD-Scenes point files of the synthetic world (docs/omnihd.md): where each reading
//! is written, its sync slot, and the radar and LiDAR encodings. The scene simulation
//! ([`super::scene`]) writes its readings with these; [`super::omnihd_writer`] writes the
//! tables that point at them.

use super::calibration::Calibration;
use super::clock::{reading_times, reference_lidar, scene_t0};
use super::preset::{Preset, RadarMount};
use super::radar::Detection;
use super::{SynthError, World};
use crate::geometry::Pose;
use crate::pcd::LidarCloud;
use nalgebra::Point3;
use rand::Rng;
use std::path::Path;

/// The token (and folder name) of scene `scene`'s clip: its first timestamp, microseconds.
pub fn clip_token(scene: usize) -> String {
    scene_t0(scene).to_string()
}

/// A reading's point file relative to the root.
pub fn reading_path(clip: &str, channel: &str, modality: &str, ts: i64) -> String {
    if modality == "radar" {
        format!("{clip}/radars/{channel}/{ts}.bin")
    } else {
        format!("{clip}/lidar/{channel}/{ts}.bin")
    }
}

/// Creates the point-file folders of scene `scene` under `root`.
pub fn create_dirs(root: &Path, cal: &[Calibration], scene: usize) -> Result<(), SynthError> {
    let clip = clip_token(scene);
    for c in cal {
        let rel = reading_path(&clip, &c.channel, c.modality, 0);
        let dir = root.join(rel);
        let dir = dir.parent().expect("a file under a folder");
        std::fs::create_dir_all(dir).map_err(|source| SynthError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    Ok(())
}

/// The sync records' times (us from the scene start): the reference LiDAR's cycle, whether or
/// not its intermediate sweeps are written.
pub fn sync_times(p: &Preset) -> Vec<i64> {
    let end = (World::duration_of(p) * 1e6).round() as i64;
    reading_times(reference_lidar(p).phase_ms, p.lidar.rate_hz, end)
}

/// The sync record a reading at `t` (us from the scene start) belongs to: the nearest LiDAR
/// cycle time, `None` before the first or after the last one. With the radars at the LiDAR's
/// rate (checked by the preset) every record gets at most one reading of each radar.
pub fn sync_slot(p: &Preset, t: i64) -> Option<usize> {
    let period = (1e6 / p.lidar.rate_hz).round() as i64;
    let phase = (reference_lidar(p).phase_ms * 1000.0).round() as i64;
    let n = sync_times(p).len() as i64;
    let k = (t - phase + period / 2).div_euclid(period);
    (0..n).contains(&k).then_some(k as usize)
}

/// One encoded radar reading.
pub struct EncodedRadar {
    /// The file: float32 x 8 per detection.
    pub bytes: Vec<u8>,
    /// Positions (sensor frame) of the points written with `valid_flag = 1`: what a reader keeps.
    pub valid_xyz: Vec<[f32; 3]>,
    /// Per detection: (power, motion_state, SNR, valid_flag) as written.
    pub fields: Vec<[f32; 4]>,
}

/// The OmniHD radar record of each detection, in order:
///
/// - `x, y, z`: the measured position, sensor frame; `v_r`: the measured Doppler (the scalar
///   the simulator drew, `vrel . p / |p|`).
/// - `SNR` (dB): the radar-equation SNR that decided the detection,
///   `RCS + sensitivity - 40 log10 r - edge loss (- ghost loss)` (for false alarms the 0 to 3 dB
///   the simulator gives them).
/// - `power` (dB): the radar equation on the *measured* values (written RCS, range, azimuth)
///   plus the receiver noise floor `omnihd.noise_floor_db`; so power and SNR differ by the
///   measurement noise, and for false alarms and ghosts by more.
/// - `motion_state`: 1 when `|v_r - (-u . v_sensor)| > omnihd.motion_threshold_mps` (`u` the
///   unit vector to the measured point, `v_sensor` the radar's velocity in its own frame: the
///   Doppler a static return would have), else 0.
/// - `valid_flag`: 0 for a share `omnihd.invalid_fraction` of the detections, drawn
///   independently per point from the reading's own random stream, else 1.
pub fn encode_radar<R: Rng>(
    det: &[Detection],
    p: &Preset,
    mount: &RadarMount,
    v_sensor: [f64; 3],
    rng: &mut R,
) -> EncodedRadar {
    let cfg = &p.radar;
    let fov = if mount.rear {
        cfg.fov_azimuth_rear_deg
    } else {
        cfg.fov_azimuth_deg
    };
    let half_az = (fov / 2.0).to_radians();
    let mut bytes = Vec::with_capacity(det.len() * 32);
    let mut valid_xyz = Vec::with_capacity(det.len());
    let mut fields = Vec::with_capacity(det.len());
    for d in det {
        let q = d.point.xyz;
        let (x, y, z) = (q[0] as f64, q[1] as f64, q[2] as f64);
        let r = (x * x + y * y + z * z).sqrt().max(1e-3);
        let v_r = d.point.doppler();
        let edge = y.atan2(x) / half_az;
        let power = d.point.rcs as f64 + cfg.sensitivity_db
            - 40.0 * r.log10()
            - cfg.edge_loss_db * edge * edge
            + p.omnihd.noise_floor_db;
        let v_static = -(x * v_sensor[0] + y * v_sensor[1] + z * v_sensor[2]) / r;
        let moving = (v_r as f64 - v_static).abs() > p.omnihd.motion_threshold_mps;
        let valid = rng.random::<f64>() >= p.omnihd.invalid_fraction;
        let rec = [
            q[0],
            q[1],
            q[2],
            v_r,
            power as f32,
            f32::from(u8::from(moving)),
            d.snr_db as f32,
            f32::from(u8::from(valid)),
        ];
        for v in rec {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        fields.push([rec[4], rec[5], rec[6], rec[7]]);
        if valid {
            valid_xyz.push(q);
        }
    }
    EncodedRadar {
        bytes,
        valid_xyz,
        fields,
    }
}

/// The OmniHD LiDAR file of a sensor-frame cloud: each point taken to the ego frame with
/// `ego_from_sensor`, `x y z intensity 0 0` as float32. Returns the ego-frame positions as
/// written and the bytes.
pub fn encode_lidar(cloud: &LidarCloud, ego_from_sensor: &Pose) -> (Vec<[f32; 3]>, Vec<u8>) {
    let mut bytes = Vec::with_capacity(cloud.len() * 24);
    let mut xyz = Vec::with_capacity(cloud.len());
    for (p, &i) in cloud.xyz.iter().zip(&cloud.intensity) {
        let q =
            ego_from_sensor.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        let e = [q.x as f32, q.y as f32, q.z as f32];
        for v in [e[0], e[1], e[2], i, 0.0, 0.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        xyz.push(e);
    }
    (xyz, bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sync_slots_take_each_radar_reading_once() {
        let p = Preset::smoke().for_format(super::super::preset::OutputFormat::Omnihd);
        p.validate().unwrap();
        let n = sync_times(&p).len();
        // LiDAR at 0, 100, 200 ms ...; radars 7 to 22 ms before the next cycle.
        assert_eq!(sync_slot(&p, 0), Some(0));
        assert_eq!(sync_slot(&p, 93_000), Some(1));
        assert_eq!(sync_slot(&p, 78_000), Some(1));
        assert_eq!(sync_slot(&p, 149_999), Some(1));
        assert_eq!(sync_slot(&p, 150_000), Some(2));
        assert_eq!(sync_slot(&p, -60_000), None);
        assert_eq!(sync_slot(&p, 100_000 * n as i64), None);
        for m in &p.radar.sensors {
            let mut seen = std::collections::HashSet::new();
            let end = (World::duration_of(&p) * 1e6).round() as i64;
            for t in reading_times(m.phase_ms, p.radar.rate_hz, end) {
                if let Some(k) = sync_slot(&p, t) {
                    assert!(seen.insert(k), "{} twice in slot {k}", m.channel);
                }
            }
        }
    }
}
