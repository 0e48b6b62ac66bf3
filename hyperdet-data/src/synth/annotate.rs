//! Annotation of a keyframe: which agents get a box (within range of the ego), the box as
//! written (global translation, size w/l/h, yaw rotation), attributes from the agent's state,
//! visibility from line-of-sight tests against the LiDARs; and the ego-motion records.

use super::World;
use super::calibration::Calibration;
use super::preset::Preset;
use super::raycast::{Occluders, SolidRef};
use crate::geometry::{Box3, quat_to_wxyz, quat_wxyz, yaw_of, yaw_quat};
use crate::truckscenes::EgoMotion;

/// One candidate box at a keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyBox {
    pub actor: usize,
    /// As written: global translation, size (w, l, h), rotation (w, x, y, z).
    pub translation: [f64; 3],
    pub size: [f64; 3],
    pub rotation: [f64; 4],
    /// The box a reader builds from the written record (global frame).
    pub global: Box3,
    pub attributes: Vec<&'static str>,
    /// Visible fraction in [0, 1].
    pub visible: f64,
}

/// The four TruckScenes visibility levels, tokens "1" to "4".
pub const VISIBILITY_LEVELS: [&str; 4] = ["v0-40", "v40-60", "v60-80", "v80-100"];

/// The visibility token of a visible fraction.
pub fn visibility_token(v: f64) -> String {
    let level = if v < 0.4 {
        1
    } else if v < 0.6 {
        2
    } else if v < 0.8 {
        3
    } else {
        4
    };
    level.to_string()
}

/// The candidate boxes at scene time `t`: every agent whose centre lies within the annotation
/// range of the ego (BEV distance).
pub fn key_boxes(
    world: &World,
    preset: &Preset,
    lidar_cal: &[Calibration],
    t: f64,
    origin: [f64; 3],
) -> Vec<KeyBox> {
    let ego = world.ego.state(t);
    let exy = [ego.pose.translation.x, ego.pose.translation.y];
    let (dynamic, _) = world.dynamic_solids(t, exy, 260.0);
    let occ = Occluders::new(&world.structures, &world.static_grid, dynamic);
    let lidars: Vec<_> = lidar_cal
        .iter()
        .zip(&preset.lidar.sensors)
        .map(|(c, m)| (ego.pose * c.ego_from_sensor(), m))
        .collect();
    let range = preset.world.annotation_range_m;
    let mut out = Vec::new();
    for (i, a) in world.actors.iter().enumerate() {
        let st = world.actor_state(i, t);
        if (st.center[0] - exy[0]).hypot(st.center[1] - exy[1]) > range {
            continue;
        }
        let translation = [
            origin[0] + st.center[0],
            origin[1] + st.center[1],
            origin[2] + st.center[2],
        ];
        let rotation = quat_to_wxyz(&yaw_quat(st.yaw));
        let global = Box3::new(translation, a.wlh, yaw_of(&quat_wxyz(rotation)));
        let me = occ
            .dynamic
            .iter()
            .position(|s| s.actor == Some(i as u32))
            .map(SolidRef::Dynamic);
        let visible = match me {
            Some(r) => visible_fraction(&occ, r, &lidars),
            None => 0.0,
        };
        out.push(KeyBox {
            actor: i,
            translation,
            size: a.wlh,
            rotation,
            global,
            attributes: a.attributes(&st),
            visible,
        });
    }
    out
}

fn visible_fraction(
    occ: &Occluders,
    me: SolidRef,
    lidars: &[(crate::geometry::Pose, &super::preset::LidarMount)],
) -> f64 {
    let s = *occ.solid(me);
    let mut seen = 0;
    let mut total = 0;
    for i in [-0.7, 0.0, 0.7] {
        for j in [-0.7, 0.0, 0.7] {
            for k in [-0.7, 0.0, 0.7] {
                total += 1;
                let p = s.to_world([i * s.half[0], j * s.half[1], k * s.half[2]]);
                let vis = lidars.iter().any(|(pose, m)| {
                    let q = pose.inverse_transform_point(&nalgebra::Point3::from(p));
                    let r = q.coords.norm();
                    if r < 0.1 || r > m.max_range_m {
                        return false;
                    }
                    let az = q.y.atan2(q.x).to_degrees();
                    let el = (q.z / r).asin().to_degrees();
                    if az.abs() > m.azimuth_fov_deg / 2.0
                        || el < m.elevation_min_deg
                        || el > m.elevation_max_deg
                    {
                        return false;
                    }
                    let o = pose.translation.vector;
                    occ.line_of_sight([o.x, o.y, o.z], p, Some(me), false)
                });
                seen += usize::from(vis);
            }
        }
    }
    seen as f64 / total as f64
}

/// The chassis and cabin ego-motion records at scene time `t` (token and timestamp left for
/// the caller). Vehicle-frame velocity and acceleration (gravity not included), attitude from
/// the body rotation; the cabin adds its suspension's pitch and roll under acceleration.
pub fn ego_motion_records(world: &World, t: f64) -> (EgoMotion, EgoMotion) {
    let at = |t: f64| {
        let s = world.ego.state(t);
        let (roll, pitch, _) = s.pose.rotation.euler_angles();
        (s, roll, pitch)
    };
    let (s, roll, pitch) = at(t);
    let h = 0.005;
    let (_, r0, p0) = at(t - h);
    let (_, r1, p1) = at(t + h);
    // Cabin suspension: ~0.4 deg of pitch and roll per m/s^2.
    let k = 0.4f64.to_radians();
    let cab = |s: &super::ego::EgoState, roll: f64, pitch: f64| {
        (roll + k * s.accel[1], pitch - k * s.accel[0])
    };
    let (s0, _, _) = at(t - h);
    let (s1, _, _) = at(t + h);
    let (cr, cp) = cab(&s, roll, pitch);
    let (cr0, cp0) = cab(&s0, r0, p0);
    let (cr1, cp1) = cab(&s1, r1, p1);
    let rec = |roll: f64, pitch: f64, roll_rate: f64, pitch_rate: f64| EgoMotion {
        token: String::new(),
        timestamp: 0,
        vx: (s.velocity[0].powi(2) + s.velocity[1].powi(2) + s.velocity[2].powi(2)).sqrt(),
        vy: 0.0,
        vz: 0.0,
        ax: s.accel[0],
        ay: s.accel[1],
        az: 0.0,
        yaw: s.yaw,
        pitch,
        roll,
        yaw_rate: s.yaw_rate,
        pitch_rate,
        roll_rate,
    };
    (
        rec(roll, pitch, (r1 - r0) / (2.0 * h), (p1 - p0) / (2.0 * h)),
        rec(cr, cp, (cr1 - cr0) / (2.0 * h), (cp1 - cp0) / (2.0 * h)),
    )
}
