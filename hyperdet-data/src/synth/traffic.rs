//! Moving agents: vehicles following lanes (trucks towing trailers, buses, cars, motorcycles)
//! with speed changes and conflict-free lane changes, cyclists, and pedestrians walking or
//! standing on sidewalks.
//!
//! Vehicles of one lane share a base speed with small sinusoidal variations, spaced at least a
//! safe gap apart, so they do not run into each other over a scene; a lane change is kept only
//! if the target lane stays clear around the vehicle for the whole manoeuvre and after it.

use super::agents::{self, Actor, ClassSpec, Motion};
use super::layout::{AreaParams, jitter};
use super::motion::{LaneChange, RoadMotion};
use super::sampling::{poisson, uniform};
use rand::Rng;

/// What moves in a lane.
#[derive(Debug, Clone, Copy)]
enum Vehicle {
    Single(ClassSpec),
    /// Tractor + trailer.
    Articulated,
}

fn vehicle_mix(area: super::layout::Area) -> &'static [(f64, &'static str)] {
    use super::layout::Area::*;
    match area {
        Highway => &[
            (0.50, "car"),
            (0.08, "van"),
            (0.27, "articulated"),
            (0.07, "rigid"),
            (0.03, "bus"),
            (0.03, "motorcycle"),
            (0.02, "other"),
        ],
        Rural => &[
            (0.60, "car"),
            (0.10, "van"),
            (0.12, "articulated"),
            (0.06, "rigid"),
            (0.04, "construction"),
            (0.04, "bus"),
            (0.04, "motorcycle"),
        ],
        City => &[
            (0.70, "car"),
            (0.10, "van"),
            (0.05, "articulated"),
            (0.05, "rigid"),
            (0.06, "bus"),
            (0.04, "motorcycle"),
        ],
        Terminal => &[
            (0.15, "car"),
            (0.10, "van"),
            (0.45, "articulated"),
            (0.15, "tractor"),
            (0.15, "construction"),
        ],
    }
}

fn pick_vehicle<R: Rng>(rng: &mut R, area: super::layout::Area) -> Vehicle {
    let mix = vehicle_mix(area);
    let total: f64 = mix.iter().map(|m| m.0).sum();
    let mut u = rng.random::<f64>() * total;
    let mut name = mix[mix.len() - 1].1;
    for (w, n) in mix {
        if u < *w {
            name = n;
            break;
        }
        u -= w;
    }
    match name {
        "car" => Vehicle::Single(agents::CAR),
        "van" => Vehicle::Single(agents::VAN),
        "rigid" => Vehicle::Single(agents::RIGID_TRUCK),
        "tractor" => Vehicle::Single(agents::TRACTOR),
        "bus" => Vehicle::Single(agents::BUS),
        "motorcycle" => Vehicle::Single(agents::MOTORCYCLE),
        "construction" => Vehicle::Single(agents::CONSTRUCTION),
        "other" => Vehicle::Single(agents::OTHER),
        _ => Vehicle::Articulated,
    }
}

/// Inputs for placing traffic.
pub struct TrafficSpec<'a> {
    pub area: super::layout::Area,
    pub params: &'a AreaParams,
    /// Arc-length range in which vehicles start.
    pub s0: f64,
    pub s1: f64,
    /// Scene duration, seconds.
    pub duration: f64,
    pub density: f64,
    /// The ego's plan (its lane is kept clear around it).
    pub ego: RoadMotion,
    /// Length of the ego rig (tractor + trailer), metres.
    pub ego_length: f64,
}

/// Places moving agents.
pub fn place<R: Rng>(rng: &mut R, spec: &TrafficSpec) -> Vec<Actor> {
    let lanes = &spec.params.lanes;
    let mut out: Vec<Actor> = Vec::new();
    // (lane offset, direction, base speed)
    let mut lane_list: Vec<(f64, f64, f64)> = Vec::new();
    let ego_lane = spec.ego.d0;
    let base = spec.ego.v0.max(spec.params.ego_speed[0]);
    for i in 0..lanes.forward {
        let d = lanes.forward_lane(i);
        let rank = (lanes.forward - 1 - i) as f64;
        let v = if (d - ego_lane).abs() < 0.1 {
            spec.ego.v0
        } else {
            base + spec.params.fast_lane_delta * rank + uniform(rng, 0.0, 2.0)
        };
        lane_list.push((d, 1.0, v));
    }
    for i in 0..lanes.backward {
        let rank = (lanes.backward - 1 - i) as f64;
        let v = base + spec.params.fast_lane_delta * rank + uniform(rng, 0.0, 3.0);
        lane_list.push((lanes.backward_lane(i), -1.0, v));
    }
    let per_m = spec.params.traffic_per_km_lane * spec.density / 1000.0;
    let ego_s0 = spec.ego.s(0.0);
    for &(d, dir, v_lane) in &lane_list {
        if per_m <= 0.0 {
            break;
        }
        let is_ego_lane = (d - ego_lane).abs() < 0.1 && dir > 0.0;
        // Oncoming and faster lanes need more road ahead to meet the ego during the scene.
        let extra = (v_lane + spec.ego.v0) * spec.duration;
        let (a, b) = if dir > 0.0 {
            (
                spec.s0 - (v_lane - spec.ego.v0).max(0.0) * spec.duration,
                spec.s1,
            )
        } else {
            (spec.s0, spec.s1 + extra)
        };
        let mut s = a + uniform(rng, 0.0, 1.0 / per_m);
        while s < b {
            let kind = pick_vehicle(rng, spec.area);
            let (lead_len, trailer_len) = match kind {
                Vehicle::Single(c) => (c.wlh[1], 0.0),
                Vehicle::Articulated => (agents::TRACTOR.wlh[1], agents::TRAILER.wlh[1]),
            };
            let total = lead_len + trailer_len;
            // The ego lane stays clear around the ego rig (it has its own speed profile).
            let clear = is_ego_lane && (s - ego_s0).abs() < 45.0 + total + spec.ego_length;
            if !clear {
                let motion = RoadMotion {
                    s0: s,
                    dir,
                    v0: v_lane,
                    dv: if v_lane > 2.0 {
                        uniform(rng, 0.2, 0.8)
                    } else {
                        0.0
                    },
                    omega: uniform(rng, 0.15, 0.4),
                    phase: uniform(rng, 0.0, std::f64::consts::TAU),
                    d0: d,
                    lane_change: None,
                    lag: 0.0,
                };
                match kind {
                    Vehicle::Single(c) => {
                        let mut act = Actor::new(c, Motion::Road(motion));
                        act.wlh = jitter(rng, c);
                        out.push(act);
                    }
                    Vehicle::Articulated => {
                        let mut tractor = Actor::new(agents::TRACTOR, Motion::Road(motion));
                        tractor.wlh = jitter(rng, agents::TRACTOR);
                        let mut trailer_motion = motion;
                        let trailer_wlh = jitter(rng, agents::TRAILER);
                        trailer_motion.lag = tractor.wlh[1] / 2.0 + trailer_wlh[1] / 2.0 - 0.6;
                        let mut trailer = Actor::new(agents::TRAILER, Motion::Road(trailer_motion));
                        trailer.wlh = trailer_wlh;
                        out.push(tractor);
                        out.push(trailer);
                    }
                }
            }
            let gap = (1.0 / per_m) * -(1.0 - rng.random::<f64>()).ln();
            s += total + 14.0 + v_lane * 0.8 + gap;
        }
    }
    plan_lane_changes(rng, spec, &mut out);

    // Cyclists on the right shoulder, pedestrians on the sidewalks.
    let span = (spec.s1 - spec.s0).max(0.0) / 1000.0;
    for _ in 0..poisson(rng, spec.params.cyclists_per_km * spec.density * span) {
        let dir = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let d = if dir > 0.0 {
            lanes.right_edge() + 0.6
        } else {
            lanes.left_edge() - 0.6
        };
        let m = RoadMotion {
            s0: uniform(rng, spec.s0, spec.s1),
            dir,
            v0: uniform(rng, 3.5, 6.5),
            dv: 0.3,
            omega: uniform(rng, 0.2, 0.5),
            phase: uniform(rng, 0.0, std::f64::consts::TAU),
            d0: d,
            lane_change: None,
            lag: 0.0,
        };
        let mut a = Actor::new(agents::BICYCLE, Motion::Road(m));
        a.wlh = jitter(rng, agents::BICYCLE);
        out.push(a);
    }
    let worker = matches!(spec.area, super::layout::Area::Terminal);
    for _ in 0..poisson(rng, spec.params.pedestrians_per_km * spec.density * span) {
        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let edge = if side > 0.0 {
            lanes.left_edge()
        } else {
            -lanes.right_edge()
        };
        let d = side * (edge + uniform(rng, 0.6, 2.4));
        let moving = rng.random::<f64>() < 0.7;
        let m = RoadMotion {
            s0: uniform(rng, spec.s0, spec.s1),
            dir: if rng.random::<bool>() { 1.0 } else { -1.0 },
            v0: if moving { uniform(rng, 0.9, 1.7) } else { 0.0 },
            dv: 0.0,
            omega: 1.0,
            phase: 0.0,
            d0: d,
            lane_change: None,
            lag: 0.0,
        };
        let class = if worker {
            agents::WORKER
        } else {
            agents::PEDESTRIAN
        };
        let mut a = Actor::new(class, Motion::Road(m));
        a.wlh = jitter(rng, class);
        out.push(a);
    }
    out
}

/// Gives some vehicles on multi-lane carriageways a lane change that stays clear of everyone.
fn plan_lane_changes<R: Rng>(rng: &mut R, spec: &TrafficSpec, actors: &mut [Actor]) {
    let lanes = &spec.params.lanes;
    let t_end = spec.duration;
    let times: Vec<f64> = (0..=(t_end / 0.5) as usize)
        .map(|k| k as f64 * 0.5)
        .collect();
    let ego = spec.ego;
    for i in 0..actors.len() {
        let Motion::Road(m) = actors[i].motion else {
            continue;
        };
        let n_lanes = if m.dir > 0.0 {
            lanes.forward
        } else {
            lanes.backward
        };
        if n_lanes < 2 || m.lag > 0.0 || actors[i].class.category == "vehicle.truck" {
            continue;
        }
        // Trucks with trailers (the tractor is followed by a lagging trailer) never change lanes.
        if actors
            .get(i + 1)
            .is_some_and(|a| matches!(a.motion, Motion::Road(n) if n.lag > 0.0))
        {
            continue;
        }
        if rng.random::<f64>() > 0.25 {
            continue;
        }
        let w = lanes.lane_width;
        let dd = if rng.random::<bool>() { w } else { -w };
        let target = m.d0 + dd;
        let on_carriageway = (0..n_lanes).any(|k| {
            let c = if m.dir > 0.0 {
                lanes.forward_lane(k)
            } else {
                lanes.backward_lane(k)
            };
            (c - target).abs() < 0.1
        });
        if !on_carriageway {
            continue;
        }
        let mut cand = m;
        cand.lane_change = Some(LaneChange {
            t: uniform(rng, 1.0, (t_end - 5.0).max(1.0)),
            dd,
            duration: uniform(rng, 3.5, 6.0),
        });
        let half_len = actors[i].wlh[1] / 2.0;
        let conflict = |s: f64, d: f64, t: f64| -> bool {
            // Other agents.
            for (j, o) in actors.iter().enumerate() {
                if j == i {
                    continue;
                }
                if let Motion::Road(om) = o.motion {
                    if om.dir != m.dir {
                        continue;
                    }
                    let (os, od) = (om.s(t), om.d(t));
                    if (od - d).abs() < w * 0.8 && (os - s).abs() < half_len + o.wlh[1] / 2.0 + 12.0
                    {
                        return true;
                    }
                }
            }
            // The ego rig.
            m.dir > 0.0 && (ego.d(t) - d).abs() < w * 0.8 && (ego.s(t) - s).abs() < half_len + 35.0
        };
        if times.iter().all(|&t| !conflict(cand.s(t), cand.d(t), t)) {
            actors[i].motion = Motion::Road(cand);
        }
    }
}
