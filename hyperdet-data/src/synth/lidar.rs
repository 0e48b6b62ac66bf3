//! The LiDAR model: one ray per (beam, column), cast against the sloped rough ground, the
//! objects and the structures (`raycast.rs`); the nearest surface returns.
//!
//! A return is kept when the target's reflectivity times the incidence cosine beats the range
//! law of the unit (`max_range_m` is where a 10 % Lambertian target at normal incidence is
//! still seen, power falling as `1/r^2`), and not randomly dropped; its range carries Gaussian
//! noise. Ground hits are lifted by the roughness height field, so the ground is a rough,
//! sloped surface that ground removal has to fit. A sweep is an instantaneous snapshot: every
//! point carries the sweep's timestamp (as a motion-compensated cloud would).

use super::World;
use super::materials::GROUND_REFLECTIVITY;
use super::preset::{LidarConfig, LidarMount};
use super::raycast::Occluders;
use super::sampling::normal;
use crate::geometry::Pose;
use crate::pcd::LidarCloud;
use rand::Rng;

/// Unit ray directions of a LiDAR in its sensor frame, beam-major.
pub fn ray_directions(m: &LidarMount) -> Vec<[f64; 3]> {
    let mut v = Vec::with_capacity(m.beams * m.columns);
    let (e0, e1) = (
        m.elevation_min_deg.to_radians(),
        m.elevation_max_deg.to_radians(),
    );
    let fov = m.azimuth_fov_deg.to_radians();
    for b in 0..m.beams {
        let e = if m.beams == 1 {
            0.5 * (e0 + e1)
        } else {
            e0 + (e1 - e0) * b as f64 / (m.beams - 1) as f64
        };
        let (se, ce) = e.sin_cos();
        for c in 0..m.columns {
            let a = -fov / 2.0 + fov * (c as f64 + 0.5) / m.columns as f64;
            let (sa, ca) = a.sin_cos();
            v.push([ce * ca, ce * sa, se]);
        }
    }
    v
}

/// One sweep's inputs.
pub struct LidarSweep<'a> {
    pub cfg: &'a LidarConfig,
    pub mount: &'a LidarMount,
    pub world: &'a World,
    pub occ: &'a Occluders<'a>,
    /// Sensor -> scene-local.
    pub sensor_pose: Pose,
    /// Unit ray directions in the sensor frame ([`ray_directions`]).
    pub dirs: &'a [[f64; 3]],
    /// Timestamp written on every point (Unix microseconds).
    pub timestamp: u64,
}

impl LidarSweep<'_> {
    /// Simulates the sweep (points in the sensor frame).
    pub fn run<R: Rng>(&self, rng: &mut R) -> LidarCloud {
        let m = self.sensor_pose.rotation.to_rotation_matrix();
        let r = m.matrix();
        let o = [
            self.sensor_pose.translation.x,
            self.sensor_pose.translation.y,
            self.sensor_pose.translation.z,
        ];
        let ground = &self.world.ground;
        let gn = ground.normal();
        let max_r = self.mount.max_range_m;
        let mut cloud = LidarCloud::default();
        let cap = self.dirs.len() / 2;
        cloud.xyz.reserve(cap);
        cloud.intensity.reserve(cap);
        for ds in self.dirs {
            let d = [
                r[(0, 0)] * ds[0] + r[(0, 1)] * ds[1] + r[(0, 2)] * ds[2],
                r[(1, 0)] * ds[0] + r[(1, 1)] * ds[1] + r[(1, 2)] * ds[2],
                r[(2, 0)] * ds[0] + r[(2, 1)] * ds[1] + r[(2, 2)] * ds[2],
            ];
            let t_ground = ground.intersect(o, d).unwrap_or(f64::INFINITY);
            let t_lim = t_ground.min(max_r);
            let (t, refl, cos_inc, lift) = match self.occ.cast(o, d, 0.3, t_lim, None, false) {
                Some((h, sref)) => {
                    let n = h.normal;
                    let c = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).abs();
                    (h.t, self.occ.solid(sref).material.reflectivity, c, 0.0)
                }
                None if t_ground <= max_r => {
                    let c = (gn[0] * d[0] + gn[1] * d[1] + gn[2] * d[2]).abs();
                    let px = o[0] + t_ground * d[0];
                    let py = o[1] + t_ground * d[1];
                    (t_ground, GROUND_REFLECTIVITY, c, ground.roughness(px, py))
                }
                None => continue,
            };
            // Range law: a 10 % target at normal incidence is seen out to max_range.
            let signal = refl as f64 * cos_inc.max(0.02);
            if signal < 0.1 * (t / max_r).powi(2) {
                continue;
            }
            if rng.random::<f64>() < self.cfg.dropout {
                continue;
            }
            let tm = normal(rng, t, self.cfg.range_std_m).max(0.0);
            let p = [o[0] + tm * d[0], o[1] + tm * d[1], o[2] + tm * d[2] + lift];
            let v = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
            // Scene -> sensor: R^T v.
            let q = [
                r[(0, 0)] * v[0] + r[(1, 0)] * v[1] + r[(2, 0)] * v[2],
                r[(0, 1)] * v[0] + r[(1, 1)] * v[1] + r[(2, 1)] * v[2],
                r[(0, 2)] * v[0] + r[(1, 2)] * v[1] + r[(2, 2)] * v[2],
            ];
            cloud.xyz.push([q[0] as f32, q[1] as f32, q[2] as f32]);
            let intensity = (255.0 * refl as f64 * (0.3 + 0.7 * cos_inc)).clamp(0.0, 255.0);
            cloud.intensity.push(intensity.round() as f32);
        }
        cloud.timestamp = vec![self.timestamp; cloud.xyz.len()];
        cloud
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::ego::Ego;
    use crate::synth::layout::Area;
    use crate::synth::motion::RoadMotion;
    use crate::synth::preset::default_lidars;
    use crate::synth::raycast::{Occluders, Solid};
    use crate::synth::road::{Ground, Lanes, Road};
    use crate::synth::sampling::stream;

    #[test]
    fn flat_ground_and_a_wall_in_closed_form() {
        let lanes = Lanes {
            lane_width: 3.5,
            forward: 1,
            backward: 1,
            median: 0.0,
            shoulder: 1.0,
        };
        let road = Road::straight(lanes, -300.0, 300.0, 0.0);
        let ground = Ground::flat();
        let ego = Ego::new(
            &road,
            &ground,
            RoadMotion::constant(0.0, 0.0, 1.0, 0.0),
            false,
            1.0,
        );
        // A wall 20 m ahead, across the road.
        let wall = Solid::new(
            [25.0, 0.0, 2.0],
            [0.5, 30.0, 2.0],
            0.0,
            crate::synth::materials::WALL,
            None,
        );
        let world = World::assemble(
            Area::Rural,
            road,
            ground,
            ego,
            vec![wall],
            Vec::new(),
            Vec::new(),
            1.0,
        );
        let cfg = LidarConfig {
            range_std_m: 0.0,
            dropout: 0.0,
            ..LidarConfig::default()
        };
        let mount = default_lidars(32, 256, 64)
            .into_iter()
            .find(|m| m.channel == "LIDAR_TOP_FRONT")
            .unwrap();
        let pose = world.ego.state(0.0).pose
            * crate::geometry::pose_from([mount.x, mount.y, mount.z], [1.0, 0.0, 0.0, 0.0]);
        let occ = Occluders::new(&world.structures, &world.static_grid, Vec::new());
        let dirs = ray_directions(&mount);
        let sweep = LidarSweep {
            cfg: &cfg,
            mount: &mount,
            world: &world,
            occ: &occ,
            sensor_pose: pose,
            dirs: &dirs,
            timestamp: 7,
        };
        let c = sweep.run(&mut stream(&[1]));
        assert!(c.len() > 500);
        let (mut ground_pts, mut wall_pts) = (0, 0);
        for p in &c.xyz {
            let x_ego = p[0] as f64 + mount.x;
            if (p[2] as f64 + mount.z).abs() < 1e-3 {
                ground_pts += 1;
                assert!(
                    x_ego <= 24.5 + 1e-3,
                    "ground seen behind the wall at x = {x_ego}"
                );
            } else {
                // Everything else is the wall's front face at x = 24.5.
                assert!((x_ego - 24.5).abs() < 1e-3, "{p:?}");
                wall_pts += 1;
            }
        }
        assert!(
            ground_pts > 100 && wall_pts > 100,
            "{ground_pts} {wall_pts}"
        );
        assert!(c.timestamp.iter().all(|&t| t == 7));
    }
}
