//! The OmniHD-Scenes protocol (ODS, the `newscenes_devkit`'s "NOS") on hand-computed cases.
//!
//! No installable OmniHD devkit exists, so the expected numbers here are derived by hand from
//! its reference code (`newscenes_devkit/eval/detection/{algo,data_classes,evaluate}.py`,
//! `eval/common/loaders.py`, config `detection_newsc_config_final.json`): thresholds 1/2/3/4 m,
//! TP errors at 3 m, the ego-frame region |x| <= 60, |y| <= 40 (bounds included), boxes kept
//! only with `visibility == 1` (predictions too; absent = 1), four classes, four TP errors
//! (no attribute) and `ODS = (4 mAP + sum of the four TP scores) / 8`. Every expected value is
//! written as the closed form it comes from (sums over the 101 recall points), not computed by
//! the code under test.

use hyperdet_det::eval::{
    DetectionConfig, EvalBox, EvalBoxes, EvalError, TpMetric, evaluate_omnihd, prepare_omnihd,
};
use std::f64::consts::FRAC_PI_2;

const TOL: f64 = 1e-12;

fn yaw_q(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

fn size_of(class: &str) -> [f64; 3] {
    match class {
        "car" => [2.0, 4.0, 1.5],
        "large_vehicle" => [2.5, 10.0, 3.5],
        "rider" => [0.8, 1.8, 1.7],
        _ => [0.7, 0.7, 1.75],
    }
}

/// A ground-truth box (score -1) in the ego frame.
fn gt(s: &str, class: &str, x: f64, y: f64, vis: Option<i64>) -> EvalBox {
    let mut b = EvalBox::new(s, [x, y, 0.9], size_of(class), yaw_q(0.0), class);
    b.visibility = vis;
    b
}

/// A prediction in the ego frame.
fn pred(s: &str, class: &str, x: f64, y: f64, score: f64) -> EvalBox {
    let mut b = gt(s, class, x, y, None);
    b.detection_score = score;
    b
}

fn close(what: &str, ours: f64, expected: f64) {
    assert!(
        (ours - expected).abs() <= TOL,
        "{what}: ours {ours:?}, expected {expected:?}"
    );
}

/// Sum of `f(i)` over the recall points `i / 100`, i = a..=b.
fn sum_pts(a: usize, b: usize, f: impl Fn(f64) -> f64) -> f64 {
    (a..=b).map(|i| f(i as f64 / 100.0)).sum()
}

/// One sample exercising every part of the protocol:
///
/// * car: one GT at (10, 0) with velocity (3, 4); one prediction 2.5 m away (a match at 3 and
///   4 m only) with length 5 instead of 4, heading turned by pi/2 and zero velocity.
/// * pedestrian: GT P1 (5, 5), P2 (60, 40) on the region's corner (kept), P3 (60.5, 0) outside
///   (dropped), P4 (20, -10) with visibility 0 (dropped), so npos = 2. Predictions, by score:
///   e 0.95 exactly on P1 but visibility 0 (dropped); a 0.9 on the dropped P4 (a false
///   positive); c 0.85 at (60.5, 0) outside the region (dropped: had it stayed, it would be a
///   false positive ahead of b); b 0.8 at 0.5 m from P1; d 0.6 at 1.5 m from P2 with velocity
///   error 2 m/s and heading error 0.3 rad.
/// * large_vehicle: one prediction, no GT. rider: nothing.
fn hand_case() -> (EvalBoxes, EvalBoxes) {
    let s = "s1";
    let mut g = EvalBoxes::new();
    let mut car = gt(s, "car", 10.0, 0.0, Some(1));
    car.velocity = [3.0, 4.0];
    g.add_boxes(
        s,
        [
            car,
            gt(s, "pedestrian", 5.0, 5.0, Some(1)),
            gt(s, "pedestrian", 60.0, 40.0, Some(1)),
            gt(s, "pedestrian", 60.5, 0.0, Some(1)),
            gt(s, "pedestrian", 20.0, -10.0, Some(0)),
        ],
    );
    let mut p = EvalBoxes::new();
    let mut c = pred(s, "car", 12.5, 0.0, 0.7);
    c.size = [2.0, 5.0, 1.5];
    c.rotation = yaw_q(FRAC_PI_2);
    let mut e = pred(s, "pedestrian", 5.0, 5.0, 0.95);
    e.visibility = Some(0);
    let mut d = pred(s, "pedestrian", 58.5, 40.0, 0.6);
    d.velocity = [2.0, 0.0];
    d.rotation = yaw_q(0.3);
    p.add_boxes(
        s,
        [
            c,
            e,
            pred(s, "pedestrian", 20.0, -10.0, 0.9),
            pred(s, "pedestrian", 60.5, 0.0, 0.85),
            pred(s, "pedestrian", 5.5, 5.0, 0.8),
            d,
            pred(s, "large_vehicle", 30.0, 30.0, 0.5),
        ],
    );
    (g, p)
}

#[test]
fn hand_case_filters_region_and_visibility() {
    let cfg = DetectionConfig::omnihd();
    let (g, p) = hand_case();
    let (g, p) = prepare_omnihd(&g, &p, &cfg).unwrap();
    // GT: the car, P1, P2. Predictions: the car, a, b, d and the large vehicle.
    assert_eq!(g.get("s1").len(), 3);
    assert_eq!(p.get("s1").len(), 5);
    let kept: Vec<f64> = p.get("s1").iter().map(|b| b.detection_score).collect();
    assert_eq!(kept, vec![0.7, 0.9, 0.8, 0.6, 0.5]);
}

#[test]
fn hand_case_ods() {
    let cfg = DetectionConfig::omnihd();
    let (g, p) = hand_case();
    let s = evaluate_omnihd(&g, &p, &cfg).unwrap();
    assert_eq!(s.score_name, "ODS");

    // Car: 2.5 m is not below 1 or 2 m (no match: AP 0), below 3 and 4 m (one TP of one GT:
    // precision 1 at every recall point, AP 1).
    for (t, ap) in [(1.0, 0.0), (2.0, 0.0), (3.0, 1.0), (4.0, 1.0)] {
        close(&format!("car AP@{t}"), s.ap("car", t).unwrap(), ap);
    }
    let car_ap = 0.5;

    // Pedestrian at 1 m, visiting a (FP), b (TP), d (FP, 1.5 m): recall 0, 1/2, 1/2 and
    // precision 0, 1/2, 1/3. np.interp: p(r) = r below 1/2, 1/3 at r = 1/2 (the last of the
    // repeated recall), 0 above (right = 0).
    // AP = [sum_{i=11}^{49} (i/100 - 0.1) + (1/3 - 0.1)] / 90 / 0.9 = (7.8 + 7/30) / 81.
    let ap1 = (sum_pts(11, 49, |r| r - 0.1) + (1.0 / 3.0 - 0.1)) / 81.0;
    close("closed form", ap1, (7.8 + 7.0 / 30.0) / 81.0);
    close("pedestrian AP@1", s.ap("pedestrian", 1.0).unwrap(), ap1);
    // At 2, 3 and 4 m d matches P2: recall 0, 1/2, 1 and precision 0, 1/2, 2/3, so
    // p(r) = r up to 1/2, then 1/2 + (r - 1/2) / 3.
    // AP = [sum_{i=11}^{50} (i/100 - 0.1) + sum_{i=51}^{100} (0.4 + (i - 50)/300)] / 81
    //    = (8.2 + 24.25) / 81.
    let ap2 = (sum_pts(11, 50, |r| r - 0.1) + sum_pts(51, 100, |r| 0.4 + (r - 0.5) / 3.0)) / 81.0;
    close("closed form", ap2, 32.45 / 81.0);
    for t in [2.0, 3.0, 4.0] {
        close(
            &format!("pedestrian AP@{t}"),
            s.ap("pedestrian", t).unwrap(),
            ap2,
        );
    }
    let ped_ap = (ap1 + 3.0 * ap2) / 4.0;
    close(
        "pedestrian mean AP",
        s.class("pedestrian").unwrap().mean_ap,
        ped_ap,
    );
    for c in ["rider", "large_vehicle"] {
        for t in [1.0, 2.0, 3.0, 4.0] {
            assert_eq!(s.ap(c, t), Some(0.0), "{c}@{t}");
        }
    }
    let map = (car_ap + ped_ap) / 4.0;
    close("mAP", s.mean_ap, map);

    // TP errors at 3 m. Car: its one match, at every recall point it reaches.
    let car_err = [2.5, 1.0 - 12.0 / 15.0, FRAC_PI_2, 5.0];
    // Pedestrian: matches b (error e_b) then d (e_d). Confidence on the recall points:
    // 0.9 - 0.2 r up to r = 1/2 (0.8 there), then 0.8 - 0.4 (r - 1/2) down to 0.6. The running
    // mean [e_b, (e_b + e_d)/2] is resampled at those confidences: e_b where the confidence is
    // >= 0.8 (r <= 1/2), then linear in the confidence between 0.8 and 0.6, which is
    // e_b + (e_d - e_b) (r - 1/2) for r in (1/2, 1]. The error is the mean over i = 11..=100.
    let ped = |eb: f64, ed: f64| {
        (sum_pts(11, 50, |_| eb) + sum_pts(51, 100, |r| eb + (ed - eb) * (r - 0.5))) / 90.0
    };
    let ped_err = [ped(0.5, 1.5), 0.0, ped(0.0, 0.3), ped(0.0, 2.0)];
    close("closed form trans", ped_err[0], 57.75 / 90.0);
    close("closed form orient", ped_err[2], 0.15 * 25.5 / 90.0);
    close("closed form vel", ped_err[3], 25.5 / 90.0);
    let metrics = [
        TpMetric::Translation,
        TpMetric::Scale,
        TpMetric::Orientation,
        TpMetric::Velocity,
    ];
    assert_eq!(
        s.tp_errors.iter().map(|e| e.0).collect::<Vec<_>>(),
        metrics.to_vec(),
        "four TP metrics, no attribute"
    );
    let mut scores = 0.0;
    for (k, m) in metrics.into_iter().enumerate() {
        close(
            &format!("car {m:?}"),
            s.tp_error("car", m).unwrap(),
            car_err[k],
        );
        close(
            &format!("pedestrian {m:?}"),
            s.tp_error("pedestrian", m).unwrap(),
            ped_err[k],
        );
        // Classes without ground truth: error 1.
        assert_eq!(s.tp_error("rider", m), Some(1.0));
        assert_eq!(s.tp_error("large_vehicle", m), Some(1.0));
        let mean = (car_err[k] + ped_err[k] + 2.0) / 4.0;
        close(&format!("mean {m:?}"), s.mean_tp_error(m).unwrap(), mean);
        scores += (1.0 - mean).max(0.0);
    }
    // Translation (1.285...) and velocity (1.82...) errors exceed 1: their scores are 0.
    close(
        "scores",
        scores,
        (1.0 - 0.55) + (1.0 - (FRAC_PI_2 + 0.0425 + 2.0) / 4.0),
    );
    close("ODS", s.score, (4.0 * map + scores) / 8.0);
    let v: serde_json::Value = serde_json::from_str(&s.to_json_pretty()).unwrap();
    assert_eq!(v["NOS"].as_f64(), Some(s.score));
    assert!(v["label_tp_errors"]["car"].get("attr_err").is_none());
}

/// Every class present in two samples and predicted exactly: mAP 1, every error 0, ODS 1.
/// Then every length halved (scale IoU 1/2, error 1/2 for each class): ODS = (4 + 3 + 1/2)/8,
/// where NDS's weighting would give a different value.
#[test]
fn perfect_and_scale_only_errors() {
    let cfg = DetectionConfig::omnihd();
    let classes = ["car", "pedestrian", "rider", "large_vehicle"];
    let mut g = EvalBoxes::new();
    let mut p = EvalBoxes::new();
    let mut half = EvalBoxes::new();
    for s in ["a", "b"] {
        let mut gs = Vec::new();
        for (k, c) in classes.iter().enumerate() {
            let x = -50.0 + 30.0 * k as f64;
            let mut b = gt(s, c, x, 12.0 - 8.0 * k as f64, Some(1));
            b.velocity = [1.0, -2.0];
            gs.push(b);
        }
        let ps: Vec<EvalBox> = gs
            .iter()
            .enumerate()
            .map(|(k, b)| {
                let mut q = b.clone();
                q.detection_score = 0.9 - 0.1 * k as f64;
                q.visibility = None;
                q
            })
            .collect();
        let hs: Vec<EvalBox> = ps
            .iter()
            .map(|b| {
                let mut q = b.clone();
                q.size[1] /= 2.0;
                q
            })
            .collect();
        g.add_boxes(s, gs);
        p.add_boxes(s, ps);
        half.add_boxes(s, hs);
    }
    let s = evaluate_omnihd(&g, &p, &cfg).unwrap();
    close("mAP", s.mean_ap, 1.0);
    for (m, e) in &s.tp_errors {
        close(&format!("{m:?}"), *e, 0.0);
    }
    close("ODS", s.score, 1.0);
    let h = evaluate_omnihd(&g, &half, &cfg).unwrap();
    close("mAP", h.mean_ap, 1.0);
    close("scale", h.mean_tp_error(TpMetric::Scale).unwrap(), 0.5);
    close("ODS", h.score, (4.0 + 3.0 + 0.5) / 8.0);
}

/// The region is in the ego frame and inclusive on all four edges; the TruckScenes range is a
/// strict radius. A GT at each corner and edge midpoint, predicted exactly: all found.
/// Just outside (60 + 1e-9): dropped, and its prediction too, so AP stays 1.
#[test]
fn region_bounds_are_inclusive() {
    let cfg = DetectionConfig::omnihd();
    let pts = [
        (60.0, 40.0),
        (-60.0, 40.0),
        (60.0, -40.0),
        (-60.0, -40.0),
        (0.0, 40.0),
        (-60.0, 0.0),
    ];
    let mut g = EvalBoxes::new();
    let mut p = EvalBoxes::new();
    let gs: Vec<EvalBox> = pts
        .iter()
        .map(|&(x, y)| gt("s", "car", x, y, Some(1)))
        .chain([gt("s", "car", 60.0 + 1e-9, 0.0, Some(1))])
        .collect();
    let ps: Vec<EvalBox> = gs
        .iter()
        .map(|b| {
            let mut q = b.clone();
            q.detection_score = 0.5;
            q
        })
        .collect();
    g.add_boxes("s", gs);
    p.add_boxes("s", ps);
    let (fg, fp) = prepare_omnihd(&g, &p, &cfg).unwrap();
    assert_eq!((fg.num_boxes(), fp.num_boxes()), (6, 6));
    let s = evaluate_omnihd(&g, &p, &cfg).unwrap();
    for t in [1.0, 2.0, 3.0, 4.0] {
        close(&format!("car AP@{t}"), s.ap("car", t).unwrap(), 1.0);
    }
    close("mAP", s.mean_ap, 0.25);
}

/// Predictions are validated (four classes only, no attribute except "") and must cover the
/// ground truth's samples.
#[test]
fn bad_predictions_are_errors() {
    let cfg = DetectionConfig::omnihd();
    let (g, p) = hand_case();
    let mut truck = p.clone();
    truck.add_boxes("s1", [pred("s1", "truck", 0.0, 0.0, 0.5)]);
    let e = evaluate_omnihd(&g, &truck, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::UnknownClass { .. }), "{e}");
    let mut attr = p.clone();
    let mut b = pred("s1", "car", 0.0, 0.0, 0.5);
    b.attribute_name = "vehicle.moving".into();
    attr.add_boxes("s1", [b]);
    let e = evaluate_omnihd(&g, &attr, &cfg).unwrap_err();
    assert!(matches!(e, EvalError::UnknownAttribute { .. }), "{e}");
    let mut extra = p.clone();
    extra.add_boxes("s2", []);
    let e = evaluate_omnihd(&g, &extra, &cfg).unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::SampleSetMismatch {
                extra_count: 1,
                missing_count: 0,
                ..
            }
        ),
        "{e}"
    );
}

/// Heading of a `[w, x, y, z]` quaternion's x axis in the xy plane.
fn heading(q: [f64; 4]) -> f64 {
    let n2 = q.iter().map(|v| v * v).sum::<f64>();
    let [w, x, y, z] = q;
    (2.0 * (x * y + w * z) / n2).atan2(1.0 - 2.0 * (y * y + z * z) / n2)
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    a - t * (a / t).round()
}

/// On a TruckScenes-format dataset the OmniHD ground truth is each annotation moved into the
/// ego frame of its sample's LIDAR_LEFT keyframe. The fixture's ego poses are turned by
/// 0.15 and 0.55 rad, so the rotation matters: centre `Rz(-yaw)(c - t)`, heading minus the ego
/// yaw, velocity turned by `-yaw`, checked against the global boxes of the TruckScenes loader.
#[test]
fn ego_frame_ground_truth_from_truckscenes_tables() {
    use hyperdet_data::Dataset;
    use hyperdet_det::eval::{load_gt, load_gt_truckscenes_ego};
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/eval/dataset");
    let ds = Dataset::open(&dir).unwrap();
    let ego = load_gt_truckscenes_ego(&ds, "mini_val").unwrap();
    let global = load_gt(&ds, "mini_val").unwrap();
    assert_eq!(
        ego.sample_tokens().collect::<Vec<_>>(),
        global.sample_tokens().collect::<Vec<_>>()
    );
    let db = ds.db();
    let mut checked = 0;
    let mut yaws = std::collections::BTreeSet::new();
    for (token, boxes) in ego.iter() {
        let sd = db
            .tables
            .sample_data
            .iter()
            .find(|sd| {
                sd.sample_token == token
                    && sd.is_key_frame
                    && db
                        .calibrated_sensor(&sd.calibrated_sensor_token)
                        .and_then(|cs| db.sensor(&cs.sensor_token))
                        .is_some_and(|s| s.channel == "LIDAR_LEFT")
            })
            .unwrap();
        let pose = db.ego_pose(&sd.ego_pose_token).unwrap();
        let yaw = heading(pose.rotation);
        yaws.insert((yaw * 1e6).round() as i64);
        let (c, s) = (yaw.cos(), yaw.sin());
        // Cars map one to one; TruckScenes' loader keeps the same annotation order.
        let cars_ego: Vec<&EvalBox> = boxes
            .iter()
            .filter(|b| *b.detection_name == *"car")
            .collect();
        let cars_global: Vec<&EvalBox> = global
            .get(token)
            .iter()
            .filter(|b| *b.detection_name == *"car")
            .collect();
        assert_eq!(cars_ego.len(), cars_global.len());
        for (e, g) in cars_ego.iter().zip(&cars_global) {
            let dx = g.translation[0] - pose.translation[0];
            let dy = g.translation[1] - pose.translation[1];
            let want = [
                c * dx + s * dy,
                -s * dx + c * dy,
                g.translation[2] - pose.translation[2],
            ];
            for k in 0..3 {
                assert!(
                    (e.translation[k] - want[k]).abs() < 1e-6,
                    "{token}: {:?} vs {want:?}",
                    e.translation
                );
            }
            assert!(wrap(heading(e.rotation) - (heading(g.rotation) - yaw)).abs() < 1e-9);
            let [vx, vy] = g.velocity;
            let v = [c * vx + s * vy, -s * vx + c * vy];
            for k in 0..2 {
                assert!(
                    (e.velocity[k] - v[k]).abs() < 1e-9
                        || (e.velocity[k].is_nan() && v[k].is_nan()),
                    "{:?} vs {v:?}",
                    e.velocity
                );
            }
            assert_eq!(e.size, g.size);
            assert_eq!(e.visibility, None);
            checked += 1;
        }
        // TruckScenes classes without an OmniHD counterpart are not loaded.
        assert!(boxes.iter().all(|b| {
            ["car", "pedestrian", "rider", "large_vehicle"].contains(&&*b.detection_name)
        }));
    }
    assert!(checked > 20, "{checked}");
    assert_eq!(yaws.len(), 2, "both ego headings exercised");
}
