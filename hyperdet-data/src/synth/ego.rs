//! The ego truck: a tractor following its lane with varying speed (its yaw rate comes from the
//! road's curvature and lane geometry), pulling a trailer whose articulation follows the
//! kinematic single-track model `dpsi_t/dt = v / L sin(psi - psi_t)`.
//!
//! The ego body frame (what `ego_pose` and the calibrations refer to) has its origin on the
//! ground under the tractor's rear axle, x forward, z along the ground normal. Sensors are all
//! on the tractor; the trailer is a moving obstacle they see (and the annotated
//! `vehicle.ego_trailer`).

use super::motion::{ActorState, RoadMotion};
use super::road::{Ground, Road};
use crate::geometry::{Pose, wrap_angle};
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Kingpin (fifth wheel) position on the tractor, ego x, metres.
pub const KINGPIN_X: f64 = 0.5;
/// The trailer's box (w, l, h), metres (a 13.6 m semi-trailer; the annotated
/// `vehicle.ego_trailer`).
pub const TRAILER_WLH: [f64; 3] = [2.55, 13.6, 4.0];
/// Trailer front overhang ahead of the kingpin, metres.
pub const TRAILER_FRONT_OVERHANG: f64 = 1.4;
/// Kingpin to trailer axle group, metres (the articulation model's wheelbase).
pub const TRAILER_WHEELBASE: f64 = 7.7;
/// Tractor extent along ego x (rear, front), metres.
pub const TRACTOR_X: (f64, f64) = (-1.9, 4.6);

const TRAILER_DT: f64 = 0.005;
const PREROLL: f64 = 30.0;

/// The ego at one instant, scene-local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoState {
    /// Ego body -> scene-local.
    pub pose: Pose,
    /// Velocity of the body origin.
    pub velocity: [f64; 3],
    pub speed: f64,
    /// Heading about the vertical, radians.
    pub yaw: f64,
    pub yaw_rate: f64,
    /// Longitudinal and lateral acceleration (vehicle frame), m/s^2.
    pub accel: [f64; 2],
    /// Unit normal of the ground (the body's z axis).
    pub up: [f64; 3],
}

impl EgoState {
    /// Velocity of a point fixed to the body at `lever` (ego frame): `v + omega x (R lever)`.
    pub fn point_velocity(&self, lever: &Vector3<f64>) -> [f64; 3] {
        let r = self.pose.rotation * lever;
        let w = Vector3::from(self.up) * self.yaw_rate;
        let c = w.cross(&r);
        [
            self.velocity[0] + c.x,
            self.velocity[1] + c.y,
            self.velocity[2] + c.z,
        ]
    }
}

/// The ego's motion plan and trailer.
#[derive(Debug, Clone)]
pub struct Ego {
    pub motion: RoadMotion,
    pub trailer: bool,
    pub trailer_wlh: [f64; 3],
    road: Road,
    ground: Ground,
    trailer_heading: Vec<f64>,
}

impl Ego {
    /// Plans the ego over scene times `[0, t_end]` (the trailer's articulation is integrated
    /// from well before 0 so that it starts settled).
    pub fn new(
        road: &Road,
        ground: &Ground,
        motion: RoadMotion,
        trailer: bool,
        t_end: f64,
    ) -> Self {
        let mut e = Self {
            motion,
            trailer,
            trailer_wlh: TRAILER_WLH,
            road: road.clone(),
            ground: ground.clone(),
            trailer_heading: Vec::new(),
        };
        let n = ((t_end + PREROLL + 1.0) / TRAILER_DT).ceil() as usize + 2;
        let mut psi_t = e.heading(-PREROLL);
        let mut table = Vec::with_capacity(n);
        for i in 0..n {
            let t = -PREROLL + i as f64 * TRAILER_DT;
            table.push(psi_t);
            // Midpoint step of the articulation ODE.
            let f = |t: f64, psi_t: f64| {
                let v = e.motion.s_dot(t).abs();
                v / TRAILER_WHEELBASE * wrap_angle(e.heading(t) - psi_t).sin()
            };
            let k1 = f(t, psi_t);
            let k2 = f(t + TRAILER_DT / 2.0, psi_t + TRAILER_DT / 2.0 * k1);
            psi_t += TRAILER_DT * k2;
        }
        e.trailer_heading = table;
        e
    }

    /// Heading of the tractor at `t`.
    pub fn heading(&self, t: f64) -> f64 {
        let m = &self.motion;
        let s = m.s(t);
        let d = m.d(t);
        let rp = self.road.at(s);
        let along = m.s_dot(t) * (1.0 - rp.curvature * d);
        rp.heading + m.d_dot(t).atan2(along.abs().max(0.5))
    }

    /// The ego's state at scene time `t`.
    pub fn state(&self, t: f64) -> EgoState {
        let m = &self.motion;
        let s = m.s(t);
        let d = m.d(t);
        let rp = self.road.at(s);
        let xy = self.road.world(s, d);
        let along = m.s_dot(t) * (1.0 - rp.curvature * d);
        let (tg, nm) = (rp.tangent(), rp.normal());
        let dd = m.d_dot(t);
        let v = [along * tg[0] + dd * nm[0], along * tg[1] + dd * nm[1]];
        let g = &self.ground;
        let yaw = wrap_angle(self.heading(t));
        let h = 1e-3;
        let yaw_rate = wrap_angle(self.heading(t + h) - self.heading(t - h)) / (2.0 * h);
        let speed_at = |t: f64| {
            let rp = self.road.at(m.s(t));
            let a = m.s_dot(t) * (1.0 - rp.curvature * m.d(t));
            a.hypot(m.d_dot(t))
        };
        let speed = v[0].hypot(v[1]);
        let accel = [
            (speed_at(t + h) - speed_at(t - h)) / (2.0 * h),
            speed * yaw_rate,
        ];
        let up = g.normal();
        let rotation = body_rotation(yaw, g);
        EgoState {
            pose: Pose::from_parts(
                Translation3::new(xy[0], xy[1], g.plane(xy[0], xy[1])),
                rotation,
            ),
            velocity: [v[0], v[1], g.gx * v[0] + g.gy * v[1]],
            speed,
            yaw,
            yaw_rate,
            accel,
            up,
        }
    }

    fn trailer_heading_at(&self, t: f64) -> f64 {
        let u = ((t + PREROLL) / TRAILER_DT).max(0.0);
        let i = (u.floor() as usize).min(self.trailer_heading.len() - 2);
        let f = (u - i as f64).min(1.0);
        let a = self.trailer_heading[i];
        let b = self.trailer_heading[i + 1];
        a + f * wrap_angle(b - a)
    }

    fn trailer_center(&self, t: f64) -> ([f64; 2], f64) {
        let st_yaw = self.heading(t);
        let m = &self.motion;
        let xy = self.road.world(m.s(t), m.d(t));
        let k = [
            xy[0] + KINGPIN_X * st_yaw.cos(),
            xy[1] + KINGPIN_X * st_yaw.sin(),
        ];
        let psi_t = self.trailer_heading_at(t);
        let back = self.trailer_wlh[1] / 2.0 - TRAILER_FRONT_OVERHANG;
        (
            [k[0] - back * psi_t.cos(), k[1] - back * psi_t.sin()],
            psi_t,
        )
    }

    /// The trailer's state at `t` (centre of its box).
    pub fn trailer_state(&self, ground: &Ground, t: f64) -> ActorState {
        let (c, psi_t) = self.trailer_center(t);
        let h = 1e-3;
        let (ca, ya) = self.trailer_center(t - h);
        let (cb, yb) = self.trailer_center(t + h);
        let v = [(cb[0] - ca[0]) / (2.0 * h), (cb[1] - ca[1]) / (2.0 * h)];
        ActorState {
            center: [
                c[0],
                c[1],
                ground.plane(c[0], c[1]) + self.trailer_wlh[2] / 2.0,
            ],
            yaw: wrap_angle(psi_t),
            velocity: [v[0], v[1], ground.gx * v[0] + ground.gy * v[1]],
            yaw_rate: wrap_angle(yb - ya) / (2.0 * h),
        }
    }
}

/// Body rotation with heading `yaw` on the ground plane: x along the heading in the plane, z
/// along the plane normal.
pub fn body_rotation(yaw: f64, g: &Ground) -> UnitQuaternion<f64> {
    if g.gx == 0.0 && g.gy == 0.0 {
        return crate::geometry::yaw_quat(yaw);
    }
    let (s, c) = yaw.sin_cos();
    let z = Vector3::from(g.normal());
    let x0 = Vector3::new(c, s, g.gx * c + g.gy * s).normalize();
    let y = z.cross(&x0).normalize();
    let x = y.cross(&z);
    let m = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::road::Lanes;
    use rand::SeedableRng;

    #[test]
    fn trailer_follows_the_tractor_through_a_curve() {
        let lanes = Lanes {
            lane_width: 3.5,
            forward: 1,
            backward: 1,
            median: 0.0,
            shoulder: 1.0,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let road = Road::random(
            &mut rng,
            lanes.clone(),
            -800.0,
            1200.0,
            0.0,
            1.0 / 150.0,
            100.0,
        );
        let ground = Ground::flat();
        let ego = Ego::new(
            &road,
            &ground,
            RoadMotion::constant(0.0, -1.75, 1.0, 15.0),
            true,
            20.0,
        );
        for k in 0..40 {
            let t = k as f64 * 0.5;
            let st = ego.state(t);
            let tr = ego.trailer_state(&ground, t);
            // The articulation stays small and the trailer centre about 5.4 m behind the kingpin.
            assert!(wrap_angle(st.yaw - tr.yaw).abs() < 0.2, "{t}");
            let k_xy = st
                .pose
                .transform_point(&nalgebra::Point3::new(KINGPIN_X, 0.0, 0.0));
            let dist = (tr.center[0] - k_xy.x).hypot(tr.center[1] - k_xy.y);
            assert!((dist - 5.4).abs() < 1e-6, "{dist}");
            // Speed of the trailer close to the tractor's.
            assert!(((tr.velocity[0].hypot(tr.velocity[1])) - 15.0).abs() < 0.6);
            // Ego velocity lies along its heading (no side slip at the rear axle).
            let fwd = st.pose.rotation * Vector3::x();
            let v = Vector3::from(st.velocity);
            assert!((v.dot(&fwd) - st.speed).abs() < 1e-6);
        }
    }

    #[test]
    fn body_rotation_aligns_z_with_ground_normal() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let g = Ground::random(&mut rng, 0.05, 0.0);
        let q = body_rotation(0.8, &g);
        let z = q * Vector3::z();
        let n = Vector3::from(g.normal());
        assert!((z - n).norm() < 1e-12);
        assert!((crate::geometry::yaw_of(&q) - 0.8).abs() < 0.01);
    }
}
