//! The sensors' calibrations as the synthetic world writes them (`calibrated_sensor.json`, ego
//! body frame): one per radar and LiDAR mount of the [`Preset`], yaw-only rotations. Read by the
//! scene simulation (poses of every reading) and by the annotation (LiDAR lines of sight).

use super::preset::Preset;
use crate::geometry::{Pose, pose_from, quat_to_wxyz, yaw_quat};

/// A sensor's calibration as written (ego body frame).
#[derive(Debug, Clone)]
pub struct Calibration {
    pub channel: String,
    pub modality: &'static str,
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

impl Calibration {
    /// The calibration pose, built from the written arrays.
    pub fn ego_from_sensor(&self) -> Pose {
        pose_from(self.translation, self.rotation)
    }
}

/// Calibrations of every sensor of a preset: radars first, then LiDARs.
pub fn calibrations(p: &Preset) -> Vec<Calibration> {
    let c = |channel: &str, modality, x: f64, y: f64, z: f64, yaw_deg: f64| Calibration {
        channel: channel.into(),
        modality,
        translation: [x, y, z],
        rotation: quat_to_wxyz(&yaw_quat(yaw_deg.to_radians())),
    };
    p.radar
        .sensors
        .iter()
        .map(|m| c(&m.channel, "radar", m.x, m.y, m.z, m.yaw_deg))
        .chain(
            p.lidar
                .sensors
                .iter()
                .map(|m| c(&m.channel, "lidar", m.x, m.y, m.z, m.yaw_deg)),
        )
        .collect()
}
