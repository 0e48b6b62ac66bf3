//! The OmniHD-Scenes reader as tolerant as the official devkit, no more:
//! `tools/devkit/make_omnihd_variants.py` wrote variants of the `omnihd_tiny` fixture's tables
//! (timestamps as strings, in every form Python's `int()` takes and as floats, or absent; extra
//! keys everywhere; optional keys absent; empty splits; visibility as booleans and floats;
//! null velocity keys; and broken ones) and ran each through the devkit
//! (`newscenes_devkit/newscenes.py` of OmniHD-Scenes at commit d94fcef: `NewScenes`, then
//! `get_annotation_box` of every sample, then `int(sample['timestamp'])` as the mmdet3d plugin
//! reads it), recording its verdict and what it read (`fixtures/omnihd_variants/manifest.json`).
//! Here every variant is opened by the project: where the devkit loads it, so must the project,
//! reading the same times, boxes and visibility flags; where the devkit raises, the project
//! refuses it with one line naming the file and, for a record of the wrong shape, the record and
//! the field. One variant is read where the devkit raises, on purpose (`MORE_TOLERANT`).

use hyperdet_data::dataset::Dataset;
use hyperdet_data::omnihd::db::record_time;
use serde_json::Value;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

const VERSION: &str = "v1.0-trainval";

/// Variants the project reads although the devkit raises, and why.
const MORE_TOLERANT: [(&str, &str); 1] = [(
    "sample_without_boxes",
    "a keyframe without boxes is a keyframe (the synthetic worlds write them); the devkit's \
     box_velocity fails to transform an empty array of centres",
)];

/// A variant's dataset: the base's point files, its tables with the variant's applied.
fn assemble(variant: &Value, out: &Path) {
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
    let base = fixtures().join("omnihd_tiny");
    cp(&base, out);
    std::fs::remove_file(out.join("expected.json")).unwrap();
    let name = variant["name"].as_str().unwrap();
    for t in variant["changed"].as_array().unwrap() {
        let t = t.as_str().unwrap();
        std::fs::copy(
            fixtures().join(format!("omnihd_variants/{name}/{t}.json")),
            out.join(VERSION).join(format!("{t}.json")),
        )
        .unwrap();
    }
    for t in variant["removed"].as_array().unwrap() {
        std::fs::remove_file(
            out.join(VERSION)
                .join(format!("{}.json", t.as_str().unwrap())),
        )
        .unwrap();
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-8
}

fn angle_close(a: f64, b: f64) -> bool {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d) <= 1e-8
}

/// The project's reading of `ds` against the devkit's `reading`.
fn same_reading(name: &str, ds: &Dataset, reading: &Value) {
    let db = ds.omnihd().expect("an OmniHD dataset");
    let samples = reading.as_array().unwrap();
    assert_eq!(db.tables.sample.len(), samples.len(), "{name}");
    for r in samples {
        let token = r["token"].as_str().unwrap();
        let s = db
            .sample(token)
            .unwrap_or_else(|| panic!("{name}: sample {token}"));
        // The devkit's time of a sample: int(timestamp) where there is one, else int(token).
        let want = r
            .get("timestamp")
            .unwrap_or(&r["time_us"])
            .as_i64()
            .unwrap();
        let got = record_time("sample", &s.token, s.timestamp).unwrap();
        assert_eq!(got, want, "{name}: sample {token} time");
        let boxes = db.boxes(token);
        let want = r["boxes"].as_array().unwrap();
        assert_eq!(boxes.len(), want.len(), "{name}: sample {token} boxes");
        for (b, w) in boxes.iter().zip(want) {
            let f = |v: &Value| v.as_f64().unwrap();
            let c = &w["center"];
            assert!(
                close(b.center.x, f(&c[0]))
                    && close(b.center.y, f(&c[1]))
                    && close(b.center.z, f(&c[2])),
                "{name}: {token} center"
            );
            let wlh = &w["wlh"];
            assert!(
                close(b.size.y, f(&wlh[0]))
                    && close(b.size.x, f(&wlh[1]))
                    && close(b.size.z, f(&wlh[2])),
                "{name}: {token} size"
            );
            assert!(
                angle_close(b.rotation.z, f(&w["yaw"])),
                "{name}: {token} yaw"
            );
            assert_eq!(b.category, w["name"].as_str().unwrap(), "{name}");
            assert_eq!(b.id.as_string(), w["id"].as_str().unwrap(), "{name}");
            assert_eq!(
                b.visibility.value() == 1,
                w["visible"].as_bool().unwrap(),
                "{name}: {token} visibility {:?} vs the devkit's {}",
                b.visibility,
                w["visibility"]
            );
        }
    }
}

#[test]
fn reads_every_variant_as_the_devkit_does() {
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(fixtures().join("omnihd_variants/manifest.json")).unwrap(),
    )
    .unwrap();
    assert!(manifest["devkit"].as_str().unwrap().contains("d94fcef"));
    // The base as the devkit read it.
    let d = tempfile::tempdir().unwrap();
    let base = Dataset::open(&fixtures().join("omnihd_tiny")).unwrap();
    same_reading("base", &base, &manifest["base_reading"]);
    let variants = manifest["variants"].as_array().unwrap();
    assert!(variants.len() >= 20, "{}", variants.len());
    let (mut loaded, mut refused) = (0, 0);
    for v in variants {
        let name = v["name"].as_str().unwrap();
        let root = d.path().join(name);
        assemble(v, &root);
        let ours = Dataset::open(&root);
        let devkit_loads = v["devkit_loads"].as_bool().unwrap();
        if let Some((_, why)) = MORE_TOLERANT.iter().find(|(n, _)| *n == name) {
            assert!(!devkit_loads, "{name}");
            assert!(ours.is_ok(), "{name} ({why}): {}", ours.err().unwrap());
            continue;
        }
        if devkit_loads {
            let ds = ours.unwrap_or_else(|e| panic!("{name}: the devkit loads it, we refuse: {e}"));
            same_reading(name, &ds, &v["reading"]);
            loaded += 1;
        } else {
            let e = match ours {
                Ok(_) => panic!(
                    "{name}: the devkit refuses it ({}), we load it",
                    v["devkit_error"]
                ),
                Err(e) => e.to_string(),
            };
            assert!(!e.contains('\n'), "{name}: not one line: {e}");
            let changed: Vec<&str> = v["changed"]
                .as_array()
                .unwrap()
                .iter()
                .chain(v["removed"].as_array().unwrap())
                .map(|t| t.as_str().unwrap())
                .collect();
            assert!(
                changed.iter().any(|t| e.contains(&format!("{t}.json"))),
                "{name}: the error does not name the file: {e}"
            );
            eprintln!("{name}: {e}");
            refused += 1;
        }
    }
    eprintln!(
        "{loaded} variants read as the devkit reads them, {refused} refused as it refuses them"
    );
    assert!(loaded >= 9 && refused >= 9, "{loaded} / {refused}");
}

/// The error of a record of the wrong shape names the file, the record (index and token) and
/// the field, on one line.
#[test]
fn a_record_of_the_wrong_shape_is_named_with_its_field() {
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(fixtures().join("omnihd_variants/manifest.json")).unwrap(),
    )
    .unwrap();
    let d = tempfile::tempdir().unwrap();
    for (name, needles) in [
        (
            "timestamp_not_an_int",
            &[
                "sample.json: record 1 (token \"1693714828900000\"), field timestamp: ",
                "1693714828.9e6",
                "int()",
            ][..],
        ),
        (
            "timestamp_null",
            &["sample.json: record 2", "field timestamp: null"],
        ),
        (
            "sample_without_token",
            &[
                "sample.json: record 1",
                "field token: missing field `token`",
            ],
        ),
        (
            "ego_pose_without_scene_token",
            &["ego_pose.json: record 3", "field scene_token"],
        ),
        (
            "box_without_center",
            &["annotations.json: record 2", "field annotations[1].center"],
        ),
        (
            "box_rotation_as_string",
            &[
                "annotations.json: record 0",
                "field annotations[2].rotation.z",
            ],
        ),
        (
            "ids_as_strings",
            &[
                "annotations.json: record 0",
                "field annotations[0].id",
                "string",
            ],
        ),
        ("pose_as_string", &["ego_pose.json: record 0", "field pose"]),
    ] {
        let v = manifest["variants"]
            .as_array()
            .unwrap()
            .iter()
            .find(|v| v["name"] == name)
            .unwrap();
        let root = d.path().join(name);
        assemble(v, &root);
        let e = Dataset::open(&root).err().unwrap().to_string();
        for n in needles {
            assert!(e.contains(n), "{name}: {e:?} does not contain {n:?}");
        }
    }
}
