//! Road layouts by area type, and the static world along them: guard rails, noise walls,
//! poles, sign posts and gantries, trees and bushes, fences, buildings, container stacks, and
//! the static annotated objects (traffic signs, parked vehicles, cones and barriers).
//!
//! Background structures dominate what a radar sees (FORMATS.md: fewer than ~4 % of returns fall
//! inside annotated boxes), so every area type gets a realistic amount of them.

use super::agents::{self, Actor, Motion};
use super::materials::{self, Material};
use super::raycast::Solid;
use super::road::{Ground, Lanes, Road};
use super::sampling::{poisson, uniform};
use rand::Rng;

/// The area types of TruckScenes (scene description tag `area.<name>`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Area {
    Highway,
    Rural,
    City,
    Terminal,
}

impl Area {
    /// The scene-description tag.
    pub fn tag(self) -> &'static str {
        match self {
            Area::Highway => "area.highway",
            Area::Rural => "area.rural",
            Area::City => "area.city",
            Area::Terminal => "area.terminal",
        }
    }
}

/// What an area type looks like.
#[derive(Debug, Clone, PartialEq)]
pub struct AreaParams {
    pub lanes: Lanes,
    /// Typical ego speed range, m/s.
    pub ego_speed: [f64; 2],
    /// Fraction of `world.max_curvature` the road may use.
    pub curvature_scale: f64,
    /// Mean length of a straight or arc piece, metres.
    pub piece_len: f64,
    /// Moving vehicles per km per lane.
    pub traffic_per_km_lane: f64,
    /// Speed gain per lane towards the median, m/s.
    pub fast_lane_delta: f64,
    /// Pedestrians per km of sidewalk (both sides).
    pub pedestrians_per_km: f64,
    /// Cyclists per km.
    pub cyclists_per_km: f64,
}

/// The parameters of an area type.
pub fn params(area: Area) -> AreaParams {
    match area {
        Area::Highway => AreaParams {
            lanes: Lanes {
                lane_width: 3.75,
                forward: 2,
                backward: 2,
                median: 3.0,
                shoulder: 2.5,
            },
            ego_speed: [21.0, 24.0],
            curvature_scale: 0.25,
            piece_len: 500.0,
            traffic_per_km_lane: 18.0,
            fast_lane_delta: 6.0,
            pedestrians_per_km: 0.0,
            cyclists_per_km: 0.0,
        },
        Area::Rural => AreaParams {
            lanes: Lanes {
                lane_width: 3.5,
                forward: 1,
                backward: 1,
                median: 0.0,
                shoulder: 0.75,
            },
            ego_speed: [15.0, 20.0],
            curvature_scale: 1.0,
            piece_len: 250.0,
            traffic_per_km_lane: 12.0,
            fast_lane_delta: 0.0,
            pedestrians_per_km: 1.5,
            cyclists_per_km: 2.0,
        },
        Area::City => AreaParams {
            lanes: Lanes {
                lane_width: 3.25,
                forward: 2,
                backward: 2,
                median: 0.0,
                shoulder: 2.3,
            },
            ego_speed: [9.0, 13.0],
            curvature_scale: 0.5,
            piece_len: 200.0,
            traffic_per_km_lane: 28.0,
            fast_lane_delta: 1.5,
            pedestrians_per_km: 80.0,
            cyclists_per_km: 8.0,
        },
        Area::Terminal => AreaParams {
            lanes: Lanes {
                lane_width: 4.0,
                forward: 1,
                backward: 1,
                median: 0.0,
                shoulder: 3.0,
            },
            ego_speed: [5.0, 8.0],
            curvature_scale: 0.2,
            piece_len: 300.0,
            traffic_per_km_lane: 16.0,
            fast_lane_delta: 0.0,
            pedestrians_per_km: 12.0,
            cyclists_per_km: 0.0,
        },
    }
}

/// A mirror line for multipath: the line `d = const` over `[s0, s1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reflector {
    pub d: f64,
    pub s0: f64,
    pub s1: f64,
}

/// The static world of a scene.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    pub structures: Vec<Solid>,
    pub reflectors: Vec<Reflector>,
    /// Static annotated objects.
    pub actors: Vec<Actor>,
}

/// Where and what to build: an area type over road arc lengths `[s0, s1]` of `road` on
/// `ground`; structures scaled by `density` (when `structures`), static annotated objects (when
/// `static_agents`).
#[derive(Debug, Clone, Copy)]
pub struct Placement<'a> {
    pub area: Area,
    pub road: &'a Road,
    pub ground: &'a Ground,
    pub s0: f64,
    pub s1: f64,
    pub density: f64,
    pub structures: bool,
    pub static_agents: bool,
}

impl Placement<'_> {
    /// Arc lengths over `[s0, s1]`, `spacing / density` apart (each gap +-20 %, the first
    /// offset uniform); none for a spacing or density that is not positive.
    fn every<R: Rng>(&self, rng: &mut R, spacing: f64) -> Vec<f64> {
        if spacing.is_nan() || spacing <= 0.0 || self.density <= 0.0 {
            return Vec::new();
        }
        let spacing = spacing / self.density;
        let mut v = Vec::new();
        let mut s = self.s0 + uniform(rng, 0.0, spacing);
        while s < self.s1 {
            v.push(s);
            s += spacing * uniform(rng, 0.8, 1.2);
        }
        v
    }
}

/// A static annotated object before it is placed: its class, size (w, l, h), the height of its
/// box bottom above the ground and its sign mounting.
#[derive(Debug, Clone, Copy)]
struct StaticObject {
    class: agents::ClassSpec,
    wlh: [f64; 3],
    lift: f64,
    overhanging: bool,
}

impl StaticObject {
    /// An object of `class` and size `wlh` standing on the ground.
    fn on_ground(class: agents::ClassSpec, wlh: [f64; 3]) -> Self {
        Self {
            class,
            wlh,
            lift: 0.0,
            overhanging: false,
        }
    }
}

struct Builder<'a> {
    p: Placement<'a>,
    out: Layout,
    /// Road-coordinate rectangles `[s0, s1, d0, d1]` kept free of vegetation and fences
    /// (parking lots, farmyards).
    clear: Vec<[f64; 4]>,
}

impl Builder<'_> {
    fn is_clear(&self, s: f64, d: f64) -> bool {
        self.clear
            .iter()
            .any(|c| s >= c[0] && s <= c[1] && d >= c[2] && d <= c[3])
    }

    /// Keeps `[s0, s1] x [d0, d1]` (any order of `d0`, `d1`) free of vegetation and fences.
    fn keep_clear(&mut self, s0: f64, s1: f64, d0: f64, d1: f64) {
        self.clear.push([s0, s1, d0.min(d1), d0.max(d1)]);
    }

    /// A structure at road coordinates `(s, d)`, bottom `bottom` above the ground, with half
    /// extents `half` (length along the road, width, height), yawed `yaw_off` from the road.
    fn put(&mut self, s: f64, d: f64, bottom: f64, half: [f64; 3], yaw_off: f64, mat: Material) {
        let xy = self.p.road.world(s, d);
        let heading = self.p.road.at(s).heading;
        let z = self.p.ground.plane(xy[0], xy[1]) + bottom + half[2];
        self.out.structures.push(Solid::new(
            [xy[0], xy[1], z],
            half,
            heading + yaw_off,
            mat,
            None,
        ));
    }

    /// A guard rail along `d` over `[s0, s1]`: 4 m segments, rail band 0.35-0.75 m high.
    fn rail(&mut self, d: f64, s0: f64, s1: f64) {
        let mut s = s0;
        while s < s1 {
            self.put(
                s + 2.0,
                d,
                0.35,
                [2.0, 0.08, 0.2],
                0.0,
                materials::GUARD_RAIL,
            );
            s += 4.0;
        }
        self.out.reflectors.push(Reflector { d, s0, s1 });
    }

    /// A wall (noise barrier) along `d`.
    fn wall(&mut self, d: f64, s0: f64, s1: f64, height: f64) {
        let mut s = s0;
        while s < s1 {
            self.put(
                s + 4.0,
                d,
                0.0,
                [4.0, 0.15, height / 2.0],
                0.0,
                materials::WALL,
            );
            s += 8.0;
        }
        self.out.reflectors.push(Reflector { d, s0, s1 });
    }

    /// A fence (mesh, weak) along `d`.
    fn fence(&mut self, d: f64, s0: f64, s1: f64) {
        let mut s = s0;
        while s < s1 {
            if !self.is_clear(s + 5.0, d) {
                self.put(s + 5.0, d, 0.0, [5.0, 0.03, 0.9], 0.0, materials::FENCE);
            }
            s += 10.0;
        }
    }

    fn pole(&mut self, s: f64, d: f64, height: f64, radius: f64) {
        self.put(
            s,
            d,
            0.0,
            [radius, radius, height / 2.0],
            0.0,
            materials::POLE,
        );
    }

    /// Trees and bushes in the band `|d|` in `[d_in, d_out]` on the side `side` (+1 left,
    /// -1 right) over the placement's `[s0, s1]`, with densities per square metre.
    fn vegetation<R: Rng>(
        &mut self,
        rng: &mut R,
        side: f64,
        [d_in, d_out]: [f64; 2],
        trees_m2: f64,
        bushes_m2: f64,
    ) {
        let (s0, s1) = (self.p.s0, self.p.s1);
        let area = (d_out - d_in).max(0.0) * (s1 - s0).max(0.0);
        for _ in 0..poisson(rng, trees_m2 * area * self.p.density) {
            let s = uniform(rng, s0, s1);
            let d = side * uniform(rng, d_in, d_out);
            if self.is_clear(s, d) {
                continue;
            }
            let trunk_h = uniform(rng, 1.5, 3.5);
            let crown = uniform(rng, 1.2, 3.0);
            let crown_h = uniform(rng, 1.5, 3.5);
            let yaw = uniform(rng, 0.0, std::f64::consts::PI);
            self.put(
                s,
                d,
                0.0,
                [0.18, 0.18, trunk_h / 2.0],
                yaw,
                materials::TRUNK,
            );
            self.put(
                s,
                d,
                trunk_h - 0.3,
                [crown, crown * uniform(rng, 0.7, 1.0), crown_h],
                yaw,
                materials::CROWN,
            );
        }
        for _ in 0..poisson(rng, bushes_m2 * area * self.p.density) {
            let s = uniform(rng, s0, s1);
            let d = side * uniform(rng, d_in, d_out);
            if self.is_clear(s, d) {
                continue;
            }
            let r = uniform(rng, 0.6, 2.0);
            let yaw = uniform(rng, 0.0, std::f64::consts::PI);
            self.put(
                s,
                d,
                0.0,
                [r, r * uniform(rng, 0.5, 1.0), uniform(rng, 0.4, 1.2)],
                yaw,
                materials::BUSH,
            );
        }
    }

    /// A traffic sign on a post at `(s, d)` facing traffic travelling along `dir`.
    fn sign<R: Rng>(&mut self, rng: &mut R, s: f64, d: f64, dir: f64) {
        let plate = uniform(rng, 0.7, 1.4);
        let post_h = uniform(rng, 2.0, 2.6);
        self.pole(s, d, post_h + plate, 0.05);
        let obj = StaticObject {
            lift: post_h,
            ..StaticObject::on_ground(agents::SIGN, [plate, 0.08, plate])
        };
        self.static_actor(obj, s, d, dir);
    }

    /// A gantry across the forward carriageway with overhanging signs.
    fn gantry<R: Rng>(&mut self, rng: &mut R, s: f64) {
        let lanes = &self.p.road.lanes;
        let d_in = -lanes.median / 2.0;
        let d_out = lanes.right_edge() - 0.5;
        let mid = 0.5 * (d_in + d_out);
        let half_span = 0.5 * (d_in - d_out);
        self.pole(s, d_out, 7.0, 0.25);
        self.pole(s, d_in, 7.0, 0.25);
        self.put(s, mid, 6.2, [0.3, half_span, 0.5], 0.0, materials::GANTRY);
        let n = rng.random_range(1..=lanes.forward.max(1));
        for i in 0..n {
            let d = lanes.forward_lane(i);
            let sign = StaticObject {
                class: agents::SIGN,
                wlh: [3.2, 0.1, 2.2],
                lift: 5.4,
                overhanging: true,
            };
            self.static_actor(sign, s - 0.5, d, 1.0);
        }
    }

    /// `obj` at `(s, d)`, facing traffic travelling along `dir`.
    fn static_actor(&mut self, obj: StaticObject, s: f64, d: f64, dir: f64) {
        let xy = self.p.road.world(s, d);
        let heading =
            self.p.road.at(s).heading + if dir < 0.0 { std::f64::consts::PI } else { 0.0 };
        let mut a = Actor::new(
            obj.class,
            Motion::Fixed {
                xy,
                yaw: crate::geometry::wrap_angle(heading),
            },
        );
        a.wlh = obj.wlh;
        a.lift = obj.lift;
        a.overhanging = obj.overhanging;
        a.parked = true;
        self.out.actors.push(a);
    }

    /// A parked vehicle of `class` at `(s, d)`, yawed `yaw_off` from the road.
    fn parked<R: Rng>(
        &mut self,
        rng: &mut R,
        class: agents::ClassSpec,
        s: f64,
        d: f64,
        yaw_off: f64,
    ) {
        let xy = self.p.road.world(s, d);
        let heading = self.p.road.at(s).heading + yaw_off;
        let mut a = Actor::new(
            class,
            Motion::Fixed {
                xy,
                yaw: crate::geometry::wrap_angle(heading),
            },
        );
        a.wlh = jitter(rng, class);
        a.parked = true;
        self.out.actors.push(a);
    }

    /// A farmstead on `side` at `s`: a house and a barn set back from the road (when the
    /// placement has structures), cars and farm vehicles in the yard between them and the road
    /// (when it has static agents).
    fn farmstead<R: Rng>(&mut self, rng: &mut R, side: f64, edge: f64, s: f64) {
        self.keep_clear(
            s - 30.0,
            s + 30.0,
            side * (edge + 2.0),
            side * (edge + 38.0),
        );
        if self.p.structures {
            let (l, w) = (uniform(rng, 10.0, 16.0), uniform(rng, 8.0, 11.0));
            self.put(
                s - 12.0,
                side * (edge + 14.0 + w / 2.0),
                0.0,
                [l / 2.0, w / 2.0, uniform(rng, 3.0, 4.5)],
                0.0,
                materials::BUILDING,
            );
            let (l, w) = (uniform(rng, 16.0, 26.0), uniform(rng, 10.0, 14.0));
            self.put(
                s + 14.0,
                side * (edge + 16.0 + w / 2.0),
                0.0,
                [l / 2.0, w / 2.0, uniform(rng, 3.5, 5.0)],
                0.0,
                materials::BUILDING,
            );
        }
        if self.p.static_agents {
            for _ in 0..rng.random_range(1..=3) {
                let class = if rng.random::<f64>() < 0.8 {
                    agents::CAR
                } else {
                    agents::VAN
                };
                let yaw = uniform(rng, 0.0, std::f64::consts::TAU);
                let (ss, dd) = (
                    uniform(rng, s - 18.0, s + 18.0),
                    edge + uniform(rng, 6.0, 10.0),
                );
                self.parked(rng, class, ss, side * dd, yaw);
            }
            if rng.random::<f64>() < 0.4 {
                let yaw = uniform(rng, 0.0, std::f64::consts::TAU);
                let class = if rng.random::<bool>() {
                    agents::OTHER
                } else {
                    agents::CONSTRUCTION
                };
                self.parked(rng, class, s + 2.0, side * (edge + 11.0), yaw);
            }
        }
    }

    /// A static agent of `class` with size `wlh` (drawn around it) at `(s, d)`, yawed
    /// `yaw_off` from the road.
    fn parked_as<R: Rng>(
        &mut self,
        rng: &mut R,
        class: agents::ClassSpec,
        wlh: [f64; 3],
        s: f64,
        d: f64,
        yaw_off: f64,
    ) {
        self.parked(rng, agents::ClassSpec { wlh, ..class }, s, d, yaw_off);
    }

    /// A construction zone on the shoulder of the forward (`dir` +1, right) or backward (-1,
    /// left) carriageway: cones at the lane edge, barriers behind, spaced out for short works
    /// or end to end (`continuous`, the mobile barrier line of a long-term motorway site).
    fn construction<R: Rng>(&mut self, rng: &mut R, s0: f64, len: f64, dir: f64, continuous: bool) {
        let lanes = &self.p.road.lanes;
        // The outer road edge and the inward direction from it.
        let (edge, inward) = if dir > 0.0 {
            (lanes.right_edge(), 1.0)
        } else {
            (lanes.left_edge(), -1.0)
        };
        let d_cone = edge + inward * lanes.shoulder.min(2.0) * 0.8;
        let mut s = s0;
        while s < s0 + len {
            let cone = StaticObject::on_ground(agents::CONE, jitter(rng, agents::CONE));
            self.static_actor(cone, s, d_cone, dir);
            s += uniform(rng, 9.0, 14.0);
        }
        let mut s = s0 + 5.0;
        while s < s0 + len {
            let mut wlh = jitter(rng, agents::BARRIER);
            if continuous {
                // Mobile steel or concrete elements are longer than the stand-alone kind.
                wlh[1] = uniform(rng, 3.2, 4.0);
            }
            let pitch = wlh[1] + 0.15;
            // A barrier element is centred half a pitch ahead of where it starts.
            let barrier = StaticObject::on_ground(agents::BARRIER, wlh);
            self.static_actor(barrier, s + pitch / 2.0, edge + inward * 0.3, dir);
            s += if continuous {
                pitch
            } else {
                pitch + uniform(rng, 1.0, 10.0)
            };
        }
    }

    /// Motorway: guard rails (shoulders and median), an occasional noise wall, delineator
    /// and lighting poles, roadside woods; signs, gantries and roadworks.
    fn highway<R: Rng>(&mut self, rng: &mut R, srng: &mut R) {
        let p = self.p;
        let lanes = &p.road.lanes;
        let (re, le) = (lanes.right_edge(), lanes.left_edge());
        let (s0, s1) = (p.s0, p.s1);
        if p.structures {
            self.rail(re - 0.5, s0, s1);
            self.rail(le + 0.5, s0, s1);
            self.rail(-lanes.median / 2.0 + 0.4, s0, s1);
            self.rail(lanes.median / 2.0 - 0.4, s0, s1);
            if rng.random::<f64>() < 0.35 {
                let len = uniform(rng, 200.0, 500.0);
                let a = uniform(rng, s0, (s1 - len).max(s0));
                let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
                let d = if side > 0.0 { le + 4.0 } else { re - 4.0 };
                self.wall(d, a, a + len, uniform(rng, 3.0, 5.0));
            }
            for s in p.every(rng, 50.0) {
                self.pole(s, re - 0.9, 1.1, 0.06);
                self.pole(s + 25.0, le + 0.9, 1.1, 0.06);
            }
            for s in p.every(rng, 90.0) {
                self.pole(s, re - 2.5, 10.0, 0.15);
            }
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                self.vegetation(rng, side, [edge + 2.0, edge + 45.0], 0.004, 0.006);
                // The landscape beyond: woods and hedgerows out to the radar's range.
                self.vegetation(rng, side, [edge + 45.0, edge + 190.0], 0.004, 0.002);
            }
            if rng.random::<f64>() < 0.3 {
                self.fence(re - 12.0, s0, s1);
            }
        }
        if p.static_agents {
            for s in p.every(srng, 35.0) {
                self.sign(srng, s, re - 1.5, 1.0);
            }
            for s in p.every(srng, 35.0) {
                self.sign(srng, s, le + 1.5, -1.0);
            }
            if p.structures {
                for s in p.every(srng, 600.0) {
                    self.gantry(srng, s);
                }
            }
            // Long-term roadworks (a continuous barrier line) and short-term works, on the
            // ego's carriageway or the oncoming one.
            for (p, dir) in [(0.35, 1.0), (0.2, -1.0)] {
                if srng.random::<f64>() < p {
                    let a = uniform(srng, s0 + 100.0, (s1 - 450.0).max(s0 + 100.0));
                    let len = uniform(srng, 200.0, 450.0);
                    self.construction(srng, a, len, dir, true);
                }
            }
            if srng.random::<f64>() < 0.8 {
                let dir = if srng.random::<f64>() < 0.6 {
                    1.0
                } else {
                    -1.0
                };
                let a = uniform(srng, s0 + 100.0, (s1 - 300.0).max(s0 + 100.0));
                let len = uniform(srng, 80.0, 200.0);
                self.construction(srng, a, len, dir, false);
            }
        }
    }

    /// Country road: farmsteads, partial guard rails, delineator and utility poles, woods,
    /// hedgerows and fences; signs, animals and a herd, short roadworks.
    fn rural<R: Rng>(&mut self, rng: &mut R, srng: &mut R) {
        let p = self.p;
        let lanes = &p.road.lanes;
        let (re, le) = (lanes.right_edge(), lanes.left_edge());
        let (s0, s1) = (p.s0, p.s1);
        // Farmsteads along the road, placed before the vegetation they clear.
        for s in p.every(srng, 120.0) {
            if srng.random::<f64>() < 0.7 {
                let side = if srng.random::<bool>() { 1.0 } else { -1.0 };
                let edge = if side > 0.0 { le } else { -re };
                self.farmstead(srng, side, edge, s);
            }
        }
        if p.structures {
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { re };
                if rng.random::<f64>() < 0.5 {
                    let len = uniform(rng, 150.0, 400.0);
                    let a = uniform(rng, s0, (s1 - len).max(s0));
                    self.rail(edge + side * 0.5, a, a + len);
                }
            }
            for s in p.every(rng, 50.0) {
                self.pole(s, re - 0.75, 1.0, 0.06);
                self.pole(s + 25.0, le + 0.75, 1.0, 0.06);
            }
            let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
            for s in p.every(rng, 45.0) {
                self.pole(s, side * (le + 6.0), 9.0, 0.15);
            }
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                self.vegetation(rng, side, [edge + 1.5, edge + 40.0], 0.006, 0.007);
                self.vegetation(rng, side, [edge + 40.0, edge + 190.0], 0.0053, 0.002);
                if rng.random::<f64>() < 0.3 {
                    self.fence(side * (edge + 8.0), s0, s1);
                }
            }
        }
        if p.static_agents {
            let mut left = false;
            for s in p.every(srng, 30.0) {
                if left {
                    self.sign(srng, s, le + 1.2, -1.0);
                } else {
                    self.sign(srng, s, re - 1.2, 1.0);
                }
                left = !left;
            }
            if srng.random::<f64>() < 0.3 {
                let s = uniform(srng, s0, s1);
                let side = if srng.random::<bool>() { 1.0 } else { -1.0 };
                let d = side * (le + uniform(srng, 15.0, 50.0));
                let yaw = uniform(srng, 0.0, std::f64::consts::TAU);
                self.parked(srng, agents::ANIMAL, s, d, yaw);
            }
            // A herd grazing on a pasture beside the road.
            if srng.random::<f64>() < 0.35 {
                let side = if srng.random::<bool>() { 1.0 } else { -1.0 };
                let (cs, cd) = (uniform(srng, s0, s1), le + uniform(srng, 20.0, 60.0));
                for _ in 0..srng.random_range(4..=14) {
                    let s = cs + uniform(srng, -30.0, 30.0);
                    let d = side * (cd + uniform(srng, -12.0, 12.0));
                    let yaw = uniform(srng, 0.0, std::f64::consts::TAU);
                    self.parked_as(srng, agents::ANIMAL, [0.8, 2.3, 1.45], s, d, yaw);
                }
            }
            if srng.random::<f64>() < 0.3 {
                let a = uniform(srng, s0 + 100.0, (s1 - 300.0).max(s0 + 100.0));
                let len = uniform(srng, 60.0, 150.0);
                self.construction(srng, a, len, 1.0, false);
            }
        }
    }

    /// Street: facades behind the sidewalks, street lights and furniture, street trees;
    /// signs, parked cars, bicycle racks, wheelie bins, short roadworks.
    fn city<R: Rng>(&mut self, rng: &mut R, srng: &mut R) {
        let p = self.p;
        let lanes = &p.road.lanes;
        let (re, le) = (lanes.right_edge(), lanes.left_edge());
        let (s0, s1) = (p.s0, p.s1);
        let sidewalk = 3.5;
        if p.structures {
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                let setback = edge + sidewalk;
                let mut s = s0;
                while s < s1 {
                    let len = uniform(rng, 12.0, 40.0);
                    let depth = uniform(rng, 10.0, 20.0);
                    let h = uniform(rng, 7.0, 24.0);
                    if rng.random::<f64>() < 0.9 * p.density.min(1.0) {
                        self.put(
                            s + len / 2.0,
                            side * (setback + depth / 2.0),
                            0.0,
                            [len / 2.0, depth / 2.0, h / 2.0],
                            0.0,
                            materials::BUILDING,
                        );
                    }
                    s += len + uniform(rng, 0.0, 10.0);
                }
                self.out.reflectors.push(Reflector {
                    d: side * setback,
                    s0,
                    s1,
                });
            }
            for s in p.every(rng, 30.0) {
                self.pole(s, re - 0.5, 7.0, 0.12);
                self.pole(s + 15.0, le + 0.5, 7.0, 0.12);
            }
            // Street furniture: bollards, bins, railings along the kerbs.
            for s in p.every(rng, 9.0) {
                self.pole(s, re - 0.3, 1.0, 0.08);
                self.pole(s + 4.5, le + 0.3, 1.0, 0.08);
            }
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                for s in p.every(rng, 16.0) {
                    if rng.random::<f64>() < 0.6 {
                        let d = side * (edge + 1.8);
                        let trunk_h = uniform(rng, 2.0, 3.0);
                        self.put(
                            s,
                            d,
                            0.0,
                            [0.15, 0.15, trunk_h / 2.0],
                            0.0,
                            materials::TRUNK,
                        );
                        let c = uniform(rng, 1.2, 2.2);
                        self.put(
                            s,
                            d,
                            trunk_h - 0.2,
                            [c, c, uniform(rng, 1.2, 2.5)],
                            0.0,
                            materials::CROWN,
                        );
                    }
                }
            }
        }
        if p.static_agents {
            let mut left = false;
            for s in p.every(srng, 35.0) {
                if left {
                    self.sign(srng, s, le + 0.6, -1.0);
                } else {
                    self.sign(srng, s, re - 0.6, 1.0);
                }
                left = !left;
            }
            for (d, dir) in [(re + 1.1, 0.0), (le - 1.1, std::f64::consts::PI)] {
                let mut s = s0;
                while s < s1 {
                    if srng.random::<f64>() < 0.4 {
                        let class = if srng.random::<f64>() < 0.85 {
                            agents::CAR
                        } else {
                            agents::VAN
                        };
                        self.parked(srng, class, s, d, dir);
                    }
                    s += uniform(srng, 6.0, 8.0);
                }
            }
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                for s in p.every(srng, 150.0) {
                    for k in 0..srng.random_range(1..5) {
                        self.parked(
                            srng,
                            agents::BICYCLE,
                            s + k as f64 * 0.8,
                            side * (edge + 2.5),
                            std::f64::consts::FRAC_PI_2,
                        );
                    }
                }
            }
            // Wheelie bins against the facades.
            for side in [-1.0, 1.0] {
                let edge = if side > 0.0 { le } else { -re };
                for s in p.every(srng, 15.0) {
                    if srng.random::<f64>() < 0.5 {
                        let yaw = std::f64::consts::FRAC_PI_2 * side;
                        self.parked(srng, agents::PUSHABLE, s, side * (edge + 3.1), yaw);
                    }
                }
            }
            if srng.random::<f64>() < 0.3 {
                let a = uniform(srng, s0 + 100.0, (s1 - 200.0).max(s0 + 100.0));
                let len = uniform(srng, 40.0, 100.0);
                self.construction(srng, a, len, 1.0, false);
            }
        }
    }

    /// Freight terminal: container rows on one side, a warehouse behind parked trailers on
    /// the other; signs, dollies and cones.
    fn terminal<R: Rng>(&mut self, rng: &mut R, srng: &mut R) {
        let p = self.p;
        let lanes = &p.road.lanes;
        let (re, le) = (lanes.right_edge(), lanes.left_edge());
        let (s0, s1) = (p.s0, p.s1);
        // Side A (left): container stacks; side B (right): parked trailers, then a warehouse.
        let side_a = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let (edge_a, edge_b) = if side_a > 0.0 { (le, -re) } else { (-re, le) };
        if p.structures {
            let mut row_d = edge_a + 3.0;
            let mut first = true;
            while row_d < edge_a + 45.0 {
                let mut s = s0;
                while s < s1 {
                    let n = rng.random_range(1..=4) as f64;
                    if rng.random::<f64>() < 0.85 * p.density.min(1.0) {
                        self.put(
                            s + 6.1,
                            side_a * (row_d + 1.22),
                            0.0,
                            [6.1, 1.22, 1.295 * n],
                            0.0,
                            materials::CONTAINER,
                        );
                    }
                    s += 12.2 + uniform(rng, 0.3, 3.0);
                }
                if first {
                    self.out.reflectors.push(Reflector {
                        d: side_a * row_d,
                        s0,
                        s1,
                    });
                    first = false;
                }
                row_d += 2.44
                    + if rng.random::<f64>() < 0.5 {
                        0.3
                    } else {
                        uniform(rng, 6.0, 12.0)
                    };
            }
            let wd = edge_b + 22.0;
            let mut s = s0;
            while s < s1 {
                let len = uniform(rng, 60.0, 120.0);
                self.put(
                    s + len / 2.0,
                    -side_a * (wd + 15.0),
                    0.0,
                    [len / 2.0, 15.0, uniform(rng, 8.0, 14.0) / 2.0],
                    0.0,
                    materials::BUILDING,
                );
                s += len + uniform(rng, 10.0, 30.0);
            }
            self.out.reflectors.push(Reflector {
                d: -side_a * wd,
                s0,
                s1,
            });
            for s in p.every(rng, 80.0) {
                self.pole(s, -side_a * (edge_b + 1.0), 20.0, 0.3);
            }
            self.fence(side_a * (edge_a + 1.5), s0, s1);
        }
        if p.static_agents {
            let mut s = s0;
            while s < s1 {
                if srng.random::<f64>() < 0.25 {
                    let d = -side_a * (edge_b + 1.5 + 6.8);
                    self.parked(srng, agents::TRAILER, s, d, std::f64::consts::FRAC_PI_2);
                }
                s += uniform(srng, 3.4, 4.5);
            }
            for s in p.every(srng, 90.0) {
                self.sign(srng, s, -side_a * (edge_b + 0.5), -side_a);
            }
            // Dollies and trolleys left beside the container rows.
            for _ in 0..poisson(srng, 6.0) {
                let s = uniform(srng, s0, s1);
                let yaw = uniform(srng, 0.0, std::f64::consts::TAU);
                let wlh = [
                    uniform(srng, 0.8, 1.2),
                    uniform(srng, 1.2, 2.0),
                    uniform(srng, 0.4, 1.2),
                ];
                self.parked_as(srng, agents::PUSHABLE, wlh, s, side_a * (edge_a - 1.0), yaw);
            }
            for _ in 0..poisson(srng, 8.0) {
                let s = uniform(srng, s0, s1);
                let cone = StaticObject::on_ground(agents::CONE, jitter(srng, agents::CONE));
                self.static_actor(cone, s, side_a * (edge_a + 1.0), 1.0);
            }
        }
    }
}

/// A size drawn around a class's typical size.
pub fn jitter<R: Rng>(rng: &mut R, class: agents::ClassSpec) -> [f64; 3] {
    let mut wlh = class.wlh;
    for (x, std) in wlh.iter_mut().zip(class.wlh_std) {
        let u: f64 = rng.random::<f64>() * 2.0 - 1.0;
        *x = (*x + 1.5 * std * u).max(0.05);
    }
    wlh
}

/// Builds the static world of `p`'s area over its road arc lengths: structures scaled by its
/// density (when it asks for structures) drawn from `rng`, static annotated objects (when it
/// asks for them) and the farmsteads and gantries that carry them drawn from `srng`, so that
/// changing what is annotated does not reshuffle the background or the traffic.
pub fn build<R: Rng>(rng: &mut R, srng: &mut R, p: &Placement) -> Layout {
    let mut b = Builder {
        p: *p,
        out: Layout::default(),
        clear: Vec::new(),
    };
    match p.area {
        Area::Highway => b.highway(rng, srng),
        Area::Rural => b.rural(rng, srng),
        Area::City => b.city(rng, srng),
        Area::Terminal => b.terminal(rng, srng),
    }
    b.out
}
