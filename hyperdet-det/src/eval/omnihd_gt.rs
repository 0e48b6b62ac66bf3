//! OmniHD ground truth from an OmniHD-Scenes root, read from its annotations directly (the
//! devkit's `load_gt` with `get_annotation_box`): per sample of the split (sample table
//! order), every box whose category has a class ([`hyperdet_data::omnihd::category_to_class`]),
//! in the keyframe ego frame as annotated: centre, wlh = (size.y, size.x, size.z), rotation
//! about z by `rotation.z`, the box's visibility flag, no point count (-1, as the devkit), and
//! the devkit's `box_velocity` (centred difference of the global centres of the same track id
//! in the neighbouring samples, 1.5 s gap limit) rotated into the ego frame (`global_to_ego`
//! of the keyframe LiDAR pose), its planar part kept.

use super::boxes::{EvalBox, EvalBoxes};
use super::error::EvalError;
use super::omnihd::load_gt_truckscenes_ego;
use super::truckscenes::split_samples;
use hyperdet_data::Dataset;
use hyperdet_data::omnihd::db::rigid_from_matrix;
use hyperdet_data::omnihd::view::annotation_token;
use hyperdet_data::omnihd::{LIDAR_CHANNEL, category_to_class};

/// The ego-frame ground truth of `split` of an OmniHD-format dataset (module doc); an error
/// for a dataset of another format.
pub fn load_gt_omnihd(dataset: &Dataset, split: &str) -> Result<EvalBoxes, EvalError> {
    let Some(db) = dataset.omnihd() else {
        return Err(EvalError::Config {
            field: "dataset".into(),
            reason: format!(
                "{} is not an OmniHD-format dataset",
                dataset.root().display()
            ),
        });
    };
    let mut gt = EvalBoxes::new();
    for token in split_samples(dataset, split)? {
        let sample = db.sample(token).expect("split samples exist");
        let pose = db
            .sync(token)
            .and_then(|r| r.ego_pose.get(LIDAR_CHANNEL))
            .and_then(|p| db.ego_pose(&sample.scene_token, p))
            .ok_or_else(|| EvalError::MissingReferenceChannel {
                sample_token: token.into(),
                channel: LIDAR_CHANNEL.into(),
            })?;
        let (_, q) = rigid_from_matrix(&pose.pose).expect("checked on open");
        let r = hyperdet_data::geometry::quat_wxyz(q).to_rotation_matrix();
        let mut boxes = Vec::new();
        for (i, b) in db.boxes(token).iter().enumerate() {
            let Some(class) = category_to_class(&b.category) else {
                continue;
            };
            let ann = dataset
                .db()
                .sample_annotation(&annotation_token(token, i))
                .expect("the view holds every box");
            let v = r.transpose() * nalgebra::Vector3::from(dataset.box_velocity(ann, 1.5));
            let half = b.rotation.z / 2.0;
            let mut e = EvalBox::new(
                token,
                [b.center.x, b.center.y, b.center.z],
                [b.size.y, b.size.x, b.size.z],
                [half.cos(), 0.0, 0.0, half.sin()],
                class,
            );
            e.velocity = [v.x, v.y];
            e.visibility = Some(b.visibility.value());
            boxes.push(e);
        }
        gt.add_boxes(token, boxes);
    }
    Ok(gt)
}

/// The ego-frame ground truth the OmniHD protocol evaluates: [`load_gt_omnihd`] on an
/// OmniHD-format dataset, [`load_gt_truckscenes_ego`] on a TruckScenes-format one.
pub fn load_gt_ego(dataset: &Dataset, split: &str) -> Result<EvalBoxes, EvalError> {
    if dataset.omnihd().is_some() {
        load_gt_omnihd(dataset, split)
    } else {
        load_gt_truckscenes_ego(dataset, split)
    }
}
