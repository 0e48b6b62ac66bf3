//! The synthetic world: a small physical simulator written in exactly the TruckScenes on-disk
//! format (SYNTH.md), or in the OmniHD-Scenes layout ([`omnihd_writer`], with that dataset's
//! passenger-car rig: [`Preset::for_format`]), so that the whole pipeline runs from a fresh
//! checkout on a dataset that exists after one command, and the paper's phenomena appear for the
//! same physical reasons as in the real data.
//!
//! | phenomenon | where it comes from here |
//! |---|---|
//! | sparse single sweeps, few returns per object | scattering centres per visible face, radar-equation detection (`radar.rs`, `materials.rs`) |
//! | noisy geometry, poor elevation | range / azimuth / elevation noise, elevation much worse (`radar.rs`) |
//! | motion trails under accumulation | objects really move between 20 Hz sweeps; radars have their own phases (`agents.rs`, `scene.rs`) |
//! | clutter seen by one radar only | false alarms, ground clutter, multipath ghosts drawn per radar (`radar.rs`) |
//! | Doppler separates moving from static | `v_d = u . (v_obj - v_sensor)`, sensor velocity from ego motion at the mount (`radar.rs`, `ego.rs`) |
//! | dense LiDAR, sparse radar | ray-cast LiDAR, beams x columns (`lidar.rs`, `raycast.rs`) |
//! | a ground that needs removing | sloped, rough ground (`road.rs`) |
//! | background dominates radar | guard rails, poles, signs, vegetation, buildings, containers (`layout.rs`) |
//!
//! Layout: [`preset`] (what to simulate), [`road`] (centreline, lanes, ground), [`layout`] (area
//! types and the static world), [`motion`] (closed-form road motion, kinematic state),
//! [`agents`] and [`traffic`] (annotated objects and their motion), [`ego`] (truck and
//! trailer), [`calibration`] (the sensor mounts as written), [`raycast`] (solids, grids,
//! occlusion), [`radar`], [`lidar`], [`annotate`] (boxes, visibility, attributes, ego motion),
//! [`scene`] (one scene's timelines, readings and tables), and here the whole dataset: scenes in
//! parallel, written to a staging directory that is renamed into place at the end (a killed run
//! never leaves something that looks like a complete dataset).
//!
//! Deterministic in (seed, scene index): scene `i` is the same whatever the number of scenes,
//! the thread count or the order in which readings run.

pub mod agents;
pub mod annotate;
pub mod calibration;
pub mod clock;
pub mod ego;
pub mod layout;
pub mod lidar;
pub mod materials;
pub mod motion;
pub mod omnihd_readings;
pub mod omnihd_writer;
pub mod preset;
pub mod radar;
pub mod raycast;
pub mod road;
pub mod sampling;
pub mod scene;
pub mod traffic;
pub mod world;

pub use preset::{OutputFormat, Preset, PresetError};
pub use world::World;

use crate::dataset::splits::{SPLITS_FILE, Splits, write_splits};
use crate::error::DatasetError;
use crate::pcd::PcdError;
use crate::truckscenes::tables::*;
use crate::truckscenes::writer::{make_token, write_tables};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Everything that can go wrong generating a dataset.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error(transparent)]
    Preset(#[from] PresetError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "output directory {path} exists and is not empty (choose a new directory, or allow overwriting)"
    )]
    OutputExists { path: PathBuf },
    #[error(
        "output directory {path} exists and does not look like a dataset written by this tool; refusing to overwrite it"
    )]
    NotADataset { path: PathBuf },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Pcd(#[from] PcdError),
}

/// How to treat an existing output directory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OutputPolicy {
    /// Replace an existing dataset (a directory holding a version directory or `samples/`).
    pub overwrite: bool,
}

/// What was written.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    pub root: PathBuf,
    pub version: String,
    pub scenes: usize,
    pub keyframes: usize,
    pub sample_data: usize,
    pub annotations: usize,
    pub radar_points: u64,
    pub lidar_points: u64,
    pub bytes: u64,
    /// Area type of each scene.
    pub areas: Vec<String>,
}

/// Every TruckScenes category (truckscenes-devkit 1.2.0), in the order of its `category.json`.
pub const CATEGORIES: [&str; 27] = [
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "static_object.traffic_sign",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
    "vehicle.train",
    "vehicle.other",
    "vehicle.ego_trailer",
];

/// Number of sensor readings a preset produces (for progress bars).
pub fn total_readings(preset: &Preset) -> u64 {
    scene::readings_per_scene(preset) * preset.scenes as u64
}

/// Generates the dataset of `preset` under `out`. `progress` is called with the number of
/// sensor readings just finished (from many threads).
pub fn generate(
    out: &Path,
    preset: &Preset,
    policy: OutputPolicy,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Summary, SynthError> {
    preset.validate()?;
    generate_with(out, preset, policy, &|i| World::random(preset, i), progress)
}

/// Like [`generate`] with the world of each scene supplied by `world_of` (tests build
/// scenarios by hand this way). `preset.scenes` scenes are written.
pub fn generate_with(
    out: &Path,
    preset: &Preset,
    policy: OutputPolicy,
    world_of: &(dyn Fn(usize) -> World + Sync),
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Summary, SynthError> {
    preset.validate()?;
    check_output(out, policy)?;
    let staging = staging_dir(out)?;
    let result = write_all(&staging, preset, world_of, progress);
    let summary = match result {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SynthError::Io { path, source }
    };
    if let Err(e) = check_output(out, policy) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    if out.exists() {
        if is_empty_dir(out) {
            std::fs::remove_dir(out).map_err(io(out))?;
        } else {
            std::fs::remove_dir_all(out).map_err(io(out))?;
        }
    }
    std::fs::rename(&staging, out).map_err(io(out))?;
    Ok(Summary {
        root: out.to_path_buf(),
        ..summary
    })
}

fn is_empty_dir(p: &Path) -> bool {
    std::fs::read_dir(p).is_ok_and(|mut d| d.next().is_none())
}

fn looks_like_dataset(p: &Path) -> bool {
    p.join("samples").is_dir() || crate::truckscenes::db::detect_version(p).is_ok()
}

fn check_output(out: &Path, policy: OutputPolicy) -> Result<(), SynthError> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        return Err(SynthError::Io {
            path: out.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists and is not a directory",
            ),
        });
    }
    if is_empty_dir(out) {
        return Ok(());
    }
    if !policy.overwrite {
        return Err(SynthError::OutputExists {
            path: out.to_path_buf(),
        });
    }
    if !looks_like_dataset(out) {
        return Err(SynthError::NotADataset {
            path: out.to_path_buf(),
        });
    }
    Ok(())
}

fn staging_dir(out: &Path) -> Result<PathBuf, SynthError> {
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|source| SynthError::Io {
        path: parent.clone(),
        source,
    })?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let staging = parent.join(format!(".{name}.partial-{}-{nanos}", std::process::id()));
    std::fs::create_dir(&staging).map_err(|source| SynthError::Io {
        path: staging.clone(),
        source,
    })?;
    Ok(staging)
}

fn write_all(
    root: &Path,
    preset: &Preset,
    world_of: &(dyn Fn(usize) -> World + Sync),
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Summary, SynthError> {
    let omnihd = preset.format == OutputFormat::Omnihd;
    if !omnihd {
        let cal = calibration::calibrations(preset);
        for c in &cal {
            for folder in ["samples", "sweeps"] {
                let d = root.join(folder).join(&c.channel);
                std::fs::create_dir_all(&d).map_err(|source| SynthError::Io { path: d, source })?;
            }
        }
    }
    // Scenes in parallel; each writes its files as it goes and returns only its tables (and,
    // for OmniHD-Scenes, the same rows in that format: its IMU records need the world).
    let scenes: Vec<(scene::SceneOutput, Option<crate::omnihd::OmniHdTables>)> = (0..preset.scenes)
        .into_par_iter()
        .map(|i| {
            let world = world_of(i);
            let s = scene::simulate(preset, i, &world, root, progress)?;
            let o = if omnihd {
                Some(omnihd_writer::scene_tables(preset, i, &world, &s)?)
            } else {
                None
            };
            Ok((s, o))
        })
        .collect::<Result<_, SynthError>>()?;

    let mut t = static_tables(preset);
    let mut splits = Splits::new();
    let val = val_scenes(preset.scenes, preset.val_fraction);
    let mut summary = Summary {
        root: root.to_path_buf(),
        version: preset.version.clone(),
        scenes: preset.scenes,
        keyframes: 0,
        sample_data: 0,
        annotations: 0,
        radar_points: 0,
        lidar_points: 0,
        bytes: 0,
        areas: Vec::new(),
    };
    let mut oh = crate::omnihd::OmniHdTables::default();
    for (i, (s, o)) in scenes.into_iter().enumerate() {
        if let Some(o) = o {
            omnihd_writer::extend(&mut oh, o);
        }
        summary
            .areas
            .push(s.area.trim_start_matches("area.").to_string());
        splits
            .entry(if val.contains(&i) { "val" } else { "train" }.to_string())
            .or_default()
            .push(s.name.clone());
        summary.radar_points += s.radar_points;
        summary.lidar_points += s.lidar_points;
        summary.bytes += s.bytes;
        let st = s.tables;
        t.scene.extend(st.scene);
        t.sample.extend(st.sample);
        t.sample_data.extend(st.sample_data);
        t.ego_pose.extend(st.ego_pose);
        t.ego_motion_chassis.extend(st.ego_motion_chassis);
        t.ego_motion_cabin.extend(st.ego_motion_cabin);
        t.instance.extend(st.instance);
        t.sample_annotation.extend(st.sample_annotation);
    }
    splits.entry("train".into()).or_default();
    splits.entry("val".into()).or_default();
    if omnihd {
        // OmniHD-Scenes: the clip tokens in `scene_split.json`, train / val only (the paper's
        // 70 / 30 convention is the preset's `val_fraction`).
        let clips: std::collections::HashMap<String, String> = t
            .scene
            .iter()
            .enumerate()
            .map(|(i, sc)| (sc.name.clone(), omnihd_readings::clip_token(i)))
            .collect();
        oh.scene_split = splits
            .iter()
            .map(|(k, v)| (k.clone(), v.iter().map(|n| clips[n].clone()).collect()))
            .collect();
        summary.keyframes = oh.sample.len();
        summary.sample_data = oh.sample_data.len();
        summary.annotations = oh.annotations.iter().map(|a| a.annotations.len()).sum();
        omnihd_writer::write_tables(root, &preset.version, &oh)?;
        return Ok(summary);
    }
    // The devkit evaluates `train` / `val` only on a `*-trainval` version and `mini_train` /
    // `mini_val` only on `*-mini`: a mini version also lists the same scenes under the mini
    // names, so the official rule accepts its evaluation.
    if preset.version.ends_with("mini") {
        let (tr, va) = (splits["train"].clone(), splits["val"].clone());
        splits.insert("mini_train".into(), tr);
        splits.insert("mini_val".into(), va);
    }
    summary.keyframes = t.sample.len();
    summary.sample_data = t.sample_data.len();
    summary.annotations = t.sample_annotation.len();
    write_tables(root, &preset.version, &t)?;
    write_splits(&root.join(&preset.version).join(SPLITS_FILE), &splits)?;
    Ok(summary)
}

/// Indices of the validation scenes: `round(n * fraction)` of them (at least one, and at least
/// one training scene, when there are two or more scenes), spread evenly.
pub fn val_scenes(n: usize, fraction: f64) -> Vec<usize> {
    if n < 2 || fraction <= 0.0 {
        return Vec::new();
    }
    let k = ((n as f64 * fraction).round() as usize).clamp(1, n - 1);
    (0..k).map(|j| (j + 1) * n / (k + 1)).collect()
}

/// Tables that do not depend on the scenes: sensors, calibrations, categories, attributes,
/// visibility levels.
pub fn static_tables(preset: &Preset) -> Tables {
    let mut t = Tables::default();
    for (i, level) in annotate::VISIBILITY_LEVELS.iter().enumerate() {
        t.visibility.push(Visibility {
            token: (i + 1).to_string(),
            level: level.to_string(),
            description: format!("visibility of whole object is between {}", &level[1..]),
        });
    }
    for a in crate::truckscenes::categories::ATTRIBUTE_NAMES {
        t.attribute.push(Attribute {
            token: make_token(&["attribute", a]),
            name: a.into(),
            description: String::new(),
        });
    }
    for (i, c) in CATEGORIES.iter().enumerate() {
        t.category.push(Category {
            token: make_token(&["category", c]),
            name: c.to_string(),
            description: String::new(),
            index: Some(i as i64),
        });
    }
    for c in calibration::calibrations(preset) {
        t.sensor.push(Sensor {
            token: make_token(&["sensor", &c.channel]),
            channel: c.channel.clone(),
            modality: c.modality.to_string(),
        });
        t.calibrated_sensor.push(CalibratedSensor {
            token: make_token(&["calib", &c.channel]),
            sensor_token: make_token(&["sensor", &c.channel]),
            translation: c.translation,
            rotation: c.rotation,
            camera_intrinsic: Vec::new(),
        });
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_scenes_are_spread_and_leave_training_scenes() {
        assert_eq!(val_scenes(10, 0.2), vec![3, 6]);
        assert_eq!(val_scenes(2, 0.2), vec![1]);
        assert!(val_scenes(1, 0.2).is_empty());
        assert!(val_scenes(5, 0.0).is_empty());
        assert_eq!(val_scenes(3, 1.0).len(), 2);
    }
}
