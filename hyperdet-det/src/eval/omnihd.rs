//! The OmniHD-Scenes protocol (the devkit `newscenes_devkit`, its score "NOS", ODS here): boxes
//! in the keyframe **ego** frame, kept when `|x| <= 60` and `|y| <= 40` m and visible
//! (`visibility == 1`; a box without the flag counts as visible, for predictions as for ground
//! truth, as the devkit's `DetectionBox.deserialize` defaults it), then the shared evaluation
//! with [`DetectionConfig::omnihd`]. Unlike TruckScenes there is no point-count or
//! bicycle-rack filter, and predictions are *not* moved: their `translation` is already the
//! ego-frame centre (`ego_translation = translation`, as the devkit sets it).
//!
//! Ground truth comes as [`EvalBoxes`] from the OmniHD annotations of an OmniHD-format root
//! ([`super::omnihd_gt::load_gt_omnihd`], their category mapped by [`category_to_class`]), or,
//! for a dataset in the TruckScenes format (the synthetic world, say), from
//! [`load_gt_truckscenes_ego`].

use super::boxes::{EvalBox, EvalBoxes};
use super::config::DetectionConfig;
use super::error::EvalError;
use super::measures::rotation_matrix;
use super::submission::validate_predictions;
use super::summary::Summary;
use super::truckscenes::{SampleIndex, category_of, check_sample_sets, split_samples};
use hyperdet_data::Dataset;

/// The devkit's `category_to_detection_name`: OmniHD category -> evaluated class (the
/// reader's mapping, [`hyperdet_data::omnihd::category_to_class`]).
pub use hyperdet_data::omnihd::category_to_class;

/// The OmniHD class of a TruckScenes annotation (our choice; the OmniHD devkit has no such
/// mapping): `vehicle.car` -> car; `vehicle.truck`, `vehicle.bus.*`, `vehicle.trailer`,
/// `vehicle.construction`, `vehicle.other` -> large_vehicle; `human.pedestrian.{adult, child,
/// construction_worker, police_officer}` -> pedestrian; a `vehicle.bicycle` or
/// `vehicle.motorcycle` with attribute `cycle.with_rider` -> rider. Not evaluated: cycles without
/// a rider (OmniHD annotates riders, not parked cycles), `vehicle.ego_trailer` (part of the ego
/// vehicle), and every other category. OmniHD category names (a world written with them) map by
/// [`category_to_class`] first.
pub fn truckscenes_category_to_class(category: &str, attribute: &str) -> Option<&'static str> {
    if let Some(c) = category_to_class(category) {
        return Some(c);
    }
    Some(match category {
        "vehicle.car" => "car",
        "vehicle.truck"
        | "vehicle.bus.bendy"
        | "vehicle.bus.rigid"
        | "vehicle.trailer"
        | "vehicle.construction"
        | "vehicle.other" => "large_vehicle",
        "human.pedestrian.adult"
        | "human.pedestrian.child"
        | "human.pedestrian.construction_worker"
        | "human.pedestrian.police_officer" => "pedestrian",
        "vehicle.bicycle" | "vehicle.motorcycle" if attribute == "cycle.with_rider" => "rider",
        _ => return None,
    })
}

/// Hamilton product `a * b` of `[w, x, y, z]` quaternions.
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// `q` normalised (a zero quaternion stays zero).
fn quat_normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n > 0.0 { q.map(|v| v / n) } else { q }
}

/// The ego-frame ground truth of `split` of a TruckScenes-format dataset, for the OmniHD
/// protocol: per sample of the split (sample table order; annotations in table order), every
/// annotation with an OmniHD class ([`truckscenes_category_to_class`]) moved from the global
/// frame into the ego frame of the sample's `LIDAR_LEFT` keyframe pose (`ego_from_global`
/// applied to the centre, the rotation and the centred-difference velocity, whose planar part
/// is kept). TruckScenes' visibility levels are not OmniHD's camera-visibility flag, so every
/// box counts as visible; no point-count filter is applied (OmniHD has none).
pub fn load_gt_truckscenes_ego(dataset: &Dataset, split: &str) -> Result<EvalBoxes, EvalError> {
    let db = dataset.db();
    let index = SampleIndex::new(dataset);
    let mut gt = EvalBoxes::new();
    for token in split_samples(dataset, split)? {
        let pose = index.reference_pose(token)?;
        // ego_from_global: x_ego = R^T (x_global - t), q_ego = conj(q_pose) * q_box.
        let r = rotation_matrix(pose.rotation);
        let q_pose = quat_normalised(pose.rotation);
        let q_inv = [q_pose[0], -q_pose[1], -q_pose[2], -q_pose[3]];
        let rt = |v: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
        };
        let mut boxes = Vec::new();
        for &i in index.anns(token) {
            let a = &db.tables.sample_annotation[i];
            let attribute = match a.attribute_tokens.as_slice() {
                [t] => db.attribute(t).map(|r| r.name.as_str()).unwrap_or(""),
                _ => "",
            };
            let Some(class) =
                category_of(dataset, a).and_then(|c| truckscenes_category_to_class(c, attribute))
            else {
                continue;
            };
            let t = pose.translation;
            let center = rt([
                a.translation[0] - t[0],
                a.translation[1] - t[1],
                a.translation[2] - t[2],
            ]);
            let v = rt(dataset.box_velocity(a, 1.5));
            let rotation = quat_mul(q_inv, quat_normalised(a.rotation));
            let mut b = EvalBox::new(token, center, a.size, rotation, class);
            b.velocity = [v[0], v[1]];
            boxes.push(b);
        }
        gt.add_boxes(token, boxes);
    }
    Ok(gt)
}

/// The devkit's `filter_eval_boxes` for OmniHD: `ego_translation` is the (ego-frame)
/// translation; boxes outside their class's region, of a class not evaluated, or not visible
/// are dropped.
fn filter_eval_boxes(boxes: &mut EvalBoxes, cfg: &DetectionConfig) {
    boxes.for_each_mut(|_, b| b.ego_translation = b.translation);
    boxes.par_retain(|_, b| {
        cfg.class_index(&b.detection_name)
            .is_some_and(|c| cfg.class_range[c].1.contains(b.ego_translation))
            && b.visibility.unwrap_or(1) == 1
    });
}

/// Ego-frame ground truth and predictions as the OmniHD devkit evaluates them: validated, the
/// sample sets compared, filtered.
pub fn prepare_omnihd(
    gt: &EvalBoxes,
    pred: &EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<(EvalBoxes, EvalBoxes), EvalError> {
    cfg.validate()?;
    validate_predictions(pred, cfg)?;
    prepare_omnihd_owned(gt.clone(), pred.clone(), cfg)
}

/// [`prepare_omnihd`] taking the boxes by value (no copy of them is made).
pub fn prepare_omnihd_owned(
    mut gt: EvalBoxes,
    mut pred: EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<(EvalBoxes, EvalBoxes), EvalError> {
    cfg.validate()?;
    validate_predictions(&pred, cfg)?;
    check_sample_sets(&gt, &pred)?;
    filter_eval_boxes(&mut gt, cfg);
    filter_eval_boxes(&mut pred, cfg);
    Ok((gt, pred))
}

/// Evaluates ego-frame predictions against ego-frame ground truth (mAP and ODS). The two must
/// cover the same samples; predictions are validated as a submission's are.
pub fn evaluate_omnihd(
    gt: &EvalBoxes,
    pred: &EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<Summary, EvalError> {
    let (gt, pred) = prepare_omnihd(gt, pred, cfg)?;
    Ok(super::evaluate(&gt, &pred, cfg))
}

/// [`evaluate_omnihd`] taking the boxes by value.
pub fn evaluate_omnihd_owned(
    gt: EvalBoxes,
    pred: EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<Summary, EvalError> {
    let (gt, pred) = prepare_omnihd_owned(gt, pred, cfg)?;
    Ok(super::evaluate(&gt, &pred, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_mappings() {
        assert_eq!(category_to_class("suv"), Some("car"));
        assert_eq!(
            category_to_class("engineering_vehicle"),
            Some("large_vehicle")
        );
        assert_eq!(category_to_class("cyclist"), None);
        let ts = truckscenes_category_to_class;
        assert_eq!(ts("vehicle.bus.bendy", ""), Some("large_vehicle"));
        assert_eq!(ts("vehicle.bicycle", "cycle.with_rider"), Some("rider"));
        assert_eq!(ts("vehicle.motorcycle", "cycle.without_rider"), None);
        assert_eq!(ts("vehicle.ego_trailer", "vehicle.moving"), None);
        assert_eq!(ts("human.pedestrian.stroller", ""), None);
        assert_eq!(ts("van", ""), Some("car"));
    }

    #[test]
    fn quaternion_product_composes_yaws() {
        let q = |yaw: f64| [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()];
        let p = quat_mul(q(0.3), q(0.5));
        let e = q(0.8);
        for k in 0..4 {
            assert!((p[k] - e[k]).abs() < 1e-15);
        }
        assert_eq!(quat_normalised([2.0, 0.0, 0.0, 0.0]), [1.0, 0.0, 0.0, 0.0]);
    }
}
