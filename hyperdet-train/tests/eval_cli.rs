//! `hyperdet eval` end to end: the TruckScenes protocols on the devkit fixtures of
//! `hyperdet-det/tests/fixtures/eval` (numbers held to the devkit's own outputs), the OmniHD
//! protocol on a testkit world with hand-written ego-frame predictions (hand-derived numbers),
//! and the errors of bad input (clear messages, non-zero exit, no panic).

use hyperdet_data::truckscenes::make_token;
use hyperdet_data::truckscenes::testkit::{self, KEY_PERIOD, TinySpec};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn hyperdet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hyperdet"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../hyperdet-det/tests/fixtures/eval")
}

fn eval(data: &Path, split: &str, results: &Path, protocol: &str, extra: &[&str]) -> Output {
    hyperdet()
        .arg("eval")
        .arg("--data")
        .arg(data)
        .args(["--split", split, "--protocol", protocol])
        .arg("--results")
        .arg(results)
        .args(extra)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn close(what: &str, ours: &Value, theirs: &Value) {
    let (a, b) = (ours.as_f64(), theirs.as_f64());
    assert!(
        matches!((a, b), (Some(a), Some(b)) if (a - b).abs() <= 1e-9),
        "{what}: ours {ours}, devkit {theirs}"
    );
}

#[test]
fn truckscenes_protocols_match_devkit_outputs() {
    let dir = fixtures();
    for (protocol, cfg) in [
        ("truckscenes", "cvpr_2024"),
        ("truckscenes-50m", "within_50m"),
    ] {
        for case in ["noisy", "ties", "class_gaps"] {
            let results = dir.join(format!("predictions/{case}.json"));
            let out = eval(
                &dir.join("dataset"),
                "mini_val",
                &results,
                protocol,
                &["--json"],
            );
            assert!(out.status.success(), "{protocol}/{case}: {}", stderr(&out));
            let ours: Value = serde_json::from_slice(&out.stdout).unwrap();
            let exp = read_json(&dir.join(format!("expected/{case}.{cfg}.json")));
            let m = &exp["metrics"];
            close("mAP", &ours["mean_ap"], &m["mean_ap"]);
            close("NDS", &ours["nd_score"], &m["nd_score"]);
            close("NDS", &ours["score"], &m["nd_score"]);
            close(
                "car AP@2",
                &ours["label_aps"]["car"]["2.0"],
                &m["label_aps"]["car"]["2.0"],
            );
            for k in [
                "trans_err",
                "scale_err",
                "orient_err",
                "vel_err",
                "attr_err",
            ] {
                close(k, &ours["tp_errors"][k], &m["tp_errors"][k]);
            }
            assert_eq!(ours["score_name"], "NDS");
            assert_eq!(ours["meta"]["use_radar"], true);
        }
    }
}

#[test]
fn table_and_out_file() {
    let dir = fixtures();
    let tmp = tempfile::tempdir().unwrap();
    let out_path = tmp.path().join("sub/summary.json");
    let results = dir.join("predictions/perfect.json");
    let out = eval(
        &dir.join("dataset"),
        "mini_val",
        &results,
        "truckscenes",
        &["--out", out_path.to_str().unwrap()],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    for needle in [
        "mAP:",
        "NDS:",
        "mATE:",
        "AP@0.5",
        "AP@4",
        "traffic_sign",
        "n/a",
    ] {
        assert!(text.contains(needle), "{needle} missing in\n{text}");
    }
    let written = read_json(&out_path);
    let exp = read_json(&dir.join("expected/perfect.cvpr_2024.json"));
    close("mAP", &written["mean_ap"], &exp["metrics"]["mean_ap"]);
    close("NDS", &written["nd_score"], &exp["metrics"]["nd_score"]);
    assert_eq!(written["cfg"]["dist_th_tp"], 2.0);
    // The table's mAP line is the same number, rounded.
    let map = written["mean_ap"].as_f64().unwrap();
    assert!(text.contains(&format!("mAP: {map:.4}")), "{text}");
}

/// A testkit world (trainval version, split `train`: both scenes) without point files.
fn testkit_world(root: &Path) -> TinySpec {
    let spec = TinySpec {
        version: "v1.2-trainval".into(),
        point_scenes: 0,
        lidar_sweeps: false,
        ..TinySpec::default()
    };
    testkit::write_tiny(root, &spec).unwrap();
    spec
}

/// Predictions equal to the testkit's closed-form objects moved into the ego frame by hand
/// (the testkit ego has no rotation: ego = global - ego position), cars, trucks and
/// pedestrians only (its bicycles carry no rider, its cones and racks have no OmniHD class).
fn perfect_ego_predictions(spec: &TinySpec) -> Value {
    let mut results = serde_json::Map::new();
    for s in 0..spec.scenes {
        for k in 0..spec.keyframes_per_scene {
            let token = make_token(&["sample", &s.to_string(), &k.to_string()]);
            let t = testkit::scene_t0(s) + KEY_PERIOD + k as i64 * KEY_PERIOD;
            let ego = testkit::global_from_ego(spec, s, t);
            let e = [ego.translation.x, ego.translation.y, ego.translation.z];
            let mut boxes = Vec::new();
            for j in 0..12 {
                let (cat, wlh, c, v) = testkit::object(s, j, t);
                let class = match cat {
                    "vehicle.car" => "car",
                    "vehicle.truck" => "large_vehicle",
                    "human.pedestrian.adult" => "pedestrian",
                    _ => continue,
                };
                boxes.push(json!({
                    "sample_token": token,
                    "translation": [c[0] - e[0], c[1] - e[1], c[2] - e[2]],
                    "size": wlh, "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [v[0], v[1]],
                    "detection_name": class, "detection_score": 0.5,
                }));
            }
            results.insert(token, Value::Array(boxes));
        }
    }
    json!({"meta": {"use_radar": true}, "results": results})
}

#[test]
fn omnihd_on_a_truckscenes_format_world() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = testkit_world(tmp.path());
    let results = tmp.path().join("ego.json");
    std::fs::write(&results, perfect_ego_predictions(&spec).to_string()).unwrap();
    let out = eval(tmp.path(), "train", &results, "omnihd", &["--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    // car, large_vehicle and pedestrian found exactly (AP 1, errors 0); rider has no ground
    // truth (AP 0, errors 1): mAP = 3/4, each mean error 1/4, ODS = (4 * 3/4 + 4 * 3/4) / 8.
    for c in ["car", "large_vehicle", "pedestrian"] {
        for t in ["1.0", "2.0", "3.0", "4.0"] {
            let ap = v["label_aps"][c][t].as_f64().unwrap();
            assert!((ap - 1.0).abs() < 1e-12, "{c}@{t}: {ap}");
        }
    }
    assert_eq!(v["label_aps"]["rider"]["1.0"], 0.0);
    let near = |x: &Value, e: f64| (x.as_f64().unwrap() - e).abs() < 1e-9;
    assert!(near(&v["mean_ap"], 0.75), "{}", v["mean_ap"]);
    for k in ["trans_err", "scale_err", "orient_err", "vel_err"] {
        assert!(near(&v["tp_errors"][k], 0.25), "{k}: {}", v["tp_errors"][k]);
    }
    assert!(v["tp_errors"].get("attr_err").is_none());
    assert!(near(&v["NOS"], 0.75) && v["score_name"] == "ODS", "{v}");

    // The same boxes in the global frame are nowhere near: nothing matches.
    let mut global = perfect_ego_predictions(&spec);
    for boxes in global["results"].as_object_mut().unwrap().values_mut() {
        for b in boxes.as_array_mut().unwrap() {
            b["translation"][0] = json!(b["translation"][0].as_f64().unwrap() + 690_000.0);
        }
    }
    std::fs::write(&results, global.to_string()).unwrap();
    let out = eval(tmp.path(), "train", &results, "omnihd", &["--json"]);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["mean_ap"], 0.0);
}

#[test]
fn bad_input_gives_clear_errors() {
    let dir = fixtures();
    let data = dir.join("dataset");
    let tmp = tempfile::tempdir().unwrap();
    let check = |o: &Output, needles: &[&str]| {
        let err = stderr(o);
        assert!(!o.status.success(), "expected failure, got success: {err}");
        assert!(!err.contains("panicked"), "{err}");
        for n in needles {
            assert!(err.contains(n), "{n:?} missing in: {err}");
        }
    };

    // Missing results file: named, with the OS's reason.
    let missing = tmp.path().join("nope.json");
    let o = eval(&data, "mini_val", &missing, "truckscenes", &[]);
    check(&o, &["nope.json", "No such file"]);

    // Not JSON / not a submission: line and column.
    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, "{\"meta\": {}, \"results\": {\"a\": [}\n").unwrap();
    let o = eval(&data, "mini_val", &bad, "truckscenes", &[]);
    check(&o, &["bad.json", "malformed submission JSON at line 1"]);
    std::fs::write(&bad, "{\"results\": {}}").unwrap();
    let o = eval(&data, "mini_val", &bad, "truckscenes", &[]);
    check(&o, &["missing field `meta`"]);

    // Wrong sample set: the perfect predictions on a split they do not cover, and with one
    // sample removed.
    let perfect = dir.join("predictions/perfect.json");
    let mut v = read_json(&perfect);
    let first = v["results"]
        .as_object()
        .unwrap()
        .keys()
        .next()
        .unwrap()
        .clone();
    v["results"].as_object_mut().unwrap().remove(&first);
    let fewer = tmp.path().join("fewer.json");
    std::fs::write(&fewer, v.to_string()).unwrap();
    let o = eval(&data, "mini_val", &fewer, "truckscenes-50m", &[]);
    check(&o, &["predicted samples differ", "1 not predicted", &first]);
    let o = eval(&data, "mini_train", &perfect, "truckscenes", &[]);
    check(
        &o,
        &["predicted samples differ", "not in the evaluated set"],
    );

    // Unknown split, split of another version, unknown protocol.
    let o = eval(&data, "nosuch", &perfect, "truckscenes", &[]);
    check(&o, &["unknown split \"nosuch\""]);
    let o = eval(&data, "val", &perfect, "truckscenes", &[]);
    check(
        &o,
        &["split \"val\" cannot be evaluated on dataset version \"v1.2-mini\""],
    );
    let o = eval(&data, "mini_val", &perfect, "kitti", &[]);
    check(&o, &["invalid value 'kitti'", "truckscenes-50m"]);

    // A NaN score and an unknown class, named with sample and box.
    let mut v = read_json(&perfect);
    v["results"][&first][0]["detection_name"] = json!("tram");
    std::fs::write(&bad, v.to_string()).unwrap();
    let o = eval(&data, "mini_val", &bad, "truckscenes", &[]);
    check(&o, &["unknown class \"tram\"", &first]);
    let text = read_json(&perfect).to_string();
    let nan = text.replacen("\"detection_score\":", "\"detection_score\":NaN,\"x\":", 1);
    std::fs::write(&bad, nan).unwrap();
    let o = eval(&data, "mini_val", &bad, "truckscenes", &[]);
    check(&o, &["detection_score", "not a finite number"]);

    // TruckScenes-protocol boxes (12 classes, 11 attributes) under the OmniHD protocol, whose
    // devkit knows 4 classes and no attribute.
    let o = eval(&data, "mini_val", &perfect, "omnihd", &[]);
    check(
        &o,
        &["omnihd protocol", "unknown attribute \"vehicle.moving\""],
    );

    // A dataset root that is not one.
    let o = eval(tmp.path(), "mini_val", &perfect, "truckscenes", &[]);
    check(&o, &["opening dataset", "no version directory"]);
}
