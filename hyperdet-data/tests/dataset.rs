//! The dataset API against the closed-form testkit world: windows, pose composition at UTM
//! magnitudes, Doppler of static returns, annotation transforms and velocities, splits, and
//! every kind of bad input.

use hyperdet_data::dataset::{Dataset, FrameOptions};
use hyperdet_data::error::DatasetError;
use hyperdet_data::geometry::transform_points;
use hyperdet_data::pcd::{DataEncoding, NonFinite, RadarCloud, write_pcd};
use hyperdet_data::truckscenes::testkit::{self, TinySpec};
use nalgebra::Point3;
use std::path::Path;

fn world() -> (tempfile::TempDir, TinySpec) {
    let d = tempfile::tempdir().unwrap();
    let spec = TinySpec::default();
    testkit::write_tiny(d.path(), &spec).unwrap();
    (d, spec)
}

#[test]
fn opens_and_indexes() {
    let (d, spec) = world();
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.version(), "v1.2-mini");
    assert_eq!(ds.scene_names().len(), spec.scenes);
    assert_eq!(ds.keyframes().len(), spec.scenes * spec.keyframes_per_scene);
    assert_eq!(ds.channels("radar").len(), 6);
    assert_eq!(ds.channels("lidar").len(), 6);
    assert_eq!(
        ds.split_keyframes("train").unwrap().len(),
        2 * spec.keyframes_per_scene
    );
    assert!(ds.split_keyframes("val").unwrap().is_empty());
    assert!(matches!(
        ds.split_keyframes("nope"),
        Err(DatasetError::Unknown { .. })
    ));
    // Official split names are known even though none of their scenes is present.
    assert!(ds.split_keyframes("mini_val").unwrap().is_empty());
}

#[test]
fn frame_window_and_static_accumulation_in_closed_form() {
    let (d, spec) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let key = ds.scene_keyframes(1)[2];
    let f = ds.frame(key, &FrameOptions::default()).unwrap();
    assert_eq!(f.lidar.len(), 6);
    // 10 or 11 sweeps per radar in the 0.5 s window, newest first, none older than 0.5 s.
    for ch in ds.channels("radar") {
        let sweeps: Vec<_> = f.radar.iter().filter(|s| s.meta.channel == ch).collect();
        assert!((10..=11).contains(&sweeps.len()), "{ch}: {}", sweeps.len());
        for w in sweeps.windows(2) {
            assert_eq!(
                w[0].meta.timestamp - w[1].meta.timestamp,
                testkit::RADAR_PERIOD
            );
        }
        assert!(sweeps.iter().all(|s| s.meta.dt(f.timestamp) <= 0.5 + 1e-9));
    }
    assert!(f.radar.len() >= 60);
    // Every static radar return lands on its landmark in the keyframe ego frame (f64 poses
    // at 10^6 m; an f32 composition would be off by decimetres).
    let ego_from_global = f.global_from_ego.inverse();
    let landmarks: Vec<[f64; 3]> = (0..spec.landmarks)
        .map(|i| {
            let p = ego_from_global.transform_point(&Point3::from(testkit::landmark(&spec, 1, i)));
            [p.x, p.y, p.z]
        })
        .collect();
    let mut worst = 0.0f64;
    let mut n = 0;
    for s in &f.radar {
        let t = s.meta.key_from_sensor(&f.global_from_ego);
        let xyz: Vec<[f32; 3]> = s.cloud.points.iter().map(|p| p.xyz).collect();
        for p in transform_points(&t, &xyz) {
            let best = landmarks
                .iter()
                .map(|l| {
                    ((p[0] as f64 - l[0]).powi(2)
                        + (p[1] as f64 - l[1]).powi(2)
                        + (p[2] as f64 - l[2]).powi(2))
                    .sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
            n += 1;
        }
        // Doppler of a static return: v_d = -u . v_sensor (sensor frame).
        let v_sensor = s.meta.ego_from_sensor.rotation.inverse()
            * nalgebra::Vector3::new(spec.ego_speed, 0.0, 0.0);
        for p in &s.cloud.points {
            let u = nalgebra::Vector3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64)
                .normalize();
            assert!((p.doppler() as f64 + u.dot(&v_sensor)).abs() < 1e-4);
        }
    }
    assert!(n > 100, "only {n} radar returns");
    assert!(worst < 2e-3, "worst landmark error {worst} m");
    // Ego motion interpolated anywhere in the window.
    let m = f.ego_motion.at(f.timestamp - 123_456).unwrap();
    assert_eq!(m.velocity[0], spec.ego_speed);
}

#[test]
fn annotations_in_keyframe_ego_frame_with_centered_velocity() {
    let (d, _spec) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let keys = ds.scene_keyframes(0);
    let f = ds
        .frame(
            keys[1],
            &FrameOptions {
                load_lidar: false,
                ..Default::default()
            },
        )
        .unwrap();
    assert!(f.lidar.is_empty());
    assert_eq!(f.annotations.len(), 12);
    let ego_x = f.global_from_ego.translation.x;
    for a in &f.annotations {
        let j: usize = f
            .annotations
            .iter()
            .position(|b| b.token == a.token)
            .unwrap();
        let (cat, wlh, c, v) = testkit::object(0, j, f.timestamp);
        assert_eq!(a.category, cat);
        assert!((a.box_ego.center.x - (c[0] - ego_x)).abs() < 1e-6);
        assert!((a.box_ego.center.y - (c[1] - testkit::ORIGIN[1])).abs() < 1e-6);
        assert_eq!(a.size, wlh);
        assert!(
            (a.box_ego.velocity.x - v[0]).abs() < 1e-9,
            "{} {:?}",
            a.category,
            a.box_ego.velocity
        );
        assert!(a.box_ego.velocity.y.abs() < 1e-9);
    }
    let classes: Vec<Option<&str>> = f.annotations.iter().take(6).map(|a| a.class).collect();
    assert_eq!(
        classes,
        vec![
            Some("car"),
            Some("truck"),
            Some("pedestrian"),
            Some("bicycle"),
            None,
            Some("traffic_cone")
        ]
    );
    assert_eq!(
        f.annotations[0].attributes,
        vec!["vehicle.moving".to_string()]
    );
    assert!(f.annotations.iter().all(|a| a.visibility.starts_with('v')));
}

#[test]
fn parallel_frames_equal_sequential() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let keys = ds.keyframes();
    let opts = FrameOptions::default();
    let par = ds.frames(&keys, &opts);
    for (k, p) in keys.iter().zip(par) {
        assert_eq!(p.unwrap(), ds.frame(k, &opts).unwrap());
    }
}

fn edit_table(root: &Path, table: &str, f: impl FnOnce(String) -> String) {
    let p = root.join("v1.2-mini").join(format!("{table}.json"));
    let s = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, f(s)).unwrap();
}

#[test]
fn missing_point_file_names_token_and_path() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let key = ds.keyframes()[3];
    let f = ds.frame(key, &FrameOptions::default()).unwrap();
    let victim = &f.radar[4].meta;
    let rec = ds.db().sample_data(&victim.sample_data_token).unwrap();
    std::fs::remove_file(d.path().join(&rec.filename)).unwrap();
    let e = ds.frame(key, &FrameOptions::default()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, DatasetError::MissingFile { .. }), "{msg}");
    assert!(
        msg.contains(&victim.sample_data_token) && msg.contains(&rec.filename),
        "{msg}"
    );
}

#[test]
fn non_finite_points_are_rejected_or_dropped() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let key = ds.keyframes()[0];
    let f = ds.frame(key, &FrameOptions::default()).unwrap();
    let sweep = f.radar.iter().find(|s| s.cloud.points.len() > 2).unwrap();
    let rec = ds.db().sample_data(&sweep.meta.sample_data_token).unwrap();
    let path = d.path().join(&rec.filename);
    let mut cloud = sweep.cloud.clone();
    cloud.points[1].xyz[2] = f32::NAN;
    write_pcd(&path, &cloud.to_table(), DataEncoding::Binary).unwrap();
    let msg = ds
        .frame(key, &FrameOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains(&rec.filename) && msg.contains("\"z\" of point 1"),
        "{msg}"
    );
    let f2 = ds
        .frame(
            key,
            &FrameOptions {
                non_finite: NonFinite::Drop,
                ..Default::default()
            },
        )
        .unwrap();
    let s2 = f2
        .radar
        .iter()
        .find(|s| s.meta.sample_data_token == sweep.meta.sample_data_token)
        .unwrap();
    assert_eq!(s2.meta.dropped_non_finite, 1);
    assert_eq!(s2.cloud.points.len(), sweep.cloud.points.len() - 1);
    let (c, _) = RadarCloud::read(&path, NonFinite::Drop).unwrap();
    assert_eq!(c.points.len(), sweep.cloud.points.len() - 1);
}

#[test]
fn dangling_token_is_reported() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let sd = ds.db().tables.sample_data[5].clone();
    edit_table(d.path(), "sample_data", |s| {
        s.replacen(&sd.ego_pose_token, "feedfacefeedfacefeedfacefeedface", 1)
    });
    let msg = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(
        msg.contains("sample_data") && msg.contains("ego_pose_token") && msg.contains("feedface"),
        "{msg}"
    );
}

#[test]
fn malformed_json_reports_line_and_column() {
    let (d, _) = world();
    edit_table(d.path(), "sample", |s| {
        let mut lines: Vec<&str> = s.lines().collect();
        lines[3] = "    \"timestamp\": 12x,";
        lines.join("\n")
    });
    let e = Dataset::open(d.path()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, DatasetError::Json { line: 4, .. }), "{msg}");
    assert!(
        msg.contains("sample.json") && msg.contains("line 4, column"),
        "{msg}"
    );
}

#[test]
fn missing_table_and_version_are_reported() {
    let (d, _) = world();
    std::fs::remove_file(d.path().join("v1.2-mini/ego_pose.json")).unwrap();
    let msg = Dataset::open(d.path()).unwrap_err().to_string();
    assert!(msg.contains("ego_pose.json"), "{msg}");
    let empty = tempfile::tempdir().unwrap();
    let msg = Dataset::open(empty.path()).unwrap_err().to_string();
    assert!(msg.contains("no version directory"), "{msg}");
    assert!(
        Dataset::open_version(d.path(), "v9.9-mini")
            .unwrap_err()
            .to_string()
            .contains("v9.9-mini")
    );
}

#[test]
fn missing_channel_errors_or_is_skipped() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let key = ds.keyframes()[0];
    let opts = FrameOptions {
        radar_channels: vec!["RADAR_TOP".into()],
        ..Default::default()
    };
    let msg = ds.frame(key, &opts).unwrap_err().to_string();
    assert!(msg.contains("RADAR_TOP") && msg.contains(key), "{msg}");
    let f = ds
        .frame(
            key,
            &FrameOptions {
                skip_missing_channels: true,
                ..opts
            },
        )
        .unwrap();
    assert_eq!(f.missing_channels, vec!["RADAR_TOP".to_string()]);
    assert!(f.radar.is_empty());
    assert!(
        ds.frame("0000", &FrameOptions::default())
            .unwrap_err()
            .to_string()
            .contains("0000")
    );
    let bad = FrameOptions {
        radar_window_s: f64::NAN,
        ..Default::default()
    };
    assert!(
        ds.frame(key, &bad)
            .unwrap_err()
            .to_string()
            .contains("radar_window_s")
    );
}

#[test]
fn writer_round_trips_tables() {
    let (d, _) = world();
    let ds = Dataset::open(d.path()).unwrap();
    let out = tempfile::tempdir().unwrap();
    hyperdet_data::truckscenes::write_tables(out.path(), "v1.2-trainval", &ds.db().tables).unwrap();
    let db2 = hyperdet_data::truckscenes::TruckScenesDb::open(out.path()).unwrap();
    assert_eq!(db2.version, "v1.2-trainval");
    assert_eq!(db2.tables, ds.db().tables);
}
