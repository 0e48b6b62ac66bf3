//! Checks of predicted boxes before evaluation: the devkit's (known class and attribute,
//! non-NaN score and geometry, the per-sample box limit) and a few it lacks, stated where they
//! are made.

use super::super::boxes::{EvalBox, EvalBoxes};
use super::super::config::DetectionConfig;
use super::super::error::EvalError;
use rayon::prelude::*;

/// Checks predicted boxes before evaluation, naming the sample, box and field at fault:
/// at most `cfg.max_boxes_per_sample` boxes per sample, a class of `cfg`, an attribute of `cfg`
/// or "", each box listed under its own sample token, and finite score, translation, size and
/// rotation (the devkit rejects NaN only; infinities are rejected here too). Sizes must be
/// positive (the devkit asserts this only when such a box is matched). Velocities may be NaN
/// (unknown), as in the devkit, but not infinite.
pub fn validate_predictions(pred: &EvalBoxes, cfg: &DetectionConfig) -> Result<(), EvalError> {
    // Samples in parallel; the first failing sample in order is reported.
    match pred
        .samples()
        .par_iter()
        .find_map_first(|(token, boxes)| validate_sample(token, boxes, cfg).err())
    {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

fn validate_sample(token: &str, boxes: &[EvalBox], cfg: &DetectionConfig) -> Result<(), EvalError> {
    if boxes.len() > cfg.max_boxes_per_sample {
        return Err(EvalError::TooManyBoxes {
            sample_token: token.into(),
            count: boxes.len(),
            max: cfg.max_boxes_per_sample,
        });
    }
    for (index, b) in boxes.iter().enumerate() {
        let at = |field: &'static str, value: f64| EvalError::NonFinite {
            sample_token: token.into(),
            index,
            field,
            value,
        };
        if *b.sample_token != *token {
            return Err(EvalError::TokenMismatch {
                sample_token: token.into(),
                index,
                box_token: b.sample_token.to_string(),
            });
        }
        if cfg.class_index(&b.detection_name).is_none() {
            return Err(EvalError::UnknownClass {
                sample_token: token.into(),
                index,
                name: b.detection_name.to_string(),
            });
        }
        if !b.attribute_name.is_empty()
            && !cfg.attribute_names.iter().any(|a| **a == *b.attribute_name)
        {
            return Err(EvalError::UnknownAttribute {
                sample_token: token.into(),
                index,
                name: b.attribute_name.to_string(),
            });
        }
        if !b.detection_score.is_finite() {
            return Err(at("detection_score", b.detection_score));
        }
        let fields: [(&'static str, &[f64]); 3] = [
            ("translation", &b.translation),
            ("size", &b.size),
            ("rotation", &b.rotation),
        ];
        for (field, v) in fields {
            if let Some(&x) = v.iter().find(|x| !x.is_finite()) {
                return Err(at(field, x));
            }
        }
        if let Some(&x) = b.velocity.iter().find(|x| x.is_infinite()) {
            return Err(at("velocity", x));
        }
        if b.size.iter().any(|&s| s <= 0.0) {
            return Err(EvalError::NonPositiveSize {
                sample_token: token.into(),
                index,
                size: b.size,
            });
        }
    }

    Ok(())
}
