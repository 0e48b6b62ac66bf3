//! What is measured between a ground-truth box and a prediction (the devkit's
//! `eval/common/utils.py`), plus the devkit's point-in-box test used by the bicycle-rack filter.
//! Each follows the devkit's arithmetic, pyquaternion's rotation matrix included, so that
//! threshold decisions (`distance < threshold`, a point on a box face) agree with it.

use super::boxes::EvalBox;
use super::numpy_compat::py_mod;
use std::f64::consts::PI;

/// Planar distance between the centres (`center_distance`).
pub fn center_distance(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let dx = pred.translation[0] - gt.translation[0];
    let dy = pred.translation[1] - gt.translation[1];
    (dx * dx + dy * dy).sqrt()
}

/// Planar velocity difference (`velocity_l2`); NaN when either velocity is unknown.
pub fn velocity_l2(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let dx = pred.velocity[0] - gt.velocity[0];
    let dy = pred.velocity[1] - gt.velocity[1];
    (dx * dx + dy * dy).sqrt()
}

/// IoU of the two boxes moved to a common centre and heading (`scale_iou`).
pub fn scale_iou(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let [a0, a1, a2] = gt.size;
    let [b0, b1, b2] = pred.size;
    let vol_gt = a0 * a1 * a2;
    let vol_pred = b0 * b1 * b2;
    let inter = a0.min(b0) * a1.min(b1) * a2.min(b2);
    inter / (vol_gt + vol_pred - inter)
}

/// pyquaternion's `rotation_matrix`: the quaternion normalised unless within 1e-14 of unit
/// (a zero quaternion stays zero), then `Q * Qbar^T` restricted to the vector part.
pub fn rotation_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let ss = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    let [w, x, y, z] = if (1.0 - ss).abs() < 1e-14 {
        q
    } else {
        let n = ss.sqrt();
        if n > 0.0 { q.map(|v| v / n) } else { q }
    };
    let qm = [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]];
    let qb = [[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]];
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            let (a, b) = (&qm[i + 1], &qb[j + 1]);
            *v = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
        }
    }
    r
}

/// Yaw of a quaternion as the devkit measures it: the heading of the rotated x axis
/// (`quaternion_yaw`).
pub fn quaternion_yaw(q: [f64; 4]) -> f64 {
    let r = rotation_matrix(q);
    r[1][0].atan2(r[0][0])
}

/// Signed smallest difference from angle `y` to angle `x` under `period` (`angle_diff`).
pub fn angle_diff(x: f64, y: f64, period: f64) -> f64 {
    let mut d = py_mod(x - y + period / 2.0, period) - period / 2.0;
    if d > PI {
        d -= 2.0 * PI;
    }
    d
}

/// Absolute yaw difference (`yaw_diff`).
pub fn yaw_diff(gt: &EvalBox, pred: &EvalBox, period: f64) -> f64 {
    angle_diff(
        quaternion_yaw(gt.rotation),
        quaternion_yaw(pred.rotation),
        period,
    )
    .abs()
}

/// Attribute accuracy, 1 or 0; NaN when the ground truth has no attribute (`attr_acc`).
pub fn attr_acc(gt: &EvalBox, pred: &EvalBox) -> f64 {
    if gt.attribute_name.is_empty() {
        f64::NAN
    } else if gt.attribute_name == pred.attribute_name {
        1.0
    } else {
        0.0
    }
}

/// The devkit's `points_in_box` for one point: project onto the edges from corner 0 of the
/// box (`Box.corners()` under the full rotation, not only yaw) and require
/// `0 <= projection <= edge length^2` on each axis, faces included.
pub fn devkit_point_in_box(
    center: [f64; 3],
    wlh: [f64; 3],
    rotation: [f64; 4],
    p: [f64; 3],
) -> bool {
    let r = rotation_matrix(rotation);
    let [w, l, h] = wlh;
    let corner = |sx: f64, sy: f64, sz: f64| -> [f64; 3] {
        let local = [l / 2.0 * sx, w / 2.0 * sy, h / 2.0 * sz];
        let mut c = [0.0; 3];
        for (k, v) in c.iter_mut().enumerate() {
            *v = r[k][0] * local[0] + r[k][1] * local[1] + r[k][2] * local[2] + center[k];
        }
        c
    };
    // Corners 0, 4, 1, 3 of the devkit's ordering.
    let p1 = corner(1.0, 1.0, 1.0);
    let px = corner(-1.0, 1.0, 1.0);
    let py = corner(1.0, -1.0, 1.0);
    let pz = corner(1.0, 1.0, -1.0);
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let v = sub(p, p1);
    [sub(px, p1), sub(py, p1), sub(pz, p1)].iter().all(|&e| {
        let t = dot(e, v);
        0.0 <= t && t <= dot(e, e)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(t: [f64; 3], s: [f64; 3], yaw: f64) -> EvalBox {
        let mut b = EvalBox::new(
            "s",
            t,
            s,
            [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
            "car",
        );
        b.velocity = [1.0, 2.0];
        b
    }

    #[test]
    fn errors_of_known_pairs() {
        let g = bx([0.0, 0.0, 0.0], [2.0, 4.0, 1.5], 0.1);
        let mut p = bx([3.0, 4.0, 9.0], [1.0, 4.0, 3.0], 0.1 + PI);
        p.velocity = [4.0, 6.0];
        assert_eq!(center_distance(&g, &p), 5.0);
        assert_eq!(velocity_l2(&g, &p), 5.0);
        // inter 1*4*1.5 = 6, union 12 + 12 - 6 = 18
        assert!((scale_iou(&g, &p) - 1.0 / 3.0).abs() < 1e-15);
        assert!((yaw_diff(&g, &p, 2.0 * PI) - PI).abs() < 1e-12);
        assert!(yaw_diff(&g, &p, PI) < 1e-12);
        assert!((quaternion_yaw(g.rotation) - 0.1).abs() < 1e-15);
        // Non-unit quaternions are normalised first; a zero quaternion gives yaw 0.
        assert!(
            (quaternion_yaw([2.0 * 0.3f64.cos(), 0.0, 0.0, 2.0 * 0.3f64.sin()]) - 0.6).abs()
                < 1e-12
        );
        assert_eq!(quaternion_yaw([0.0; 4]), 0.0);
    }

    #[test]
    fn angle_diff_wraps_like_python() {
        assert!((angle_diff(3.0, -3.0, 2.0 * PI) - (6.0 - 2.0 * PI)).abs() < 1e-12);
        assert!((angle_diff(-3.0, 3.0, 2.0 * PI) + (6.0 - 2.0 * PI)).abs() < 1e-12);
        assert!((angle_diff(1.5, -1.5, PI) - (3.0 - PI)).abs() < 1e-12);
    }

    #[test]
    fn point_in_box_includes_faces_and_follows_rotation() {
        let q = [(0.25f64).cos(), 0.0, 0.0, (0.25f64).sin()];
        let c = [10.0, 5.0, 1.0];
        assert!(devkit_point_in_box(c, [2.0, 4.0, 2.0], q, c));
        // Along the rotated length axis, just inside and outside the half length 2.
        let (s, co) = (0.5f64).sin_cos();
        let at = |d: f64| [c[0] + d * co, c[1] + d * s, 1.0];
        assert!(devkit_point_in_box(c, [2.0, 4.0, 2.0], q, at(1.99)));
        assert!(!devkit_point_in_box(c, [2.0, 4.0, 2.0], q, at(2.01)));
        // Axis-aligned face exactly on the boundary counts as inside.
        let id = [1.0, 0.0, 0.0, 0.0];
        assert!(devkit_point_in_box(
            [0.0; 3],
            [2.0, 4.0, 2.0],
            id,
            [2.0, 1.0, 1.0]
        ));
        assert!(!devkit_point_in_box(
            [0.0; 3],
            [2.0, 4.0, 2.0],
            id,
            [0.0, 0.0, 1.5]
        ));
    }
}
