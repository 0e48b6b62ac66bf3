//! Geometry on nalgebra: poses (f64), quaternions in the files' w,x,y,z order, 3D boxes with
//! yaw and velocity, point-in-box over many points, BEV corners and frame transforms.
//!
//! Names carry frames: `global_from_ego` maps ego coordinates to global ones, so
//! `ego_from_global = global_from_ego.inverse()` and compositions read right to left like
//! the paper's `T_{t <- i}`.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector2, Vector3};
use rayon::prelude::*;

/// A rigid transform in f64.
pub type Pose = Isometry3<f64>;

/// A unit quaternion from the files' `[w, x, y, z]` order (normalised; a zero quaternion is
/// rejected by the callers' validation before it gets here).
pub fn quat_wxyz(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The `[w, x, y, z]` array of a unit quaternion.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// A pose from a table record's `translation` and `rotation` (w, x, y, z).
pub fn pose_from(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Pose {
    Isometry3::from_parts(
        Translation3::new(translation[0], translation[1], translation[2]),
        quat_wxyz(rotation_wxyz),
    )
}

/// Yaw (rotation about z) of a quaternion, in (-pi, pi], as pyquaternion's `yaw_pitch_roll[0]`.
pub fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// A rotation about z by `yaw`.
pub fn yaw_quat(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// Wraps an angle to [-pi, pi).
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut r = (a + std::f64::consts::PI).rem_euclid(two_pi) - std::f64::consts::PI;
    if r >= std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// A 3D box: centre, size as (width, length, height), yaw about z and planar velocity.
///
/// The box frame has x along the length, y along the width (as the devkits' `Box`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3 {
    pub center: Vector3<f64>,
    /// (width, length, height), the files' `size` order.
    pub wlh: Vector3<f64>,
    pub yaw: f64,
    /// Velocity (vx, vy) in the same frame; NaN where unknown.
    pub velocity: Vector2<f64>,
}

impl Box3 {
    /// A box with unknown (NaN) velocity.
    pub fn new(center: [f64; 3], wlh: [f64; 3], yaw: f64) -> Self {
        Self {
            center: center.into(),
            wlh: wlh.into(),
            yaw,
            velocity: Vector2::new(f64::NAN, f64::NAN),
        }
    }

    /// The box after applying `t` (rotation about any axis is reduced to its yaw part, as boxes
    /// are kept upright; the velocity is rotated, not translated).
    pub fn transformed(&self, t: &Pose) -> Self {
        let center = t.transform_point(&Point3::from(self.center)).coords;
        let q = t.rotation * yaw_quat(self.yaw);
        let v = t.rotation * Vector3::new(self.velocity.x, self.velocity.y, 0.0);
        Self {
            center,
            wlh: self.wlh,
            yaw: yaw_of(&q),
            velocity: Vector2::new(v.x, v.y),
        }
    }

    /// The four BEV corners, counter-clockwise, starting at front-left.
    pub fn bev_corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw.sin_cos();
        let hl = self.wlh.y / 2.0;
        let hw = self.wlh.x / 2.0;
        let local = [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]];
        local.map(|[x, y]| [self.center.x + c * x - s * y, self.center.y + s * x + c * y])
    }

    /// Whether `p` lies inside the box (boundary included, as the devkits' `points_in_box`).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let dx = p[0] - self.center.x;
        let dy = p[1] - self.center.y;
        let dz = p[2] - self.center.z;
        let lx = c * dx + s * dy;
        let ly = -s * dx + c * dy;
        lx.abs() <= self.wlh.y / 2.0 && ly.abs() <= self.wlh.x / 2.0 && dz.abs() <= self.wlh.z / 2.0
    }

    /// Indices of the points inside the box, in order (parallel over points).
    pub fn points_inside(&self, points: &[[f32; 3]]) -> Vec<usize> {
        let m = self.inside_mask(points);
        m.iter()
            .enumerate()
            .filter_map(|(i, &b)| b.then_some(i))
            .collect()
    }

    /// Inside flag per point (parallel over points).
    pub fn inside_mask(&self, points: &[[f32; 3]]) -> Vec<bool> {
        // A bounding-circle reject first: most points of a cloud are far from any given box.
        let r2 = (self.wlh.x * self.wlh.x + self.wlh.y * self.wlh.y) / 4.0;
        let test = |p: &[f32; 3]| {
            let dx = p[0] as f64 - self.center.x;
            let dy = p[1] as f64 - self.center.y;
            dx * dx + dy * dy <= r2 && self.contains([p[0] as f64, p[1] as f64, p[2] as f64])
        };
        if points.len() < 4096 {
            points.iter().map(test).collect()
        } else {
            points.par_iter().map(test).collect()
        }
    }
}

/// Applies `t` to f32 points (computing in f64).
pub fn transform_points(t: &Pose, points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let m = t.to_homogeneous();
    points
        .iter()
        .map(|p| {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            [
                (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + m[(0, 3)]) as f32,
                (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + m[(1, 3)]) as f32,
                (m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + m[(2, 3)]) as f32,
            ]
        })
        .collect()
}

/// Rotates f32 vectors (e.g. radar `vrel`) by the rotation part of `t`; no translation.
pub fn rotate_vectors(t: &Pose, v: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let r = t.rotation.to_rotation_matrix();
    let m = r.matrix();
    v.iter()
        .map(|p| {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            [
                (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z) as f32,
                (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z) as f32,
                (m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z) as f32,
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    #[test]
    fn quaternion_order_is_wxyz() {
        // 90 deg about z: w = cos 45, z = sin 45.
        let h = FRAC_PI_2 / 2.0;
        let q = quat_wxyz([h.cos(), 0.0, 0.0, h.sin()]);
        let v = q * Vector3::x();
        assert!((v - Vector3::y()).norm() < 1e-12);
        assert!((yaw_of(&q) - FRAC_PI_2).abs() < 1e-12);
        assert_eq!(quat_to_wxyz(&q), [h.cos(), 0.0, 0.0, h.sin()]);
    }

    #[test]
    fn pose_composition_reads_right_to_left() {
        let global_from_ego = pose_from([10.0, 0.0, 0.0], quat_to_wxyz(&yaw_quat(FRAC_PI_2)));
        let ego_from_sensor = pose_from([1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
        let p = (global_from_ego * ego_from_sensor).transform_point(&Point3::new(1.0, 0.0, 0.0));
        // Sensor point (1,0,0) -> ego (2,0,0) -> rotated 90 deg -> (0,2,0) -> + (10,0,0).
        assert!((p.coords - Vector3::new(10.0, 2.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn box_contains_matches_rotated_closed_form() {
        // A 2 m wide, 4 m long box rotated 90 deg: its length runs along y.
        let b = Box3::new([0.0, 0.0, 0.0], [2.0, 4.0, 2.0], FRAC_PI_2);
        assert!(b.contains([0.0, 1.9, 0.0]));
        assert!(!b.contains([1.9, 0.0, 0.0]));
        assert!(b.contains([0.99, 0.0, 0.99]));
        assert!(!b.contains([0.0, 0.0, 1.01]));
        // Boundary included.
        assert!(Box3::new([0.0; 3], [2.0, 4.0, 2.0], 0.0).contains([2.0, 1.0, 1.0]));
        let pts: Vec<[f32; 3]> = (0..10000)
            .map(|i| {
                [
                    (i % 100) as f32 * 0.1 - 5.0,
                    (i / 100) as f32 * 0.1 - 5.0,
                    0.0,
                ]
            })
            .collect();
        let inside = b.points_inside(&pts);
        let brute: Vec<usize> = (0..pts.len())
            .filter(|&i| {
                let p = pts[i];
                (p[0] as f64).abs() <= 1.0 + 1e-9 && (p[1] as f64).abs() <= 2.0 + 1e-9
            })
            .collect();
        // Rotation by exactly pi/2 in floating point may move boundary points by an ulp.
        let diff = inside.len().abs_diff(brute.len());
        assert!(diff <= 60, "{} vs {}", inside.len(), brute.len());
        assert!(inside.len() > 700);
    }

    #[test]
    fn bev_corners_of_rotated_box() {
        let b = Box3::new([1.0, 2.0, 0.0], [2.0, 4.0, 1.0], PI / 2.0);
        let c = b.bev_corners();
        // front-left in the box frame (2, 1) rotated by 90 deg -> (-1, 2), plus centre.
        assert!((c[0][0] - 0.0).abs() < 1e-12 && (c[0][1] - 4.0).abs() < 1e-12);
        assert!((c[2][0] - 2.0).abs() < 1e-12 && (c[2][1] - 0.0).abs() < 1e-12);
    }

    #[test]
    fn box_transform_rotates_velocity_and_yaw() {
        let mut b = Box3::new([1.0, 0.0, 0.0], [1.0, 2.0, 1.0], 0.0);
        b.velocity = Vector2::new(3.0, 0.0);
        let t = pose_from([0.0, 0.0, 5.0], quat_to_wxyz(&yaw_quat(FRAC_PI_2)));
        let o = b.transformed(&t);
        assert!((o.center - Vector3::new(0.0, 1.0, 5.0)).norm() < 1e-12);
        assert!((o.yaw - FRAC_PI_2).abs() < 1e-12);
        assert!((o.velocity - Vector2::new(0.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -PI, 0.0, PI, 3.5, 100.0] {
            let w = wrap_angle(a);
            assert!((-PI..PI).contains(&w));
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }
}
