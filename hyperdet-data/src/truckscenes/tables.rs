//! Serde types for every TruckScenes table (FORMATS.md section 1). Field names follow the
//! files exactly; unknown extra fields in a record are tolerated on read (future versions),
//! never produced on write.
//!
//! The reader accepts what the official devkit loads. The devkit type-checks nothing, so a
//! field this project never interprets (descriptions, `visibility.level`, `log_token`,
//! `fileformat`, image sizes, camera intrinsics, `nbr_*` counts, `category.index`) is read
//! leniently through [`lenient`]: it may be absent or of any JSON type. Fields the project
//! uses (tokens, timestamps, poses, boxes, names, channels) keep their strict types, and their
//! references are checked on open.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Readers for fields the project carries but does not interpret (see the module doc).
pub mod lenient {
    use serde::Deserialize;
    use serde::de::{DeserializeOwned, Deserializer};
    use serde_json::Value;

    /// Any JSON value as text: a string as itself, `null` as the empty string, anything else
    /// as its compact JSON (`1` -> `"1"`, `0.4` -> `"0.4"`). Strings, the only type the
    /// project writes, round-trip unchanged.
    pub fn text<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
        Ok(match Value::deserialize(d)? {
            Value::String(s) => s,
            Value::Null => String::new(),
            other => other.to_string(),
        })
    }

    /// The value when it has the expected type, else `T::default()`: only for fields nothing
    /// reads (at most a capacity hint), so a foreign type cannot change a result.
    pub fn or_default<'de, D, T>(d: D) -> Result<T, D::Error>
    where
        D: Deserializer<'de>,
        T: DeserializeOwned + Default,
    {
        Ok(T::deserialize(Value::deserialize(d)?).unwrap_or_default())
    }
}

/// `scene.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub token: String,
    pub name: String,
    /// `;`-joined tags, e.g. `weather.clear;area.highway`.
    #[serde(default, deserialize_with = "lenient::text")]
    pub description: String,
    #[serde(default, deserialize_with = "lenient::text")]
    pub log_token: String,
    /// Only a capacity hint here (the `next` links decide the samples).
    #[serde(default, deserialize_with = "lenient::or_default")]
    pub nbr_samples: usize,
    pub first_sample_token: String,
    pub last_sample_token: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weather_annotation_token: Option<String>,
}

/// `sample.json`: one keyframe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub token: String,
    pub timestamp: i64,
    pub scene_token: String,
    pub prev: String,
    pub next: String,
}

/// `sample_data.json`: one sensor reading (keyframe or sweep).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleData {
    pub token: String,
    pub sample_token: String,
    pub ego_pose_token: String,
    pub calibrated_sensor_token: String,
    /// Relative to the dataset root.
    pub filename: String,
    #[serde(default, deserialize_with = "lenient::text")]
    pub fileformat: String,
    #[serde(default, deserialize_with = "lenient::or_default")]
    pub width: u32,
    #[serde(default, deserialize_with = "lenient::or_default")]
    pub height: u32,
    pub timestamp: i64,
    pub is_key_frame: bool,
    pub prev: String,
    pub next: String,
}

/// `ego_pose.json`: ego body frame -> global (UTM), at a timestamp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoPose {
    pub token: String,
    pub translation: [f64; 3],
    /// w, x, y, z.
    pub rotation: [f64; 4],
    pub timestamp: i64,
}

/// `ego_motion_cabin.json` / `ego_motion_chassis.json`: vehicle-frame kinematics (SI units).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoMotion {
    pub token: String,
    pub timestamp: i64,
    pub vx: f64,
    pub vy: f64,
    pub vz: f64,
    pub ax: f64,
    pub ay: f64,
    pub az: f64,
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
    pub yaw_rate: f64,
    pub pitch_rate: f64,
    pub roll_rate: f64,
}

/// `calibrated_sensor.json`: sensor -> ego body frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibratedSensor {
    pub token: String,
    pub sensor_token: String,
    pub translation: [f64; 3],
    /// w, x, y, z.
    pub rotation: [f64; 4],
    /// 3x3 for cameras, empty otherwise.
    #[serde(default, deserialize_with = "lenient::or_default")]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `sensor.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    pub token: String,
    pub channel: String,
    /// `camera`, `lidar` or `radar`.
    pub modality: String,
}

/// `sample_annotation.json`: one box at one keyframe (global frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleAnnotation {
    pub token: String,
    pub sample_token: String,
    pub instance_token: String,
    #[serde(default)]
    pub attribute_tokens: Vec<String>,
    #[serde(default)]
    pub visibility_token: String,
    pub translation: [f64; 3],
    /// width, length, height.
    pub size: [f64; 3],
    /// w, x, y, z.
    pub rotation: [f64; 4],
    pub num_lidar_pts: i64,
    pub num_radar_pts: i64,
    pub prev: String,
    pub next: String,
}

/// `instance.json`: one tracked object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    pub token: String,
    pub category_token: String,
    #[serde(default, deserialize_with = "lenient::or_default")]
    pub nbr_annotations: usize,
    pub first_annotation_token: String,
    pub last_annotation_token: String,
}

/// `category.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    pub token: String,
    pub name: String,
    #[serde(default, deserialize_with = "lenient::text")]
    pub description: String,
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "lenient::or_default"
    )]
    pub index: Option<i64>,
}

/// `attribute.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attribute {
    pub token: String,
    pub name: String,
    #[serde(default, deserialize_with = "lenient::text")]
    pub description: String,
}

/// `visibility.json`: 4 bins of the visible fraction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Visibility {
    pub token: String,
    /// e.g. `v0-40`, `v40-60`, `v60-80`, `v80-100`; carried into frames as text, never
    /// interpreted (datasets that the devkit loads also write it as a number).
    #[serde(default, deserialize_with = "lenient::text")]
    pub level: String,
    #[serde(default, deserialize_with = "lenient::text")]
    pub description: String,
}

/// `weather_annotation.json` (optional, from v1.1): a token plus numeric weather fields whose
/// names the format does not fix, kept verbatim.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeatherAnnotation {
    pub token: String,
    #[serde(flatten)]
    pub fields: BTreeMap<String, serde_json::Value>,
}

/// All tables of one version directory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tables {
    pub attribute: Vec<Attribute>,
    pub calibrated_sensor: Vec<CalibratedSensor>,
    pub category: Vec<Category>,
    pub ego_motion_cabin: Vec<EgoMotion>,
    pub ego_motion_chassis: Vec<EgoMotion>,
    pub ego_pose: Vec<EgoPose>,
    pub instance: Vec<Instance>,
    pub sample: Vec<Sample>,
    pub sample_annotation: Vec<SampleAnnotation>,
    pub sample_data: Vec<SampleData>,
    pub scene: Vec<Scene>,
    pub sensor: Vec<Sensor>,
    pub visibility: Vec<Visibility>,
    /// Empty when the file is absent (versions before 1.1).
    pub weather_annotation: Vec<WeatherAnnotation>,
}

/// Table names in the devkit's load order; `weather_annotation` is optional.
pub const TABLE_NAMES: [&str; 14] = [
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_motion_cabin",
    "ego_motion_chassis",
    "ego_pose",
    "instance",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
    "weather_annotation",
];
