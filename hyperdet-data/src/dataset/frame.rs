//! Building a [`Frame`]: everything the pipeline needs about one keyframe.

use super::{Dataset, EgoMotionSeries};
use crate::error::DatasetError;
use crate::geometry::{Box3, Pose, pose_from, quat_wxyz, yaw_of};
use crate::pcd::{LidarCloud, NonFinite, PcdError, RadarCloud};
use crate::truckscenes::REFERENCE_CHANNEL;
use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;
use std::path::PathBuf;

/// What a frame contains and how bad data is treated.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrameOptions {
    /// Radar accumulation window ending at the keyframe, seconds (paper Sec. 3.3: 0.5 s, i.e.
    /// 10-11 sweeps at 20 Hz). Sweeps with `t_ref - t <= window` are included. The refinement
    /// pipeline sets it from `RefineConfig::window_s` through `RefineConfig::frame_options`.
    pub radar_window_s: f64,
    /// Radar channels to load; empty = every radar sensor of the dataset.
    pub radar_channels: Vec<String>,
    /// LiDAR channels to load; empty = every LiDAR sensor. Ignored when `load_lidar` is false.
    pub lidar_channels: Vec<String>,
    /// Whether to read the keyframe LiDAR clouds (inference needs radar only).
    pub load_lidar: bool,
    /// Channel whose keyframe defines the ego frame and the evaluation origin.
    pub reference_channel: String,
    /// NaN / Inf points: reject (error) or drop (counted in the sweep).
    pub non_finite: NonFinite,
    /// A requested channel without keyframe data: error (false) or skip and list it in
    /// [`Frame::missing_channels`] (true).
    pub skip_missing_channels: bool,
    /// The devkit's velocity estimate gap limit, seconds (`box_velocity(max_time_diff=1.5)`).
    pub velocity_max_time_diff: f64,
}

impl Default for FrameOptions {
    fn default() -> Self {
        Self {
            radar_window_s: 0.5,
            radar_channels: Vec::new(),
            lidar_channels: Vec::new(),
            load_lidar: true,
            reference_channel: REFERENCE_CHANNEL.into(),
            non_finite: NonFinite::Reject,
            skip_missing_channels: false,
            velocity_max_time_diff: 1.5,
        }
    }
}

/// Where and when one sensor reading was taken.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepMeta {
    pub channel: String,
    pub sample_data_token: String,
    /// Unix microseconds.
    pub timestamp: i64,
    pub is_key_frame: bool,
    /// The ego pose at this reading's own timestamp.
    pub global_from_ego: Pose,
    /// The sensor's mounting (calibration).
    pub ego_from_sensor: Pose,
    /// Points dropped as non-finite under [`NonFinite::Drop`].
    pub dropped_non_finite: usize,
    /// Points dropped because the sensor flagged them invalid (OmniHD `valid_flag == 0`).
    pub dropped_invalid: usize,
}

impl SweepMeta {
    /// Sensor frame -> keyframe ego frame, composed through the global frame in f64:
    /// `T_{key <- sensor} = (global_from_key)^-1 * global_from_ego(t) * ego_from_sensor`.
    pub fn key_from_sensor(&self, global_from_key: &Pose) -> Pose {
        global_from_key.inverse() * self.global_from_ego * self.ego_from_sensor
    }

    /// `t_ref - t_sweep` in seconds.
    pub fn dt(&self, reference_timestamp: i64) -> f64 {
        (reference_timestamp - self.timestamp) as f64 * 1e-6
    }
}

/// One radar sweep in its sensor frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RadarSweep {
    pub meta: SweepMeta,
    pub cloud: RadarCloud,
}

/// One LiDAR sweep in its sensor frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarSweep {
    pub meta: SweepMeta,
    pub cloud: LidarCloud,
}

/// One annotated box at the keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct Annotation {
    pub token: String,
    pub instance_token: String,
    /// General category, e.g. `vehicle.car`.
    pub category: String,
    /// Detection class under the devkit's mapping, or `None` (not evaluated).
    pub class: Option<&'static str>,
    pub attributes: Vec<String>,
    /// Visibility level, e.g. `v80-100` ("" when not annotated).
    pub visibility: String,
    pub num_lidar_pts: i64,
    pub num_radar_pts: i64,
    /// The box in the keyframe ego frame, velocity included (NaN where unknown).
    pub box_ego: Box3,
    /// The record's global translation, size (wlh) and rotation (wxyz), as stored.
    pub translation_global: [f64; 3],
    pub size: [f64; 3],
    pub rotation_global: [f64; 4],
    /// Centered-difference velocity in the global frame (devkit `box_velocity`).
    pub velocity_global: [f64; 3],
}

/// Everything about one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub sample_token: String,
    pub scene_token: String,
    pub scene_name: String,
    /// Timestamp of the reference channel's keyframe (Unix microseconds).
    pub timestamp: i64,
    /// The ego pose of the reference channel's keyframe: defines the frame's `ego` frame.
    pub global_from_ego: Pose,
    /// Radar sweeps of the window: channels in option order, newest first within a channel.
    pub radar: Vec<RadarSweep>,
    /// Keyframe LiDAR clouds.
    pub lidar: Vec<LidarSweep>,
    pub annotations: Vec<Annotation>,
    /// Chassis ego motion covering the radar window.
    pub ego_motion: EgoMotionSeries,
    /// Requested channels that had no data (only with `skip_missing_channels`).
    pub missing_channels: Vec<String>,
}

impl Dataset {
    /// Builds the frame of keyframe `sample_token`.
    pub fn frame(&self, sample_token: &str, opts: &FrameOptions) -> Result<Frame, DatasetError> {
        if !(opts.radar_window_s.is_finite() && opts.radar_window_s >= 0.0) {
            return Err(DatasetError::Invalid {
                table: "options",
                token: "radar_window_s".into(),
                reason: format!(
                    "{} is not a non-negative number of seconds",
                    opts.radar_window_s
                ),
            });
        }
        let db = self.db();
        let srow = self.sample_row(sample_token)?;
        let sample = &db.tables.sample[srow];
        let scene = db.scene(&sample.scene_token).expect("checked reference");
        let kf = &self.keyframe_data[srow];
        let reference_channel = self.reference_channel(opts);
        let ref_sd = *kf
            .get(reference_channel)
            .ok_or_else(|| DatasetError::MissingChannel {
                sample: sample_token.into(),
                channel: reference_channel.into(),
            })?;
        let ref_rec = &db.tables.sample_data[ref_sd];
        let ref_pose = db
            .ego_pose(&ref_rec.ego_pose_token)
            .expect("checked reference");
        let global_from_ego = pose_from(ref_pose.translation, ref_pose.rotation);
        let t_ref = ref_rec.timestamp;

        let pick = |wanted: &[String], modality: &str| -> Vec<String> {
            if wanted.is_empty() {
                self.channels(modality)
                    .into_iter()
                    .map(String::from)
                    .collect()
            } else {
                wanted.to_vec()
            }
        };
        let radar_channels = pick(&opts.radar_channels, "radar");
        let lidar_channels = if opts.load_lidar {
            pick(&opts.lidar_channels, "lidar")
        } else {
            Vec::new()
        };
        let mut missing = Vec::new();
        let mut keyed = |channels: &[String]| -> Result<Vec<usize>, DatasetError> {
            let mut rows = Vec::new();
            for ch in channels {
                match kf.get(ch) {
                    Some(&r) => rows.push(r),
                    None if opts.skip_missing_channels => missing.push(ch.clone()),
                    None => {
                        return Err(DatasetError::MissingChannel {
                            sample: sample_token.into(),
                            channel: ch.clone(),
                        });
                    }
                }
            }
            Ok(rows)
        };
        let radar_keys = keyed(&radar_channels)?;
        let lidar_rows = keyed(&lidar_channels)?;

        // Radar: walk `prev` from each keyframe while inside the window.
        let window_us = (opts.radar_window_s * 1e6).round() as i64;
        let mut radar_rows = Vec::new();
        for &k in &radar_keys {
            let mut row = k;
            let mut steps = 0usize;
            loop {
                let rec = &db.tables.sample_data[row];
                if t_ref - rec.timestamp > window_us {
                    break;
                }
                radar_rows.push(row);
                steps += 1;
                if rec.prev.is_empty() || steps > db.tables.sample_data.len() {
                    break;
                }
                row = db.index.sample_data[&rec.prev];
            }
        }

        let radar: Vec<RadarSweep> = radar_rows
            .par_iter()
            .map(|&row| {
                let meta = self.sweep_meta(row);
                let path = self.data_path(row)?;
                let (cloud, dropped, invalid) = self.read_radar(row, &path, opts.non_finite)?;
                Ok(RadarSweep {
                    meta: SweepMeta {
                        dropped_non_finite: dropped,
                        dropped_invalid: invalid,
                        ..meta
                    },
                    cloud,
                })
            })
            .collect::<Result<_, DatasetError>>()?;
        let lidar: Vec<LidarSweep> = lidar_rows
            .par_iter()
            .map(|&row| {
                let meta = self.sweep_meta(row);
                let path = self.data_path(row)?;
                let (cloud, dropped) = self.read_lidar(row, &path, opts.non_finite)?;
                Ok(LidarSweep {
                    meta: SweepMeta {
                        dropped_non_finite: dropped,
                        ..meta
                    },
                    cloud,
                })
            })
            .collect::<Result<_, DatasetError>>()?;

        let ego_from_global = global_from_ego.inverse();
        let annotations = self.sample_anns[srow]
            .iter()
            .map(|&ai| {
                let a = &db.tables.sample_annotation[ai];
                let inst = db.instance(&a.instance_token).expect("checked reference");
                let category = db
                    .category(&inst.category_token)
                    .expect("checked reference")
                    .name
                    .clone();
                let velocity_global = self.box_velocity(a, opts.velocity_max_time_diff);
                let q = quat_wxyz(a.rotation);
                let mut b = Box3::new(a.translation, a.size, yaw_of(&q));
                b.velocity = Vector2::new(velocity_global[0], velocity_global[1]);
                let mut box_ego = match self.omnihd_box_ego(ai) {
                    // OmniHD boxes are annotated in this ego frame: kept as read.
                    Some(o) => *o,
                    None => b.transformed(&ego_from_global),
                };
                // The velocity keeps its vertical component through the rotation.
                let v = ego_from_global.rotation * Vector3::from(velocity_global);
                box_ego.velocity = Vector2::new(v.x, v.y);
                Annotation {
                    token: a.token.clone(),
                    instance_token: a.instance_token.clone(),
                    class: self.category_class(&category),
                    category,
                    attributes: a
                        .attribute_tokens
                        .iter()
                        .map(|t| db.attribute(t).expect("checked reference").name.clone())
                        .collect(),
                    visibility: db
                        .visibility(&a.visibility_token)
                        .map(|v| v.level.clone())
                        .unwrap_or_default(),
                    num_lidar_pts: a.num_lidar_pts,
                    num_radar_pts: a.num_radar_pts,
                    box_ego,
                    translation_global: a.translation,
                    size: a.size,
                    rotation_global: a.rotation,
                    velocity_global,
                }
            })
            .collect();

        let t_first = radar
            .iter()
            .map(|s| s.meta.timestamp)
            .min()
            .unwrap_or(t_ref)
            .min(t_ref);
        let t_last = radar
            .iter()
            .map(|s| s.meta.timestamp)
            .max()
            .unwrap_or(t_ref)
            .max(t_ref);
        Ok(Frame {
            sample_token: sample.token.clone(),
            scene_token: scene.token.clone(),
            scene_name: scene.name.clone(),
            timestamp: t_ref,
            global_from_ego,
            radar,
            lidar,
            annotations,
            ego_motion: self.ego_motion().window(t_first, t_last),
            missing_channels: missing,
        })
    }

    /// Builds many frames in parallel; one result per token, in order.
    pub fn frames(&self, tokens: &[&str], opts: &FrameOptions) -> Vec<Result<Frame, DatasetError>> {
        tokens.par_iter().map(|t| self.frame(t, opts)).collect()
    }

    fn sweep_meta(&self, row: usize) -> SweepMeta {
        let db = self.db();
        let rec = &db.tables.sample_data[row];
        let pose = db.ego_pose(&rec.ego_pose_token).expect("checked reference");
        let cs = db
            .calibrated_sensor(&rec.calibrated_sensor_token)
            .expect("checked reference");
        SweepMeta {
            channel: self.db.tables.sensor[self.sd_sensor[row]].channel.clone(),
            sample_data_token: rec.token.clone(),
            timestamp: rec.timestamp,
            is_key_frame: rec.is_key_frame,
            global_from_ego: pose_from(pose.translation, pose.rotation),
            ego_from_sensor: pose_from(cs.translation, cs.rotation),
            dropped_non_finite: 0,
            dropped_invalid: 0,
        }
    }

    fn data_path(&self, row: usize) -> Result<PathBuf, DatasetError> {
        let rec = &self.db().tables.sample_data[row];
        let rel = std::path::Path::new(&rec.filename);
        if rec.filename.is_empty()
            || rel.is_absolute()
            || rel
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            return Err(DatasetError::Invalid {
                table: "sample_data",
                token: rec.token.clone(),
                reason: format!(
                    "filename {:?} is not a relative path inside the dataset root",
                    rec.filename
                ),
            });
        }
        Ok(self.root().join(rel))
    }

    pub(super) fn missing_or(
        &self,
        row: usize,
        path: &std::path::Path,
        e: PcdError,
    ) -> DatasetError {
        match e {
            PcdError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                DatasetError::MissingFile {
                    token: self.db().tables.sample_data[row].token.clone(),
                    path: path.to_path_buf(),
                }
            }
            other => DatasetError::Pcd(other),
        }
    }
}
