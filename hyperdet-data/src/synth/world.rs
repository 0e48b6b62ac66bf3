//! One scene's world: area type, road, ground, the ego rig, background structures (with their
//! ray-casting grid), mirror lines for multipath, and every annotated agent. Built from
//! `(seed, scene index)` alone, or by hand in tests.

use super::agents::{self, Actor, Motion};
use super::ego::Ego;
use super::layout::{self, Area, Reflector};
use super::motion::{ActorState, RoadMotion};
use super::preset::Preset;
use super::raycast::{BevGrid, Solid};
use super::road::{Ground, Road};
use super::sampling::{stream, uniform};
use super::traffic;
use rand::Rng;

/// Cell of the static ray-casting grid, metres.
pub const STATIC_CELL: f64 = 4.0;

/// A scene's world.
#[derive(Debug, Clone)]
pub struct World {
    pub area: Area,
    pub road: Road,
    pub ground: Ground,
    pub ego: Ego,
    /// Background structures (not annotated).
    pub structures: Vec<Solid>,
    pub static_grid: BevGrid,
    pub reflectors: Vec<Reflector>,
    /// Annotated agents; the ego trailer (when present) is first.
    pub actors: Vec<Actor>,
    /// Scene duration, seconds from the first reading.
    pub duration: f64,
}

impl World {
    /// Scene duration implied by a preset: lead-in, keyframes, one radar period after.
    pub fn duration_of(p: &Preset) -> f64 {
        p.lead_in_s
            + (p.keyframes.saturating_sub(1)) as f64 / p.keyframe_hz
            + 1.0 / p.radar.rate_hz
            + 0.01
    }

    /// The random world of scene `scene` under `preset` (depends only on the seed, the scene
    /// index and the preset).
    pub fn random(preset: &Preset, scene: usize) -> Self {
        let mut rng = stream(&[preset.seed, scene as u64, 0x3011d]);
        let w = &preset.world;
        let aw = &w.area_weights;
        let weights = [
            (Area::Highway, aw.highway),
            (Area::Rural, aw.rural),
            (Area::City, aw.city),
            (Area::Terminal, aw.terminal),
        ];
        let total: f64 = weights.iter().map(|x| x.1).sum();
        // Area types follow a golden-ratio sequence over scene indices (offset by the seed), so
        // that any run of scenes has close to the configured mix, each scene still depending
        // only on (seed, index).
        let offset = stream(&[preset.seed, 0xa7ea]).random::<f64>();
        let mut u = (offset + scene as f64 * 0.618_033_988_749_895).fract() * total;
        let mut area = Area::Highway;
        for (a, wt) in weights {
            if wt > 0.0 && u < wt {
                area = a;
                break;
            }
            u -= wt;
        }
        let params = layout::params(area);
        let duration = Self::duration_of(preset);
        let v0 =
            uniform(&mut rng, params.ego_speed[0], params.ego_speed[1]) * preset.ego.speed_scale;
        let dv = preset.ego.speed_variation_mps.min(0.3 * v0);
        let lanes = params.lanes.clone();
        let ego_motion = RoadMotion {
            s0: 0.0,
            dir: 1.0,
            v0,
            dv,
            omega: uniform(&mut rng, 0.12, 0.3),
            phase: uniform(&mut rng, 0.0, std::f64::consts::TAU),
            d0: lanes.forward_lane(lanes.forward - 1),
            lane_change: None,
            lag: 0.0,
        };
        let travel = (v0 + dv) * duration;
        let heading0 = uniform(&mut rng, -std::f64::consts::PI, std::f64::consts::PI);
        let road = Road::random(
            &mut rng,
            lanes,
            -900.0,
            travel + 900.0 + 35.0 * duration,
            heading0,
            w.max_curvature * params.curvature_scale,
            params.piece_len,
        );
        let ground = Ground::random(&mut rng, w.max_grade, w.roughness_m);
        let ego = Ego::new(&road, &ground, ego_motion, preset.ego.trailer, duration);
        let (s0, s1) = (-260.0, travel + 260.0);
        // Static annotated objects have their own stream (see `layout::build`).
        let mut srng = stream(&[preset.seed, scene as u64, 0x57a71c]);
        let lay = layout::build(
            &mut rng,
            &mut srng,
            &layout::Placement {
                area,
                road: &road,
                ground: &ground,
                s0,
                s1,
                density: w.structure_density,
                structures: w.structures,
                static_agents: w.agents,
            },
        );
        let mut actors = Vec::new();
        if preset.ego.trailer {
            actors.push(Actor::new(agents::EGO_TRAILER, Motion::EgoTrailer));
        }
        if w.agents {
            actors.extend(lay.actors);
            let spec = traffic::TrafficSpec {
                area,
                params: &params,
                s0,
                s1,
                duration,
                density: w.traffic_density,
                ego: ego_motion,
                ego_length: preset.ego.length_m,
            };
            actors.extend(traffic::place(&mut rng, &spec));
        }
        Self::assemble(
            area,
            road,
            ground,
            ego,
            lay.structures,
            lay.reflectors,
            actors,
            duration,
        )
    }

    /// A world from its parts (tests build scenarios this way).
    #[allow(clippy::too_many_arguments)]
    pub fn assemble(
        area: Area,
        road: Road,
        ground: Ground,
        ego: Ego,
        structures: Vec<Solid>,
        reflectors: Vec<Reflector>,
        actors: Vec<Actor>,
        duration: f64,
    ) -> Self {
        let static_grid = BevGrid::build(&structures, STATIC_CELL);
        Self {
            area,
            road,
            ground,
            ego,
            structures,
            static_grid,
            reflectors,
            actors,
            duration,
        }
    }

    /// State of actor `i` at scene time `t`.
    pub fn actor_state(&self, i: usize, t: f64) -> ActorState {
        self.actors[i].state(&self.road, &self.ground, &self.ego, t)
    }

    /// The solids of the actors within `radius` of `center` at time `t`, with their states.
    pub fn dynamic_solids(
        &self,
        t: f64,
        center: [f64; 2],
        radius: f64,
    ) -> (Vec<Solid>, Vec<ActorState>) {
        let mut solids = Vec::new();
        let mut states = Vec::new();
        for (i, a) in self.actors.iter().enumerate() {
            let st = self.actor_state(i, t);
            let dx = st.center[0] - center[0];
            let dy = st.center[1] - center[1];
            if dx * dx + dy * dy > radius * radius {
                continue;
            }
            solids.push(Solid::new(
                st.center,
                a.solid_half(),
                st.yaw,
                a.class.material,
                Some(i as u32),
            ));
            states.push(st);
        }
        (solids, states)
    }
}
