//! Serde types for the OmniHD-Scenes tables (`v1.0-*/<table>.json`), as the public devkit
//! (`newscenes_devkit/newscenes.py`, `newscenes_converter_final.py`) reads them. Unknown extra
//! fields are tolerated; fields the devkit never reads are optional here.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// `sample.json`: one annotated keyframe. The devkit uses the token as the timestamp too
/// (`int(sample_token) * 1e-6` in `box_velocity`); the reader uses `timestamp`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub token: String,
    pub timestamp: i64,
    /// The clip: its folder name under the root.
    pub scene_token: String,
    pub prev: String,
    pub next: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_idx: Option<i64>,
}

/// `sample_data.json`: one synchronised frame of every sensor ("sync record"). Keyframes share
/// their token with their `sample`; the other records are sweeps, linked by `prev`/`next`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SyncRecord {
    pub token: String,
    pub prev: String,
    pub next: String,
    /// Channel -> path relative to the root (`lidar_top_compensation`).
    #[serde(default)]
    pub lidar: BTreeMap<String, String>,
    /// Radar channel -> path relative to the root; the file stem is the radar's timestamp.
    #[serde(default)]
    pub radars: BTreeMap<String, String>,
    #[serde(default)]
    pub cameras: BTreeMap<String, String>,
    /// Sensor channel -> ego pose token (the pose and IMU records of that sensor's reading).
    pub ego_pose: BTreeMap<String, String>,
    /// Not read by the devkit (it uses the token as the LiDAR timestamp); used when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<i64>,
}

/// A 4x4 homogeneous matrix stored flat (16 numbers, row-major) or nested (4 rows); the devkit
/// accepts both (`np.array(m).reshape(4, 4)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Matrix4 {
    Flat(Vec<f64>),
    Nested(Vec<Vec<f64>>),
}

impl Matrix4 {
    /// The matrix, row-major; `None` unless it has exactly 16 entries in 4 rows of 4.
    pub fn rows(&self) -> Option<[[f64; 4]; 4]> {
        let flat: Vec<f64> = match self {
            Matrix4::Flat(v) => v.clone(),
            Matrix4::Nested(r) if r.len() == 4 && r.iter().all(|x| x.len() == 4) => {
                r.iter().flatten().copied().collect()
            }
            Matrix4::Nested(_) => return None,
        };
        if flat.len() != 16 {
            return None;
        }
        Some(std::array::from_fn(|i| {
            std::array::from_fn(|j| flat[4 * i + j])
        }))
    }
}

/// `ego_pose.json`: ego -> global at one sensor reading; keyed `scene_token + "_" + token`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoPose {
    pub token: String,
    pub scene_token: String,
    /// 4x4 ego -> global.
    pub pose: Matrix4,
    /// Not read by the devkit; when absent the token is taken as the timestamp (microseconds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<i64>,
}

/// `imu_data.json`: ego state at one reading; keyed like `ego_pose` (same tokens).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImuData {
    pub token: String,
    pub scene_token: String,
    /// Acceleration, ego frame, m/s^2.
    pub acc_xyz: [f64; 3],
    /// Angular rate about the ego x, y, z axes (rad/s: our reading, the devkit never uses it).
    pub gyro_xyz: [f64; 3],
    /// Velocity in the ego frame, m/s (the devkit's radar ego-motion compensation uses it).
    pub velocity_ego: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestamp: Option<i64>,
}

/// One sensor's entry of `sensor_calibration[scene].calib`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorCalib {
    /// Radar -> ego (radars only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radar2ego: Option<Matrix4>,
}

/// `sensor_calibration.json`: per clip (token = scene token), every sensor's calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorCalibration {
    pub token: String,
    pub calib: BTreeMap<String, SensorCalib>,
}

/// A `{x, y, z}` triple.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Xyz {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// An annotation's rotation; only `z` (the yaw) is read, as in the devkit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rotation {
    pub z: f64,
}

/// A JSON integer or string (track ids), kept as text.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum IdValue {
    Int(i64),
    Text(String),
}

impl IdValue {
    pub fn as_string(&self) -> String {
        match self {
            IdValue::Int(i) => i.to_string(),
            IdValue::Text(s) => s.clone(),
        }
    }
}

/// A visibility flag stored as an integer or a boolean (the devkit compares it with 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Flag {
    Int(i64),
    Bool(bool),
}

impl Flag {
    pub fn value(self) -> i64 {
        match self {
            Flag::Int(i) => i,
            Flag::Bool(b) => i64::from(b),
        }
    }
}

fn minus_one() -> i64 {
    -1
}

/// One box of `annotations[sample].annotations`, in the keyframe **ego** frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxRecord {
    pub center: Xyz,
    /// `x` is the length, `y` the width: wlh = (y, x, z).
    pub size: Xyz,
    pub rotation: Rotation,
    pub visibility: Flag,
    pub category: String,
    /// Track id, unique within a clip.
    pub id: IdValue,
    #[serde(default = "minus_one")]
    pub num_lidar_pts: i64,
    #[serde(default = "minus_one")]
    pub num_radar_pts: i64,
}

/// `annotations.json`: the boxes of one sample (token = sample token).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleAnnotations {
    pub token: String,
    pub annotations: Vec<BoxRecord>,
}

/// `meta.json`: a clip's description (token = scene token), e.g. `{"weather": "rainy",
/// "lighting": "night"}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    pub token: String,
    #[serde(default)]
    pub meta: BTreeMap<String, serde_json::Value>,
}

/// Every table of one version directory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct OmniHdTables {
    pub sample: Vec<Sample>,
    pub sample_data: Vec<SyncRecord>,
    pub annotations: Vec<SampleAnnotations>,
    pub ego_pose: Vec<EgoPose>,
    /// Empty when the open skipped it ([`crate::truckscenes::OpenOptions::ego_motion`]).
    pub imu_data: Vec<ImuData>,
    pub sensor_calibration: Vec<SensorCalibration>,
    /// Empty when `meta.json` is absent.
    pub meta: Vec<Meta>,
    /// Split name -> scene tokens.
    pub scene_split: BTreeMap<String, Vec<String>>,
}
