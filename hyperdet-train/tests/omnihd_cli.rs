//! `hyperdet info` and `hyperdet eval --protocol omnihd` on an OmniHD-format root: the
//! independent tiny fixture of `hyperdet-data/tests/fixtures/omnihd_tiny` (written by
//! `tools/omnihd/make_omnihd_tiny.py`), its expected boxes turned into predictions. Numbers are
//! derived by hand in the comments.

use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn hyperdet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hyperdet"))
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../hyperdet-data/tests/fixtures/omnihd_tiny")
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture().join("expected.json")).unwrap())
        .unwrap()
}

fn eval(results: &Path) -> Output {
    hyperdet()
        .arg("eval")
        .arg("--data")
        .arg(fixture())
        .args(["--split", "train", "--protocol", "omnihd", "--json"])
        .arg("--results")
        .arg(results)
        .output()
        .unwrap()
}

/// One prediction per visible, evaluated ground-truth box of the fixture, exactly on it;
/// `edit(class, box)` may move or drop it (`None`).
fn predictions(mut edit: impl FnMut(&str, Value) -> Option<Value>) -> Value {
    let mut results = serde_json::Map::new();
    for s in expected()["samples"].as_array().unwrap() {
        let token = s["token"].as_str().unwrap();
        let mut boxes = Vec::new();
        for b in s["boxes"].as_array().unwrap() {
            let Some(class) = b["class"].as_str() else {
                continue;
            };
            if b["visibility"] != 1 {
                continue;
            }
            let half = b["yaw"].as_f64().unwrap() / 2.0;
            let v = |k: usize| b["velocity_ego"][k].as_f64().unwrap_or(0.0);
            let p = json!({
                "sample_token": token,
                "translation": b["center"],
                "size": b["wlh"],
                "rotation": [half.cos(), 0.0, 0.0, half.sin()],
                "velocity": [v(0), v(1)],
                "detection_name": class,
                "detection_score": 1.0,
                "attribute_name": "",
            });
            if let Some(p) = edit(class, p) {
                boxes.push(p);
            }
        }
        results.insert(token.into(), Value::Array(boxes));
    }
    json!({"meta": {"use_radar": true}, "results": results})
}

fn near(x: &Value, e: f64) -> bool {
    x.as_f64().is_some_and(|x| (x - e).abs() < 1e-9)
}

#[test]
fn info_on_an_omnihd_root() {
    let out = hyperdet()
        .args(["info", "--json"])
        .arg(fixture())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "omnihd");
    assert_eq!(v["version"], "v1.0-trainval");
    assert_eq!(
        (v["scenes"].as_u64(), v["keyframes"].as_u64()),
        (Some(1), Some(3))
    );
    // Boxes: suv x3, pedestrian x2, bus x2, rider x3, cyclist x1 (not evaluated).
    assert_eq!(v["annotations"], 11);
    let per = &v["annotations_per_class"];
    assert_eq!(
        (
            &per["car"],
            &per["pedestrian"],
            &per["large_vehicle"],
            &per["rider"]
        ),
        (&json!(3), &json!(2), &json!(2), &json!(3))
    );
    assert_eq!(per.as_object().unwrap().len(), 4);
    assert_eq!(v["unmapped_categories"]["cyclist"], 1);
    // Six radars (5 readings each) and the LiDAR (5 readings, 3 of them keyframes).
    let sensors = v["sensors"].as_array().unwrap();
    assert_eq!(sensors.len(), 7);
    let lidar = sensors
        .iter()
        .find(|s| s["channel"] == "lidar_top_compensation")
        .unwrap();
    assert_eq!(
        (&lidar["keyframes"], &lidar["sweeps"]),
        (&json!(3), &json!(2))
    );
    assert_eq!(v["splits"]["train"], 1);
    let out = hyperdet().arg("info").arg(fixture()).output().unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("omnihd")
            && text.contains("large_vehicle")
            && text.contains("radar_left_back"),
        "{text}"
    );
}

#[test]
fn perfect_predictions_score_map_one() {
    let tmp = tempfile::tempdir().unwrap();
    let results = tmp.path().join("perfect.json");
    std::fs::write(&results, predictions(|_, p| Some(p)).to_string()).unwrap();
    let out = eval(&results);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(near(&v["mean_ap"], 1.0), "{}", v["mean_ap"]);
    for k in ["trans_err", "scale_err", "orient_err"] {
        assert!(near(&v["tp_errors"][k], 0.0), "{k}: {}", v["tp_errors"][k]);
    }
    assert_eq!(v["score_name"], "ODS");
}

#[test]
fn hand_computed_case() {
    // car, rider: exact (AP 1 at every threshold). pedestrian: its one visible box (sample 0;
    // the sample-1 box has visibility 0 and is not evaluated) predicted 1.5 m off: matched at
    // 2, 3, 4 m, not at 1 m -> AP 3/4, translation error 1.5. large_vehicle: not predicted ->
    // AP 0. mAP = (1 + 3/4 + 0 + 1) / 4 = 0.6875. A car far outside the region (x = 70 m) with
    // a lower score would cost car precision if it were not filtered.
    let mut pred = predictions(|class, mut p| match class {
        "large_vehicle" => None,
        "pedestrian" => {
            p["translation"][0] = json!(p["translation"][0].as_f64().unwrap() + 1.5);
            Some(p)
        }
        _ => Some(p),
    });
    let first = pred["results"]
        .as_object()
        .unwrap()
        .keys()
        .next()
        .unwrap()
        .clone();
    let mut far = pred["results"][&first][0].clone();
    far["translation"] = json!([70.0, 0.0, 1.0]);
    far["detection_name"] = json!("car");
    far["detection_score"] = json!(0.5);
    pred["results"][&first].as_array_mut().unwrap().push(far);
    let tmp = tempfile::tempdir().unwrap();
    let results = tmp.path().join("hand.json");
    std::fs::write(&results, pred.to_string()).unwrap();
    let out = eval(&results);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(near(&v["mean_ap"], 0.6875), "{}", v["mean_ap"]);
    let ap = &v["label_aps"];
    assert!(near(&ap["pedestrian"]["1.0"], 0.0) && near(&ap["pedestrian"]["2.0"], 1.0));
    assert!(near(&ap["large_vehicle"]["4.0"], 0.0) && near(&ap["car"]["1.0"], 1.0));
    assert!(
        near(&v["label_tp_errors"]["pedestrian"]["trans_err"], 1.5),
        "{}",
        v["label_tp_errors"]
    );
    assert!(near(&v["label_tp_errors"]["car"]["trans_err"], 0.0));
}

/// The synthetic OmniHD-Scenes world end to end through the CLI: `synth --format omnihd` ->
/// `info` (format omnihd, its four classes) -> `stats` -> `refine` -> `quality` -> a few
/// `train-det` steps on the refine cache -> `detect` -> `eval --protocol omnihd` (finite mAP
/// and ODS; ODS = (4 mAP + sum of the four TP scores) / 8 checked from the printed parts).
#[test]
fn synthetic_omnihd_world_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("omnihd_smoke");
    let run = |args: &[&str]| -> Output {
        let o = hyperdet().args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        o
    };
    let r = root.to_str().unwrap();
    run(&[
        "synth", "--preset", "smoke", "--format", "omnihd", "--out", r, "--quiet",
    ]);

    let v: Value = serde_json::from_slice(&run(&["info", "--json", r]).stdout).unwrap();
    assert_eq!(v["format"], "omnihd");
    assert_eq!(v["version"], "v1.0-trainval");
    assert_eq!(
        (v["scenes"].as_u64(), v["keyframes"].as_u64()),
        (Some(2), Some(12))
    );
    let classes: Vec<&str> = v["annotations_per_class"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(classes, ["car", "large_vehicle", "pedestrian", "rider"]);
    assert!(v["annotations_per_class"]["car"].as_u64().unwrap() > 0);
    assert_eq!(v["sensors"].as_array().unwrap().len(), 7);
    assert_eq!(
        (v["splits"]["train"].as_u64(), v["splits"]["val"].as_u64()),
        (Some(1), Some(1))
    );

    // stats reads the .bin files and measures box distances from lidar_top_compensation.
    let s: Value = serde_json::from_slice(&run(&["stats", r, "--json"]).stdout).unwrap();
    let s = &s["stats"];
    assert_eq!(s["format"], "omnihd");
    assert_eq!(s["radar_channels"], 6);
    assert!(s["returns_per_sensor_per_sweep"].as_f64().unwrap() > 10.0);
    assert!(s["lidar_points_per_keyframe"].as_f64().unwrap() > 1000.0);
    assert!(s["boxes_with_radar_return"]["r0_50"].as_f64().unwrap() > 0.0);

    let cache = dir.path().join("cache");
    let o = run(&["refine", r, "--out", cache.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("12 written"));
    let q: Value = serde_json::from_slice(&run(&["quality", r, "--json"]).stdout).unwrap();
    for stage in ["accumulated", "validated", "compensated"] {
        assert!(q["report"][stage]["returns"].as_u64().unwrap() > 0, "{q}");
        assert!(q["report"][stage]["boxes"].as_u64().unwrap() > 0, "{q}");
        let f = q[stage]["f_score"].as_f64().unwrap();
        assert!(f > 0.0 && f <= 1.0, "{q}");
    }
    assert_eq!(q["report"]["keyframes"], 12);

    // A few training steps of the smoke config on the refine cache.
    let cfg_text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/omnihd_smoke.toml"),
    )
    .unwrap()
    .replace("epochs = 20", "epochs = 1")
    .replace(
        "input = \"refined\"",
        &format!("input = \"refined\"\ncache = {:?}", cache.to_str().unwrap()),
    );
    let cfg = dir.path().join("omnihd_smoke.toml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let (c, runs) = (cfg.to_str().unwrap(), dir.path().join("runs"));
    let o = run(&[
        "train-det",
        c,
        "--data",
        r,
        "--out-dir",
        runs.to_str().unwrap(),
    ]);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("omnihd_smoke: 3 steps"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ck = runs.join("omnihd_smoke/checkpoint.hdck");
    let preds = dir.path().join("preds.json");
    run(&[
        "detect",
        "--config",
        c,
        "--checkpoint",
        ck.to_str().unwrap(),
        "--data",
        r,
        "--split",
        "val",
        "--out",
        preds.to_str().unwrap(),
    ]);
    // Ego-frame predictions for every val keyframe, without attributes.
    let p: Value = serde_json::from_slice(&std::fs::read(&preds).unwrap()).unwrap();
    assert_eq!(p["results"].as_object().unwrap().len(), 6);

    let o = hyperdet()
        .arg("eval")
        .args([
            "--data",
            r,
            "--split",
            "val",
            "--protocol",
            "omnihd",
            "--json",
        ])
        .arg("--results")
        .arg(&preds)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = e["mean_ap"].as_f64().unwrap();
    let ods = e["score"].as_f64().unwrap();
    assert!(m.is_finite() && (0.0..=1.0).contains(&m), "{e}");
    assert!(ods.is_finite() && (0.0..=1.0).contains(&ods), "{e}");
    assert_eq!(e["score_name"], "ODS");
    // The four TP metrics (translation, scale, orientation, velocity), no attribute.
    let tp = e["tp_scores"].as_object().unwrap();
    assert_eq!(tp.len(), 4, "{e}");
    let tp_score: f64 = tp.values().map(|v| v.as_f64().unwrap()).sum();
    assert!((ods - (4.0 * m + tp_score) / 8.0).abs() < 1e-9, "{e}");
    // `detect` + `eval --protocol omnihd` on the final checkpoint gives what `train-det`'s own
    // evaluation at the end of the run wrote: the same submission and the same metrics.
    let trained: Value =
        serde_json::from_slice(&std::fs::read(runs.join("omnihd_smoke/metrics_val.json")).unwrap())
            .unwrap();
    // Within 1e-12, not bit for bit: `eval` prints its summary after parsing it back with
    // serde_json, whose default float parser can move the last bit (0.011679823156822785 was
    // printed as 0.01167982315682274).
    let near = |a: &Value, b: &Value| (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-12;
    assert!(near(&trained["mean_ap"], &e["mean_ap"]), "{trained}");
    assert!(near(&trained["score"], &e["score"]), "{trained}");
    for k in ["trans_err", "scale_err", "orient_err", "vel_err"] {
        assert!(near(&trained["tp_scores"][k], &e["tp_scores"][k]), "{k}");
    }
    let own: Value =
        serde_json::from_slice(&std::fs::read(runs.join("omnihd_smoke/results_val.json")).unwrap())
            .unwrap();
    assert_eq!(
        own["results"], p["results"],
        "train-det's and detect's boxes differ"
    );
}

/// The OmniHD experiment configs parse, train the four OmniHD classes, evaluate with the OmniHD
/// protocol and their grid covers its region (|x| <= 60 m, |y| <= 40 m).
#[test]
fn omnihd_experiment_configs_name_the_four_classes() {
    for name in ["omnihd_smoke", "omnihd_mini_single", "omnihd_mini_refined"] {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../experiments/{name}.toml"));
        let cfg = hyperdet_train::det::ExperimentConfig::load(&path).unwrap();
        let mut classes: Vec<&str> = cfg
            .model
            .class_groups
            .iter()
            .flatten()
            .map(String::as_str)
            .collect();
        classes.sort_unstable();
        assert_eq!(
            classes,
            ["car", "large_vehicle", "pedestrian", "rider"],
            "{name}"
        );
        assert_eq!(cfg.eval.protocol.name(), "omnihd", "{name}");
        let r = cfg.model.grid.range;
        assert!(
            r[0] <= -60.0 && r[3] >= 60.0 && r[1] <= -40.0 && r[4] >= 40.0,
            "{name}: {r:?}"
        );
        assert_eq!(cfg.data.val_split, "val");
    }
}
