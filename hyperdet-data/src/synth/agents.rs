//! Agents: everything that is annotated. Class-typical sizes and radar/LiDAR materials, and the
//! motion models that place an agent at any instant (lane following with speed changes and lane
//! changes ([`super::motion`]), straight walks, parked or static objects, the ego's own trailer
//! ([`super::ego`])).
//!
//! A state is a pure function of time, so every sensor reading and every keyframe annotation of
//! a scene sees the same, consistent motion, and annotation velocities (the devkit's centred
//! differences) agree with the simulated ones.

use super::ego::{self, Ego};
use super::materials::{self, Material};
use super::motion::{ActorState, RoadMotion};
use super::road::{Ground, Road};

/// What kind of agent, for attributes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Vehicle,
    Pedestrian,
    Cycle,
    Sign {
        overhanging: bool,
    },
    /// Cones, barriers, animals: no attribute.
    Plain,
}

/// A class of agent: TruckScenes category, typical size (w, l, h) and its spread, material.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassSpec {
    pub category: &'static str,
    pub wlh: [f64; 3],
    pub wlh_std: [f64; 3],
    pub material: Material,
    pub kind: Kind,
}

const fn class(
    category: &'static str,
    wlh: [f64; 3],
    wlh_std: [f64; 3],
    material: Material,
    kind: Kind,
) -> ClassSpec {
    ClassSpec {
        category,
        wlh,
        wlh_std,
        material,
        kind,
    }
}

pub const CAR: ClassSpec = class(
    "vehicle.car",
    [1.85, 4.6, 1.55],
    [0.08, 0.3, 0.1],
    materials::CAR,
    Kind::Vehicle,
);
pub const VAN: ClassSpec = class(
    "vehicle.car",
    [2.0, 5.6, 2.3],
    [0.08, 0.4, 0.2],
    materials::VAN,
    Kind::Vehicle,
);
pub const TRACTOR: ClassSpec = class(
    "vehicle.truck",
    [2.5, 6.2, 3.8],
    [0.03, 0.3, 0.1],
    materials::TRUCK,
    Kind::Vehicle,
);
pub const RIGID_TRUCK: ClassSpec = class(
    "vehicle.truck",
    [2.5, 9.0, 3.5],
    [0.03, 1.0, 0.2],
    materials::TRUCK,
    Kind::Vehicle,
);
pub const TRAILER: ClassSpec = class(
    "vehicle.trailer",
    [2.55, 13.6, 4.0],
    [0.02, 0.4, 0.05],
    materials::TRAILER,
    Kind::Vehicle,
);
pub const BUS: ClassSpec = class(
    "vehicle.bus.rigid",
    [2.55, 12.0, 3.2],
    [0.02, 0.5, 0.1],
    materials::BUS,
    Kind::Vehicle,
);
pub const OTHER: ClassSpec = class(
    "vehicle.other",
    [2.3, 6.0, 2.8],
    [0.2, 1.0, 0.3],
    materials::VAN,
    Kind::Vehicle,
);
pub const CONSTRUCTION: ClassSpec = class(
    "vehicle.construction",
    [2.6, 7.0, 3.2],
    [0.2, 1.0, 0.3],
    materials::TRUCK,
    Kind::Vehicle,
);
pub const MOTORCYCLE: ClassSpec = class(
    "vehicle.motorcycle",
    [0.8, 2.1, 1.5],
    [0.05, 0.1, 0.05],
    materials::MOTORCYCLE,
    Kind::Cycle,
);
pub const BICYCLE: ClassSpec = class(
    "vehicle.bicycle",
    [0.65, 1.8, 1.7],
    [0.05, 0.1, 0.05],
    materials::BICYCLE,
    Kind::Cycle,
);
pub const PEDESTRIAN: ClassSpec = class(
    "human.pedestrian.adult",
    [0.65, 0.7, 1.75],
    [0.05, 0.08, 0.08],
    materials::PEDESTRIAN,
    Kind::Pedestrian,
);
pub const WORKER: ClassSpec = class(
    "human.pedestrian.construction_worker",
    [0.7, 0.7, 1.8],
    [0.05, 0.08, 0.06],
    materials::PEDESTRIAN,
    Kind::Pedestrian,
);
pub const ANIMAL: ClassSpec = class(
    "animal",
    [0.5, 1.2, 0.9],
    [0.1, 0.2, 0.15],
    materials::ANIMAL,
    Kind::Plain,
);
pub const CONE: ClassSpec = class(
    "movable_object.trafficcone",
    [0.4, 0.4, 0.75],
    [0.02, 0.02, 0.03],
    materials::CONE,
    Kind::Plain,
);
pub const BARRIER: ClassSpec = class(
    "movable_object.barrier",
    [0.5, 2.0, 1.0],
    [0.05, 0.2, 0.1],
    materials::BARRIER,
    Kind::Plain,
);
/// Wheelie bins, trolleys and dollies: things a pedestrian pushes or pulls.
pub const PUSHABLE: ClassSpec = class(
    "movable_object.pushable_pullable",
    [0.6, 0.75, 1.05],
    [0.05, 0.1, 0.1],
    materials::PUSHABLE,
    Kind::Plain,
);
/// A sign plate facing traffic: thin along the road (its "length").
pub const SIGN: ClassSpec = class(
    "static_object.traffic_sign",
    [1.0, 0.1, 1.0],
    [0.2, 0.0, 0.2],
    materials::SIGN,
    Kind::Sign { overhanging: false },
);
pub const EGO_TRAILER: ClassSpec = class(
    "vehicle.ego_trailer",
    ego::TRAILER_WLH,
    [0.0; 3],
    materials::EGO_TRAILER,
    Kind::Vehicle,
);

/// Margin between an agent's surface (what sensors hit) and its annotated box, metres per side:
/// annotators draw boxes around the LiDAR points, which scatter by the range noise.
pub const BOX_MARGIN: f64 = 0.05;

/// How an agent moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Road(RoadMotion),
    /// Standing still at a scene-local position.
    Fixed {
        xy: [f64; 2],
        yaw: f64,
    },
    /// Walking in a straight line at constant velocity from `xy0` at t = 0.
    Line {
        xy0: [f64; 2],
        velocity: [f64; 2],
    },
    /// The ego's own trailer (its state comes from the ego model).
    EgoTrailer,
}

/// An annotated object.
#[derive(Debug, Clone, PartialEq)]
pub struct Actor {
    pub class: ClassSpec,
    /// Annotated size (w, l, h).
    pub wlh: [f64; 3],
    /// Height of the box bottom above the ground (sign plates on poles, overhanging signs).
    pub lift: f64,
    pub motion: Motion,
    /// Parked (as opposed to stopped in traffic) when not moving.
    pub parked: bool,
    /// Overrides the class's sign mounting (`traffic_sign.overhanging` vs `pole_mounted`).
    pub overhanging: bool,
}

impl Actor {
    /// An actor of `class` with its typical size.
    pub fn new(class: ClassSpec, motion: Motion) -> Self {
        Self {
            class,
            wlh: class.wlh,
            lift: 0.0,
            motion,
            parked: false,
            overhanging: matches!(class.kind, Kind::Sign { overhanging: true }),
        }
    }

    /// The state at scene time `t` (seconds from the scene's first reading).
    pub fn state(&self, road: &Road, ground: &Ground, ego: &Ego, t: f64) -> ActorState {
        let h = self.wlh[2];
        let lift = |x: f64, y: f64| ground.plane(x, y) + self.lift + h / 2.0;
        let slope_vz = |v: [f64; 2]| ground.gx * v[0] + ground.gy * v[1];
        match self.motion {
            Motion::Road(m) => {
                let s = m.s(t);
                let d = m.d(t);
                let rp = road.at(s);
                let xy = road.world(s, d);
                let sd = m.s_dot(t);
                let dd = m.d_dot(t);
                let along = sd * (1.0 - rp.curvature * d);
                let tg = rp.tangent();
                let nm = rp.normal();
                let v = [along * tg[0] + dd * nm[0], along * tg[1] + dd * nm[1]];
                let base = if m.dir < 0.0 {
                    rp.heading + std::f64::consts::PI
                } else {
                    rp.heading
                };
                let yaw = base + (m.dir * dd).atan2(along.abs().max(0.5));
                ActorState {
                    center: [xy[0], xy[1], lift(xy[0], xy[1])],
                    yaw: crate::geometry::wrap_angle(yaw),
                    velocity: [v[0], v[1], slope_vz(v)],
                    yaw_rate: rp.curvature * sd,
                }
            }
            Motion::Fixed { xy, yaw } => ActorState {
                center: [xy[0], xy[1], lift(xy[0], xy[1])],
                yaw,
                velocity: [0.0; 3],
                yaw_rate: 0.0,
            },
            Motion::Line { xy0, velocity } => {
                let xy = [xy0[0] + velocity[0] * t, xy0[1] + velocity[1] * t];
                ActorState {
                    center: [xy[0], xy[1], lift(xy[0], xy[1])],
                    yaw: velocity[1].atan2(velocity[0]),
                    velocity: [velocity[0], velocity[1], slope_vz(velocity)],
                    yaw_rate: 0.0,
                }
            }
            Motion::EgoTrailer => ego.trailer_state(ground, t),
        }
    }

    /// Whether this actor ever moves.
    pub fn is_static(&self) -> bool {
        match self.motion {
            Motion::Fixed { .. } => true,
            Motion::Road(m) => m.v0 == 0.0 && m.dv == 0.0 && m.lane_change.is_none(),
            Motion::Line { velocity, .. } => velocity == [0.0, 0.0],
            Motion::EgoTrailer => false,
        }
    }

    /// The attribute names of this actor in state `st` (TruckScenes attribute vocabulary).
    pub fn attributes(&self, st: &ActorState) -> Vec<&'static str> {
        let moving = st.speed() > 0.3;
        match self.class.kind {
            Kind::Vehicle => vec![if moving {
                "vehicle.moving"
            } else if self.parked {
                "vehicle.parked"
            } else {
                "vehicle.stopped"
            }],
            Kind::Pedestrian => vec![if moving {
                "pedestrian.moving"
            } else {
                "pedestrian.standing"
            }],
            Kind::Cycle => vec![if moving || !self.parked {
                "cycle.with_rider"
            } else {
                "cycle.without_rider"
            }],
            Kind::Sign { .. } => vec![if self.overhanging {
                "traffic_sign.overhanging"
            } else {
                "traffic_sign.pole_mounted"
            }],
            Kind::Plain => Vec::new(),
        }
    }

    /// Half extents of the solid that sensors see: the annotated box less [`BOX_MARGIN`].
    pub fn solid_half(&self) -> [f64; 3] {
        let shrink = |x: f64| (x / 2.0 - BOX_MARGIN.min(0.1 * x)).max(0.01);
        // Solid half extents are (length, width, height); wlh is (width, length, height).
        [
            shrink(self.wlh[1]),
            shrink(self.wlh[0]),
            shrink(self.wlh[2]),
        ]
    }
}
