//! Global augmentations of a whole sample: flip about the x axis, rotation about z, uniform
//! scaling (ALGORITHMS.md section 6). The rig moves rigidly with the scene, so the scalar
//! Doppler is unchanged by flip and rotation; box velocities, sensor positions and sensor
//! velocities are flipped / rotated with the points. Scaling scales every length and velocity,
//! so `v_d` is scaled by the same factor. Each keeps the static-Doppler identity
//! `v_d = -u . v_s` of every static return.

use crate::sample::DetSample;
use hyperdet_data::geometry::Pose;
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Mirrors the sample across the x axis (y -> -y).
pub fn flip_y(s: &mut DetSample) {
    for p in &mut s.cloud.points {
        p.xyz[1] = -p.xyz[1];
    }
    for b in &mut s.boxes {
        b.bbox.center.y = -b.bbox.center.y;
        b.bbox.yaw = -b.bbox.yaw;
        b.bbox.velocity.y = -b.bbox.velocity.y;
    }
    let m = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
    for sw in &mut s.cloud.sweeps {
        let t = sw.key_from_sensor.translation.vector;
        // M R M is a proper rotation: the mirrored sensor frame, re-handed.
        let r = m
            * sw.key_from_sensor
                .rotation
                .to_rotation_matrix()
                .into_inner()
            * m;
        sw.key_from_sensor = Pose::from_parts(
            Translation3::new(t.x, -t.y, t.z),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
        );
        sw.velocity[1] = -sw.velocity[1];
    }
}

/// Rotates the sample by `angle` (radians) about the ego z axis.
pub fn rotate(s: &mut DetSample, angle: f64) {
    let (sn, cs) = angle.sin_cos();
    let (sf, cf) = (sn as f32, cs as f32);
    for p in &mut s.cloud.points {
        let [x, y, z] = p.xyz;
        p.xyz = [cf * x - sf * y, sf * x + cf * y, z];
    }
    for b in &mut s.boxes {
        let c = b.bbox.center;
        b.bbox.center = Vector3::new(cs * c.x - sn * c.y, sn * c.x + cs * c.y, c.z);
        b.bbox.yaw = hyperdet_data::geometry::wrap_angle(b.bbox.yaw + angle);
        let v = b.bbox.velocity;
        b.bbox.velocity = nalgebra::Vector2::new(cs * v.x - sn * v.y, sn * v.x + cs * v.y);
    }
    let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
    for sw in &mut s.cloud.sweeps {
        sw.key_from_sensor = Pose::from_parts(Translation3::identity(), q) * sw.key_from_sensor;
        sw.velocity = super::gt_database::rotate_z(angle, sw.velocity);
    }
}

/// Scales the sample by `factor` about the ego origin.
pub fn scale(s: &mut DetSample, factor: f64) {
    let f = factor as f32;
    for p in &mut s.cloud.points {
        p.xyz = p.xyz.map(|v| v * f);
        p.v_d *= f;
    }
    for b in &mut s.boxes {
        b.bbox.center *= factor;
        b.bbox.wlh *= factor;
        b.bbox.velocity *= factor;
    }
    for sw in &mut s.cloud.sweeps {
        sw.key_from_sensor.translation.vector *= factor;
        sw.velocity = sw.velocity.map(|v| v * factor);
    }
}
