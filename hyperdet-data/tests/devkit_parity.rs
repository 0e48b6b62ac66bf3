//! Parity with the official truckscenes-devkit 1.2.0 on the same files.
//!
//! `fixtures/devkit/testkit_view.json` is what the devkit read from the testkit world written
//! by this project (`cargo run -p hyperdet-data --example write_testkit -- DIR`, then
//! `tools/devkit/devkit_view.py DIR v1.2-mini OUT`): every file loaded with the devkit's own
//! readers, multi-sweep radar in the LIDAR_LEFT frame, LiDAR sums, boxes and velocities. This
//! test regenerates the same (deterministic) world and checks that this project reads the same.

use hyperdet_data::dataset::{Dataset, FrameOptions};
use hyperdet_data::geometry::{quat_wxyz, rotate_vectors, transform_points, yaw_of};
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use serde_json::Value;

#[test]
fn reads_the_testkit_world_as_the_devkit_does() {
    let fixture: Value =
        serde_json::from_str(include_str!("fixtures/devkit/testkit_view.json")).unwrap();
    let d = tempfile::tempdir().unwrap();
    let tables = write_tiny(d.path(), &TinySpec::default()).unwrap();
    assert_eq!(
        fixture["files_read"].as_u64().unwrap() as usize,
        tables.sample_data.len()
    );
    let compared = compare(d.path(), &fixture);
    assert!(compared > 1000, "only {compared} radar points compared");
}

/// `fixtures/devkit_style/` was written without this project: JSON tables by hand and point
/// files by pypcd4 (`tools/devkit/make_devkit_style_dataset.py`): radar in ascii, binary and
/// binary_compressed with shuffled fields and an extra field, a turning and pitching ego,
/// rotated sensors. `devkit_style_view.json` is what the official devkit read from it.
#[test]
fn reads_a_pypcd4_dataset_as_the_devkit_does() {
    let fixture: Value =
        serde_json::from_str(include_str!("fixtures/devkit/devkit_style_view.json")).unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/devkit_style");
    let compared = compare(&root, &fixture);
    assert!(compared > 300, "only {compared} radar points compared");
    let ds = Dataset::open(&root).unwrap();
    assert_eq!(ds.db().tables.weather_annotation.len(), 1);
    assert_eq!(ds.channels("radar").len(), 3);
}

fn compare(root: &std::path::Path, fixture: &Value) -> usize {
    let ds = Dataset::open(root).unwrap();
    let samples = fixture["samples"].as_array().unwrap();
    assert_eq!(samples.len(), ds.keyframes().len());
    let mut compared = 0usize;
    for s in samples {
        let tok = s["token"].as_str().unwrap();
        let f = ds.frame(tok, &FrameOptions::default()).unwrap();
        let left = f
            .lidar
            .iter()
            .find(|l| l.meta.channel == "LIDAR_LEFT")
            .unwrap();
        let ref_from_key = left.meta.ego_from_sensor.inverse();
        for (ch, dk) in s["radar"].as_object().unwrap() {
            // The devkit walks a fixed number of sweeps; keep those inside our 0.5 s window.
            let lags: Vec<f64> = dk["time_lag"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let pts = dk["points"].as_array().unwrap();
            let want: Vec<&Value> = pts
                .iter()
                .zip(&lags)
                .filter(|(_, l)| **l <= 0.5 + 1e-6)
                .map(|(p, _)| p)
                .collect();
            let mut got: Vec<([f32; 3], [f32; 3], f32, f64)> = Vec::new();
            for sw in f.radar.iter().filter(|x| &x.meta.channel == ch) {
                let t = ref_from_key * sw.meta.key_from_sensor(&f.global_from_ego);
                let xyz: Vec<[f32; 3]> = sw.cloud.points.iter().map(|p| p.xyz).collect();
                let vel: Vec<[f32; 3]> = sw.cloud.points.iter().map(|p| p.vrel).collect();
                for ((p, v), r) in transform_points(&t, &xyz)
                    .into_iter()
                    .zip(rotate_vectors(&t, &vel))
                    .zip(&sw.cloud.points)
                {
                    got.push((p, v, r.rcs, sw.meta.dt(f.timestamp)));
                }
            }
            assert_eq!(got.len(), want.len(), "{tok} {ch}");
            for (g, w) in got.iter().zip(&want) {
                let w: Vec<f64> = w
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                for k in 0..3 {
                    assert!(
                        (g.0[k] as f64 - w[k]).abs() < 2e-4,
                        "{tok} {ch} pos {g:?} vs {w:?}"
                    );
                    assert!(
                        (g.1[k] as f64 - w[3 + k]).abs() < 2e-4,
                        "{tok} {ch} vel {g:?} vs {w:?}"
                    );
                }
                assert!((g.2 as f64 - w[6]).abs() < 1e-5);
                compared += 1;
            }
        }
        for (ch, dk) in s["lidar"].as_object().unwrap() {
            let l = f.lidar.iter().find(|l| &l.meta.channel == ch).unwrap();
            assert_eq!(l.cloud.len() as u64, dk["n"].as_u64().unwrap());
            let sums = [0, 1, 2].map(|k| l.cloud.xyz.iter().map(|p| p[k] as f64).sum::<f64>());
            let isum: f64 = l.cloud.intensity.iter().map(|&v| v as f64).sum();
            let dsum: Vec<f64> = dk["sum"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            for k in 0..3 {
                assert!(
                    (sums[k] - dsum[k]).abs() < 1e-6 * (1.0 + dsum[k].abs()),
                    "{ch} {k}"
                );
            }
            assert!((isum - dsum[3]).abs() < 1e-6 * (1.0 + dsum[3].abs()));
            assert_eq!(
                *l.cloud.timestamp.iter().min().unwrap(),
                dk["ts_min"].as_u64().unwrap()
            );
            assert_eq!(
                *l.cloud.timestamp.iter().max().unwrap(),
                dk["ts_max"].as_u64().unwrap()
            );
        }
        let boxes = s["boxes"].as_array().unwrap();
        assert_eq!(boxes.len(), f.annotations.len());
        for (b, a) in boxes.iter().zip(&f.annotations) {
            assert_eq!(b["token"].as_str().unwrap(), a.token);
            assert_eq!(b["name"].as_str().unwrap(), a.category);
            for k in 0..3 {
                assert!((b["center"][k].as_f64().unwrap() - a.translation_global[k]).abs() < 1e-9);
                assert!((b["wlh"][k].as_f64().unwrap() - a.size[k]).abs() < 1e-12);
                match b["velocity"][k].as_f64() {
                    Some(v) => assert!(
                        (v - a.velocity_global[k]).abs() < 1e-9,
                        "{} {v} {:?}",
                        a.token,
                        a.velocity_global
                    ),
                    None => assert!(a.velocity_global[k].is_nan()),
                }
            }
            assert!(
                (b["yaw"].as_f64().unwrap() - yaw_of(&quat_wxyz(a.rotation_global))).abs() < 1e-12
            );
        }
    }
    compared
}

/// `fixtures/devkit_variants/` (`tools/devkit/make_table_variants.py`): variants of the
/// devkit-style tables, each loaded by truckscenes-devkit 1.2.0 (its manifest records whether
/// it loaded and, for those that did, that the devkit read exactly the base's view). Every
/// variant the devkit loads (numeric or float `visibility.level`, extra keys of every type in
/// every record, no `weather_annotation.json`, unused fields of foreign types or absent) must
/// open here and read as the devkit read it; the genuinely broken ones (a dangling instance or
/// visibility token, a missing required table, truncated JSON) must still be errors naming the
/// table, token or file.
#[test]
fn reads_every_table_variant_as_the_devkit_does() {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let base = fixtures.join("devkit_style");
    let view: Value =
        serde_json::from_str(include_str!("fixtures/devkit/devkit_style_view.json")).unwrap();
    let manifest: Value =
        serde_json::from_str(include_str!("fixtures/devkit_variants/manifest.json")).unwrap();
    assert_eq!(manifest["devkit"], "truckscenes-devkit 1.2.0");
    let version = manifest["version"].as_str().unwrap();
    // What each broken variant's error must name.
    let bad: &[(&str, &[&str])] = &[
        (
            "dangling_instance",
            &[
                "sample_annotation",
                "instance_token",
                "ffffffffffffffffffffffffffffffff",
            ],
        ),
        (
            "dangling_visibility",
            &["sample_annotation", "visibility_token", "\"9\""],
        ),
        ("no_visibility_table", &["visibility.json"]),
        ("truncated_sample", &["sample.json", "line 11"]),
    ];
    let variants = manifest["variants"].as_array().unwrap();
    let mut loaded = 0;
    for v in variants {
        let name = v["name"].as_str().unwrap();
        let d = tempfile::tempdir().unwrap();
        // The variant's dataset, assembled as the script assembled it for the devkit.
        for sub in ["samples", "sweeps"] {
            copy_dir(&base.join(sub), &d.path().join(sub));
        }
        copy_dir(&base.join(version), &d.path().join(version));
        for t in v["removed"].as_array().unwrap() {
            let p = d
                .path()
                .join(version)
                .join(format!("{}.json", t.as_str().unwrap()));
            std::fs::remove_file(p).unwrap();
        }
        for t in v["changed"].as_array().unwrap() {
            let f = format!("{}.json", t.as_str().unwrap());
            std::fs::copy(
                fixtures.join("devkit_variants").join(name).join(&f),
                d.path().join(version).join(&f),
            )
            .unwrap();
        }
        let devkit_reads = v["devkit_loads"] == true && v["devkit_lookups"] == "ok";
        match bad.iter().find(|(n, _)| *n == name) {
            None => {
                assert!(devkit_reads, "{name}: the devkit did not load it: {v}");
                assert_eq!(v["view_equals_base"], true, "{name}");
                let ds = Dataset::open(d.path()).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert!(compare(d.path(), &view) > 300, "{name}");
                // The level is carried as text, whatever its JSON type.
                let f = ds
                    .frame(
                        view["samples"][0]["token"].as_str().unwrap(),
                        &FrameOptions::default(),
                    )
                    .unwrap();
                let levels: Vec<&str> = f
                    .annotations
                    .iter()
                    .map(|a| a.visibility.as_str())
                    .collect();
                let ok = match name {
                    "level_numeric" => levels.iter().all(|l| ["1", "2", "3", "4"].contains(l)),
                    "level_float_description_null" => levels
                        .iter()
                        .all(|l| ["0.4", "0.6", "0.8", "1.0"].contains(l)),
                    "unused_fields_foreign_types" => levels.iter().all(|l| *l == "[0,40]"),
                    "unused_fields_absent" => levels.iter().all(|l| l.is_empty()),
                    _ => levels.iter().all(|l| l.starts_with('v')),
                };
                assert!(ok && !levels.is_empty(), "{name}: levels {levels:?}");
                loaded += 1;
            }
            Some((_, names)) => {
                assert!(
                    !devkit_reads || name == "dangling_visibility",
                    "{name}: {v}"
                );
                let e = Dataset::open(d.path()).expect_err(name).to_string();
                for n in *names {
                    assert!(e.contains(n), "{name}: the error does not name {n}: {e}");
                }
            }
        }
    }
    assert_eq!(loaded, 7);
    assert_eq!(variants.len(), loaded + bad.len());
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}
