//! Parity with the official truckscenes-devkit 1.2.0: every number of its metrics summary, for
//! every prediction case of `tests/fixtures/eval` under both the official configuration and the
//! paper's "within 50 m" one, and the number of boxes per sample its filters keep.
//!
//! The fixtures (a small TruckScenes-format dataset, the submissions and the devkit's outputs)
//! are produced by `tools/fixtures/eval_devkit_fixtures.py` with the devkit itself; NaN is
//! stored as null there. `testkit/` holds a second dataset, written by this project (the
//! testkit world), with a submission and the devkit's outputs on it.

use hyperdet_data::Dataset;
use hyperdet_det::eval::{
    DetectionConfig, Submission, Summary, TpMetric, evaluate_truckscenes, prepare_truckscenes,
};
use serde_json::Value;
use std::path::{Path, PathBuf};

const CASES: [&str; 8] = [
    "perfect",
    "noisy",
    "random",
    "ties",
    "empty_samples",
    "class_gaps",
    "large_errors",
    "attrs_orient",
];
const TOL: f64 = 1e-9;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/eval")
}

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn configs() -> [(&'static str, DetectionConfig); 2] {
    [
        ("cvpr_2024", DetectionConfig::truckscenes_cvpr_2024()),
        ("within_50m", DetectionConfig::truckscenes_within_50m()),
    ]
}

/// Compares our value with the devkit's (null = NaN), recording a readable mismatch.
fn check(errors: &mut Vec<String>, what: &str, ours: f64, theirs: &Value) {
    let ok = match theirs {
        Value::Null => ours.is_nan(),
        v => v
            .as_f64()
            .is_some_and(|t| (ours - t).abs() <= TOL && !ours.is_nan()),
    };
    if !ok {
        errors.push(format!("{what}: ours {ours:?}, devkit {theirs}"));
    }
}

/// Keys of our summary JSON that the devkit's file lacks by design: the score under a
/// devkit-independent name beside its name (the devkit's key, `nd_score`, is there too) and
/// the timing (`eval_devkit_fixtures.py` drops the devkit's `eval_time`).
const OURS_ONLY: [&str; 3] = ["score", "score_name", "eval_time"];

/// The two JSON trees have the same shape: at every level the same object keys (both ways)
/// and the same array lengths, so a metric missing on either side fails (indexing a missing
/// key gives null, which would otherwise pass for NaN).
fn same_keys(path: &str, ours: &Value, theirs: &Value, errors: &mut Vec<String>) {
    match (ours, theirs) {
        (Value::Object(a), Value::Object(b)) => {
            for k in a.keys().filter(|k| !b.contains_key(*k)) {
                errors.push(format!("{path}/{k}: ours only"));
            }
            for k in b.keys().filter(|k| !a.contains_key(*k)) {
                errors.push(format!("{path}/{k}: devkit only"));
            }
            for (k, v) in a {
                if let Some(w) = b.get(k) {
                    same_keys(&format!("{path}/{k}"), v, w, errors);
                }
            }
        }
        (Value::Array(a), Value::Array(b)) => {
            if a.len() != b.len() {
                errors.push(format!("{path}: {} items, devkit {}", a.len(), b.len()));
            }
            for (i, (v, w)) in a.iter().zip(b).enumerate() {
                same_keys(&format!("{path}/{i}"), v, w, errors);
            }
        }
        (Value::Object(_) | Value::Array(_), _) | (_, Value::Object(_) | Value::Array(_)) => {
            errors.push(format!("{path}: ours {ours}, devkit {theirs}"));
        }
        _ => {}
    }
}

fn compare(s: &Summary, m: &Value, errors: &mut Vec<String>) {
    let mut ours: Value = serde_json::from_str(&s.to_json_pretty()).unwrap();
    for k in OURS_ONLY {
        assert!(
            ours.as_object_mut().unwrap().remove(k).is_some(),
            "summary key {k}"
        );
    }
    // `cfg` is the configuration, not a metric: ours is the project's (more general) config
    // type, compared value by value in `fixture_configs_are_our_presets`.
    let mut theirs = m.clone();
    for v in [&mut ours, &mut theirs] {
        assert!(v.as_object_mut().unwrap().remove("cfg").is_some(), "cfg");
    }
    same_keys("metrics", &ours, &theirs, errors);
    check(errors, "mean_ap", s.mean_ap, &m["mean_ap"]);
    check(errors, "nd_score", s.score, &m["nd_score"]);
    let label_aps = m["label_aps"].as_object().expect("label_aps");
    assert_eq!(label_aps.len(), s.classes.len(), "number of classes");
    for c in &s.classes {
        let theirs = &m["label_aps"][&c.name];
        assert_eq!(
            theirs.as_object().map(|o| o.len()),
            Some(c.ap.len()),
            "thresholds of {}",
            c.name
        );
        for (t, ap) in &c.ap {
            check(
                errors,
                &format!("AP {} @{t}", c.name),
                *ap,
                &theirs[format!("{t:?}")],
            );
        }
        check(
            errors,
            &format!("mean AP {}", c.name),
            c.mean_ap,
            &m["mean_dist_aps"][&c.name],
        );
        for (metric, e) in &c.tp_errors {
            check(
                errors,
                &format!("{} {}", metric.key(), c.name),
                *e,
                &m["label_tp_errors"][&c.name][metric.key()],
            );
        }
    }
    for (metric, e) in &s.tp_errors {
        check(
            errors,
            &format!("mean {}", metric.key()),
            *e,
            &m["tp_errors"][metric.key()],
        );
    }
    for (metric, e) in &s.tp_scores {
        check(
            errors,
            &format!("score {}", metric.key()),
            *e,
            &m["tp_scores"][metric.key()],
        );
    }
    assert_eq!(s.tp_errors.len(), TpMetric::ALL.len());
}

#[test]
fn matches_devkit_on_every_case_and_config() {
    let dir = fixtures();
    let ds = Dataset::open(&dir.join("dataset")).expect("fixture dataset opens");
    let mut errors = Vec::new();
    let mut compared = 0;
    for case in CASES {
        let sub = Submission::read(&dir.join(format!("predictions/{case}.json")))
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        for (cname, cfg) in configs() {
            let exp = read_json(&dir.join(format!("expected/{case}.{cname}.json")));
            let mut errs = Vec::new();

            // The filters keep the same boxes per sample.
            let (gt, pred) = prepare_truckscenes(&ds, "mini_val", &sub, &cfg).unwrap();
            for (kind, boxes) in [("gt", &gt), ("pred", &pred)] {
                let counts = exp["filtered_counts"][kind].as_object().unwrap();
                assert_eq!(counts.len(), boxes.len(), "{case}/{cname}: {kind} samples");
                for (token, n) in counts {
                    let ours = boxes.get(token).len() as u64;
                    if Some(ours) != n.as_u64() {
                        errs.push(format!(
                            "{kind} boxes kept in {token}: ours {ours}, devkit {n}"
                        ));
                    }
                }
            }

            let s = evaluate_truckscenes(&ds, "mini_val", &sub, &cfg).unwrap();
            compare(&s, &exp["metrics"], &mut errs);
            compared += 1;
            errors.extend(errs.into_iter().map(|e| format!("{case}/{cname}: {e}")));
        }
    }
    assert_eq!(compared, CASES.len() * 2);
    assert!(
        errors.is_empty(),
        "{} mismatches:\n{}",
        errors.len(),
        errors.join("\n")
    );
}

/// The same on a dataset written by this project: the testkit world with a 60-box-per-sample
/// submission (`examples/eval_testkit_data.rs`), scored by the devkit with only its split
/// lookup pointed at the world's `splits.json` (`eval_devkit_fixtures.py --testkit`).
#[test]
fn matches_devkit_on_project_written_world() {
    let dir = fixtures().join("testkit");
    let ds = Dataset::open(&dir.join("dataset")).expect("testkit fixture opens");
    let sub = Submission::read(&dir.join("predictions.json")).unwrap();
    assert!(
        sub.results.num_boxes() >= 400,
        "{}",
        sub.results.num_boxes()
    );
    let mut errors = Vec::new();
    for (cname, cfg) in configs() {
        let exp = read_json(&dir.join(format!("expected.{cname}.json")));
        let (gt, pred) = prepare_truckscenes(&ds, "mini_val", &sub, &cfg).unwrap();
        for (kind, boxes) in [("gt", &gt), ("pred", &pred)] {
            let counts = exp["filtered_counts"][kind].as_object().unwrap();
            assert_eq!(counts.len(), boxes.len(), "{cname}: {kind} samples");
            for (token, n) in counts {
                assert_eq!(
                    Some(boxes.get(token).len() as u64),
                    n.as_u64(),
                    "{cname} {kind} {token}"
                );
            }
        }
        let s = evaluate_truckscenes(&ds, "mini_val", &sub, &cfg).unwrap();
        let mut errs = Vec::new();
        compare(&s, &exp["metrics"], &mut errs);
        errors.extend(errs.into_iter().map(|e| format!("testkit/{cname}: {e}")));
        // A non-trivial case: something found, something missed.
        assert!(
            s.mean_ap > 0.05 && s.mean_ap < 0.95,
            "{cname}: mAP {}",
            s.mean_ap
        );
    }
    assert!(
        errors.is_empty(),
        "{} mismatches:\n{}",
        errors.len(),
        errors.join("\n")
    );
}

#[test]
fn fixture_configs_are_our_presets() {
    // The devkit serialisation of the two configs the expected files were made with.
    let dir = fixtures();
    for (cname, cfg) in configs() {
        let dev = read_json(&dir.join(format!("configs/{cname}.json")));
        let ranges = dev["class_range"].as_object().unwrap();
        let ours: Vec<(String, f64)> = cfg
            .class_range
            .iter()
            .map(|(c, r)| match r {
                hyperdet_det::eval::ClassRange::Radius(v) => (c.clone(), *v),
                other => panic!("{other:?}"),
            })
            .collect();
        let theirs: Vec<(String, f64)> = ranges
            .iter()
            .map(|(c, v)| (c.clone(), v.as_f64().unwrap()))
            .collect();
        let mut sorted_ours = ours.clone();
        sorted_ours.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(sorted_ours, theirs, "{cname} class ranges");
        let ths: Vec<f64> = dev["dist_ths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(ths, cfg.dist_ths);
        assert_eq!(dev["dist_th_tp"].as_f64(), Some(cfg.dist_th_tp));
        assert_eq!(dev["min_recall"].as_f64(), Some(cfg.min_recall));
        assert_eq!(dev["min_precision"].as_f64(), Some(cfg.min_precision));
        assert_eq!(
            dev["max_boxes_per_sample"].as_u64(),
            Some(cfg.max_boxes_per_sample as u64)
        );
        assert_eq!(dev["mean_ap_weight"].as_f64(), Some(cfg.mean_ap_weight));
    }
}

#[test]
fn rejects_bad_submissions_with_typed_errors() {
    use hyperdet_det::eval::EvalError;
    let dir = fixtures();
    let ds = Dataset::open(&dir.join("dataset")).unwrap();
    let cfg = DetectionConfig::truckscenes_cvpr_2024();
    let good = Submission::read(&dir.join("predictions/perfect.json")).unwrap();

    // A sample of the split left out.
    let mut missing = Submission::new(good.meta.clone());
    for (t, b) in good.results.iter().skip(1) {
        missing.results.add_boxes(t, b.to_vec());
    }
    let e = evaluate_truckscenes(&ds, "mini_val", &missing, &cfg).unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::SampleSetMismatch {
                missing_count: 1,
                extra_count: 0,
                ..
            }
        ),
        "{e}"
    );

    // A sample outside the split.
    let mut extra = good.clone();
    extra.results.add_boxes("not-a-sample", []);
    let e = evaluate_truckscenes(&ds, "mini_val", &extra, &cfg).unwrap_err();
    assert!(
        matches!(e, EvalError::SampleSetMismatch { extra_count: 1, .. }),
        "{e}"
    );

    // 501 boxes in one sample.
    let mut many = good.clone();
    let (t0, b0) = {
        let (t, b) = good.results.iter().next().unwrap();
        (t.to_string(), b[0].clone())
    };
    many.results.add_boxes(&t0, vec![b0.clone(); 501]);
    let e = evaluate_truckscenes(&ds, "mini_val", &many, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::TooManyBoxes { .. }), "{e}");

    // A NaN score and an unknown class, each named with its sample.
    for (field, edit) in [
        (
            "detection_score",
            Box::new(|b: &mut hyperdet_det::eval::EvalBox| b.detection_score = f64::NAN)
                as Box<dyn Fn(&mut hyperdet_det::eval::EvalBox)>,
        ),
        (
            "detection_name",
            Box::new(|b: &mut hyperdet_det::eval::EvalBox| b.detection_name = "tram".into()),
        ),
    ] {
        let mut bad = Submission::new(good.meta.clone());
        for (k, (t, b)) in good.results.iter().enumerate() {
            let mut b = b.to_vec();
            if k == 0 {
                edit(&mut b[0]);
            }
            bad.results.add_boxes(t, b);
        }
        let e = evaluate_truckscenes(&ds, "mini_val", &bad, &cfg).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(&t0) && msg.contains(field), "{field}: {msg}");
    }

    // Splits the devkit refuses.
    let e = evaluate_truckscenes(&ds, "val", &good, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::SplitVersionMismatch { .. }), "{e}");
    let e = evaluate_truckscenes(&ds, "nope", &good, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::UnknownSplit { .. }), "{e}");
}

#[test]
fn summary_serialises_and_renders() {
    let dir = fixtures();
    let ds = Dataset::open(&dir.join("dataset")).unwrap();
    let sub = Submission::read(&dir.join("predictions/noisy.json")).unwrap();
    let s = evaluate_truckscenes(
        &ds,
        "mini_val",
        &sub,
        &DetectionConfig::truckscenes_cvpr_2024(),
    )
    .unwrap();
    let v: Value = serde_json::from_str(&s.to_json_pretty()).unwrap();
    assert_eq!(v["score_name"], "NDS");
    assert_eq!(v["label_aps"]["car"]["0.5"].as_f64(), s.ap("car", 0.5));
    // Excluded metrics are NaN, written as null.
    assert!(v["label_tp_errors"]["traffic_cone"]["attr_err"].is_null());
    let keys: Vec<&String> = v["label_aps"].as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 12);
    let table = s.render();
    assert!(
        table.contains("NDS:") && table.contains("traffic_sign"),
        "{table}"
    );
    assert!(table.contains("AP@0.5") && table.contains("n/a"), "{table}");
}
