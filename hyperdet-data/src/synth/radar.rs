//! The radar sensor model (Continental ARS 548-like), one sweep at a time.
//!
//! Radar returns come mostly from persistent dominant scatterers (corners, edges, poles, wheel
//! houses, facets turned to the sensor) that repeat from sweep to sweep and are seen by every
//! radar whose field of view holds them, plus a weaker diffuse part. So every solid carries a
//! set of persistent scattering centres, fixed in its own frame (they move with a moving object)
//! and drawn deterministically from the scene seed and the solid's identity, with counts from
//! the material's density model (`materials.rs`, `persistent_centres`); the share
//! `diffuse_fraction` of that density is instead drawn afresh at random places on the visible
//! faces in every sweep. In each sweep, a centre on a face seen from the radar (facets only
//! within their aspect lobe) wanders by `scatter_jitter_m` and is detected with the
//! probability of a Swerling-I target under the radar equation,
//! `SNR = RCS * sensitivity / r^4` (antenna gain falling off towards the edge of the azimuth
//! field of view), `P_d = exp(-1 / SNR)`, and only if nothing else stands on the line of sight.
//! A detection is measured with noise in range, azimuth and (much worse) elevation, converted
//! to Cartesian, and with a Doppler
//!
//! `v_d = u . (v_obj - v_sensor) + noise`,
//!
//! `u` the unit vector from the sensor to the scattering centre, `v_obj` the velocity of the
//! material point (rigid-body motion of the object, zero for the static world) and
//! `v_sensor = v_ego + omega x (R lever)` the velocity of the radar itself from the ego's linear
//! and yaw motion at the mounting point.
//!
//! Added to the physical returns: ground clutter (weak, near, static), false alarms (uniform in
//! the field of view, random Doppler) and multipath ghosts (a moving object's return mirrored
//! across a guard rail or wall, the mirror image moving with the mirrored velocity). Each radar
//! draws these independently, so they are seen by one radar and not by its neighbour. At most
//! `max_detections` are kept, strongest first.
//!
//! **`vrel` convention.** A radar measures only the radial velocity. The simulator writes
//! `vrel = v_d * p / |p|` (the radial vector along the written point `p`, sensor frame), so the
//! reader's `v_d = vrel . p / |p|` (FORMATS.md section 1) returns exactly the simulated
//! Doppler; the tangential part of `vrel` is zero.

use super::World;
use super::layout::Reflector;
use super::motion::ActorState;
use super::preset::{RadarConfig, RadarMount};
use super::raycast::{Occluders, Solid, SolidRef};
use super::sampling::{normal, poisson, stream, uniform};
use crate::geometry::Pose;
use crate::pcd::RadarPoint;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// One sweep's inputs.
pub struct RadarSweep<'a> {
    pub cfg: &'a RadarConfig,
    pub mount: &'a RadarMount,
    pub world: &'a World,
    pub occ: &'a Occluders<'a>,
    /// States of the actors of `occ.dynamic` (same order).
    pub states: &'a [ActorState],
    /// Sensor -> scene-local.
    pub sensor_pose: Pose,
    /// Velocity of the radar, scene frame.
    pub v_sensor: [f64; 3],
    /// A road arc length near the sensor (start of the road-coordinate search).
    pub s_hint: f64,
    /// `[seed, scene]`: the key of the scene's persistent scattering centres (the same for
    /// every radar and sweep of the scene).
    pub scene_seed: [u64; 2],
}

/// Where a detection came from (for tests and statistics; not written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Structure,
    Actor(u32),
    Ground,
    FalseAlarm,
    Ghost,
}

/// A detection before writing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub point: RadarPoint,
    pub snr_db: f64,
    pub source: Source,
}

struct Frame {
    o: [f64; 3],
    /// Rows of the scene -> sensor rotation.
    rt: [[f64; 3]; 3],
    half_az: f64,
    half_el: f64,
}

impl Frame {
    fn to_sensor(&self, p: [f64; 3]) -> [f64; 3] {
        let v = [p[0] - self.o[0], p[1] - self.o[1], p[2] - self.o[2]];
        [
            self.rt[0][0] * v[0] + self.rt[0][1] * v[1] + self.rt[0][2] * v[2],
            self.rt[1][0] * v[0] + self.rt[1][1] * v[1] + self.rt[1][2] * v[2],
            self.rt[2][0] * v[0] + self.rt[2][1] * v[1] + self.rt[2][2] * v[2],
        ]
    }
}

fn spherical(q: [f64; 3]) -> (f64, f64, f64) {
    let r = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
    let az = q[1].atan2(q[0]);
    let el = if r > 0.0 {
        (q[2] / r).clamp(-1.0, 1.0).asin()
    } else {
        0.0
    };
    (r, az, el)
}

/// Where a persistent scatterer sits and when it is seen.
#[derive(Debug, Clone, Copy, PartialEq)]
enum CentreKind {
    /// On face (`axis`, `sign`) of the box; seen while the cosine between the face normal and
    /// the direction to the radar exceeds `lobe` (uniform in [0, 1]), so that on average a face
    /// shows the share `cos` of its facets, as the projected area of the diffuse model.
    Facet { axis: usize, sign: f64, lobe: f64 },
    /// Along the solid's length (local x) on its side `sign` (local y): corrugations, posts,
    /// wheels; seen whenever that side is.
    Line { sign: f64 },
    /// On the vertical edge at local corner (`sx`, `sy`): seen while either adjacent face is.
    Edge { sx: f64, sy: f64 },
}

/// One persistent scattering centre in its solid's own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Centre {
    local: [f64; 3],
    /// Mean RCS of this centre, dBsm (the Swerling-I fluctuation is per sweep).
    rcs_dbsm: f64,
    kind: CentreKind,
}

/// The persistent scattering centres of solid `identity` (`[0, structure index]` or
/// `[1, actor index]`) of the scene keyed by `scene_seed`: a deterministic function of these,
/// the solid's size and material, independent of the viewpoint, so that every radar and sweep
/// sees the same physical scatterers and they move with the solid.
///
/// Counts follow the material's density model (`materials.rs`) scaled by `scale`: each face
/// carries `per_m2 x area` facets (on average `per_m2 x area x cos` are seen, the diffuse
/// model's projected area); each long side `per_m x length` line scatterers (one side is
/// seen at a time); the four vertical edges together `4/3 x fixed` corner scatterers (from a
/// generic viewpoint three of the four edges are seen). Mean RCS per centre around `rcs_dbsm`
/// with spread `rcs_spread_db`, once.
fn persistent_centres(
    scene_seed: [u64; 2],
    identity: [u64; 2],
    s: &Solid,
    scale: f64,
) -> Vec<Centre> {
    let mat = s.material;
    let h = s.half;
    let mut rng = stream(&[
        scene_seed[0],
        scene_seed[1],
        0x5ca7,
        identity[0],
        identity[1],
    ]);
    let mut out = Vec::new();
    let rcs = |rng: &mut ChaCha8Rng| normal(rng, mat.rcs_dbsm, mat.rcs_spread_db);
    let sym = |rng: &mut ChaCha8Rng, half: f64| (2.0 * rng.random::<f64>() - 1.0) * half;
    if mat.per_m2 > 0.0 {
        for (axis, sign) in [(0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0), (2, 1.0)] {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let n = poisson(&mut rng, scale * mat.per_m2 * 4.0 * h[a] * h[b]);
            for _ in 0..n {
                let mut local = [0.0; 3];
                local[axis] = sign * h[axis];
                local[a] = sym(&mut rng, h[a]);
                local[b] = sym(&mut rng, h[b]);
                let lobe = rng.random::<f64>();
                out.push(Centre {
                    local,
                    rcs_dbsm: rcs(&mut rng),
                    kind: CentreKind::Facet { axis, sign, lobe },
                });
            }
        }
    }
    if mat.per_m > 0.0 {
        for sign in [-1.0, 1.0] {
            let n = poisson(&mut rng, scale * mat.per_m * 2.0 * h[0]);
            for _ in 0..n {
                let local = [sym(&mut rng, h[0]), sign * h[1], sym(&mut rng, h[2])];
                out.push(Centre {
                    local,
                    rcs_dbsm: rcs(&mut rng),
                    kind: CentreKind::Line { sign },
                });
            }
        }
    }
    if mat.fixed > 0.0 {
        let n = poisson(&mut rng, scale * mat.fixed * 4.0 / 3.0);
        for _ in 0..n {
            let sx = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let sy = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let local = [sx * h[0], sy * h[1], sym(&mut rng, h[2])];
            out.push(Centre {
                local,
                rcs_dbsm: rcs(&mut rng),
                kind: CentreKind::Edge { sx, sy },
            });
        }
    }
    out
}

impl RadarSweep<'_> {
    /// Simulates the sweep. `rng` is this reading's own stream.
    pub fn run<R: Rng>(&self, rng: &mut R) -> Vec<Detection> {
        let cfg = self.cfg;
        let m = self.sensor_pose.rotation.to_rotation_matrix();
        let mm = m.matrix();
        let rt = [
            [mm[(0, 0)], mm[(1, 0)], mm[(2, 0)]],
            [mm[(0, 1)], mm[(1, 1)], mm[(2, 1)]],
            [mm[(0, 2)], mm[(1, 2)], mm[(2, 2)]],
        ];
        let o = [
            self.sensor_pose.translation.x,
            self.sensor_pose.translation.y,
            self.sensor_pose.translation.z,
        ];
        let fov = if self.mount.rear {
            cfg.fov_azimuth_rear_deg
        } else {
            cfg.fov_azimuth_deg
        };
        let f = Frame {
            o,
            rt,
            half_az: (fov / 2.0).to_radians(),
            half_el: (cfg.fov_elevation_deg / 2.0).to_radians(),
        };
        let mut out: Vec<Detection> = Vec::new();
        let sensor_road = self.world.road.to_road([o[0], o[1]], self.s_hint);

        // Physical scatterers: the static world, then moving things.
        for (i, s) in self.occ.static_solids.iter().enumerate() {
            self.scatter(rng, &f, s, SolidRef::Static(i), None, &mut out, sensor_road);
        }
        for (i, s) in self.occ.dynamic.iter().enumerate() {
            self.scatter(
                rng,
                &f,
                s,
                SolidRef::Dynamic(i),
                Some(&self.states[i]),
                &mut out,
                sensor_road,
            );
        }

        // Ground clutter: weak returns from the road surface and verge, area-uniform in range.
        let n_gc = poisson(rng, cfg.ground_clutter_per_sweep);
        let heading = mm[(1, 0)].atan2(mm[(0, 0)]);
        let (r0, r1) = (cfg.min_range_m.max(3.0), cfg.max_range_m.min(90.0));
        for _ in 0..n_gc {
            if r1 <= r0 {
                break;
            }
            let az = uniform(rng, -f.half_az, f.half_az);
            let rho = uniform(rng, r0 * r0, r1 * r1).sqrt();
            let x = o[0] + rho * (heading + az).cos();
            let y = o[1] + rho * (heading + az).sin();
            let p = [x, y, self.world.ground.height(x, y) + 0.02];
            let rcs = normal(rng, cfg.ground_clutter_rcs_dbsm, 4.0);
            if let Some(d) = self.detect(rng, &f, p, [0.0; 3], rcs, 0.0, None, Source::Ground) {
                out.push(d);
            }
        }

        // False alarms: noise crossings of the detection threshold anywhere in the field of view.
        for _ in 0..poisson(rng, cfg.false_alarms_per_sweep) {
            let r = uniform(rng, cfg.min_range_m, cfg.max_range_m);
            let az = uniform(rng, -f.half_az, f.half_az);
            let el = uniform(rng, -f.half_el, f.half_el);
            let q = [
                r * el.cos() * az.cos(),
                r * el.cos() * az.sin(),
                r * el.sin(),
            ];
            let v_d = uniform(rng, -30.0, 30.0);
            out.push(Detection {
                point: RadarPoint {
                    xyz: [q[0] as f32, q[1] as f32, q[2] as f32],
                    vrel: [
                        (v_d * q[0] / r) as f32,
                        (v_d * q[1] / r) as f32,
                        (v_d * q[2] / r) as f32,
                    ],
                    rcs: uniform(rng, -25.0, 0.0) as f32,
                },
                snr_db: uniform(rng, 0.0, 3.0),
                source: Source::FalseAlarm,
            });
        }

        if out.len() > cfg.max_detections {
            out.sort_by(|a, b| b.snr_db.total_cmp(&a.snr_db));
            out.truncate(cfg.max_detections);
        }
        out.shuffle(rng);
        out
    }

    /// Candidate scattering centres of one solid: its persistent scatterers on the faces seen
    /// from this radar, then a fresh diffuse part.
    #[allow(clippy::too_many_arguments)]
    fn scatter<R: Rng>(
        &self,
        rng: &mut R,
        f: &Frame,
        s: &Solid,
        me: SolidRef,
        state: Option<&ActorState>,
        out: &mut Vec<Detection>,
        sensor_road: (f64, f64),
    ) {
        let cfg = self.cfg;
        let mat = s.material;
        let q = f.to_sensor(s.center);
        let (rc, azc, elc) = spherical(q);
        let rad = s.radius();
        if rc - rad > cfg.max_range_m {
            return;
        }
        if rc > rad {
            let ang = (rad / rc).asin();
            if azc.abs() - ang > f.half_az || elc.abs() - ang > f.half_el {
                return;
            }
        }
        let faces = s.visible_faces(f.o);
        if faces.is_empty() {
            return;
        }
        let moving = state.is_some_and(|st| st.speed() > 0.5 || st.yaw_rate.abs() > 0.05);
        let source = match s.actor {
            Some(a) => Source::Actor(a),
            None => Source::Structure,
        };
        let diffuse = cfg.diffuse_fraction.clamp(0.0, 1.0);

        // Persistent scatterers: the same ones in every sweep and for every radar.
        if diffuse < 1.0 {
            let identity = match (me, s.actor) {
                (_, Some(a)) => [1, a as u64],
                (SolidRef::Static(i), None) => [0, i as u64],
                (SolidRef::Dynamic(i), None) => [2, i as u64],
            };
            let seen = |axis: usize, sign: f64| {
                faces
                    .iter()
                    .find(|fc| fc.axis == axis && fc.sign == sign)
                    .map(|fc| fc.cos)
            };
            for c in persistent_centres(
                self.scene_seed,
                identity,
                s,
                cfg.scatter_scale * (1.0 - diffuse),
            ) {
                let visible = match c.kind {
                    CentreKind::Facet { axis, sign, lobe } => {
                        seen(axis, sign).is_some_and(|cos| cos > lobe)
                    }
                    CentreKind::Line { sign } => seen(1, sign).is_some(),
                    CentreKind::Edge { sx, sy } => seen(0, sx).is_some() || seen(1, sy).is_some(),
                };
                if !visible {
                    continue;
                }
                let j = cfg.scatter_jitter_m;
                let local = [
                    normal(rng, c.local[0], j),
                    normal(rng, c.local[1], j),
                    normal(rng, c.local[2], j),
                ];
                let p = s.to_world(local);
                self.emit(
                    rng,
                    f,
                    p,
                    c.rcs_dbsm,
                    me,
                    state,
                    source,
                    moving,
                    out,
                    sensor_road,
                );
            }
        }

        // Diffuse part: fresh places on the visible faces in every sweep.
        if diffuse <= 0.0 {
            return;
        }
        let projected: f64 = faces.iter().map(|fc| fc.area * fc.cos).sum();
        let lambda = diffuse
            * cfg.scatter_scale
            * (mat.per_m2 * projected + mat.per_m * 2.0 * s.half[0] + mat.fixed);
        let n = poisson(rng, lambda);
        if n == 0 {
            return;
        }
        let weights: Vec<f64> = faces
            .iter()
            .map(|fc| fc.area * (0.2 + 0.8 * fc.cos))
            .collect();
        let total: f64 = weights.iter().sum();
        for _ in 0..n {
            let mut u = rng.random::<f64>() * total;
            let mut k = 0;
            while k + 1 < faces.len() && u >= weights[k] {
                u -= weights[k];
                k += 1;
            }
            let p = s.point_on_face(&faces[k], rng.random(), rng.random());
            let rcs = normal(rng, mat.rcs_dbsm, mat.rcs_spread_db);
            self.emit(rng, f, p, rcs, me, state, source, moving, out, sensor_road);
        }
    }

    /// Detection test of one candidate centre at scene point `p` on solid `me`, with its
    /// multipath ghost for moving objects.
    #[allow(clippy::too_many_arguments)]
    fn emit<R: Rng>(
        &self,
        rng: &mut R,
        f: &Frame,
        p: [f64; 3],
        rcs: f64,
        me: SolidRef,
        state: Option<&ActorState>,
        source: Source,
        moving: bool,
        out: &mut Vec<Detection>,
        sensor_road: (f64, f64),
    ) {
        let v = state.map_or([0.0; 3], |st| st.point_velocity(p));
        if let Some(d) = self.detect(rng, f, p, v, rcs, 0.0, Some(me), source) {
            out.push(d);
            if moving
                && rng.random::<f64>() < self.cfg.ghost_probability
                && let Some(g) = self.ghost(rng, f, p, v, rcs, sensor_road)
            {
                out.push(g);
            }
        }
    }

    /// Detection test and measurement of a scattering centre at scene point `p` moving with
    /// `v`; `extra_loss_db` for multipath. `skip` is the solid the centre lies on.
    #[allow(clippy::too_many_arguments)]
    fn detect<R: Rng>(
        &self,
        rng: &mut R,
        f: &Frame,
        p: [f64; 3],
        v: [f64; 3],
        rcs: f64,
        extra_loss_db: f64,
        skip: Option<SolidRef>,
        source: Source,
    ) -> Option<Detection> {
        let cfg = self.cfg;
        let q = f.to_sensor(p);
        let (r, az, el) = spherical(q);
        if r < cfg.min_range_m
            || r > cfg.max_range_m
            || az.abs() > f.half_az
            || el.abs() > f.half_el
        {
            return None;
        }
        let edge = az / f.half_az;
        let snr_db = rcs + cfg.sensitivity_db
            - 40.0 * r.log10()
            - cfg.edge_loss_db * edge * edge
            - extra_loss_db;
        let pd = (-1.0 / 10f64.powf(snr_db / 10.0)).exp();
        if rng.random::<f64>() >= pd {
            return None;
        }
        // Ghost images lie behind the mirror: their line of sight is the mirrored path.
        if source != Source::Ghost && !self.occ.line_of_sight(f.o, p, skip, true) {
            return None;
        }
        let u = [
            (p[0] - f.o[0]) / r,
            (p[1] - f.o[1]) / r,
            (p[2] - f.o[2]) / r,
        ];
        let rel = [
            v[0] - self.v_sensor[0],
            v[1] - self.v_sensor[1],
            v[2] - self.v_sensor[2],
        ];
        let v_d = normal(
            rng,
            u[0] * rel[0] + u[1] * rel[1] + u[2] * rel[2],
            cfg.doppler_std_mps,
        );
        let az_std = cfg.azimuth_std_deg.to_radians() * (1.0 + edge * edge);
        let rm = normal(rng, r, cfg.range_std_m).max(0.05);
        let azm = normal(rng, az, az_std);
        let elm = normal(rng, el, cfg.elevation_std_deg.to_radians());
        let qm = [
            rm * elm.cos() * azm.cos(),
            rm * elm.cos() * azm.sin(),
            rm * elm.sin(),
        ];
        Some(Detection {
            point: RadarPoint {
                xyz: [qm[0] as f32, qm[1] as f32, qm[2] as f32],
                vrel: [
                    (v_d * qm[0] / rm) as f32,
                    (v_d * qm[1] / rm) as f32,
                    (v_d * qm[2] / rm) as f32,
                ],
                rcs: normal(rng, rcs, cfg.rcs_std_db) as f32,
            },
            snr_db,
            source,
        })
    }

    /// The mirror image of a detected centre across the nearest reflector between (laterally)
    /// the sensor and the target's far side, if the reflection point lies on that reflector.
    fn ghost<R: Rng>(
        &self,
        rng: &mut R,
        f: &Frame,
        p: [f64; 3],
        v: [f64; 3],
        rcs: f64,
        sensor_road: (f64, f64),
    ) -> Option<Detection> {
        let road = &self.world.road;
        let (s_o, d_o) = sensor_road;
        let (s_p, d_p) = road.to_road([p[0], p[1]], s_o);
        let mut best: Option<(&Reflector, f64)> = None;
        for r in &self.world.reflectors {
            let a = r.d - d_o;
            let b = r.d - d_p;
            if a * b <= 0.0 || b.abs() < 0.3 {
                continue;
            }
            let d_img = 2.0 * r.d - d_p;
            let frac = (r.d - d_o) / (d_img - d_o);
            let s_refl = s_o + frac * (s_p - s_o);
            if s_refl < r.s0 || s_refl > r.s1 {
                continue;
            }
            if best.is_none_or(|(_, bb)| b.abs() < bb) {
                best = Some((r, b.abs()));
            }
        }
        let (r, _) = best?;
        let d_img = 2.0 * r.d - d_p;
        let xy = road.world(s_p, d_img);
        let frac = (r.d - d_o) / (d_img - d_o);
        let n = road.at(s_o + frac * (s_p - s_o)).normal();
        let vn = v[0] * n[0] + v[1] * n[1];
        let v_img = [v[0] - 2.0 * vn * n[0], v[1] - 2.0 * vn * n[1], v[2]];
        self.detect(
            rng,
            f,
            [xy[0], xy[1], p[2]],
            v_img,
            rcs,
            self.cfg.ghost_loss_db,
            None,
            Source::Ghost,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::agents::{self, Actor, Motion};
    use crate::synth::ego::Ego;
    use crate::synth::layout::Area;
    use crate::synth::motion::RoadMotion;
    use crate::synth::preset::default_radars;
    use crate::synth::road::{Ground, Lanes, Road};
    use crate::synth::sampling::stream;

    fn exact(mut cfg: RadarConfig) -> RadarConfig {
        cfg.range_std_m = 0.0;
        cfg.azimuth_std_deg = 0.0;
        cfg.elevation_std_deg = 0.0;
        cfg.doppler_std_mps = 0.0;
        cfg.rcs_std_db = 0.0;
        cfg.false_alarms_per_sweep = 0.0;
        cfg.ground_clutter_per_sweep = 0.0;
        cfg
    }

    #[test]
    fn ghosts_mirror_a_moving_object_across_the_rail() {
        let lanes = Lanes {
            lane_width: 3.75,
            forward: 2,
            backward: 2,
            median: 3.0,
            shoulder: 2.5,
        };
        let road = Road::straight(lanes, -500.0, 500.0, 0.0);
        let ground = Ground::flat();
        let ego = Ego::new(
            &road,
            &ground,
            RoadMotion::constant(0.0, -1.8, 1.0, 0.0),
            false,
            2.0,
        );
        let rail = Reflector {
            d: -8.0,
            s0: -500.0,
            s1: 500.0,
        };
        let car = Actor::new(
            agents::CAR,
            Motion::Road(RoadMotion::constant(25.0, -5.0, 1.0, 10.0)),
        );
        let world = World::assemble(
            Area::Highway,
            road,
            ground,
            ego,
            Vec::new(),
            vec![rail],
            vec![car],
            2.0,
        );
        let cfg = RadarConfig {
            ghost_probability: 1.0,
            ghost_loss_db: 0.0,
            ..exact(RadarConfig::default())
        };
        let mount = default_radars()
            .into_iter()
            .find(|m| m.channel == "RADAR_RIGHT_FRONT")
            .unwrap();
        let cal = crate::geometry::pose_from(
            [mount.x, mount.y, mount.z],
            crate::geometry::quat_to_wxyz(&crate::geometry::yaw_quat(mount.yaw_deg.to_radians())),
        );
        let st = world.ego.state(0.0);
        let (dynamic, states) = world.dynamic_solids(0.0, [0.0, 0.0], 200.0);
        let occ = Occluders::new(&world.structures, &world.static_grid, dynamic);
        let pose = st.pose * cal;
        let sweep = RadarSweep {
            cfg: &cfg,
            mount: &mount,
            world: &world,
            occ: &occ,
            states: &states,
            sensor_pose: pose,
            v_sensor: [0.0; 3],
            s_hint: 0.0,
            scene_seed: [1, 0],
        };
        let det = sweep.run(&mut stream(&[4]));
        let ghosts: Vec<_> = det.iter().filter(|d| d.source == Source::Ghost).collect();
        let real = det.iter().filter(|d| d.source == Source::Actor(0)).count();
        assert!(
            real > 2 && !ghosts.is_empty(),
            "{real} real, {} ghosts",
            ghosts.len()
        );
        for g in ghosts {
            let q = g.point.xyz;
            let p = pose.transform_point(&nalgebra::Point3::new(
                q[0] as f64,
                q[1] as f64,
                q[2] as f64,
            ));
            let (s, d) = world.road.to_road([p.x, p.y], 25.0);
            // The car spans d in -5 +- 0.9: its mirror image across d = -8 spans -11 +- 0.9.
            assert!((-11.95..=-10.05).contains(&d), "ghost at s {s}, d {d}");
            // Moving along the rail, the image keeps the car's velocity: v_d = u . v_car.
            let u = nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64).normalize();
            let v_car = pose.rotation.inverse() * nalgebra::Vector3::new(10.0, 0.0, 0.0);
            assert!((g.point.doppler() as f64 - u.dot(&v_car)).abs() < 1e-3);
        }
    }

    #[test]
    fn at_most_max_detections_strongest_first() {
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
            RoadMotion::constant(0.0, -1.75, 1.0, 10.0),
            false,
            1.0,
        );
        let world = World::assemble(
            Area::Rural,
            road,
            ground,
            ego,
            Vec::new(),
            Vec::new(),
            Vec::new(),
            1.0,
        );
        let cfg = RadarConfig {
            false_alarms_per_sweep: 2000.0,
            max_detections: 300,
            ..RadarConfig::default()
        };
        let mount = default_radars().remove(0);
        let occ = Occluders::new(&world.structures, &world.static_grid, Vec::new());
        let sweep = RadarSweep {
            cfg: &cfg,
            mount: &mount,
            world: &world,
            occ: &occ,
            states: &[],
            sensor_pose: world.ego.state(0.0).pose,
            v_sensor: [10.0, 0.0, 0.0],
            s_hint: 0.0,
            scene_seed: [1, 0],
        };
        let det = sweep.run(&mut stream(&[5]));
        assert_eq!(det.len(), 300);
        assert!(
            det.iter()
                .all(|d| d.point.xyz.iter().all(|v| v.is_finite()))
        );
    }

    /// Scene-frame positions of one sweep's structure returns from `mount_name` looking at a
    /// static container ahead of a standing truck.
    fn container_sweeps(cfg: &RadarConfig, mount_name: &str, sweeps: u64) -> Vec<Vec<[f64; 3]>> {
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
            RoadMotion::constant(0.0, -1.75, 1.0, 0.0),
            false,
            1.0,
        );
        let container = Solid::new(
            [30.0, 0.0, 1.3],
            [1.2, 6.0, 1.3],
            0.0,
            crate::synth::materials::CONTAINER,
            None,
        );
        let world = World::assemble(
            Area::Terminal,
            road,
            ground,
            ego,
            vec![container],
            Vec::new(),
            Vec::new(),
            1.0,
        );
        let mount = default_radars()
            .into_iter()
            .find(|m| m.channel == mount_name)
            .unwrap();
        let cal = crate::geometry::pose_from(
            [mount.x, mount.y, mount.z],
            crate::geometry::quat_to_wxyz(&crate::geometry::yaw_quat(mount.yaw_deg.to_radians())),
        );
        let pose = world.ego.state(0.0).pose * cal;
        let occ = Occluders::new(&world.structures, &world.static_grid, Vec::new());
        let sweep = RadarSweep {
            cfg,
            mount: &mount,
            world: &world,
            occ: &occ,
            states: &[],
            sensor_pose: pose,
            v_sensor: [0.0; 3],
            s_hint: 0.0,
            scene_seed: [7, 3],
        };
        (0..sweeps)
            .map(|k| {
                sweep
                    .run(&mut stream(&[11, k]))
                    .iter()
                    .filter(|d| d.source == Source::Structure)
                    .map(|d| {
                        let q = d.point.xyz;
                        let p = pose.transform_point(&nalgebra::Point3::new(
                            q[0] as f64,
                            q[1] as f64,
                            q[2] as f64,
                        ));
                        [p.x, p.y, p.z]
                    })
                    .collect()
            })
            .collect()
    }

    /// Share of the returns of sweeps 1.. within `tol` of a return of sweep 0, and their count.
    fn repeated(sweeps: &[Vec<[f64; 3]>], tol: f64) -> (f64, usize) {
        let near = |p: &[f64; 3]| {
            sweeps[0].iter().any(|q| {
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) <= tol * tol
            })
        };
        let later: Vec<&[f64; 3]> = sweeps[1..].iter().flatten().collect();
        let hits = later.iter().filter(|p| near(p)).count();
        (hits as f64 / later.len().max(1) as f64, later.len())
    }

    /// Median distance from a return of sweeps 1.. to the nearest return of sweep 0.
    fn median_nearest(sweeps: &[Vec<[f64; 3]>]) -> f64 {
        let mut d: Vec<f64> = sweeps[1..]
            .iter()
            .flatten()
            .map(|p| {
                sweeps[0]
                    .iter()
                    .map(|q| {
                        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
                            .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        d.sort_by(f64::total_cmp);
        d.get(d.len() / 2).copied().unwrap_or(f64::INFINITY)
    }

    #[test]
    fn a_static_solids_returns_repeat_at_the_same_places_across_sweeps() {
        // Noise-free: persistent scatterers come back exactly, diffuse ones do not.
        let exact_cfg = |diffuse| RadarConfig {
            diffuse_fraction: diffuse,
            scatter_jitter_m: 0.0,
            ..exact(RadarConfig::default())
        };
        let persistent = container_sweeps(&exact_cfg(0.0), "RADAR_LEFT_FRONT", 8);
        let (share, n) = repeated(&persistent, 1e-6);
        assert!(n > 40 && share > 0.97, "persistent: {share} of {n} repeat");
        let diffuse = container_sweeps(&exact_cfg(1.0), "RADAR_LEFT_FRONT", 8);
        let (share_d, n_d) = repeated(&diffuse, 1e-6);
        assert!(
            n_d > 40 && share_d < 0.02,
            "diffuse: {share_d} of {n_d} repeat"
        );
        // The neighbouring radar sees the same physical scatterers.
        let other = container_sweeps(&exact_cfg(0.0), "RADAR_RIGHT_FRONT", 1);
        let both = [persistent[0].clone(), other[0].clone()];
        let (share_o, n_o) = repeated(&both, 1e-6);
        assert!(
            n_o > 5 && share_o > 0.5,
            "overlap: {share_o} of {n_o} shared"
        );

        // With the default measurement noise and jitter the returns repeat within the noise:
        // the typical distance to the nearest return of the first sweep is that of two noisy
        // measurements of one point (elevation 1 deg at ~30 m: ~0.5 m each), well under the
        // diffuse model's.
        let noisy = |diffuse| RadarConfig {
            diffuse_fraction: diffuse,
            false_alarms_per_sweep: 0.0,
            ground_clutter_per_sweep: 0.0,
            ..RadarConfig::default()
        };
        let persistent = container_sweeps(&noisy(0.0), "RADAR_LEFT_FRONT", 8);
        let diffuse = container_sweeps(&noisy(1.0), "RADAR_LEFT_FRONT", 8);
        let (share, n) = repeated(&persistent, 1.0);
        assert!(n > 40 && share > 0.9, "noisy: {share} of {n} within 1 m");
        let (d_p, d_d) = (median_nearest(&persistent), median_nearest(&diffuse));
        assert!(
            d_p < 0.5 && d_p < 0.8 * d_d,
            "median nearest distance: persistent {d_p} m, diffuse {d_d} m"
        );
    }
}
