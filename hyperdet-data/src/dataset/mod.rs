//! The dataset API: open a TruckScenes-format root, iterate scenes and keyframes, build a
//! [`Frame`] per keyframe (radar sweeps of the window, keyframe LiDAR, poses, ego motion,
//! annotations in the keyframe ego frame of `LIDAR_LEFT`).
//!
//! An OmniHD-Scenes root opens the same way (detected by its tables) and yields the same
//! frames ([`omnihd`]).
//!
//! Opening reads the tables only; point files are read when a frame is built, and frames build
//! in parallel ([`Dataset::frames`]).

pub mod ego_motion;
mod frame;
pub mod omnihd;
pub mod splits;

pub use ego_motion::{EgoMotionSeries, EgoMotionState};
pub use frame::{Annotation, Frame, FrameOptions, LidarSweep, RadarSweep, SweepMeta};
pub use omnihd::DatasetFormat;
pub use splits::{Splits, official_splits, read_splits, write_splits};

use crate::error::DatasetError;
use crate::truckscenes::{OpenOptions, SampleAnnotation, TruckScenesDb};
use std::collections::HashMap;
use std::path::Path;

/// An opened dataset with the derived indices that frame building needs.
#[derive(Debug, Clone)]
pub struct Dataset {
    db: TruckScenesDb,
    /// Per scene (table order): sample rows in time order (following `next` links).
    scene_samples: Vec<Vec<usize>>,
    /// Per sample row: channel -> keyframe sample_data row.
    keyframe_data: Vec<HashMap<String, usize>>,
    /// Per sample row: annotation rows.
    sample_anns: Vec<Vec<usize>>,
    /// Per sample_data row: its sensor's row.
    sd_sensor: Vec<usize>,
    chassis: EgoMotionSeries,
    splits: Splits,
    /// The OmniHD tables behind the view, for a dataset read from that format.
    omnihd: Option<std::sync::Arc<omnihd::OmniHdSide>>,
}

impl Dataset {
    /// Opens `root`, auto-detecting the version directory.
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        Self::open_with(root, None, OpenOptions::default())
    }

    /// Opens `root/version`.
    pub fn open_version(root: &Path, version: &str) -> Result<Self, DatasetError> {
        Self::open_with(root, Some(version), OpenOptions::default())
    }

    /// Opens `root` (`version`, or the auto-detected one when `None`), reading only the tables
    /// `opts` selects (see [`OpenOptions`]).
    pub fn open_with(
        root: &Path,
        version: Option<&str>,
        opts: OpenOptions,
    ) -> Result<Self, DatasetError> {
        let version = match version {
            Some(v) => v.to_string(),
            None => crate::truckscenes::detect_version(root)?,
        };
        if Self::is_omnihd(root, &version) {
            return Self::open_omnihd(root, Some(&version), opts);
        }
        Self::from_db(TruckScenesDb::open_version_with(root, &version, opts)?)
    }

    /// Derives the indices of an already loaded database.
    pub fn from_db(db: TruckScenesDb) -> Result<Self, DatasetError> {
        let t = &db.tables;
        let mut scene_samples = Vec::with_capacity(t.scene.len());
        for sc in &t.scene {
            // `nbr_samples` is read from the file: a hint, bounded by the table it counts.
            let mut rows = Vec::with_capacity(sc.nbr_samples.min(t.sample.len()));
            let mut tok = sc.first_sample_token.as_str();
            while !tok.is_empty() {
                let i = db.index.sample[tok];
                if rows.len() > t.sample.len() {
                    return Err(DatasetError::Invalid {
                        table: "scene",
                        token: sc.token.clone(),
                        reason: "sample next links form a cycle".into(),
                    });
                }
                if t.sample[i].scene_token != sc.token {
                    return Err(DatasetError::Invalid {
                        table: "sample",
                        token: tok.into(),
                        reason: format!(
                            "reached from scene {} but belongs to scene {}",
                            sc.token, t.sample[i].scene_token
                        ),
                    });
                }
                rows.push(i);
                tok = t.sample[i].next.as_str();
            }
            scene_samples.push(rows);
        }
        let sd_sensor: Vec<usize> = t
            .sample_data
            .iter()
            .map(|sd| {
                let cs = db
                    .calibrated_sensor(&sd.calibrated_sensor_token)
                    .expect("checked reference");
                db.index.sensor[&cs.sensor_token]
            })
            .collect();
        let mut keyframe_data = vec![HashMap::new(); t.sample.len()];
        for (i, sd) in t.sample_data.iter().enumerate() {
            if sd.is_key_frame {
                keyframe_data[db.index.sample[&sd.sample_token]]
                    .insert(t.sensor[sd_sensor[i]].channel.clone(), i);
            }
        }
        let mut sample_anns = vec![Vec::new(); t.sample.len()];
        for (i, a) in t.sample_annotation.iter().enumerate() {
            sample_anns[db.index.sample[&a.sample_token]].push(i);
        }
        let chassis = EgoMotionSeries::new(&t.ego_motion_chassis);
        let mut splits = official_splits();
        let splits_path = db.root.join(&db.version).join(splits::SPLITS_FILE);
        if splits_path.exists() {
            splits.extend(read_splits(&splits_path)?);
        }
        Ok(Self {
            db,
            scene_samples,
            keyframe_data,
            sample_anns,
            sd_sensor,
            chassis,
            splits,
            omnihd: None,
        })
    }

    /// The underlying tables and indices.
    pub fn db(&self) -> &TruckScenesDb {
        &self.db
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        &self.db.root
    }

    /// The version directory name, e.g. `v1.2-mini`.
    pub fn version(&self) -> &str {
        &self.db.version
    }

    /// The known splits: the official TruckScenes ones (OmniHD: its `scene_split.json`) plus
    /// the dataset's own `splits.json`.
    pub fn splits(&self) -> &Splits {
        &self.splits
    }

    /// Scene names present in this dataset.
    pub fn scene_names(&self) -> Vec<&str> {
        self.db
            .tables
            .scene
            .iter()
            .map(|s| s.name.as_str())
            .collect()
    }

    /// Keyframe (sample) tokens of scene `scene_row`, in time order.
    pub fn scene_keyframes(&self, scene_row: usize) -> Vec<&str> {
        self.scene_samples[scene_row]
            .iter()
            .map(|&i| self.db.tables.sample[i].token.as_str())
            .collect()
    }

    /// Every keyframe token, scene by scene in table order.
    pub fn keyframes(&self) -> Vec<&str> {
        (0..self.scene_samples.len())
            .flat_map(|s| self.scene_keyframes(s))
            .collect()
    }

    /// Keyframe tokens of the scenes of split `split` that are present in this dataset; an
    /// unknown split name is an error, scenes of the split missing here are skipped.
    pub fn split_keyframes(&self, split: &str) -> Result<Vec<&str>, DatasetError> {
        let names = self
            .splits
            .get(split)
            .ok_or_else(|| DatasetError::Unknown {
                kind: "split",
                name: split.into(),
            })?;
        let wanted: std::collections::HashSet<&str> = names.iter().map(String::as_str).collect();
        Ok((0..self.scene_samples.len())
            .filter(|&s| wanted.contains(self.db.tables.scene[s].name.as_str()))
            .flat_map(|s| self.scene_keyframes(s))
            .collect())
    }

    /// The chassis ego-motion series of the whole dataset.
    pub fn ego_motion(&self) -> &EgoMotionSeries {
        &self.chassis
    }

    /// Sensor channels by modality (`radar`, `lidar`, `camera`), sorted.
    pub fn channels(&self, modality: &str) -> Vec<&str> {
        let mut v: Vec<&str> = self
            .db
            .tables
            .sensor
            .iter()
            .filter(|s| s.modality == modality)
            .map(|s| s.channel.as_str())
            .collect();
        v.sort();
        v
    }

    /// The devkit's `box_velocity`: centered difference of the neighbouring annotations in the
    /// global frame (one-sided at the ends), NaN when only one annotation exists or the time gap
    /// exceeds `max_time_diff` seconds (twice that for a centered difference).
    pub fn box_velocity(&self, ann: &SampleAnnotation, max_time_diff: f64) -> [f64; 3] {
        let has_prev = !ann.prev.is_empty();
        let has_next = !ann.next.is_empty();
        if !has_prev && !has_next {
            return [f64::NAN; 3];
        }
        let first = if has_prev {
            self.db.sample_annotation(&ann.prev).expect("checked")
        } else {
            ann
        };
        let last = if has_next {
            self.db.sample_annotation(&ann.next).expect("checked")
        } else {
            ann
        };
        let t_first = 1e-6
            * self
                .db
                .sample(&first.sample_token)
                .expect("checked")
                .timestamp as f64;
        let t_last = 1e-6
            * self
                .db
                .sample(&last.sample_token)
                .expect("checked")
                .timestamp as f64;
        let dt = t_last - t_first;
        let limit = if has_prev && has_next {
            2.0 * max_time_diff
        } else {
            max_time_diff
        };
        if dt > limit {
            return [f64::NAN; 3];
        }
        [0, 1, 2].map(|k| (last.translation[k] - first.translation[k]) / dt)
    }

    pub(crate) fn sample_row(&self, token: &str) -> Result<usize, DatasetError> {
        self.db
            .index
            .sample
            .get(token)
            .copied()
            .ok_or_else(|| DatasetError::Unknown {
                kind: "sample token",
                name: token.into(),
            })
    }
}
