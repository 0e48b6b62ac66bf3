//! The synthetic world's clock: when each scene starts and when each sensor reads (shared by
//! the TruckScenes scene writer, [`super::scene`], and the OmniHD-Scenes layout,
//! [`super::omnihd_readings`]).

use super::preset::{LidarMount, Preset};

/// First timestamp of the synthetic world (Unix microseconds, 2023-09-18).
pub const T0_US: i64 = 1_695_000_000_000_000;
/// Scenes are an hour apart, so their timestamps never interleave.
pub const SCENE_SPACING_US: i64 = 3_600_000_000;

/// First timestamp of scene `scene`.
pub fn scene_t0(scene: usize) -> i64 {
    T0_US + scene as i64 * SCENE_SPACING_US
}

/// Reading times (us from the scene start) of a sensor with phase `phase_ms` at `rate` Hz, up
/// to `end`.
pub fn reading_times(phase_ms: f64, rate: f64, end: i64) -> Vec<i64> {
    let period = (1e6 / rate).round() as i64;
    let phase = (phase_ms * 1000.0).round() as i64;
    (0..)
        .map(|i| phase + i * period)
        .take_while(|&x| x <= end)
        .collect()
}

/// The reference LiDAR's mount ([`Preset::reference_channel`]).
pub fn reference_lidar(p: &Preset) -> &LidarMount {
    p.lidar
        .sensors
        .iter()
        .find(|m| m.channel == p.reference_channel())
        .expect("validated: the reference LiDAR exists")
}
