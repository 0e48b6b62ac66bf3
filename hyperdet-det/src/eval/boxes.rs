//! The boxes the evaluation compares: [`EvalBox`] (a ground-truth or predicted box, the devkit's
//! `DetectionBox`) and [`EvalBoxes`] (boxes grouped by sample token).
//!
//! [`EvalBoxes`] keeps samples in insertion order and boxes in list order: the devkit's
//! tie rule among equal scores follows the order of all predictions (samples in submission
//! order, boxes in list order), and greedy matching breaks distance ties by ground-truth order.

use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::Arc;

/// One box in the evaluation, ground truth or prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalBox {
    pub sample_token: Arc<str>,
    /// Centre: global frame for TruckScenes, ego frame for OmniHD.
    pub translation: [f64; 3],
    /// Width, length, height.
    pub size: [f64; 3],
    /// w, x, y, z (normalised where used, as pyquaternion does).
    pub rotation: [f64; 4],
    /// vx, vy in the frame of `translation`; NaN where unknown.
    pub velocity: [f64; 2],
    /// Centre relative to the sample's reference ego pose (translation difference only; the
    /// evaluation uses its planar norm, [`EvalBox::ego_dist`], or its x/y for region filters).
    pub ego_translation: [f64; 3],
    /// LiDAR + radar points inside a ground-truth box; -1 when unknown (predictions).
    pub num_pts: i64,
    pub detection_name: Arc<str>,
    /// -1 for ground truth.
    pub detection_score: f64,
    /// "" when none.
    pub attribute_name: Arc<str>,
    /// OmniHD's visibility flag (boxes are evaluated only where it is 1); `None` = not given,
    /// treated as 1 as the OmniHD devkit does.
    pub visibility: Option<i64>,
}

impl EvalBox {
    /// A box with the devkit's defaults: zero velocity, no points information (-1), no score
    /// (-1), no attribute.
    pub fn new(
        sample_token: &str,
        translation: [f64; 3],
        size: [f64; 3],
        rotation: [f64; 4],
        detection_name: &str,
    ) -> Self {
        Self {
            sample_token: sample_token.into(),
            translation,
            size,
            rotation,
            velocity: [0.0, 0.0],
            ego_translation: [0.0; 3],
            num_pts: -1,
            detection_name: detection_name.into(),
            detection_score: -1.0,
            attribute_name: "".into(),
            visibility: None,
        }
    }

    /// Planar distance of the centre from the ego vehicle (`EvalBox.ego_dist`).
    pub fn ego_dist(&self) -> f64 {
        let [x, y, _] = self.ego_translation;
        (x * x + y * y).sqrt()
    }
}

/// Boxes grouped by sample token, samples in insertion order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalBoxes {
    samples: Vec<(String, Vec<EvalBox>)>,
    index: HashMap<String, usize>,
}

impl EvalBoxes {
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends `boxes` to sample `sample_token`, creating the sample (possibly with no boxes)
    /// at the end when it is new.
    pub fn add_boxes(&mut self, sample_token: &str, boxes: impl IntoIterator<Item = EvalBox>) {
        let i = match self.index.get(sample_token) {
            Some(&i) => i,
            None => {
                self.index
                    .insert(sample_token.to_string(), self.samples.len());
                self.samples.push((sample_token.to_string(), Vec::new()));
                self.samples.len() - 1
            }
        };
        self.samples[i].1.extend(boxes);
    }

    /// [`EvalBoxes::add_boxes`] for an owned token and vector: a new sample (or one without
    /// boxes yet) takes the vector as it is, without copying the boxes.
    pub(crate) fn add_boxes_vec(&mut self, sample_token: String, boxes: Vec<EvalBox>) {
        match self.index.get(&sample_token) {
            Some(&i) if self.samples[i].1.is_empty() => self.samples[i].1 = boxes,
            Some(&i) => self.samples[i].1.extend(boxes),
            None => {
                self.index.insert(sample_token.clone(), self.samples.len());
                self.samples.push((sample_token, boxes));
            }
        }
    }

    /// The boxes of a sample; empty when the sample is absent.
    pub fn get(&self, sample_token: &str) -> &[EvalBox] {
        self.index
            .get(sample_token)
            .map(|&i| self.samples[i].1.as_slice())
            .unwrap_or(&[])
    }

    /// Whether the sample is present (with or without boxes).
    pub fn contains(&self, sample_token: &str) -> bool {
        self.index.contains_key(sample_token)
    }

    /// Position of a sample in insertion order.
    pub fn position(&self, sample_token: &str) -> Option<usize> {
        self.index.get(sample_token).copied()
    }

    /// Sample tokens in insertion order.
    pub fn sample_tokens(&self) -> impl Iterator<Item = &str> {
        self.samples.iter().map(|(t, _)| t.as_str())
    }

    /// (sample token, boxes) in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &[EvalBox])> {
        self.samples.iter().map(|(t, b)| (t.as_str(), b.as_slice()))
    }

    /// Every box, samples in insertion order (`EvalBoxes.all`).
    pub fn all(&self) -> impl Iterator<Item = &EvalBox> {
        self.samples.iter().flat_map(|(_, b)| b.iter())
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Number of boxes over all samples.
    pub fn num_boxes(&self) -> usize {
        self.samples.iter().map(|(_, b)| b.len()).sum()
    }

    /// Keeps, in every sample, the boxes for which `keep(sample position, box)` holds; samples
    /// themselves stay (possibly empty).
    pub fn retain(&mut self, mut keep: impl FnMut(usize, &EvalBox) -> bool) {
        for (i, (_, boxes)) in self.samples.iter_mut().enumerate() {
            boxes.retain(|b| keep(i, b));
        }
    }

    /// [`EvalBoxes::retain`], samples in parallel.
    pub fn par_retain(&mut self, keep: impl Fn(usize, &EvalBox) -> bool + Sync) {
        self.samples
            .par_iter_mut()
            .enumerate()
            .for_each(|(i, (_, boxes))| boxes.retain(|b| keep(i, b)));
    }

    /// (sample token, boxes) pairs in insertion order, as a slice (for parallel iteration).
    pub(crate) fn samples(&self) -> &[(String, Vec<EvalBox>)] {
        &self.samples
    }

    /// Mutable access to every box, with its sample position.
    pub fn for_each_mut(&mut self, mut f: impl FnMut(usize, &mut EvalBox)) {
        for (i, (_, boxes)) in self.samples.iter_mut().enumerate() {
            for b in boxes {
                f(i, b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_insertion_order_and_empty_samples() {
        let mut e = EvalBoxes::new();
        let b = |t: &str| EvalBox::new(t, [0.0; 3], [1.0; 3], [1.0, 0.0, 0.0, 0.0], "car");
        e.add_boxes("s2", [b("s2")]);
        e.add_boxes("s1", []);
        e.add_boxes("s2", [b("s2")]);
        assert_eq!(e.sample_tokens().collect::<Vec<_>>(), vec!["s2", "s1"]);
        assert_eq!(e.get("s2").len(), 2);
        assert!(e.get("s1").is_empty() && e.contains("s1"));
        assert!(e.get("nope").is_empty() && !e.contains("nope"));
        assert_eq!(e.num_boxes(), 2);
    }
}
