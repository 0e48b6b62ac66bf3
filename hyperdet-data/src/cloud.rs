//! The radar point cloud that flows through the pipeline (DESIGN.md "The way data flows"):
//! refinement produces it, target building and generation extend it, detectors consume it.
//! `hyperdet-gen` and `hyperdet-det` exchange nothing else.
//!
//! Every point is `[x, y, z, rcs, v_d]` in the keyframe ego frame plus metadata (ALGORITHMS.md
//! section 1): the acquisition time offset `dt = t_key - t_sweep`, the sweep it came from (whose
//! record holds the source radar, its position and velocity at acquisition), and an origin flag.

use crate::geometry::Pose;

/// Where a point came from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[repr(u8)]
pub enum Origin {
    /// A radar return as measured (after refinement).
    #[default]
    Measured = 0,
    /// A LiDAR foreground point with transferred radar attributes (pseudo-radar target, Sec. 3.4).
    Pseudo = 1,
    /// A point recovered from the generative model (Sec. 3.5).
    Generated = 2,
}

impl Origin {
    /// The flag from its stored byte.
    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => Self::Measured,
            1 => Self::Pseudo,
            2 => Self::Generated,
            _ => return None,
        })
    }
}

/// One point of a radar cloud in the keyframe ego frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HyperPoint {
    pub xyz: [f32; 3],
    /// Radar cross-section, dBsm.
    pub rcs: f32,
    /// Scalar Doppler `v_d = u . (v_target - v_sensor)`, m/s, u from sensor to point.
    pub v_d: f32,
    /// `t_key - t_sweep`, seconds (>= 0 for sweeps before the keyframe).
    pub dt: f32,
    /// Index into [`HyperCloud::sweeps`].
    pub sweep: u32,
    pub origin: Origin,
}

/// One radar sweep that contributed points: which radar, when, and where it was.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepInfo {
    /// Index into [`HyperCloud::channels`].
    pub channel: u8,
    /// Unix microseconds.
    pub timestamp: i64,
    /// `t_key - t_sweep`, seconds.
    pub dt: f32,
    /// Sensor frame -> keyframe ego frame at acquisition.
    pub key_from_sensor: Pose,
    /// The sensor's velocity over ground at acquisition, in keyframe ego axes, m/s.
    pub velocity: [f64; 3],
}

impl SweepInfo {
    /// The sensor position in the keyframe ego frame.
    pub fn position(&self) -> [f32; 3] {
        let t = &self.key_from_sensor.translation;
        [t.x as f32, t.y as f32, t.z as f32]
    }
}

/// A radar point cloud of one keyframe in its ego frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HyperCloud {
    /// The keyframe timestamp (Unix microseconds).
    pub timestamp: i64,
    /// Radar channel names, indexed by [`SweepInfo::channel`].
    pub channels: Vec<String>,
    pub sweeps: Vec<SweepInfo>,
    pub points: Vec<HyperPoint>,
}

impl HyperCloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Coordinates of every point.
    pub fn xyz(&self) -> Vec<[f32; 3]> {
        self.points.iter().map(|p| p.xyz).collect()
    }

    /// The channel index of every point.
    pub fn point_channel(&self, i: usize) -> u8 {
        self.sweeps[self.points[i].sweep as usize].channel
    }

    /// A copy keeping the points where `keep` is true (sweeps and channels unchanged).
    pub fn filtered(&self, keep: &[bool]) -> Self {
        Self {
            timestamp: self.timestamp,
            channels: self.channels.clone(),
            sweeps: self.sweeps.clone(),
            points: self
                .points
                .iter()
                .zip(keep)
                .filter(|(_, k)| **k)
                .map(|(p, _)| *p)
                .collect(),
        }
    }
}
