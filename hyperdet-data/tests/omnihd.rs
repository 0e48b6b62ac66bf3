//! The OmniHD-Scenes reader against an independent fixture: `tools/omnihd/make_omnihd_tiny.py`
//! writes a tiny dataset straight from the documented layout with numpy and records what a
//! reader must get from it (`expected.json`: points after `radar2ego`, Doppler, invalid points,
//! boxes wlh / yaw / class / visibility, the devkit's box velocity, IMU motion). Plus every kind
//! of bad input, each on a mutated copy of the fixture.

use hyperdet_data::dataset::{Dataset, DatasetFormat, FrameOptions};
use hyperdet_data::error::DatasetError;
use hyperdet_data::pcd::NonFinite;
use hyperdet_data::refine::accumulate::{SensorVelocitySource, accumulate};
use nalgebra::Point3;
use serde_json::Value;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/omnihd_tiny")
}

fn expected() -> Value {
    let text = std::fs::read_to_string(fixture().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn vec3(v: &Value) -> [f64; 3] {
    [f(&v[0]), f(&v[1]), f(&v[2])]
}

/// A copy of the fixture in a temporary directory, for mutation.
fn copy() -> tempfile::TempDir {
    fn cp(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let t = to.join(e.file_name());
            if e.path().is_dir() {
                cp(&e.path(), &t);
            } else {
                std::fs::copy(e.path(), t).unwrap();
            }
        }
    }
    let d = tempfile::tempdir().unwrap();
    cp(&fixture(), d.path());
    d
}

fn table_path(root: &Path, name: &str) -> PathBuf {
    root.join("v1.0-trainval").join(format!("{name}.json"))
}

fn edit_table(root: &Path, name: &str, edit: impl FnOnce(&mut Value)) {
    let p = table_path(root, name);
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a.is_nan() && b.is_nan()) || (a - b).abs() <= tol
}

#[test]
fn opens_as_omnihd_with_its_clips_and_splits() {
    let ds = Dataset::open(&fixture()).unwrap();
    let e = expected();
    assert_eq!(ds.format(), DatasetFormat::OmniHd);
    assert_eq!(ds.version(), "v1.0-trainval");
    assert_eq!(ds.scene_names(), vec![e["clip"].as_str().unwrap()]);
    assert_eq!(ds.keyframes().len(), 3);
    assert_eq!(ds.split_keyframes("train").unwrap().len(), 3);
    assert!(ds.split_keyframes("val").unwrap().is_empty());
    assert_eq!(ds.channels("radar").len(), 6);
    assert_eq!(ds.channels("lidar"), vec!["lidar_top_compensation"]);
    assert_eq!(
        ds.db().tables.scene[0].description,
        "lighting.day;weather.sunny"
    );
    assert_eq!(ds.detection_classes().len(), 4);
    assert!(ds.omnihd().is_some());
}

#[test]
fn frames_match_the_independent_fixture() {
    let ds = Dataset::open(&fixture()).unwrap();
    let e = expected();
    let opts = FrameOptions::default();
    let mut seen_invalid = 0;
    for s in e["samples"].as_array().unwrap() {
        let token = s["token"].as_str().unwrap();
        let fr = ds.frame(token, &opts).unwrap();
        assert_eq!(fr.timestamp, s["timestamp"].as_i64().unwrap());
        let m = fr.global_from_ego.to_homogeneous();
        for i in 0..4 {
            for j in 0..4 {
                let want = f(&s["global_from_ego"][i][j]);
                assert!(close(m[(i, j)], want, 1e-9), "{token} pose {i}{j}");
            }
        }
        // Radar: every reading within 0.5 s before the keyframe, each file's points as written.
        let t_ref = fr.timestamp;
        let want_files: Vec<&String> = e["radar"]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(_, r)| {
                let t = r["timestamp"].as_i64().unwrap();
                t <= t_ref && t_ref - t <= 500_000
            })
            .map(|(k, _)| k)
            .collect();
        assert_eq!(fr.radar.len(), want_files.len(), "{token}");
        for sw in &fr.radar {
            let sd = ds.db().sample_data(&sw.meta.sample_data_token).unwrap();
            let r = &e["radar"][&sd.filename];
            assert_eq!(sw.meta.channel, r["channel"].as_str().unwrap());
            assert_eq!(sw.meta.timestamp, r["timestamp"].as_i64().unwrap());
            assert_eq!(
                sw.meta.dropped_invalid,
                r["invalid"].as_u64().unwrap() as usize
            );
            seen_invalid += sw.meta.dropped_invalid;
            let pts = &sw.cloud.points;
            assert_eq!(pts.len(), r["xyz_ego"].as_array().unwrap().len());
            for (k, p) in pts.iter().enumerate() {
                let xs = vec3(&r["xyz_sensor"][k]);
                assert_eq!(p.xyz.map(f64::from), xs.map(|v| v as f32 as f64));
                let ego = sw
                    .meta
                    .ego_from_sensor
                    .transform_point(&Point3::from(p.xyz.map(f64::from)));
                let want = vec3(&r["xyz_ego"][k]);
                for c in 0..3 {
                    assert!(close(ego[c], want[c], 1e-9), "{} {k} {c}", sd.filename);
                }
                assert!(close(f64::from(p.doppler()), f(&r["doppler"][k]), 1e-5));
                assert_eq!(f64::from(p.rcs), f(&r["power"][k]));
            }
        }
        // LiDAR: the keyframe's cloud, already in the ego frame (identity calibration).
        assert_eq!(fr.lidar.len(), 1);
        let sd = ds
            .db()
            .sample_data(&fr.lidar[0].meta.sample_data_token)
            .unwrap();
        let l = &e["lidar"][&sd.filename];
        assert_eq!(fr.lidar[0].meta.timestamp, l["timestamp"].as_i64().unwrap());
        assert_eq!(
            fr.lidar[0].meta.ego_from_sensor,
            nalgebra::Isometry3::identity()
        );
        for (k, p) in fr.lidar[0].cloud.xyz.iter().enumerate() {
            assert_eq!(p.map(f64::from), vec3(&l["xyz"][k]));
            assert_eq!(
                f64::from(fr.lidar[0].cloud.intensity[k]),
                f(&l["intensity"][k])
            );
        }
        // Boxes in the ego frame, as annotated; velocity by the devkit's box_velocity.
        let boxes = s["boxes"].as_array().unwrap();
        assert_eq!(fr.annotations.len(), boxes.len());
        for (a, b) in fr.annotations.iter().zip(boxes) {
            assert_eq!(a.category, b["category"].as_str().unwrap());
            assert_eq!(a.class, b["class"].as_str());
            assert_eq!(a.visibility, b["visibility"].as_i64().unwrap().to_string());
            assert_eq!(a.num_lidar_pts, b["num_lidar_pts"].as_i64().unwrap());
            assert_eq!(a.num_radar_pts, b["num_radar_pts"].as_i64().unwrap());
            let c = vec3(&b["center"]);
            let wlh = vec3(&b["wlh"]);
            for k in 0..3 {
                assert_eq!(a.box_ego.center[k], c[k]);
                assert_eq!(a.box_ego.wlh[k], wlh[k]);
            }
            assert_eq!(a.box_ego.yaw, f(&b["yaw"]));
            for k in 0..2 {
                let want = f(&b["velocity_ego"][k]);
                assert!(
                    close(a.box_ego.velocity[k], want, 1e-9),
                    "{token} id {} v{k}: {} vs {want}",
                    b["id"],
                    a.box_ego.velocity[k]
                );
            }
        }
        // Ego motion from the IMU at each radar reading (records at those very times).
        for sw in &fr.radar {
            let m = fr.ego_motion.at(sw.meta.timestamp).unwrap();
            let imu = &e["imu"][sw.meta.timestamp.to_string()];
            assert_eq!(m.velocity, vec3(&imu["velocity"]));
            assert_eq!(m.rates, vec3(&imu["rates_ypr"]));
        }
    }
    assert_eq!(
        seen_invalid, 1,
        "the fixture's one invalid point is dropped once"
    );
}

#[test]
fn accumulation_reads_omnihd_frames_like_any_other() {
    let ds = Dataset::open(&fixture()).unwrap();
    let e = expected();
    let last = e["samples"][2]["token"].as_str().unwrap();
    let fr = ds.frame(last, &FrameOptions::default()).unwrap();
    let cloud = accumulate(&fr, 0.5, SensorVelocitySource::EgoMotion);
    let n: usize = fr.radar.iter().map(|s| s.cloud.points.len()).sum();
    assert_eq!(cloud.points.len(), n);
    // The keyframe's own sweep of radar_front: keyframe ego = this sweep's ego up to the ego
    // motion over a few ms, so the accumulated points sit within centimetres of xyz_ego.
    let sw = fr
        .radar
        .iter()
        .position(|s| s.meta.channel == "radar_front")
        .unwrap();
    let sd = ds
        .db()
        .sample_data(&fr.radar[sw].meta.sample_data_token)
        .unwrap();
    let want = &e["radar"][&sd.filename]["xyz_ego"];
    let got: Vec<_> = cloud
        .points
        .iter()
        .filter(|p| p.sweep as usize == sw)
        .collect();
    assert_eq!(got.len(), want.as_array().unwrap().len());
    for (p, w) in got.iter().zip(want.as_array().unwrap()) {
        let w = vec3(w);
        let d = (0..3)
            .map(|k| (f64::from(p.xyz[k]) - w[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(d < 0.2, "{d}");
    }
    // Sensor velocities come from the IMU: ~8 m/s forward plus the lever arm.
    let v = cloud.sweeps[sw].velocity;
    assert!((v[0] - 8.0).abs() < 0.5 && v[1].abs() < 1.0, "{v:?}");
}

fn first_radar_file(root: &Path) -> PathBuf {
    let e = expected();
    let rel = e["radar"]
        .as_object()
        .unwrap()
        .iter()
        .find(|(_, r)| r["channel"] == "radar_front" && r["invalid"] == 0)
        .map(|(k, _)| k.clone())
        .unwrap();
    root.join(rel)
}

/// Builds every frame; the first error.
fn all_frames(root: &Path, opts: &FrameOptions) -> Result<(), DatasetError> {
    let ds = Dataset::open(root)?;
    for t in ds.keyframes() {
        ds.frame(t, opts)?;
    }
    Ok(())
}

#[test]
fn truncated_bin_names_the_file() {
    let d = copy();
    let p = first_radar_file(d.path());
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
    let e = all_frames(d.path(), &FrameOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&p.display().to_string()) && e.contains("54 bytes"),
        "{e}"
    );
}

#[test]
fn length_not_a_multiple_of_the_record_is_an_error() {
    let d = copy();
    let e = expected();
    let rel = e["lidar"]
        .as_object()
        .unwrap()
        .keys()
        .next()
        .unwrap()
        .clone();
    let p = d.path().join(&rel);
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.extend_from_slice(&[0, 0, 0, 0]);
    std::fs::write(&p, &bytes).unwrap();
    let err = all_frames(d.path(), &FrameOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(&rel) && err.contains("6-float records"),
        "{err}"
    );
}

#[test]
fn missing_bin_is_a_missing_file() {
    let d = copy();
    let p = first_radar_file(d.path());
    std::fs::remove_file(&p).unwrap();
    match all_frames(d.path(), &FrameOptions::default()) {
        Err(DatasetError::MissingFile { path, .. }) => assert_eq!(path, p),
        other => panic!("{other:?}"),
    }
}

#[test]
fn nan_points_rejected_or_dropped() {
    let d = copy();
    let p = first_radar_file(d.path());
    let mut bytes = std::fs::read(&p).unwrap();
    // Point 1, field z (float 8 * 1 + 2).
    bytes[40..44].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&p, &bytes).unwrap();
    let e = all_frames(d.path(), &FrameOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("\"z\"") && e.contains("point 1") && e.contains(&p.display().to_string()),
        "{e}"
    );
    let ds = Dataset::open(d.path()).unwrap();
    let opts = FrameOptions {
        non_finite: NonFinite::Drop,
        ..FrameOptions::default()
    };
    let dropped: usize = ds
        .keyframes()
        .iter()
        .map(|t| ds.frame(t, &opts).unwrap())
        .flat_map(|fr| fr.radar)
        .filter(|s| {
            ds.root().join(
                &ds.db()
                    .sample_data(&s.meta.sample_data_token)
                    .unwrap()
                    .filename,
            ) == p
        })
        .map(|s| s.meta.dropped_non_finite)
        .sum();
    assert!(dropped >= 1);
}

#[test]
fn dangling_tokens_are_named() {
    let d = copy();
    edit_table(d.path(), "sample", |v| v[1]["next"] = "nope".into());
    match Dataset::open(d.path()) {
        Err(DatasetError::DanglingToken {
            table,
            field,
            missing,
            ..
        }) => assert_eq!((table, field, missing.as_str()), ("sample", "next", "nope")),
        other => panic!("{other:?}"),
    }
    let d = copy();
    edit_table(d.path(), "sample_data", |v| {
        v[1]["ego_pose"]["radar_back"] = "123".into()
    });
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("ego_pose") && e.contains("_123"), "{e}");
    let d = copy();
    edit_table(d.path(), "annotations", |v| v[0]["token"] = "ghost".into());
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("annotations") && e.contains("ghost"), "{e}");
    let d = copy();
    edit_table(d.path(), "sample_data", |v| v[2]["prev"] = "lost".into());
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("sample_data") && e.contains("lost"), "{e}");
}

#[test]
fn malformed_json_reports_line_and_column() {
    let d = copy();
    std::fs::write(
        table_path(d.path(), "ego_pose"),
        "[\n  {\"token\": \"1\",\n   \"scene_token\": 5,}\n]",
    )
    .unwrap();
    match Dataset::open(d.path()) {
        Err(DatasetError::Json {
            path, line, column, ..
        }) => {
            assert!(path.ends_with("ego_pose.json"));
            assert_eq!(line, 3);
            assert!(column > 0);
        }
        other => panic!("{other:?}"),
    }
    // JSON of the wrong shape names the record and the field instead.
    std::fs::write(
        table_path(d.path(), "ego_pose"),
        "[\n  {\"token\": \"1\",\n   \"scene_token\": 5}\n]",
    )
    .unwrap();
    match Dataset::open(d.path()) {
        Err(DatasetError::Record {
            path,
            record,
            token,
            field,
            ..
        }) => {
            assert!(path.ends_with("ego_pose.json"));
            assert_eq!(
                (record, token.as_deref(), field.as_str()),
                (0, Some("1"), "scene_token")
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn bad_values_are_rejected() {
    let d = copy();
    edit_table(d.path(), "sensor_calibration", |v| {
        v[0]["calib"]["radar_back"]["radar2ego"][0] = 2.0.into()
    });
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(
        e.contains("radar_back.radar2ego") && e.contains("not a rotation"),
        "{e}"
    );
    let d = copy();
    edit_table(d.path(), "sensor_calibration", |v| {
        v[0]["calib"]
            .as_object_mut()
            .unwrap()
            .remove("radar_left_back");
    });
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("calib.radar_left_back.radar2ego"), "{e}");
    let d = copy();
    edit_table(d.path(), "annotations", |v| {
        v[1]["annotations"][0]["size"]["x"] = (-1.0).into()
    });
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("annotations") && e.contains("size"), "{e}");
    let d = copy();
    edit_table(d.path(), "ego_pose", |v| {
        v[0]["pose"] = serde_json::json!([1.0, 2.0])
    });
    let e = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(e.contains("4x4"), "{e}");
}
