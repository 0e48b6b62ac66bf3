//! Writing the synthetic world in the OmniHD-Scenes layout (docs/omnihd.md, FORMATS.md
//! section 3), exactly as [`crate::omnihd`] reads it. The simulation is the same as for
//! TruckScenes ([`super::scene`]); only the rig ([`super::Preset::for_format`]) and what is
//! written differ:
//!
//! - **Radar** `<clip>/radars/<radar>/<t_us>.bin`: float32 x 8 per detection, sensor frame:
//!   `x y z` (the measured position), `v_r` (the simulated Doppler `u . (v_obj - v_sensor)` plus
//!   noise), `power`, `motion_state`, `SNR`, `valid_flag` (rules in [`super::omnihd_readings::encode_radar`]).
//! - **LiDAR** `<clip>/lidar/lidar_top_compensation/<t_us>.bin`: float32 x 6 per point in the
//!   **ego** frame: `x y z intensity 0 0` (the devkit never reads the last two).
//! - **Tables** `v1.0-*/{sample, sample_data, annotations, ego_pose, imu_data,
//!   sensor_calibration, scene_split, meta}.json` ([`scene_tables`], [`write_tables`]).
//!
//! A clip's token (and folder) is its first timestamp; a sample's and a sync record's token is
//! its LiDAR time, an ego pose's (and IMU record's) the time of its reading, all in
//! microseconds, as in the devkit (`int(token)` is a time there).

use super::calibration::{Calibration, calibrations};
use super::clock::scene_t0;
use super::omnihd_readings::{clip_token, sync_slot, sync_times};
use super::preset::Preset;
use super::scene::SceneOutput;
use super::{CATEGORIES, SynthError, World};
use crate::error::DatasetError;
use crate::geometry::{Pose, pose_from, quat_wxyz};
use crate::omnihd::tables::*;
use crate::truckscenes::writer::make_token;
use nalgebra::{Point3, Vector3};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Standard gravity, m/s^2 (the IMU's specific force at rest).
pub const GRAVITY: f64 = 9.80665;

/// The raw OmniHD category an annotated agent is written with. The devkit maps car, suv, van,
/// tricyclist, handcart to `car`; truck, light_truck, bus, engineering_vehicle, trailer to
/// `large_vehicle`; `rider` and `pedestrian` to themselves; anything else is not evaluated.
/// A `vehicle.car` at least 1.9 m tall (the simulator's vans) is a `van`; a bicycle or
/// motorcycle (always ridden in the simulator) is a `rider`, box and rider as one.
pub fn omnihd_category(truckscenes: &str, wlh: [f64; 3]) -> &'static str {
    match truckscenes {
        "vehicle.car" if wlh[2] >= 1.9 => "van",
        "vehicle.car" => "car",
        "vehicle.truck" => "truck",
        "vehicle.other" => "light_truck",
        "vehicle.trailer" | "vehicle.ego_trailer" => "trailer",
        "vehicle.construction" => "engineering_vehicle",
        "vehicle.bicycle" | "vehicle.motorcycle" => "rider",
        c if c.starts_with("vehicle.bus") => "bus",
        c if c.starts_with("human.pedestrian") => "pedestrian",
        "animal" => "animal",
        "movable_object.trafficcone" => "traffic_cone",
        "movable_object.barrier" => "barrier",
        "static_object.traffic_sign" => "traffic_sign",
        _ => "other",
    }
}

/// A 4x4 rigid transform, row-major, flat.
fn matrix(t: [f64; 3], q_wxyz: [f64; 4]) -> Matrix4 {
    let r = quat_wxyz(q_wxyz).to_rotation_matrix();
    let m = r.matrix();
    Matrix4::Flat(vec![
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        t[0],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        t[1],
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
        t[2],
        0.0,
        0.0,
        0.0,
        1.0,
    ])
}

fn invalid(table: &'static str, token: &str, reason: String) -> SynthError {
    SynthError::Dataset(DatasetError::Invalid {
        table,
        token: token.into(),
        reason,
    })
}

/// The IMU record at scene time `t`: `velocity_ego` and `gyro_xyz` the ego's velocity and
/// angular rate in its own frame (rad/s about x, y, z), `acc_xyz` the specific force in the ego
/// frame (the vehicle-frame longitudinal and lateral acceleration plus gravity's reaction).
pub fn imu_at(world: &World, t: f64) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let s = world.ego.state(t);
    let rinv = s.pose.rotation.inverse();
    let v = rinv * Vector3::from(s.velocity);
    let w = rinv * (Vector3::from(s.up) * s.yaw_rate);
    let g = rinv * Vector3::new(0.0, 0.0, GRAVITY);
    (
        [v.x, v.y, v.z],
        [w.x, w.y, w.z],
        [s.accel[0] + g.x, s.accel[1] + g.y, g.z],
    )
}

/// The OmniHD tables of one simulated scene, from its TruckScenes-shaped rows (the same
/// readings, poses and boxes) and its world (IMU).
///
/// - **sample_data**: one sync record per LiDAR cycle that holds a reading (the LiDAR's when
///   written, each radar's reading nearest in time), linked by `prev`/`next`; a keyframe's
///   token is its sample's.
/// - **ego_pose** / **imu_data**: one per reading time (readings at the same time share it).
/// - **annotations**: each box in the ego frame of its keyframe LiDAR reading: centre
///   `inverse(global_from_ego) * translation`, yaw the heading of the box's x axis in that
///   frame, `size {x: l, y: w, z: h}` (the devkit's wlh = (y, x, z)); `visibility` 1 when at
///   least 40 % of the box is seen by the LiDAR (TruckScenes level v40-60 and up), else 0;
///   `id` the track (1, 2, ... per clip); the point counts as for TruckScenes (valid radar
///   points only).
/// - **sensor_calibration**: `calib[<radar>].radar2ego` of each radar.
/// - **meta**: `weather sunny, lighting day, area <area>`.
pub fn scene_tables(
    p: &Preset,
    scene: usize,
    world: &World,
    out: &SceneOutput,
) -> Result<OmniHdTables, SynthError> {
    let t = &out.tables;
    let clip = clip_token(scene);
    let t0 = scene_t0(scene);
    let cal = calibrations(p);
    let by_calib: HashMap<String, &Calibration> = cal
        .iter()
        .map(|c| (make_token(&["calib", &c.channel]), c))
        .collect();
    let poses: HashMap<&str, &crate::truckscenes::EgoPose> =
        t.ego_pose.iter().map(|e| (e.token.as_str(), e)).collect();
    let slots = sync_times(p);
    let mut records: Vec<Option<SyncRecord>> = vec![None; slots.len()];
    let mut ego_pose: BTreeMap<i64, EgoPose> = BTreeMap::new();
    // Keyframe LiDAR pose of each TruckScenes sample token.
    let mut key_pose: HashMap<&str, Pose> = HashMap::new();
    for sd in &t.sample_data {
        let c = by_calib[&sd.calibrated_sensor_token];
        let e = poses[sd.ego_pose_token.as_str()];
        let off = sd.timestamp - t0;
        let k = sync_slot(p, off).ok_or_else(|| {
            invalid(
                "sample_data",
                &sd.token,
                format!("reading at {off} us has no sync record"),
            )
        })?;
        let rec = records[k].get_or_insert_with(|| SyncRecord {
            token: (t0 + slots[k]).to_string(),
            prev: String::new(),
            next: String::new(),
            lidar: BTreeMap::new(),
            radars: BTreeMap::new(),
            cameras: BTreeMap::new(),
            ego_pose: BTreeMap::new(),
            timestamp: None,
        });
        let map = if c.modality == "radar" {
            &mut rec.radars
        } else {
            &mut rec.lidar
        };
        if map.insert(c.channel.clone(), sd.filename.clone()).is_some() {
            return Err(invalid(
                "sample_data",
                &rec.token,
                format!("two readings of {} in one sync record", c.channel),
            ));
        }
        rec.ego_pose
            .insert(c.channel.clone(), sd.timestamp.to_string());
        ego_pose.entry(sd.timestamp).or_insert_with(|| EgoPose {
            token: sd.timestamp.to_string(),
            scene_token: clip.clone(),
            pose: matrix(e.translation, e.rotation),
            timestamp: None,
        });
        if c.modality == "lidar" && sd.is_key_frame {
            key_pose.insert(
                sd.sample_token.as_str(),
                pose_from(e.translation, e.rotation),
            );
        }
    }
    let mut sample_data: Vec<SyncRecord> = records.into_iter().flatten().collect();
    for i in 0..sample_data.len() {
        if i > 0 {
            sample_data[i].prev = sample_data[i - 1].token.clone();
        }
        if i + 1 < sample_data.len() {
            sample_data[i].next = sample_data[i + 1].token.clone();
        }
    }
    let imu_data: Vec<ImuData> = ego_pose
        .keys()
        .map(|&ts| {
            let (v, w, a) = imu_at(world, (ts - t0) as f64 * 1e-6);
            ImuData {
                token: ts.to_string(),
                scene_token: clip.clone(),
                acc_xyz: a,
                gyro_xyz: w,
                velocity_ego: v,
                timestamp: None,
            }
        })
        .collect();

    // Samples: token = the keyframe's LiDAR time.
    let token_of: HashMap<&str, String> = t
        .sample
        .iter()
        .map(|s| (s.token.as_str(), s.timestamp.to_string()))
        .collect();
    let map_tok = |s: &str| -> String {
        if s.is_empty() {
            String::new()
        } else {
            token_of[s].clone()
        }
    };
    let sample: Vec<Sample> = t
        .sample
        .iter()
        .enumerate()
        .map(|(k, s)| Sample {
            token: token_of[s.token.as_str()].clone(),
            timestamp: Some(s.timestamp),
            scene_token: clip.clone(),
            prev: map_tok(&s.prev),
            next: map_tok(&s.next),
            frame_idx: Some(k as i64),
        })
        .collect();

    // Annotations, in the keyframe ego frame.
    let category_of: HashMap<String, &str> = CATEGORIES
        .iter()
        .map(|c| (make_token(&["category", c]), *c))
        .collect();
    let instance: HashMap<&str, (i64, &str)> = t
        .instance
        .iter()
        .enumerate()
        .map(|(i, r)| {
            (
                r.token.as_str(),
                (i as i64 + 1, category_of[&r.category_token]),
            )
        })
        .collect();
    let mut boxes: HashMap<&str, Vec<BoxRecord>> = HashMap::new();
    for a in &t.sample_annotation {
        let g = key_pose.get(a.sample_token.as_str()).ok_or_else(|| {
            invalid(
                "annotations",
                &a.sample_token,
                "its sample has no keyframe LiDAR reading".into(),
            )
        })?;
        let (id, category) = instance[a.instance_token.as_str()];
        let c = g.inverse_transform_point(&Point3::from(a.translation));
        let x_axis = g.rotation.inverse() * (quat_wxyz(a.rotation) * Vector3::x());
        boxes
            .entry(a.sample_token.as_str())
            .or_default()
            .push(BoxRecord {
                center: Xyz {
                    x: c.x,
                    y: c.y,
                    z: c.z,
                },
                size: Xyz {
                    x: a.size[1],
                    y: a.size[0],
                    z: a.size[2],
                },
                rotation: Rotation {
                    z: x_axis.y.atan2(x_axis.x),
                },
                visibility: Flag::Int(i64::from(a.visibility_token != "1")),
                category: omnihd_category(category, a.size).into(),
                id: IdValue::Int(id),
                num_lidar_pts: a.num_lidar_pts,
                num_radar_pts: a.num_radar_pts,
            });
    }
    let annotations: Vec<SampleAnnotations> = t
        .sample
        .iter()
        .map(|s| SampleAnnotations {
            token: token_of[s.token.as_str()].clone(),
            annotations: boxes.remove(s.token.as_str()).unwrap_or_default(),
        })
        .collect();

    let calib = cal
        .iter()
        .filter(|c| c.modality == "radar")
        .map(|c| {
            (
                c.channel.clone(),
                SensorCalib {
                    radar2ego: Some(matrix(c.translation, c.rotation)),
                },
            )
        })
        .collect();
    let meta = Meta {
        token: clip.clone(),
        meta: [
            ("weather", "sunny"),
            ("lighting", "day"),
            ("area", world.area.tag().trim_start_matches("area.")),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), serde_json::Value::from(v)))
        .collect(),
    };
    Ok(OmniHdTables {
        sample,
        sample_data,
        annotations,
        ego_pose: ego_pose.into_values().collect(),
        imu_data,
        sensor_calibration: vec![SensorCalibration {
            token: clip.clone(),
            calib,
        }],
        meta: vec![meta],
        scene_split: BTreeMap::new(),
    })
}

/// Appends one scene's tables to the dataset's.
pub fn extend(all: &mut OmniHdTables, s: OmniHdTables) {
    all.sample.extend(s.sample);
    all.sample_data.extend(s.sample_data);
    all.annotations.extend(s.annotations);
    all.ego_pose.extend(s.ego_pose);
    all.imu_data.extend(s.imu_data);
    all.sensor_calibration.extend(s.sensor_calibration);
    all.meta.extend(s.meta);
}

/// Writes the eight tables under `root/version` (each atomically).
pub fn write_tables(root: &Path, version: &str, t: &OmniHdTables) -> Result<(), DatasetError> {
    if crate::truckscenes::db::parse_version_dir(version).is_none() {
        return Err(DatasetError::Unknown {
            kind: "version directory name (expected v<major>.<minor>-(mini|trainval|test))",
            name: version.into(),
        });
    }
    let dir = root.join(version);
    fn put<T: serde::Serialize + ?Sized>(
        dir: &Path,
        name: &str,
        rows: &T,
    ) -> Result<(), DatasetError> {
        let path = dir.join(format!("{name}.json"));
        let bytes = serde_json::to_vec_pretty(rows).map_err(|e| DatasetError::json(&path, &e))?;
        crate::atomic::write_atomic(&path, &bytes)
            .map_err(|source| DatasetError::Io { path, source })
    }
    put(&dir, "sample", &t.sample)?;
    put(&dir, "sample_data", &t.sample_data)?;
    put(&dir, "annotations", &t.annotations)?;
    put(&dir, "ego_pose", &t.ego_pose)?;
    put(&dir, "imu_data", &t.imu_data)?;
    put(&dir, "sensor_calibration", &t.sensor_calibration)?;
    put(&dir, "meta", &t.meta)?;
    put(&dir, "scene_split", &t.scene_split)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categories_map_to_the_four_omnihd_classes() {
        use crate::omnihd::category_to_class;
        let car = [1.85, 4.6, 1.55];
        let cases = [
            ("vehicle.car", car, Some("car")),
            ("vehicle.car", [2.0, 5.6, 2.3], Some("car")),
            ("vehicle.truck", [2.5, 9.0, 3.5], Some("large_vehicle")),
            ("vehicle.bus.rigid", [2.5, 12.0, 3.2], Some("large_vehicle")),
            ("vehicle.trailer", [2.5, 13.6, 4.0], Some("large_vehicle")),
            ("vehicle.construction", car, Some("large_vehicle")),
            ("vehicle.other", car, Some("large_vehicle")),
            ("vehicle.bicycle", car, Some("rider")),
            ("vehicle.motorcycle", car, Some("rider")),
            ("human.pedestrian.adult", car, Some("pedestrian")),
            (
                "human.pedestrian.construction_worker",
                car,
                Some("pedestrian"),
            ),
            ("movable_object.trafficcone", car, None),
            ("static_object.traffic_sign", car, None),
            ("animal", car, None),
        ];
        for (ts, wlh, class) in cases {
            assert_eq!(category_to_class(omnihd_category(ts, wlh)), class, "{ts}");
        }
    }

    #[test]
    fn matrix_is_row_major_with_translation_in_the_last_column() {
        let q =
            crate::geometry::quat_to_wxyz(&crate::geometry::yaw_quat(std::f64::consts::FRAC_PI_2));
        let Matrix4::Flat(m) = matrix([1.0, 2.0, 3.0], q) else {
            panic!("flat")
        };
        let want = [
            0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0,
        ];
        for (a, b) in m.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{m:?}");
        }
    }
}
