//! Radar-aware augmentation (paper Sec. 3.5, ALGORITHMS.md section 6) on a training sample:
//! a ground-truth database of radar objects ([`gt_database`]), copy-paste with relocation and
//! Doppler reprojection ([`copy_paste`]), and global flip / rotation / scaling that keep the
//! point features, the boxes, their velocities and the sensor positions consistent
//! ([`global`]). The sample itself is [`crate::sample`]'s.

pub mod copy_paste;
pub mod global;
pub mod gt_database;

use hyperdet_data::geometry::Box3;

/// Whether two boxes overlap in bird's-eye view (separating-axis test on the two rectangles;
/// touching counts as overlapping).
pub fn bev_overlap(a: &Box3, b: &Box3) -> bool {
    let ca = a.bev_corners();
    let cb = b.bev_corners();
    for poly in [&ca, &cb] {
        for k in 0..4 {
            let p = poly[k];
            let q = poly[(k + 1) % 4];
            let axis = [q[1] - p[1], p[0] - q[0]];
            let proj = |c: &[[f64; 2]; 4]| {
                c.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        let d = v[0] * axis[0] + v[1] * axis[1];
                        (lo.min(d), hi.max(d))
                    })
            };
            let (a0, a1) = proj(&ca);
            let (b0, b1) = proj(&cb);
            if a1 < b0 || b1 < a0 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlap_closed_forms() {
        let a = Box3::new([0.0, 0.0, 0.0], [2.0, 2.0, 1.0], 0.0);
        // Axis-aligned neighbours 2.1 m apart do not overlap; 1.9 m apart do.
        assert!(!bev_overlap(
            &a,
            &Box3::new([2.1, 0.0, 0.0], [2.0, 2.0, 1.0], 0.0)
        ));
        assert!(bev_overlap(
            &a,
            &Box3::new([1.9, 0.0, 0.0], [2.0, 2.0, 1.0], 0.0)
        ));
        // A square rotated 45 deg reaches sqrt(2) from its centre along x.
        let r = |x: f64| Box3::new([x, 0.0, 0.0], [2.0, 2.0, 1.0], std::f64::consts::FRAC_PI_4);
        assert!(bev_overlap(&a, &r(1.0 + 2f64.sqrt() - 0.01)));
        assert!(!bev_overlap(&a, &r(1.0 + 2f64.sqrt() + 0.01)));
        // Diagonal placement where the bounding circles overlap but the rectangles do not.
        let thin = |c: [f64; 3], yaw: f64| Box3::new(c, [0.2, 4.0, 1.0], yaw);
        assert!(!bev_overlap(
            &thin([0.0, 0.0, 0.0], 0.0),
            &thin([0.0, 0.5, 0.0], 0.0)
        ));
    }
}
