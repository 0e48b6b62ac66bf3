//! The TruckScenes protocol on a dataset (truckscenes-devkit 1.2.0 `eval/common/loaders.py` and
//! `eval/detection/evaluate.py`): ground truth from the tables, distances from the reference
//! ego pose, the range / points / bicycle-rack filters, then the shared evaluation.
//!
//! Ground truth, per sample of the split (samples in `sample` table order, annotations in
//! `sample_annotation` table order): every annotation whose category maps to a detection class,
//! in the global frame, with the centred-difference velocity (`box_velocity`, 1.5 s gap limit),
//! its one attribute (or ""), and `num_pts = num_lidar_pts + num_radar_pts`.
//!
//! Both ground truth and predictions then get `ego_translation = translation - t`, with `t` the
//! ego pose of the sample's `LIDAR_LEFT` keyframe, and are filtered in the same way: planar
//! distance `< class_range`, then `num_pts != 0` (predictions carry -1 unless their file says
//! otherwise), then bicycles and motorcycles whose centre lies in (or on) a
//! `static_object.bicycle_rack` annotation of the sample are dropped; the rack test uses the
//! rack's full rotation, in the global frame where both live.

use super::boxes::{EvalBox, EvalBoxes};
use super::config::DetectionConfig;
use super::error::EvalError;
use super::measures::devkit_point_in_box;
use super::submission::{Submission, validate_predictions};
use super::summary::Summary;
use hyperdet_data::Dataset;
use hyperdet_data::truckscenes::categories::category_to_detection_name;
use hyperdet_data::truckscenes::{EgoPose, REFERENCE_CHANNEL};
use std::collections::{HashMap, HashSet};

/// The category whose boxes hide bicycles and motorcycles from the evaluation.
pub const BICYCLE_RACK: &str = "static_object.bicycle_rack";

/// A bicycle rack annotation: centre, size (wlh), rotation (wxyz), global frame.
type Rack = ([f64; 3], [f64; 3], [f64; 4]);

/// What the loaders and filters need to know about the samples of a dataset.
pub(crate) struct SampleIndex<'a> {
    /// sample token -> its annotation rows in table order.
    anns: HashMap<&'a str, Vec<usize>>,
    /// sample token -> the reference channel's keyframe ego pose (global from ego).
    reference: HashMap<&'a str, &'a EgoPose>,
}

impl<'a> SampleIndex<'a> {
    pub(crate) fn new(dataset: &'a Dataset) -> Self {
        let db = dataset.db();
        let t = &db.tables;
        let mut anns: HashMap<&str, Vec<usize>> = HashMap::new();
        for (i, a) in t.sample_annotation.iter().enumerate() {
            anns.entry(a.sample_token.as_str()).or_default().push(i);
        }
        // As the devkit's reverse index: the last keyframe record of the channel wins.
        let mut reference = HashMap::new();
        for sd in t.sample_data.iter().filter(|sd| sd.is_key_frame) {
            let channel = db
                .calibrated_sensor(&sd.calibrated_sensor_token)
                .and_then(|cs| db.sensor(&cs.sensor_token))
                .map(|s| s.channel.as_str());
            if channel == Some(REFERENCE_CHANNEL)
                && let Some(pose) = db.ego_pose(&sd.ego_pose_token)
            {
                reference.insert(sd.sample_token.as_str(), pose);
            }
        }
        Self { anns, reference }
    }

    /// The sample's annotation rows, in table order.
    pub(crate) fn anns(&self, sample_token: &str) -> &[usize] {
        self.anns
            .get(sample_token)
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// The reference ego pose of a sample, or the error naming the missing channel.
    pub(crate) fn reference_pose(&self, sample_token: &str) -> Result<&'a EgoPose, EvalError> {
        self.reference.get(sample_token).copied().ok_or_else(|| {
            EvalError::MissingReferenceChannel {
                sample_token: sample_token.into(),
                channel: REFERENCE_CHANNEL.into(),
            }
        })
    }

    fn racks(&self, dataset: &Dataset, sample_token: &str) -> Vec<Rack> {
        let db = dataset.db();
        self.anns(sample_token)
            .iter()
            .map(|&i| &db.tables.sample_annotation[i])
            .filter(|a| category_of(dataset, a) == Some(BICYCLE_RACK))
            .map(|a| (a.translation, a.size, a.rotation))
            .collect()
    }
}

pub(crate) fn category_of<'d>(
    dataset: &'d Dataset,
    a: &hyperdet_data::truckscenes::SampleAnnotation,
) -> Option<&'d str> {
    let db = dataset.db();
    let inst = db.instance(&a.instance_token)?;
    Some(db.category(&inst.category_token)?.name.as_str())
}

/// Sample tokens of `split`, in `sample` table order, after the devkit's checks: an official
/// split name must fit the version (`train`, `val`, `train_detect`, `train_track` need
/// `trainval`; `mini_train`, `mini_val` need `mini`; `test` needs `test` and annotations).
/// Splits from the dataset's own `splits.json` with other names are not checked.
pub fn split_samples<'d>(dataset: &'d Dataset, split: &str) -> Result<Vec<&'d str>, EvalError> {
    let db = dataset.db();
    let scenes = dataset
        .splits()
        .get(split)
        .ok_or_else(|| EvalError::UnknownSplit {
            split: split.into(),
        })?;
    if db.tables.sample.is_empty() {
        return Err(EvalError::Empty { what: "samples" });
    }
    let needs = match split {
        "train" | "val" | "train_detect" | "train_track" => Some("trainval"),
        "mini_train" | "mini_val" => Some("mini"),
        "test" => Some("test"),
        _ => None,
    };
    if let Some(v) = needs
        && !dataset.version().ends_with(v)
    {
        return Err(EvalError::SplitVersionMismatch {
            split: split.into(),
            version: dataset.version().into(),
        });
    }
    if split == "test" && db.tables.sample_annotation.is_empty() {
        return Err(EvalError::Empty {
            what: "annotations (test split without ground truth)",
        });
    }
    let wanted: HashSet<&str> = scenes.iter().map(String::as_str).collect();
    Ok(db
        .tables
        .sample
        .iter()
        .filter(|s| {
            db.scene(&s.scene_token)
                .is_some_and(|sc| wanted.contains(sc.name.as_str()))
        })
        .map(|s| s.token.as_str())
        .collect())
}

/// The ground-truth boxes of `split` (the devkit's `load_gt`), before distances and filters.
pub fn load_gt(dataset: &Dataset, split: &str) -> Result<EvalBoxes, EvalError> {
    let index = SampleIndex::new(dataset);
    load_gt_with(dataset, split, &index)
}

fn load_gt_with(
    dataset: &Dataset,
    split: &str,
    index: &SampleIndex,
) -> Result<EvalBoxes, EvalError> {
    let db = dataset.db();
    let mut gt = EvalBoxes::new();
    for token in split_samples(dataset, split)? {
        let mut boxes = Vec::new();
        for &i in index.anns(token) {
            let a = &db.tables.sample_annotation[i];
            let Some(class) = category_of(dataset, a).and_then(category_to_detection_name) else {
                continue;
            };
            let attribute_name = match a.attribute_tokens.as_slice() {
                [] => String::new(),
                [t] => db.attribute(t).map(|r| r.name.clone()).unwrap_or_default(),
                many => {
                    return Err(EvalError::MultipleAttributes {
                        token: a.token.clone(),
                        count: many.len(),
                    });
                }
            };
            let v = dataset.box_velocity(a, 1.5);
            let mut b = EvalBox::new(token, a.translation, a.size, a.rotation, class);
            b.velocity = [v[0], v[1]];
            b.num_pts = a.num_lidar_pts + a.num_radar_pts;
            b.attribute_name = attribute_name.into();
            boxes.push(b);
        }
        gt.add_boxes(token, boxes);
    }
    Ok(gt)
}

/// Sets every box's `ego_translation` from its sample's reference ego pose
/// (`add_center_dist`).
fn add_center_dist(boxes: &mut EvalBoxes, index: &SampleIndex) -> Result<(), EvalError> {
    let poses: Vec<[f64; 3]> = boxes
        .sample_tokens()
        .map(|t| index.reference_pose(t).map(|p| p.translation))
        .collect::<Result<_, _>>()?;
    boxes.for_each_mut(|s, b| {
        let p = poses[s];
        b.ego_translation = [
            b.translation[0] - p[0],
            b.translation[1] - p[1],
            b.translation[2] - p[2],
        ];
    });
    Ok(())
}

/// The devkit's `filter_eval_boxes`: class range, then points, then bicycle racks.
fn filter_eval_boxes(
    boxes: &mut EvalBoxes,
    cfg: &DetectionConfig,
    dataset: &Dataset,
    index: &SampleIndex,
) {
    let racks: Vec<Vec<Rack>> = boxes
        .sample_tokens()
        .map(|t| index.racks(dataset, t))
        .collect();
    boxes.par_retain(|s, b| {
        let in_range = cfg
            .class_index(&b.detection_name)
            .is_some_and(|c| cfg.class_range[c].1.contains(b.ego_translation));
        let in_rack = matches!(&*b.detection_name, "bicycle" | "motorcycle")
            && racks[s]
                .iter()
                .any(|&(c, wlh, q)| devkit_point_in_box(c, wlh, q, b.translation));
        in_range && b.num_pts != 0 && !in_rack
    });
}

/// Compares the predicted and evaluated sample sets (order aside).
pub(crate) fn check_sample_sets(gt: &EvalBoxes, pred: &EvalBoxes) -> Result<(), EvalError> {
    let missing: Vec<String> = gt
        .sample_tokens()
        .filter(|t| !pred.contains(t))
        .map(String::from)
        .collect();
    let extra: Vec<String> = pred
        .sample_tokens()
        .filter(|t| !gt.contains(t))
        .map(String::from)
        .collect();
    if missing.is_empty() && extra.is_empty() {
        return Ok(());
    }
    Err(EvalError::SampleSetMismatch {
        missing_count: missing.len(),
        missing: missing.into_iter().take(5).collect(),
        extra_count: extra.len(),
        extra: extra.into_iter().take(5).collect(),
    })
}

/// Ground truth and predictions as the devkit evaluates them: validated, with distances, filtered.
pub fn prepare_truckscenes(
    dataset: &Dataset,
    split: &str,
    predictions: &Submission,
    cfg: &DetectionConfig,
) -> Result<(EvalBoxes, EvalBoxes), EvalError> {
    cfg.validate()?;
    predictions.validate(cfg)?;
    prepare_validated(dataset, split, predictions.results.clone(), cfg)
}

/// [`prepare_truckscenes`] taking the predicted boxes by value (no copy of them is made).
pub fn prepare_truckscenes_owned(
    dataset: &Dataset,
    split: &str,
    predictions: EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<(EvalBoxes, EvalBoxes), EvalError> {
    cfg.validate()?;
    validate_predictions(&predictions, cfg)?;
    prepare_validated(dataset, split, predictions, cfg)
}

fn prepare_validated(
    dataset: &Dataset,
    split: &str,
    mut pred: EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<(EvalBoxes, EvalBoxes), EvalError> {
    let index = SampleIndex::new(dataset);
    let mut gt = load_gt_with(dataset, split, &index)?;
    check_sample_sets(&gt, &pred)?;
    add_center_dist(&mut pred, &index)?;
    add_center_dist(&mut gt, &index)?;
    filter_eval_boxes(&mut pred, cfg, dataset, &index);
    filter_eval_boxes(&mut gt, cfg, dataset, &index);
    Ok((gt, pred))
}

/// Evaluates a submission on `split` of a TruckScenes-format dataset (mAP and NDS).
pub fn evaluate_truckscenes(
    dataset: &Dataset,
    split: &str,
    predictions: &Submission,
    cfg: &DetectionConfig,
) -> Result<Summary, EvalError> {
    let (gt, pred) = prepare_truckscenes(dataset, split, predictions, cfg)?;
    Ok(super::evaluate(&gt, &pred, cfg))
}

/// [`evaluate_truckscenes`] taking the predicted boxes by value.
pub fn evaluate_truckscenes_owned(
    dataset: &Dataset,
    split: &str,
    predictions: EvalBoxes,
    cfg: &DetectionConfig,
) -> Result<Summary, EvalError> {
    let (gt, pred) = prepare_truckscenes_owned(dataset, split, predictions, cfg)?;
    Ok(super::evaluate(&gt, &pred, cfg))
}
