//! Greedy rotated NMS over BEV boxes (OpenPCDet's `class_agnostic_nms` with `nms_type =
//! nms_gpu`): keep the highest-scoring box, drop every remaining box whose BEV IoU with it
//! exceeds the threshold, repeat.

use hyperdet_data::geometry::Box3;

use super::iou::bev_iou;

/// NMS parameters (VoxelNeXt's defaults: ALGORITHMS.md section 7).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NmsConfig {
    /// A box is suppressed when its IoU with a kept box is above this.
    pub iou_threshold: f64,
    /// At most this many of the highest-scoring boxes enter NMS.
    pub pre_max: usize,
    /// At most this many boxes are kept.
    pub post_max: usize,
}

impl Default for NmsConfig {
    fn default() -> Self {
        Self {
            iou_threshold: 0.2,
            pre_max: 4096,
            post_max: 500,
        }
    }
}

/// Indices of the kept boxes, highest score first (ties keep input order). Boxes with a NaN
/// score are dropped; `scores` shorter or longer than `boxes` is read up to the shorter one.
pub fn rotated_nms(boxes: &[Box3], scores: &[f32], config: &NmsConfig) -> Vec<usize> {
    let n = boxes.len().min(scores.len());
    let mut order: Vec<usize> = (0..n).filter(|&i| !scores[i].is_nan()).collect();
    // Stable: equal scores keep input order.
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order.truncate(config.pre_max);
    let mut suppressed = vec![false; order.len()];
    let mut keep = Vec::new();
    // Bounding circles (centre, radius) of the candidates: pairs whose circles are apart have
    // IoU 0 and are passed over without the polygon clipping (most pairs, and the circles of
    // `bev_intersection` cost a `hypot` per pair). With a negative threshold an IoU of 0
    // suppresses, so every pair is computed.
    let circles: Vec<[f64; 3]> = order
        .iter()
        .map(|&i| {
            let b = &boxes[i];
            let r = 0.5 * (b.wlh.x * b.wlh.x + b.wlh.y * b.wlh.y).sqrt();
            [b.center.x, b.center.y, r]
        })
        .collect();
    let apart = |i: usize, j: usize| {
        let ([xi, yi, ri], [xj, yj, rj]) = (circles[i], circles[j]);
        let (dx, dy, r) = (xi - xj, yi - yj, ri + rj);
        // A margin keeps near-touching pairs on the exact path.
        config.iou_threshold >= 0.0 && dx * dx + dy * dy > r * r * (1.0 + 1e-9)
    };
    for i in 0..order.len() {
        if suppressed[i] {
            continue;
        }
        keep.push(order[i]);
        if keep.len() == config.post_max {
            break;
        }
        let kept = &boxes[order[i]];
        for j in i + 1..order.len() {
            if !suppressed[j]
                && !apart(i, j)
                && bev_iou(kept, &boxes[order[j]]) > config.iou_threshold
            {
                suppressed[j] = true;
            }
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x: f64, y: f64, yaw: f64) -> Box3 {
        Box3::new([x, y, 0.0], [2.0, 2.0, 1.0], yaw)
    }

    #[test]
    fn greedy_suppression_by_score() {
        // b overlaps a with IoU 1/3; c is apart; d is a's copy (IoU 1).
        let boxes = [
            bx(0.0, 0.0, 0.0),
            bx(1.0, 0.0, 0.0),
            bx(5.0, 5.0, 0.0),
            bx(0.0, 0.0, 0.0),
        ];
        let scores = [0.9, 0.8, 0.7, 0.6];
        let cfg = |t: f64| NmsConfig {
            iou_threshold: t,
            ..NmsConfig::default()
        };
        assert_eq!(rotated_nms(&boxes, &scores, &cfg(0.2)), vec![0, 2]);
        // Suppression needs IoU strictly above the threshold.
        assert_eq!(
            rotated_nms(&boxes, &scores, &cfg(1.0 / 3.0 + 1e-9)),
            vec![0, 1, 2]
        );
        // d first; it suppresses b (IoU 1/3) and a (IoU 1).
        assert_eq!(
            rotated_nms(&boxes, &[0.5, 0.8, 0.7, 0.9], &cfg(0.2)),
            vec![3, 2]
        );
        let capped = NmsConfig {
            post_max: 1,
            ..cfg(0.2)
        };
        assert_eq!(rotated_nms(&boxes, &scores, &capped), vec![0]);
        let pre = NmsConfig {
            pre_max: 2,
            ..cfg(0.5)
        };
        assert_eq!(rotated_nms(&boxes, &scores, &pre), vec![0, 1]);
    }

    #[test]
    fn nan_scores_and_ties() {
        let boxes = [bx(0.0, 0.0, 0.0), bx(10.0, 0.0, 0.0), bx(20.0, 0.0, 0.0)];
        let cfg = NmsConfig::default();
        assert_eq!(rotated_nms(&boxes, &[0.5, f32::NAN, 0.5], &cfg), vec![0, 2]);
        assert_eq!(rotated_nms(&boxes, &[0.5, 0.5], &cfg), vec![0, 1]);
        assert!(rotated_nms(&[], &[], &cfg).is_empty());
    }
}
