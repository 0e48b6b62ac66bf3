//! Rotated bird's-eye-view overlap: the exact intersection of two rotated rectangles (convex
//! polygon clipping), their IoU, and greedy rotated NMS (ALGORITHMS.md section 7: a box is
//! suppressed when its IoU with a kept box exceeds the threshold).
//!
//! Boxes are the project's [`hyperdet_data::geometry::Box3`]; only `center.xy`, the length
//! (along the heading), the width and the yaw count.

pub mod iou;
pub mod nms;
pub mod polygon;

pub use iou::{bev_intersection, bev_iou};
pub use nms::{NmsConfig, rotated_nms};
