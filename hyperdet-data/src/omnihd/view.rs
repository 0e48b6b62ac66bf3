//! The TruckScenes-shaped view of an OmniHD database: the same tables the TruckScenes reader
//! fills, so that [`crate::Dataset`] builds the same [`crate::Frame`] from either format.
//!
//! How each OmniHD table becomes TruckScenes rows (tokens are ours, built from OmniHD keys):
//! - **scene**: one per clip (`sample.scene_token`, in order of first appearance), named by its
//!   token; `description` from `meta` (`weather.<w>;lighting.<l>`).
//! - **sample**: one per sample (timestamp from its `timestamp` field).
//! - **sample_data**: one per sync record of a clip's chain (the `prev`/`next` links through
//!   its keyframes) and per channel in it, token `<sync>_<channel>`; `filename` is the OmniHD
//!   path, `fileformat` `bin`; a sweep's `sample_token` is the last keyframe before it (the
//!   clip's first before any); `prev`/`next` link the channel's readings along the chain.
//!   Timestamps: LiDAR the sync record's (`timestamp`, else its token, as the devkit), radar
//!   its file stem (as the devkit). Ego pose: `ego_pose[<channel>]` of the sync record.
//! - **calibrated_sensor**: per clip and channel, token `<scene>_<channel>`: a radar's
//!   `radar2ego`; identity for the LiDAR (its points are already in the ego frame).
//! - **ego_pose**: every pose, token `<scene>_<token>`, from the 4x4 matrix.
//! - **ego_motion_chassis**: one record per IMU record: `velocity_ego` -> v, `acc_xyz` -> a,
//!   `gyro_xyz` (x, y, z) -> roll, pitch, yaw rates, attitude from the pose with the same key.
//! - **sample_annotation / instance / category / visibility**: each box, token
//!   `<sample>_<index>`; its global translation and rotation from the keyframe LiDAR ego pose
//!   (as the devkit's `transform_anno_center_to_global`), size wlh = (y, x, z); instance per
//!   clip, track id and category; `prev`/`next` the same track id in the neighbouring samples
//!   (the devkit's `box_velocity` matching); visibility level the flag's value (`"1"`).
//!
//! The ego-frame boxes themselves are kept as read ([`OmniHdView::box_ego`]): a box that goes
//! to the global frame and back under a tilted pose would not keep its yaw exactly.

use super::db::{OmniHdDb, pose_key, record_time, rigid_from_matrix};
use super::{LIDAR_CHANNEL, tables::SyncRecord};
use crate::error::DatasetError;
use crate::geometry::{Box3, pose_from, quat_to_wxyz, yaw_quat};
use crate::truckscenes::tables as ts;
use nalgebra::Point3;
use std::collections::{BTreeSet, HashMap};

/// The TruckScenes tables of an OmniHD database and its boxes in the ego frame.
#[derive(Debug, Clone)]
pub struct OmniHdView {
    pub tables: ts::Tables,
    /// Per `sample_annotation` row: the box in the keyframe ego frame as annotated (zero
    /// velocity; the frame fills it from the neighbouring annotations).
    pub box_ego: Vec<Box3>,
}

fn invalid(table: &'static str, token: &str, reason: String) -> DatasetError {
    DatasetError::Invalid {
        table,
        token: token.into(),
        reason,
    }
}

/// The token of a box annotation.
pub fn annotation_token(sample: &str, index: usize) -> String {
    format!("{sample}_{index}")
}

/// The channels met so far (with their modality) and the calibrations written, across clips.
#[derive(Default)]
struct SensorsSeen {
    sensors: BTreeSet<(String, &'static str)>,
    calibrated: BTreeSet<String>,
}

impl OmniHdDb {
    /// Builds the TruckScenes view (module doc): samples, then per clip its scene row and its
    /// chain's sample_data, the sensors, ego poses and motion, then the annotations.
    pub fn truckscenes_view(&self) -> Result<OmniHdView, DatasetError> {
        let mut out = ts::Tables::default();
        let (scenes, scene_samples) = self.sample_rows(&mut out)?;
        let mut seen = SensorsSeen::default();
        for &scene in &scenes {
            self.clip_rows(scene, &scene_samples[scene], &mut seen, &mut out)?;
        }
        out.sensor = seen
            .sensors
            .into_iter()
            .map(|(channel, modality)| ts::Sensor {
                token: channel.clone(),
                channel,
                modality: modality.into(),
            })
            .collect();
        self.ego_rows(&mut out)?;
        let box_ego = self.annotation_rows(&mut out)?;
        Ok(OmniHdView {
            tables: out,
            box_ego,
        })
    }

    /// The sample rows; the clips in order of first appearance and each clip's sample rows.
    #[allow(clippy::type_complexity)]
    fn sample_rows(
        &self,
        out: &mut ts::Tables,
    ) -> Result<(Vec<&str>, HashMap<&str, Vec<usize>>), DatasetError> {
        let t = &self.tables;
        let mut scenes: Vec<&str> = Vec::new();
        let mut scene_samples: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, s) in t.sample.iter().enumerate() {
            let e = scene_samples.entry(s.scene_token.as_str()).or_default();
            if e.is_empty() {
                scenes.push(&s.scene_token);
            }
            e.push(i);
        }
        for s in &t.sample {
            for (field, v) in [("prev", &s.prev), ("next", &s.next)] {
                if !v.is_empty() {
                    let o = &t.sample[self.index.sample[v]];
                    if o.scene_token != s.scene_token {
                        return Err(invalid(
                            "sample",
                            &s.token,
                            format!("{field} {v:?} belongs to another clip ({})", o.scene_token),
                        ));
                    }
                }
            }
            out.sample.push(ts::Sample {
                token: s.token.clone(),
                timestamp: record_time("sample", &s.token, s.timestamp)?,
                scene_token: s.scene_token.clone(),
                prev: s.prev.clone(),
                next: s.next.clone(),
            });
        }
        Ok((scenes, scene_samples))
    }

    /// One clip: its scene row, then a sample_data row per reading of its sync chain.
    fn clip_rows(
        &self,
        scene: &str,
        rows: &[usize],
        seen: &mut SensorsSeen,
        out: &mut ts::Tables,
    ) -> Result<(), DatasetError> {
        let (first, last) = self.clip_ends(scene, rows)?;
        out.scene.push(ts::Scene {
            token: scene.into(),
            name: scene.into(),
            description: self.description(scene),
            log_token: String::new(),
            nbr_samples: rows.len(),
            first_sample_token: first.clone(),
            last_sample_token: last,
            weather_annotation_token: None,
        });
        let chain = self.sync_chain(&first)?;
        let t = &self.tables;
        let on_chain: BTreeSet<&str> = chain.iter().map(|r| r.token.as_str()).collect();
        if let Some(&i) = rows
            .iter()
            .find(|&&i| !on_chain.contains(t.sample[i].token.as_str()))
        {
            return Err(invalid(
                "sample",
                &t.sample[i].token,
                format!("is not on the sample_data chain of its clip {scene}"),
            ));
        }
        let mut key_sample = first;
        let mut last_of: HashMap<String, usize> = HashMap::new();
        for r in chain {
            let is_key = self.index.sample.contains_key(&r.token);
            if is_key {
                key_sample = r.token.clone();
            }
            let readings = r
                .lidar
                .iter()
                .map(|(c, p)| (c, p, "lidar"))
                .chain(r.radars.iter().map(|(c, p)| (c, p, "radar")));
            for (channel, path, modality) in readings {
                let pose_tok = r.ego_pose.get(channel).ok_or_else(|| {
                    invalid(
                        "sample_data",
                        &r.token,
                        format!("ego_pose has no entry for channel {channel}"),
                    )
                })?;
                let key = pose_key(scene, pose_tok);
                if !self.index.ego_pose.contains_key(&key) {
                    return Err(DatasetError::DanglingToken {
                        table: "sample_data",
                        token: r.token.clone(),
                        field: "ego_pose",
                        target: "ego_pose",
                        missing: key,
                    });
                }
                let timestamp = reading_time(r, path, modality)?;
                let cs = format!("{scene}_{channel}");
                if seen.calibrated.insert(cs.clone()) {
                    out.calibrated_sensor
                        .push(self.calibrated_sensor(scene, channel, modality, &cs)?);
                }
                seen.sensors.insert((channel.clone(), modality));
                let token = format!("{}_{channel}", r.token);
                let row = out.sample_data.len();
                let prev = match last_of.insert(channel.clone(), row) {
                    Some(p) => {
                        out.sample_data[p].next = token.clone();
                        out.sample_data[p].token.clone()
                    }
                    None => String::new(),
                };
                out.sample_data.push(ts::SampleData {
                    token,
                    sample_token: key_sample.clone(),
                    ego_pose_token: key,
                    calibrated_sensor_token: cs,
                    filename: path.clone(),
                    fileformat: "bin".into(),
                    width: 0,
                    height: 0,
                    timestamp,
                    is_key_frame: is_key,
                    prev,
                    next: String::new(),
                });
            }
        }
        Ok(())
    }

    /// A clip's first and last sample tokens: its one sample without `prev`, followed by its
    /// `next` links (a cycle is an error).
    fn clip_ends(&self, scene: &str, rows: &[usize]) -> Result<(String, String), DatasetError> {
        let t = &self.tables;
        let heads: Vec<usize> = rows
            .iter()
            .copied()
            .filter(|&i| t.sample[i].prev.is_empty())
            .collect();
        let [head] = heads.as_slice() else {
            return Err(invalid(
                "sample",
                &t.sample[rows[0]].token,
                format!(
                    "clip {scene} has {} samples without prev (one expected)",
                    heads.len()
                ),
            ));
        };
        let first = t.sample[*head].token.clone();
        let mut last = first.clone();
        let mut steps = 0;
        while let Some(n) = Some(&t.sample[self.index.sample[&last]].next).filter(|n| !n.is_empty())
        {
            steps += 1;
            if steps > rows.len() {
                return Err(invalid("sample", &last, "next links form a cycle".into()));
            }
            last = n.clone();
        }
        Ok((first, last))
    }

    /// The sync chain through the record `tok`, from its head to its tail (a cycle either way
    /// is an error).
    fn sync_chain(&self, tok: &str) -> Result<Vec<&SyncRecord>, DatasetError> {
        let t = &self.tables;
        let mut tok = tok.to_string();
        let mut guard = 0;
        loop {
            let r = self.sync(&tok).expect("checked reference");
            if r.prev.is_empty() {
                break;
            }
            guard += 1;
            if guard > t.sample_data.len() {
                return Err(invalid(
                    "sample_data",
                    &tok,
                    "prev links form a cycle".into(),
                ));
            }
            tok = r.prev.clone();
        }
        let mut chain: Vec<&SyncRecord> = Vec::new();
        loop {
            let r = self.sync(&tok).expect("checked reference");
            chain.push(r);
            if chain.len() > t.sample_data.len() {
                return Err(invalid(
                    "sample_data",
                    &tok,
                    "next links form a cycle".into(),
                ));
            }
            if r.next.is_empty() {
                break;
            }
            tok = r.next.clone();
        }
        Ok(chain)
    }

    /// The calibrated_sensor row `cs` of a clip's channel: a radar's `radar2ego`, identity for
    /// the LiDAR.
    fn calibrated_sensor(
        &self,
        scene: &str,
        channel: &str,
        modality: &str,
        cs: &str,
    ) -> Result<ts::CalibratedSensor, DatasetError> {
        let t = &self.tables;
        let (translation, rotation) = if modality == "lidar" {
            ([0.0; 3], [1.0, 0.0, 0.0, 0.0])
        } else {
            let cal = &t.sensor_calibration[self.index.sensor_calibration[scene]];
            let m = cal
                .calib
                .get(channel)
                .and_then(|c| c.radar2ego.as_ref())
                .ok_or_else(|| {
                    invalid(
                        "sensor_calibration",
                        scene,
                        format!("has no calib.{channel}.radar2ego"),
                    )
                })?;
            rigid_from_matrix(m).expect("checked on open")
        };
        Ok(ts::CalibratedSensor {
            token: cs.to_string(),
            sensor_token: channel.to_string(),
            translation,
            rotation,
            camera_intrinsic: Vec::new(),
        })
    }

    /// The ego_pose rows (every pose) and the ego_motion_chassis rows (one per IMU record,
    /// attitude from the pose with the same key).
    fn ego_rows(&self, out: &mut ts::Tables) -> Result<(), DatasetError> {
        let t = &self.tables;
        let mut attitude: HashMap<String, [f64; 3]> = HashMap::new();
        for p in &t.ego_pose {
            let key = pose_key(&p.scene_token, &p.token);
            let (translation, rotation) = rigid_from_matrix(&p.pose).expect("checked on open");
            let q = crate::geometry::quat_wxyz(rotation);
            let (roll, pitch, yaw) = q.euler_angles();
            attitude.insert(key.clone(), [yaw, pitch, roll]);
            // Not read by the frames (sweeps carry their own times).
            let timestamp = p.timestamp.or_else(|| p.token.parse().ok()).unwrap_or(0);
            out.ego_pose.push(ts::EgoPose {
                token: key,
                translation,
                rotation,
                timestamp,
            });
        }
        for m in &t.imu_data {
            let key = pose_key(&m.scene_token, &m.token);
            let timestamp = record_time("imu_data", &m.token, m.timestamp)?;
            let [yaw, pitch, roll] = attitude.get(&key).copied().unwrap_or_default();
            out.ego_motion_chassis.push(ts::EgoMotion {
                token: key,
                timestamp,
                vx: m.velocity_ego[0],
                vy: m.velocity_ego[1],
                vz: m.velocity_ego[2],
                ax: m.acc_xyz[0],
                ay: m.acc_xyz[1],
                az: m.acc_xyz[2],
                yaw,
                pitch,
                roll,
                yaw_rate: m.gyro_xyz[2],
                pitch_rate: m.gyro_xyz[1],
                roll_rate: m.gyro_xyz[0],
            });
        }
        Ok(())
    }

    /// Per sample: each track id's annotation token (an id twice in a sample is an error).
    fn track_ids(&self) -> Result<HashMap<&str, HashMap<String, String>>, DatasetError> {
        let mut by_id = HashMap::new();
        for s in &self.tables.sample {
            let mut ids = HashMap::new();
            for (i, b) in self.boxes(&s.token).iter().enumerate() {
                if ids
                    .insert(b.id.as_string(), annotation_token(&s.token, i))
                    .is_some()
                {
                    return Err(invalid(
                        "annotations",
                        &s.token,
                        format!("track id {} appears twice", b.id.as_string()),
                    ));
                }
            }
            by_id.insert(s.token.as_str(), ids);
        }
        Ok(by_id)
    }

    /// The keyframe LiDAR ego pose of sample `s` (the annotations' frame).
    fn annotation_pose(
        &self,
        s: &super::tables::Sample,
    ) -> Result<crate::geometry::Pose, DatasetError> {
        let sync = self.sync(&s.token).expect("checked reference");
        let pose_tok = sync.ego_pose.get(LIDAR_CHANNEL).ok_or_else(|| {
            invalid(
                "sample_data",
                &s.token,
                format!("ego_pose has no entry for {LIDAR_CHANNEL} (annotations need it)"),
            )
        })?;
        let key = pose_key(&s.scene_token, pose_tok);
        let Some(&pi) = self.index.ego_pose.get(&key) else {
            return Err(DatasetError::DanglingToken {
                table: "sample_data",
                token: s.token.clone(),
                field: "ego_pose",
                target: "ego_pose",
                missing: key,
            });
        };
        let (tr, rot) = rigid_from_matrix(&self.tables.ego_pose[pi].pose).expect("checked on open");
        Ok(pose_from(tr, rot))
    }

    /// The sample_annotation, instance, category and visibility rows, in sample table order;
    /// the boxes in the ego frame, one per sample_annotation row.
    fn annotation_rows(&self, out: &mut ts::Tables) -> Result<Vec<Box3>, DatasetError> {
        let t = &self.tables;
        let mut box_ego = Vec::new();
        let mut categories: BTreeSet<&str> = BTreeSet::new();
        let mut visibilities: BTreeSet<String> = BTreeSet::new();
        let mut instances: HashMap<String, usize> = HashMap::new();
        let by_id = self.track_ids()?;
        for s in &t.sample {
            let boxes = self.boxes(&s.token);
            if boxes.is_empty() {
                continue;
            }
            let global_from_ego = self.annotation_pose(s)?;
            let link = |tok: &str, id: &str| -> String {
                by_id
                    .get(tok)
                    .and_then(|m| m.get(id))
                    .cloned()
                    .unwrap_or_default()
            };
            for (i, b) in boxes.iter().enumerate() {
                let id = b.id.as_string();
                let token = annotation_token(&s.token, i);
                let inst = format!("{}_{id}_{}", s.scene_token, b.category);
                categories.insert(&b.category);
                visibilities.insert(b.visibility.text());
                let centre = [b.center.x, b.center.y, b.center.z];
                let g = global_from_ego.transform_point(&Point3::from(centre));
                let q = global_from_ego.rotation * yaw_quat(b.rotation.z);
                match instances.get(&inst) {
                    Some(&k) => {
                        let r = &mut out.instance[k];
                        r.nbr_annotations += 1;
                        r.last_annotation_token = token.clone();
                    }
                    None => {
                        instances.insert(inst.clone(), out.instance.len());
                        out.instance.push(ts::Instance {
                            token: inst.clone(),
                            category_token: category_token(&b.category),
                            nbr_annotations: 1,
                            first_annotation_token: token.clone(),
                            last_annotation_token: token.clone(),
                        });
                    }
                }
                let size = [b.size.y, b.size.x, b.size.z];
                out.sample_annotation.push(ts::SampleAnnotation {
                    token,
                    sample_token: s.token.clone(),
                    instance_token: inst,
                    attribute_tokens: Vec::new(),
                    visibility_token: visibility_token(&b.visibility.text()),
                    translation: [g.x, g.y, g.z],
                    size,
                    rotation: quat_to_wxyz(&q),
                    num_lidar_pts: b.num_lidar_pts,
                    num_radar_pts: b.num_radar_pts,
                    prev: if s.prev.is_empty() {
                        String::new()
                    } else {
                        link(&s.prev, &id)
                    },
                    next: if s.next.is_empty() {
                        String::new()
                    } else {
                        link(&s.next, &id)
                    },
                });
                box_ego.push(Box3::new(centre, size, b.rotation.z));
            }
        }
        out.category = categories
            .into_iter()
            .map(|c| ts::Category {
                token: category_token(c),
                name: c.into(),
                description: String::new(),
                index: None,
            })
            .collect();
        out.visibility = visibilities
            .into_iter()
            .map(|v| ts::Visibility {
                token: visibility_token(&v),
                level: v.clone(),
                description: "OmniHD visibility flag".into(),
            })
            .collect();
        Ok(box_ego)
    }

    /// A clip's `meta` as TruckScenes-style tags, e.g. `weather.rainy;lighting.night`.
    fn description(&self, scene: &str) -> String {
        let Some(&i) = self.index.meta.get(scene) else {
            return String::new();
        };
        self.tables.meta[i]
            .meta
            .iter()
            .filter_map(|(k, v)| v.as_str().map(|v| format!("{k}.{v}")))
            .collect::<Vec<_>>()
            .join(";")
    }
}

/// A reading's time: the sync record's for the LiDAR, the file stem for a radar (as the devkit).
fn reading_time(r: &SyncRecord, path: &str, modality: &str) -> Result<i64, DatasetError> {
    if modality == "lidar" {
        return record_time("sample_data", &r.token, r.timestamp);
    }
    let stem = std::path::Path::new(path)
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("");
    stem.parse().map_err(|_| {
        invalid(
            "sample_data",
            &r.token,
            format!("radar file {path:?}: its stem is not a timestamp (microseconds)"),
        )
    })
}

fn category_token(name: &str) -> String {
    format!("omnihd_category_{name}")
}

fn visibility_token(v: &str) -> String {
    format!("omnihd_visibility_{v}")
}
