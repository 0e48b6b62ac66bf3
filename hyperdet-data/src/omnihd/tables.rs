//! Serde types for the OmniHD-Scenes tables (`v1.0-*/<table>.json`), as the public devkit
//! (`newscenes_devkit/newscenes.py`, `newscenes_converter_final.py`) reads them. Unknown extra
//! fields are tolerated; fields the devkit never reads are optional here. Where the devkit (or
//! the mmdet3d plugin of the same repository) passes a value through Python's `int()`, the
//! reader takes what `int()` takes ([`python_int`]): timestamps as JSON integers, floats
//! (truncated), booleans or strings of digits; track ids as `int()` after numpy's `isnan` takes
//! them (numbers and booleans, not strings). `tools/devkit/make_omnihd_variants.py` runs the
//! devkit on variants of a dataset, and `hyperdet-data/tests/omnihd_variants.rs` holds this
//! reader to its verdicts.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Python's `int()` of a JSON value, or why it refuses it: an integer; a float, truncated
/// toward zero (finite); a boolean (0 or 1); a string of an optional sign and ASCII digits
/// (single underscores between digits allowed) with white space around it. Values out of the
/// `i64` range are refused (microsecond timestamps are far inside it).
pub fn python_int(v: &serde_json::Value) -> Result<i64, String> {
    use serde_json::Value;
    let range = || format!("{v} is out of the 64-bit range");
    match v {
        Value::Bool(b) => Ok(i64::from(*b)),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                Ok(i)
            } else if n.is_u64() {
                Err(range())
            } else {
                let f = n.as_f64().ok_or_else(range)?;
                let t = f.trunc();
                // [-2^63, 2^63): both ends exact in f64.
                let min = i64::MIN as f64;
                if t.is_finite() && (min..-min).contains(&t) {
                    Ok(t as i64)
                } else {
                    Err(range())
                }
            }
        }
        Value::String(s) => {
            let refuse = || format!("{s:?} is not an integer (Python's int() refuses it)");
            let t = s.trim_matches(char::is_whitespace);
            let (neg, digits) = match t.as_bytes().first() {
                Some(b'+') => (false, &t[1..]),
                Some(b'-') => (true, &t[1..]),
                _ => (false, t),
            };
            let b = digits.as_bytes();
            let ok = !b.is_empty()
                && b.first().is_some_and(u8::is_ascii_digit)
                && b.last().is_some_and(u8::is_ascii_digit)
                && b.iter().all(|c| c.is_ascii_digit() || *c == b'_')
                && !digits.contains("__");
            if !ok {
                return Err(refuse());
            }
            let clean: String = digits.chars().filter(|c| *c != '_').collect();
            let text = if neg { format!("-{clean}") } else { clean };
            text.parse::<i64>().map_err(|_| range())
        }
        Value::Null => Err("null is not an integer (Python's int() refuses it)".into()),
        _ => Err(format!("{v} is not an integer (Python's int() refuses it)")),
    }
}

/// A timestamp through [`python_int`]; absent = `None`, null refused.
fn python_int_opt<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    python_int(&v).map(Some).map_err(serde::de::Error::custom)
}

/// `sample.json`: one annotated keyframe. The devkit uses the token as the timestamp
/// (`int(sample_token) * 1e-6` in `box_velocity`); the mmdet3d plugin reads `timestamp` through
/// `int()`. The reader uses `timestamp` where present, else the token.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub token: String,
    #[serde(
        default,
        deserialize_with = "python_int_opt",
        skip_serializing_if = "Option::is_none"
    )]
    pub timestamp: Option<i64>,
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
    #[serde(
        default,
        deserialize_with = "python_int_opt",
        skip_serializing_if = "Option::is_none"
    )]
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
    #[serde(
        default,
        deserialize_with = "python_int_opt",
        skip_serializing_if = "Option::is_none"
    )]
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
    #[serde(
        default,
        deserialize_with = "python_int_opt",
        skip_serializing_if = "Option::is_none"
    )]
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

/// A track id as the devkit's `Box` takes it: `int(track_id)` after `np.isnan(track_id)`, so a
/// JSON integer, float (truncated) or boolean; a string is refused (numpy's `isnan` refuses it).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum IdValue {
    Int(i64),
}

impl<'de> Deserialize<'de> for IdValue {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = serde_json::Value::deserialize(d)?;
        if v.is_string() {
            return Err(serde::de::Error::custom(format!(
                "track id {v} is a string (the devkit's Box takes numbers: np.isnan refuses strings)"
            )));
        }
        python_int(&v)
            .map(IdValue::Int)
            .map_err(|e| serde::de::Error::custom(format!("track id {e}")))
    }
}

impl IdValue {
    pub fn as_string(&self) -> String {
        match self {
            IdValue::Int(i) => i.to_string(),
        }
    }
}

/// A visibility flag as the devkit keeps it (any number or boolean; the OmniHD protocol
/// evaluates the boxes where it equals 1, and in Python `True == 1.0 == 1`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Flag {
    Int(i64),
    Bool(bool),
    Float(f64),
}

impl Flag {
    /// The flag as an integer: a float with a fraction (which equals no integer, 1 included)
    /// gives -1.
    pub fn value(self) -> i64 {
        match self {
            Flag::Int(i) => i,
            Flag::Bool(b) => i64::from(b),
            Flag::Float(f) if f.fract() == 0.0 && f.abs() < 9.0e18 => f as i64,
            Flag::Float(_) => -1,
        }
    }

    /// The flag as text (its visibility level): the integer, or the float with its fraction.
    pub fn text(self) -> String {
        match self {
            Flag::Float(f) if f.fract() != 0.0 => f.to_string(),
            _ => self.value().to_string(),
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
    pub meta: Vec<Meta>,
    /// Split name -> scene tokens.
    pub scene_split: BTreeMap<String, Vec<String>>,
}
