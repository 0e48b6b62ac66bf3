//! A closed-form TruckScenes-format dataset for tests and benchmarks.
//!
//! Not the synthetic world (that is a physical simulator): this is a world whose every value
//! is known in closed form, so tests can check loaders against it. The ego drives straight
//! along global +x at constant speed through a field of static landmarks; each radar sees the
//! landmarks in its field of view with the exact relative velocity of a static target; each
//! LiDAR sees the same landmarks plus a flat ground. Objects move at constant velocity.
//! Poses are UTM-sized (~10^6 m) to exercise the f64 composition.

use super::tables::*;
use super::writer::{make_token, write_tables};
use super::{LIDAR_CHANNELS, RADAR_CHANNELS};
use crate::dataset::splits::{SPLITS_FILE, Splits, write_splits};
use crate::error::DatasetError;
use crate::geometry::{Pose, pose_from, quat_to_wxyz, yaw_quat};
use crate::pcd::{DataEncoding, LidarCloud, RadarCloud, RadarPoint, write_pcd};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::path::Path;

/// What to generate.
#[derive(Debug, Clone)]
pub struct TinySpec {
    pub scenes: usize,
    pub keyframes_per_scene: usize,
    /// Landmarks in the world (radar and LiDAR returns come from these).
    pub landmarks: usize,
    /// Ground points per LiDAR per keyframe.
    pub lidar_ground_points: usize,
    /// Point files are written for the first this-many scenes only (tables for all).
    pub point_scenes: usize,
    /// Whether to write the non-keyframe LiDAR sweeps too (a real dataset has them; benches
    /// that only read keyframes skip them to save disk).
    pub lidar_sweeps: bool,
    /// Ego speed along global +x, m/s.
    pub ego_speed: f64,
    pub version: String,
    pub encoding: DataEncoding,
}

impl Default for TinySpec {
    fn default() -> Self {
        Self {
            scenes: 2,
            keyframes_per_scene: 4,
            landmarks: 60,
            lidar_ground_points: 200,
            point_scenes: usize::MAX,
            lidar_sweeps: true,
            ego_speed: 10.0,
            version: "v1.2-mini".into(),
            encoding: DataEncoding::BinaryCompressed,
        }
    }
}

/// Global origin of the world (UTM zone 32U-like).
pub const ORIGIN: [f64; 3] = [690_000.0, 5_335_000.0, 0.0];
/// First timestamp (Unix us).
pub const T0: i64 = 1_695_000_000_000_000;
/// Radar period (20 Hz) and LiDAR period (10 Hz), us.
pub const RADAR_PERIOD: i64 = 50_000;
pub const LIDAR_PERIOD: i64 = 100_000;
/// Keyframe period (2 Hz), us.
pub const KEY_PERIOD: i64 = 500_000;

/// A sensor mounting: x, y, z (metres, ego frame) and yaw (degrees).
pub type Mount = (f64, f64, f64, f64);

/// Mounting of each radar (x, y, z, yaw deg), TruckScenes-like: left/right x front/side/back.
pub const RADAR_MOUNTS: [(f64, f64, f64, f64); 6] = [
    (6.0, 1.2, 0.8, 30.0),
    (3.0, 1.3, 0.8, 90.0),
    (-8.0, 1.3, 0.8, 150.0),
    (6.0, -1.2, 0.8, -30.0),
    (3.0, -1.3, 0.8, -90.0),
    (-8.0, -1.3, 0.8, -150.0),
];
/// Mounting of each LiDAR (x, y, z, yaw deg).
pub const LIDAR_MOUNTS: [(f64, f64, f64, f64); 6] = [
    (5.5, 1.3, 2.0, 45.0),
    (5.5, -1.3, 2.0, -45.0),
    (6.0, 0.0, 3.5, 0.0),
    (4.0, 1.2, 3.5, 90.0),
    (4.0, -1.2, 3.5, -90.0),
    (-9.0, 0.0, 2.0, 180.0),
];

/// Per-radar phase offset of the 20 Hz cycle, us (the radars are not synchronised).
pub fn radar_phase(k: usize) -> i64 {
    (k as i64 * 7_000) % RADAR_PERIOD
}

/// The ego pose at time `t` of scene `s`: straight along +x from x = 100 s.
pub fn global_from_ego(spec: &TinySpec, s: usize, t: i64) -> Pose {
    let dt = (t - scene_t0(s)) as f64 * 1e-6;
    pose_from(
        [
            ORIGIN[0] + 1000.0 * s as f64 + spec.ego_speed * dt,
            ORIGIN[1],
            ORIGIN[2],
        ],
        [1.0, 0.0, 0.0, 0.0],
    )
}

/// First timestamp of scene `s`.
pub fn scene_t0(s: usize) -> i64 {
    T0 + s as i64 * 100_000_000
}

/// Landmark `i` of scene `s` in the global frame.
pub fn landmark(spec: &TinySpec, s: usize, i: usize) -> [f64; 3] {
    let span = spec.ego_speed * spec.keyframes_per_scene as f64 * 0.5 + 120.0;
    let u = (i as f64 * 0.618_033_988_75).fract();
    let side = if i.is_multiple_of(2) { 1.0 } else { -1.0 };
    [
        ORIGIN[0] + 1000.0 * s as f64 - 60.0 + u * span,
        ORIGIN[1] + side * (4.0 + (i % 7) as f64 * 3.0),
        0.5 + (i % 3) as f64 * 0.5,
    ]
}

/// Ego-frame pose of sensor mount `(x, y, z, yaw_deg)`.
pub fn mount_pose(m: (f64, f64, f64, f64)) -> Pose {
    pose_from([m.0, m.1, m.2], quat_to_wxyz(&yaw_quat(m.3.to_radians())))
}

/// Categories of the objects, cycled over object indices.
pub const OBJECT_CATEGORIES: [&str; 6] = [
    "vehicle.car",
    "vehicle.truck",
    "human.pedestrian.adult",
    "vehicle.bicycle",
    "static_object.bicycle_rack",
    "movable_object.trafficcone",
];

/// Object `j` of scene `s` at time `t`: (category, wlh, global centre, global velocity).
/// Objects come in groups of six spaced 25 m along x; the bicycle stands inside the rack.
pub fn object(s: usize, j: usize, t: i64) -> (&'static str, [f64; 3], [f64; 3], [f64; 3]) {
    // (wlh, speed along +x, offset (x, y) within the group)
    const SPEC: [([f64; 3], f64, [f64; 2]); 6] = [
        ([1.9, 4.5, 1.6], 12.0, [0.0, -3.5]),
        ([2.5, 9.0, 3.5], 8.0, [0.0, -7.0]),
        ([0.7, 0.7, 1.8], 1.2, [0.0, -10.0]),
        ([0.6, 1.8, 1.5], 0.0, [12.0, 6.0]),
        ([1.0, 4.0, 1.6], 0.0, [12.0, 6.0]),
        ([0.4, 0.4, 0.8], 0.0, [5.0, 9.0]),
    ];
    let c = j % 6;
    let (wlh, speed, off) = SPEC[c];
    let dt = (t - scene_t0(s)) as f64 * 1e-6;
    let x0 = ORIGIN[0] + 1000.0 * s as f64 + 10.0 + 25.0 * (j / 6) as f64 + off[0];
    (
        OBJECT_CATEGORIES[c],
        wlh,
        [x0 + speed * dt, ORIGIN[1] + off[1], wlh[2] / 2.0],
        [speed, 0.0, 0.0],
    )
}

/// Writes the dataset under `root` and returns its tables.
pub fn write_tiny(root: &Path, spec: &TinySpec) -> Result<Tables, DatasetError> {
    let mut t = Tables::default();
    let tok = |parts: &[&str]| make_token(parts);
    // Static tables.
    let visibility = ["v0-40", "v40-60", "v60-80", "v80-100"];
    for (i, v) in visibility.iter().enumerate() {
        t.visibility.push(Visibility {
            token: (i + 1).to_string(),
            level: v.to_string(),
            description: format!("visibility of whole object is in {v}"),
        });
    }
    for a in crate::truckscenes::categories::ATTRIBUTE_NAMES {
        t.attribute.push(Attribute {
            token: tok(&["attribute", a]),
            name: a.into(),
            description: String::new(),
        });
    }
    for (i, c) in OBJECT_CATEGORIES.iter().enumerate() {
        t.category.push(Category {
            token: tok(&["category", c]),
            name: c.to_string(),
            description: String::new(),
            index: Some(i as i64),
        });
    }
    let mut sensors: Vec<(&str, &str, Mount)> = Vec::new();
    for (k, ch) in RADAR_CHANNELS.iter().enumerate() {
        sensors.push((ch, "radar", RADAR_MOUNTS[k]));
    }
    for (k, ch) in LIDAR_CHANNELS.iter().enumerate() {
        sensors.push((ch, "lidar", LIDAR_MOUNTS[k]));
    }
    for (ch, modality, m) in &sensors {
        t.sensor.push(Sensor {
            token: tok(&["sensor", ch]),
            channel: ch.to_string(),
            modality: modality.to_string(),
        });
        let p = mount_pose(*m);
        t.calibrated_sensor.push(CalibratedSensor {
            token: tok(&["calib", ch]),
            sensor_token: tok(&["sensor", ch]),
            translation: [p.translation.x, p.translation.y, p.translation.z],
            rotation: quat_to_wxyz(&p.rotation),
            camera_intrinsic: Vec::new(),
        });
    }
    let mut point_jobs: Vec<(std::path::PathBuf, PointJob)> = Vec::new();
    let mut splits = Splits::new();
    for s in 0..spec.scenes {
        let sname = format!("scene-{}-{s}", &tok(&["scene-log", &s.to_string()]));
        let scene_token = tok(&["scene", &s.to_string()]);
        splits
            .entry(if s % 4 == 3 {
                "val".to_string()
            } else {
                "train".to_string()
            })
            .or_default()
            .push(sname.clone());
        let n_key = spec.keyframes_per_scene;
        // Keyframe times = LIDAR_LEFT keyframe times, starting one window into the scene.
        let key_t: Vec<i64> = (0..n_key)
            .map(|k| scene_t0(s) + KEY_PERIOD + k as i64 * KEY_PERIOD)
            .collect();
        let sample_tokens: Vec<String> = (0..n_key)
            .map(|k| tok(&["sample", &s.to_string(), &k.to_string()]))
            .collect();
        for k in 0..n_key {
            t.sample.push(Sample {
                token: sample_tokens[k].clone(),
                timestamp: key_t[k],
                scene_token: scene_token.clone(),
                prev: if k > 0 {
                    sample_tokens[k - 1].clone()
                } else {
                    String::new()
                },
                next: if k + 1 < n_key {
                    sample_tokens[k + 1].clone()
                } else {
                    String::new()
                },
            });
        }
        t.scene.push(Scene {
            token: scene_token.clone(),
            name: sname,
            description: "weather.clear;area.highway".into(),
            log_token: String::new(),
            nbr_samples: n_key,
            first_sample_token: sample_tokens[0].clone(),
            last_sample_token: sample_tokens[n_key - 1].clone(),
            weather_annotation_token: None,
        });
        let t_start = scene_t0(s);
        let t_end = key_t[n_key - 1] + 1;
        // Ego motion at 100 Hz.
        let mut tt = t_start;
        while tt <= t_end {
            for table in [&mut t.ego_motion_chassis, &mut t.ego_motion_cabin] {
                table.push(EgoMotion {
                    token: tok(&[
                        "motion",
                        &s.to_string(),
                        &tt.to_string(),
                        &table.len().to_string(),
                    ]),
                    timestamp: tt,
                    vx: spec.ego_speed,
                    vy: 0.0,
                    vz: 0.0,
                    ax: 0.0,
                    ay: 0.0,
                    az: 0.0,
                    yaw: 0.0,
                    pitch: 0.0,
                    roll: 0.0,
                    yaw_rate: 0.0,
                    pitch_rate: 0.0,
                    roll_rate: 0.0,
                });
            }
            tt += 10_000;
        }
        // Sensor readings.
        for (si, (ch, modality, m)) in sensors.iter().enumerate() {
            let (period, phase) = if *modality == "radar" {
                (RADAR_PERIOD, radar_phase(si))
            } else {
                (
                    LIDAR_PERIOD,
                    if *ch == "LIDAR_LEFT" {
                        0
                    } else {
                        3_000 * si as i64 % LIDAR_PERIOD
                    },
                )
            };
            let times: Vec<i64> = (0..)
                .map(|i| t_start + phase + i * period)
                .take_while(|&x| x <= t_end + period)
                .collect();
            // The reading closest to each keyframe is that keyframe's data.
            let key_idx: Vec<usize> = key_t
                .iter()
                .map(|&kt| {
                    (0..times.len())
                        .min_by_key(|&i| (times[i] - kt).abs())
                        .expect("non-empty")
                })
                .collect();
            let sd_tokens: Vec<String> = (0..times.len())
                .map(|i| tok(&["sd", ch, &s.to_string(), &i.to_string()]))
                .collect();
            for (i, &ts) in times.iter().enumerate() {
                let is_key = key_idx.contains(&i);
                // Sweeps belong to the next keyframe at or after them (nuScenes convention), the
                // last ones to the final keyframe.
                let owner = key_t.iter().position(|&kt| kt >= ts).unwrap_or(n_key - 1);
                let owner = if is_key {
                    key_idx.iter().position(|&k| k == i).expect("key")
                } else {
                    owner
                };
                let folder = if is_key { "samples" } else { "sweeps" };
                let filename = format!("{folder}/{ch}/{ch}_{ts}.pcd");
                let pose_token = tok(&["pose", &sd_tokens[i]]);
                let g = global_from_ego(spec, s, ts);
                t.ego_pose.push(EgoPose {
                    token: pose_token.clone(),
                    translation: [g.translation.x, g.translation.y, g.translation.z],
                    rotation: quat_to_wxyz(&g.rotation),
                    timestamp: ts,
                });
                t.sample_data.push(SampleData {
                    token: sd_tokens[i].clone(),
                    sample_token: sample_tokens[owner].clone(),
                    ego_pose_token: pose_token,
                    calibrated_sensor_token: tok(&["calib", ch]),
                    filename: filename.clone(),
                    fileformat: "pcd".into(),
                    width: 0,
                    height: 0,
                    timestamp: ts,
                    is_key_frame: is_key,
                    prev: if i > 0 {
                        sd_tokens[i - 1].clone()
                    } else {
                        String::new()
                    },
                    next: if i + 1 < times.len() {
                        sd_tokens[i + 1].clone()
                    } else {
                        String::new()
                    },
                });
                let wanted =
                    s < spec.point_scenes && (*modality == "radar" || is_key || spec.lidar_sweeps);
                if wanted {
                    point_jobs.push((
                        root.join(&filename),
                        PointJob {
                            scene: s,
                            t: ts,
                            radar: *modality == "radar",
                            mount: *m,
                        },
                    ));
                }
            }
        }
        // Annotations: 12 objects tracked over all keyframes.
        let n_obj = 12;
        for j in 0..n_obj {
            let inst = tok(&["instance", &s.to_string(), &j.to_string()]);
            let ann_tokens: Vec<String> = (0..n_key)
                .map(|k| tok(&["ann", &s.to_string(), &j.to_string(), &k.to_string()]))
                .collect();
            let cat_name = object(s, j, key_t[0]).0;
            t.instance.push(Instance {
                token: inst.clone(),
                category_token: tok(&["category", cat_name]),
                nbr_annotations: n_key,
                first_annotation_token: ann_tokens[0].clone(),
                last_annotation_token: ann_tokens[n_key - 1].clone(),
            });
            for k in 0..n_key {
                let (_, wlh, c, _) = object(s, j, key_t[k]);
                let attribute = match cat_name {
                    "vehicle.car" | "vehicle.truck" => vec![tok(&["attribute", "vehicle.moving"])],
                    "human.pedestrian.adult" => vec![tok(&["attribute", "pedestrian.moving"])],
                    "vehicle.bicycle" => vec![tok(&["attribute", "cycle.without_rider"])],
                    _ => vec![],
                };
                t.sample_annotation.push(SampleAnnotation {
                    token: ann_tokens[k].clone(),
                    sample_token: sample_tokens[k].clone(),
                    instance_token: inst.clone(),
                    attribute_tokens: attribute,
                    visibility_token: (1 + (j + k) % 4).to_string(),
                    translation: c,
                    size: wlh,
                    rotation: [1.0, 0.0, 0.0, 0.0],
                    num_lidar_pts: if j % 6 == 5 { 0 } else { 10 + j as i64 },
                    num_radar_pts: if j % 6 == 5 { 0 } else { 1 },
                    prev: if k > 0 {
                        ann_tokens[k - 1].clone()
                    } else {
                        String::new()
                    },
                    next: if k + 1 < n_key {
                        ann_tokens[k + 1].clone()
                    } else {
                        String::new()
                    },
                });
            }
        }
    }
    write_tables(root, &spec.version, &t)?;
    write_splits(&root.join(&spec.version).join(SPLITS_FILE), &splits)?;
    point_jobs
        .par_iter()
        .try_for_each(|(path, job)| write_points(spec, path, job))?;
    Ok(t)
}

#[derive(Debug, Clone, Copy)]
struct PointJob {
    scene: usize,
    t: i64,
    radar: bool,
    mount: (f64, f64, f64, f64),
}

/// Radar: every landmark within 100 m and +-50 deg of boresight, with the relative velocity of
/// a static target, `vrel = -R_sensor^T v_ego` (the ego does not rotate). LiDAR: landmarks
/// within 80 m plus a flat ground ring, per-point timestamps at the sweep time.
fn write_points(spec: &TinySpec, path: &Path, job: &PointJob) -> Result<(), DatasetError> {
    let global_from_sensor = global_from_ego(spec, job.scene, job.t) * mount_pose(job.mount);
    let sensor_from_global = global_from_sensor.inverse();
    let lm: Vec<[f64; 3]> = (0..spec.landmarks)
        .map(|i| landmark(spec, job.scene, i))
        .collect();
    // Landmarks relative to the sensor in f64, then f32.
    let local: Vec<[f32; 3]> = lm
        .iter()
        .map(|p| {
            let q = sensor_from_global.transform_point(&nalgebra::Point3::new(p[0], p[1], p[2]));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    if job.radar {
        let v_sensor = sensor_from_global.rotation * Vector3::new(spec.ego_speed, 0.0, 0.0);
        let points = local
            .iter()
            .filter(|p| {
                let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
                r < 100.0 && p[1].atan2(p[0]).abs() < 50f32.to_radians()
            })
            .map(|p| RadarPoint {
                xyz: *p,
                vrel: [-v_sensor.x as f32, -v_sensor.y as f32, -v_sensor.z as f32],
                rcs: 5.0,
            })
            .collect();
        write_pcd(path, &RadarCloud { points }.to_table(), spec.encoding)?;
    } else {
        let mut xyz: Vec<[f32; 3]> = local
            .into_iter()
            .filter(|p| (p[0] * p[0] + p[1] * p[1]).sqrt() < 80.0)
            .collect();
        let ground: Vec<[f32; 3]> = (0..spec.lidar_ground_points)
            .map(|i| {
                let a = i as f32 * 0.7;
                let r = 3.0 + (i % 50) as f32;
                [r * a.cos(), r * a.sin(), -(job.mount.2 as f32)]
            })
            .collect();
        xyz.extend(ground);
        let n = xyz.len();
        let cloud = LidarCloud {
            xyz,
            intensity: (0..n).map(|i| (i % 100) as f32).collect(),
            timestamp: vec![job.t as u64; n],
        };
        write_pcd(path, &cloud.to_table(), spec.encoding)?;
    }
    Ok(())
}
