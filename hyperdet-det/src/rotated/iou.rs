//! Exact BEV intersection and IoU of two rotated boxes.

use hyperdet_data::geometry::Box3;

use super::polygon::{area, convex_intersection};

/// Whether the box has a finite, positive BEV footprint.
fn has_area(b: &Box3) -> bool {
    let finite = b.center.x.is_finite()
        && b.center.y.is_finite()
        && b.yaw.is_finite()
        && b.wlh.x.is_finite()
        && b.wlh.y.is_finite();
    finite && b.wlh.x > 0.0 && b.wlh.y > 0.0
}

/// The BEV area of `a` (length x width), 0 for a degenerate box.
pub fn bev_area(a: &Box3) -> f64 {
    if has_area(a) { a.wlh.x * a.wlh.y } else { 0.0 }
}

/// The area of the BEV intersection of two boxes; 0 when either is degenerate (zero or
/// negative size, non-finite values) or they only touch.
pub fn bev_intersection(a: &Box3, b: &Box3) -> f64 {
    if !has_area(a) || !has_area(b) {
        return 0.0;
    }
    // Bounding circles first: most pairs in NMS are far apart.
    let ra = a.wlh.x.hypot(a.wlh.y) / 2.0;
    let rb = b.wlh.x.hypot(b.wlh.y) / 2.0;
    let d = (a.center.x - b.center.x).hypot(a.center.y - b.center.y);
    if d >= ra + rb {
        return 0.0;
    }
    area(&convex_intersection(&a.bev_corners(), &b.bev_corners()))
}

/// The BEV IoU of two boxes in `[0, 1]`; 0 when either is degenerate.
pub fn bev_iou(a: &Box3, b: &Box3) -> f64 {
    let inter = bev_intersection(a, b);
    if inter <= 0.0 {
        return 0.0;
    }
    let union = bev_area(a) + bev_area(b) - inter;
    (inter / union).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

    use super::*;

    /// A BEV box: centre (x, y), length along the heading, width, yaw.
    fn bx(x: f64, y: f64, length: f64, width: f64, yaw: f64) -> Box3 {
        Box3::new([x, y, 0.0], [width, length, 1.0], yaw)
    }

    fn near(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }

    #[test]
    fn identical_and_symmetric_boxes() {
        let a = bx(1.0, -2.0, 4.0, 2.0, 0.3);
        near(bev_iou(&a, &a), 1.0);
        // Turning by pi gives the same footprint.
        near(bev_iou(&a, &bx(1.0, -2.0, 4.0, 2.0, 0.3 + PI)), 1.0);
        // Length and width swapped and turned by pi / 2: the same footprint.
        near(bev_iou(&a, &bx(1.0, -2.0, 2.0, 4.0, 0.3 + FRAC_PI_2)), 1.0);
    }

    #[test]
    fn unit_squares_at_45_degrees() {
        // The intersection is the regular octagon of inradius 1/2: area 8 r^2 tan(pi/8)
        // = 2 (sqrt 2 - 1); IoU = 2 (sqrt 2 - 1) / (2 - 2 (sqrt 2 - 1)) = 1 / sqrt 2.
        let a = bx(0.0, 0.0, 1.0, 1.0, 0.0);
        let b = bx(0.0, 0.0, 1.0, 1.0, FRAC_PI_4);
        near(bev_intersection(&a, &b), 2.0 * (2f64.sqrt() - 1.0));
        near(bev_iou(&a, &b), 1.0 / 2f64.sqrt());
        near(bev_iou(&b, &a), 1.0 / 2f64.sqrt());
    }

    #[test]
    fn hand_computed_overlaps() {
        // 2 x 2 squares one apart: intersection 2, union 6.
        near(
            bev_iou(&bx(0.0, 0.0, 2.0, 2.0, 0.0), &bx(1.0, 0.0, 2.0, 2.0, 0.0)),
            1.0 / 3.0,
        );
        // 4 x 2 and the same turned by 90 degrees: a 2 x 2 cross centre, union 8 + 8 - 4.
        near(
            bev_iou(
                &bx(0.0, 0.0, 4.0, 2.0, 0.0),
                &bx(0.0, 0.0, 4.0, 2.0, FRAC_PI_2),
            ),
            1.0 / 3.0,
        );
        // Containment: 1 x 1 inside 2 x 2.
        near(
            bev_iou(&bx(0.2, 0.1, 1.0, 1.0, 0.7), &bx(0.0, 0.0, 2.0, 2.0, 0.0)),
            0.25,
        );
        // A diamond (side sqrt 2, vertices 1 from its centre) centred on the right edge of a
        // 2 x 2 square: the left half, a triangle of area 1, overlaps; union 4 + 2 - 1.
        let square = bx(1.0, 1.0, 2.0, 2.0, 0.0);
        let diamond = bx(2.0, 1.0, 2f64.sqrt(), 2f64.sqrt(), FRAC_PI_4);
        near(bev_intersection(&square, &diamond), 1.0);
        near(bev_iou(&square, &diamond), 0.2);
    }

    #[test]
    fn degenerate_touching_and_disjoint_boxes() {
        let a = bx(0.0, 0.0, 2.0, 2.0, 0.0);
        // Sharing an edge, sharing a corner, a diamond touching a corner, far apart.
        for b in [
            bx(2.0, 0.0, 2.0, 2.0, 0.0),
            bx(2.0, 2.0, 2.0, 2.0, 0.0),
            // Its left vertex (sqrt 2 / 2 from the centre along -x) on the corner (1, 1).
            bx(1.0 + 0.5 * 2f64.sqrt(), 1.0, 1.0, 1.0, FRAC_PI_4),
            bx(10.0, -3.0, 2.0, 2.0, 0.4),
        ] {
            assert!(bev_iou(&a, &b).abs() < 1e-12, "{b:?}");
        }
        // Zero, negative and non-finite sizes.
        for b in [
            bx(0.0, 0.0, 0.0, 2.0, 0.0),
            bx(0.0, 0.0, 2.0, 0.0, 0.3),
            bx(0.0, 0.0, -2.0, 2.0, 0.0),
            bx(f64::NAN, 0.0, 2.0, 2.0, 0.0),
            bx(0.0, 0.0, 2.0, 2.0, f64::INFINITY),
        ] {
            assert_eq!(bev_iou(&a, &b), 0.0, "{b:?}");
            assert_eq!(bev_iou(&b, &b), 0.0, "{b:?}");
        }
    }

    #[test]
    fn rotated_overlap_matches_a_sampled_area() {
        // An independent estimate: count grid samples inside both footprints.
        let a = bx(0.3, -0.2, 4.5, 1.9, 0.35);
        let b = bx(1.4, 0.6, 3.9, 2.3, -0.8);
        let (lo, hi, n) = (-4.0, 4.0, 1600);
        let step = (hi - lo) / n as f64;
        let mut both = 0usize;
        for i in 0..n {
            for j in 0..n {
                let p = [
                    lo + (i as f64 + 0.5) * step,
                    lo + (j as f64 + 0.5) * step,
                    0.0,
                ];
                if a.contains(p) && b.contains(p) {
                    both += 1;
                }
            }
        }
        let sampled = both as f64 * step * step;
        let exact = bev_intersection(&a, &b);
        assert!(exact > 1.0);
        assert!(
            (exact - sampled).abs() < 0.01 * exact,
            "{exact} vs {sampled}"
        );
    }
}
