//! The synthetic world against its specification (SYNTH.md): determinism, the Doppler of static
//! targets, moving targets' returns moving with them, occlusion, point counts that match the
//! written files, and the smoke preset opening as a dataset. Worlds are kept small (thin LiDAR,
//! few keyframes) so that the suite stays fast on two cores.

use hyperdet_data::geometry::{Box3, quat_wxyz, yaw_of};
use hyperdet_data::pcd::{LidarCloud, NonFinite, RadarCloud};
use hyperdet_data::synth::agents::{self, Actor, Motion};
use hyperdet_data::synth::ego::Ego;
use hyperdet_data::synth::layout::{self, Area};
use hyperdet_data::synth::motion::RoadMotion;
use hyperdet_data::synth::preset::default_lidars;
use hyperdet_data::synth::road::{Ground, Road};
use hyperdet_data::synth::sampling;
use hyperdet_data::synth::{self, OutputPolicy, Preset, World};
use hyperdet_data::{Dataset, FrameOptions};
use nalgebra::{Point3, Vector3};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A small, fast preset: 2 scenes x 3 keyframes, thin LiDAR, full radar model.
fn tiny() -> Preset {
    let mut p = Preset::smoke();
    p.scenes = 2;
    p.keyframes = 3;
    p.lidar.sensors = default_lidars(16, 256, 64);
    p
}

/// No noise, no clutter, no false alarms, no ghosts, no scatterer jitter: the radar returns only
/// physical centres on the surfaces, measured exactly.
fn noise_free(mut p: Preset) -> Preset {
    let r = &mut p.radar;
    r.range_std_m = 0.0;
    r.azimuth_std_deg = 0.0;
    r.elevation_std_deg = 0.0;
    r.doppler_std_mps = 0.0;
    r.rcs_std_db = 0.0;
    r.scatter_jitter_m = 0.0;
    r.false_alarms_per_sweep = 0.0;
    r.ground_clutter_per_sweep = 0.0;
    r.ghost_probability = 0.0;
    p.lidar.range_std_m = 0.0;
    p.lidar.dropout = 0.0;
    p.world.max_grade = 0.0;
    p.world.roughness_m = 0.0;
    p
}

fn only_area(mut p: Preset, area: &str) -> Preset {
    let w = &mut p.world.area_weights;
    w.highway = f64::from(area == "highway");
    w.rural = f64::from(area == "rural");
    w.city = f64::from(area == "city");
    w.terminal = f64::from(area == "terminal");
    p
}

fn generate(dir: &Path, p: &Preset) -> synth::Summary {
    synth::generate(dir, p, OutputPolicy::default(), &|_| {}).unwrap()
}

fn files_under(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(base: &Path, d: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(base).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn same_seed_and_scene_give_identical_bytes() {
    let d = tempfile::tempdir().unwrap();
    let p = tiny();
    generate(&d.path().join("a"), &p);
    generate(&d.path().join("b"), &p);
    let mut p3 = p.clone();
    p3.scenes = 3;
    generate(&d.path().join("c"), &p3);
    let a = files_under(&d.path().join("a"));
    let b = files_under(&d.path().join("b"));
    let c = files_under(&d.path().join("c"));
    assert!(a.len() > 100, "{}", a.len());
    assert_eq!(a, b, "two runs of the same preset differ");
    // Scenes 0 and 1 are the same whether or not a third scene is generated.
    let mut compared = 0;
    for (k, v) in &a {
        if k.extension().is_some_and(|e| e == "pcd") {
            assert_eq!(Some(v), c.get(k), "{}", k.display());
            compared += 1;
        }
    }
    assert!(compared > 100);
    // Another seed gives another world.
    let mut p2 = p.clone();
    p2.seed = 7;
    generate(&d.path().join("s"), &p2);
    let s = files_under(&d.path().join("s"));
    let differing = a.iter().filter(|(k, v)| s.get(*k) != Some(*v)).count();
    assert!(differing > a.len() / 2, "{differing} of {}", a.len());
}

#[test]
fn doppler_of_static_targets_is_minus_u_dot_sensor_velocity() {
    // A rural road bending with a constant 150 m radius (the yaw rate makes the lever-arm term
    // matter), only static structures, a noise-free radar.
    let mut p = only_area(noise_free(tiny()), "rural");
    p.scenes = 1;
    p.keyframes = 4;
    p.world.agents = false;
    p.ego.trailer = false;
    let world_of = |_| {
        let lanes = layout::params(Area::Rural).lanes;
        let road = Road::arc(lanes, -900.0, 900.0, 0.3, 1.0 / 150.0);
        let ground = Ground::flat();
        let mut motion = RoadMotion::constant(0.0, road.lanes.forward_lane(0), 1.0, 15.0);
        motion.dv = 1.5;
        motion.omega = 0.4;
        let duration = World::duration_of(&p);
        let ego = Ego::new(&road, &ground, motion, false, duration);
        let mut rng = sampling::stream(&[1, 2, 3]);
        let mut srng = sampling::stream(&[1, 2, 4]);
        let lay = layout::build(
            &mut rng,
            &mut srng,
            &layout::Placement {
                area: Area::Rural,
                road: &road,
                ground: &ground,
                s0: -260.0,
                s1: 300.0,
                density: 1.0,
                structures: true,
                static_agents: false,
            },
        );
        World::assemble(
            Area::Rural,
            road,
            ground,
            ego,
            lay.structures,
            lay.reflectors,
            Vec::new(),
            duration,
        )
    };
    let d = tempfile::tempdir().unwrap();
    synth::generate_with(d.path(), &p, OutputPolicy::default(), &world_of, &|_| {}).unwrap();
    let ds = Dataset::open(d.path()).unwrap();
    let opts = FrameOptions {
        load_lidar: false,
        ..FrameOptions::default()
    };
    let (mut checked, mut max_err, mut max_yaw_rate, mut min_speed) =
        (0usize, 0f64, 0f64, f64::MAX);
    for kf in ds.keyframes() {
        let f = ds.frame(kf, &opts).unwrap();
        for sw in &f.radar {
            let m = f.ego_motion.at(sw.meta.timestamp).unwrap();
            let (vx, vy, w) = (m.velocity[0], m.velocity[1], m.rates[0]);
            let lever = sw.meta.ego_from_sensor.translation.vector;
            // v_sensor = v + omega x lever (ego frame), then into the sensor frame.
            let v_ego = Vector3::new(vx - w * lever.y, vy + w * lever.x, 0.0);
            let v_s = sw.meta.ego_from_sensor.rotation.inverse() * v_ego;
            max_yaw_rate = max_yaw_rate.max(w.abs());
            min_speed = min_speed.min(vx);
            for pt in &sw.cloud.points {
                let q = Vector3::new(pt.xyz[0] as f64, pt.xyz[1] as f64, pt.xyz[2] as f64);
                let expected = -q.normalize().dot(&v_s);
                let err = (pt.doppler() as f64 - expected).abs();
                max_err = max_err.max(err);
                checked += 1;
            }
        }
    }
    assert!(checked > 1000, "{checked}");
    assert!(min_speed > 5.0, "{min_speed}");
    assert!(max_yaw_rate > 0.05, "the road should curve: {max_yaw_rate}");
    assert!(max_err < 2e-3, "max |v_d - (-u . v_sensor)| = {max_err}");
}

/// A world with nothing but the ego (no trailer) and the given actors.
fn bare_world(
    p: &Preset,
    extra: &dyn Fn(&World) -> Vec<Actor>,
) -> impl Fn(usize) -> World + Sync + use<> {
    let p = p.clone();
    let extra: Vec<Actor> = extra(&World::random(&p, 0));
    move |i| {
        let mut w = World::random(&p, i);
        w.actors = extra.clone();
        w
    }
}

fn bare_preset() -> Preset {
    let mut p = only_area(noise_free(tiny()), "highway");
    p.scenes = 1;
    p.world.agents = false;
    p.world.structures = false;
    p.world.max_curvature = 0.0;
    p.ego.trailer = false;
    p
}

#[test]
fn a_moving_target_returns_move_with_it() {
    let mut p = bare_preset();
    p.keyframes = 3;
    p.ego.speed_scale = 0.0;
    // A car overtaking on the lane to the left, 12 m/s, seen by the left radars.
    let world_of = bare_world(&p, &|w| {
        let d = w.ego.motion.d0 + w.road.lanes.lane_width;
        vec![Actor::new(
            agents::CAR,
            Motion::Road(RoadMotion::constant(-10.0, d, 1.0, 12.0)),
        )]
    });
    let d = tempfile::tempdir().unwrap();
    synth::generate_with(d.path(), &p, OutputPolicy::default(), &world_of, &|_| {}).unwrap();
    let ds = Dataset::open(d.path()).unwrap();
    let t = &ds.db().tables;
    // The car's annotated track: global box centre per keyframe timestamp.
    let mut track: Vec<(i64, [f64; 3], [f64; 3], f64)> = t
        .sample_annotation
        .iter()
        .map(|a| {
            let ts = ds.db().sample(&a.sample_token).unwrap().timestamp;
            (ts, a.translation, a.size, yaw_of(&quat_wxyz(a.rotation)))
        })
        .collect();
    track.sort_by_key(|x| x.0);
    assert!(
        track.len() >= 2,
        "the car must be annotated at several keyframes"
    );
    let box_at = |ts: i64| {
        // Constant velocity on a straight road: linear in time.
        let (t0, c0, wlh, yaw) = track[0];
        let (t1, c1, _, _) = track[track.len() - 1];
        let f = (ts - t0) as f64 / (t1 - t0) as f64;
        let c = [0, 1, 2].map(|k| c0[k] + f * (c1[k] - c0[k]));
        // A little margin: returns lie on the car's surface, measured exactly.
        Box3::new(c, [wlh[0] + 0.02, wlh[1] + 0.02, wlh[2] + 0.02], yaw)
    };
    let (mut sweeps_with_returns, mut returns) = (0, 0);
    let mut centroids: Vec<(i64, [f64; 3])> = Vec::new();
    for (i, sd) in t.sample_data.iter().enumerate() {
        let _ = i;
        if !sd.filename.contains("RADAR") {
            continue;
        }
        let (cloud, _) =
            RadarCloud::read(&ds.root().join(&sd.filename), NonFinite::Reject).unwrap();
        if cloud.points.is_empty() {
            continue;
        }
        let pose = ds.db().ego_pose(&sd.ego_pose_token).unwrap();
        let cs = ds
            .db()
            .calibrated_sensor(&sd.calibrated_sensor_token)
            .unwrap();
        let g = hyperdet_data::geometry::pose_from(pose.translation, pose.rotation)
            * hyperdet_data::geometry::pose_from(cs.translation, cs.rotation);
        let b = box_at(sd.timestamp);
        let mut sum = [0.0; 3];
        for pt in &cloud.points {
            let q = g.transform_point(&Point3::new(
                pt.xyz[0] as f64,
                pt.xyz[1] as f64,
                pt.xyz[2] as f64,
            ));
            assert!(
                b.contains([q.x, q.y, q.z]),
                "a return at t={} lies outside the car's box: {q:?} vs {:?}",
                sd.timestamp,
                b.center
            );
            sum = [sum[0] + q.x, sum[1] + q.y, sum[2] + q.z];
        }
        let n = cloud.points.len() as f64;
        centroids.push((sd.timestamp, sum.map(|s| s / n)));
        sweeps_with_returns += 1;
        returns += cloud.points.len();
    }
    assert!(
        sweeps_with_returns > 10 && returns > 30,
        "{sweeps_with_returns} sweeps, {returns} returns"
    );
    // The returns travel with the car: first and last centroids ~ 12 m/s x dt apart.
    centroids.sort_by_key(|c| c.0);
    let (ta, ca) = centroids[0];
    let (tb, cb) = centroids[centroids.len() - 1];
    let moved = (cb[0] - ca[0]).hypot(cb[1] - ca[1]);
    let expected = 12.0 * (tb - ta) as f64 * 1e-6;
    assert!(
        expected > 5.0 && (moved - expected).abs() < 4.0,
        "moved {moved} m, expected {expected} m"
    );
}

#[test]
fn occluded_objects_get_no_returns() {
    let mut p = bare_preset();
    p.keyframes = 2;
    p.ego.speed_scale = 0.0;
    let scenario = |with_wall: bool| {
        move |w: &World| {
            let d = w.ego.motion.d0;
            let at = |s: f64| w.road.world(s, d);
            let yaw = w.road.at(0.0).heading;
            let mut v = Vec::new();
            if with_wall {
                let mut truck =
                    Actor::new(agents::RIGID_TRUCK, Motion::Fixed { xy: at(22.0), yaw });
                truck.wlh = [3.0, 9.0, 4.2];
                v.push(truck);
            }
            v.push(Actor::new(agents::CAR, Motion::Fixed { xy: at(42.0), yaw }));
            v
        }
    };
    let run = |with_wall: bool| {
        let d = tempfile::tempdir().unwrap();
        let world_of = bare_world(&p, &scenario(with_wall));
        synth::generate_with(d.path(), &p, OutputPolicy::default(), &world_of, &|_| {}).unwrap();
        let ds = Dataset::open(d.path()).unwrap();
        // The car's box, from the world itself (it may not be annotated).
        let w = world_of(0);
        let car = w.actors.len() - 1;
        let origin = synth::scene::scene_origin(0);
        let st = w.actor_state(car, 0.0);
        let b = Box3::new(
            [
                origin[0] + st.center[0],
                origin[1] + st.center[1],
                origin[2] + st.center[2],
            ],
            w.actors[car].wlh,
            st.yaw,
        );
        let (mut radar, mut lidar) = (0usize, 0usize);
        let t = &ds.db().tables;
        for sd in &t.sample_data {
            let pose = ds.db().ego_pose(&sd.ego_pose_token).unwrap();
            let cs = ds
                .db()
                .calibrated_sensor(&sd.calibrated_sensor_token)
                .unwrap();
            let g = hyperdet_data::geometry::pose_from(pose.translation, pose.rotation)
                * hyperdet_data::geometry::pose_from(cs.translation, cs.rotation);
            let path = ds.root().join(&sd.filename);
            let pts: Vec<[f32; 3]> = if sd.filename.contains("RADAR") {
                RadarCloud::read(&path, NonFinite::Reject)
                    .unwrap()
                    .0
                    .points
                    .iter()
                    .map(|p| p.xyz)
                    .collect()
            } else {
                LidarCloud::read(&path, NonFinite::Reject).unwrap().0.xyz
            };
            let n = pts
                .iter()
                .filter(|p| {
                    let q = g.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                    b.contains([q.x, q.y, q.z])
                })
                .count();
            if sd.filename.contains("RADAR") {
                radar += n;
            } else {
                lidar += n;
            }
        }
        let car_annotations = t
            .sample_annotation
            .iter()
            .filter(|a| {
                let inst = ds.db().instance(&a.instance_token).unwrap();
                ds.db().category(&inst.category_token).unwrap().name == "vehicle.car"
            })
            .count();
        (radar, lidar, car_annotations)
    };
    let (radar, lidar, anns) = run(false);
    assert!(
        radar > 5 && lidar > 20 && anns == 2,
        "visible car: {radar} radar, {lidar} LiDAR, {anns} boxes"
    );
    let (radar, lidar, anns) = run(true);
    assert_eq!(
        (radar, lidar, anns),
        (0, 0, 0),
        "the car behind the truck must get nothing"
    );
}

/// Every annotation of a written dataset with its point counts recomputed from the files
/// through `Dataset::frame` (keyframe readings of the sample, reader poses, `Box3::contains` in
/// f64): `(annotation, recounted radar, recounted LiDAR)`.
fn recount(ds: &Dataset, p: &Preset) -> Vec<(hyperdet_data::dataset::Annotation, i64, i64)> {
    let opts = FrameOptions::default();
    let mut out = Vec::new();
    for kf in ds.keyframes() {
        let f = ds.frame(kf, &opts).unwrap();
        // Keyframe readings only: one per radar, one per LiDAR.
        let key_radar: Vec<_> = f
            .radar
            .iter()
            .filter(|s| {
                s.meta.is_key_frame
                    && ds
                        .db()
                        .sample_data(&s.meta.sample_data_token)
                        .unwrap()
                        .sample_token
                        == kf
            })
            .collect();
        assert_eq!(key_radar.len(), p.radar.sensors.len());
        assert_eq!(f.lidar.len(), p.lidar.sensors.len());
        for a in &f.annotations {
            let b = Box3::new(
                a.translation_global,
                a.size,
                yaw_of(&quat_wxyz(a.rotation_global)),
            );
            let count = |meta: &hyperdet_data::dataset::SweepMeta,
                         pts: &mut dyn Iterator<Item = [f32; 3]>| {
                let g = meta.global_from_ego * meta.ego_from_sensor;
                pts.filter(|p| {
                    let q = g.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                    b.contains([q.x, q.y, q.z])
                })
                .count() as i64
            };
            let radar: i64 = key_radar
                .iter()
                .map(|s| count(&s.meta, &mut s.cloud.points.iter().map(|p| p.xyz)))
                .sum();
            let lidar: i64 = f
                .lidar
                .iter()
                .map(|s| count(&s.meta, &mut s.cloud.xyz.iter().copied()))
                .sum();
            assert!(a.box_ego.center.xy().norm() <= p.world.annotation_range_m + 1e-6);
            out.push((a.clone(), radar, lidar));
        }
    }
    out
}

#[test]
fn annotation_point_counts_match_the_written_files() {
    let p = tiny();
    let d = tempfile::tempdir().unwrap();
    let summary = generate(d.path(), &p);
    assert!(summary.annotations > 10);
    let ds = Dataset::open(d.path()).unwrap();
    let mut boxes = 0;
    let mut with_radar = 0;
    for (a, radar, lidar) in recount(&ds, &p) {
        assert_eq!(a.num_radar_pts, radar, "{} ({})", a.token, a.category);
        assert_eq!(a.num_lidar_pts, lidar, "{} ({})", a.token, a.category);
        assert!(radar + lidar > 0, "annotated boxes have points");
        boxes += 1;
        with_radar += usize::from(radar > 0);
    }
    assert!(
        boxes > 10 && with_radar > 3,
        "{boxes} boxes, {with_radar} with radar"
    );
}

#[test]
fn static_objects_are_annotated_with_their_classes_and_counts() {
    // One city and one highway scene: parked cars, bins, signs; roadworks, signs.
    for area in ["city", "highway"] {
        let mut p = only_area(tiny(), area);
        p.scenes = 1;
        let d = tempfile::tempdir().unwrap();
        generate(d.path(), &p);
        let ds = Dataset::open(d.path()).unwrap();
        // The world's static annotated objects, by category.
        let w = World::random(&p, 0);
        let statics: BTreeMap<&str, usize> = w
            .actors
            .iter()
            .filter(|a| matches!(a.motion, Motion::Fixed { .. }))
            .fold(BTreeMap::new(), |mut m, a| {
                *m.entry(a.class.category).or_default() += 1;
                m
            });
        let expected: &[&str] = if area == "city" {
            &[
                "vehicle.car",
                "movable_object.pushable_pullable",
                "static_object.traffic_sign",
            ]
        } else {
            &["static_object.traffic_sign"]
        };
        for c in expected {
            assert!(
                statics.get(c).is_some_and(|&n| n > 0),
                "{area}: no {c} in {statics:?}"
            );
        }
        let mut seen: BTreeMap<String, usize> = BTreeMap::new();
        let mut first_pos: BTreeMap<String, [f64; 3]> = BTreeMap::new();
        for (a, radar, lidar) in recount(&ds, &p) {
            assert_eq!(a.num_radar_pts, radar, "{} ({})", a.token, a.category);
            assert_eq!(a.num_lidar_pts, lidar, "{} ({})", a.token, a.category);
            let attrs = a.attributes.join(",");
            let is_static = match a.category.as_str() {
                "static_object.traffic_sign" => {
                    assert!(
                        attrs == "traffic_sign.pole_mounted" || attrs == "traffic_sign.overhanging",
                        "sign attributes {attrs}"
                    );
                    true
                }
                "movable_object.pushable_pullable"
                | "movable_object.barrier"
                | "movable_object.trafficcone" => {
                    assert!(attrs.is_empty(), "{}: {attrs}", a.category);
                    true
                }
                _ => attrs == "vehicle.parked",
            };
            if is_static {
                *seen.entry(a.category.clone()).or_default() += 1;
                // A static object keeps its place from keyframe to keyframe.
                let p0 = *first_pos
                    .entry(a.instance_token.clone())
                    .or_insert(a.translation_global);
                let moved = (0..3).map(|k| (a.translation_global[k] - p0[k]).abs());
                assert!(moved.fold(0.0, f64::max) < 1e-6, "{} moved", a.token);
                assert!(
                    a.velocity_global
                        .iter()
                        .all(|v| v.abs() < 1e-6 || v.is_nan()),
                    "{} has velocity {:?}",
                    a.token,
                    a.velocity_global
                );
                assert!(radar + lidar > 0, "{}: annotated without points", a.token);
            }
        }
        for c in expected {
            assert!(
                seen.get(*c).is_some_and(|&n| n > 0),
                "{area}: {c} never annotated: {seen:?}"
            );
        }
    }
}

#[test]
fn smoke_dataset_opens_and_builds_frames() {
    let d = tempfile::tempdir().unwrap();
    let p = Preset::smoke();
    let s = generate(d.path(), &p);
    assert_eq!(s.version, "v1.2-mini");
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.version(), "v1.2-mini");
    assert_eq!(ds.scene_names().len(), p.scenes);
    assert_eq!(
        ds.split_keyframes("train").unwrap().len() + ds.split_keyframes("val").unwrap().len(),
        p.scenes * p.keyframes
    );
    assert!(!ds.split_keyframes("val").unwrap().is_empty());
    let keys = ds.keyframes();
    let frames = ds.frames(&keys, &FrameOptions::default());
    let mut ego_trailers = 0;
    for f in frames {
        let f = f.unwrap();
        // 0.5 s window at 20 Hz: 10 or 11 sweeps per radar.
        assert!(
            (60..=66).contains(&f.radar.len()),
            "{} radar sweeps",
            f.radar.len()
        );
        assert_eq!(f.lidar.len(), 6);
        assert!(
            f.radar
                .iter()
                .all(|s| s.cloud.points.len() <= p.radar.max_detections)
        );
        assert!(f.lidar.iter().map(|s| s.cloud.len()).sum::<usize>() > 5_000);
        // Instances seen at more than one keyframe have a (centred-difference) velocity.
        let finite = f
            .annotations
            .iter()
            .filter(|a| a.velocity_global.iter().all(|v| v.is_finite()))
            .count();
        assert!(
            finite * 2 > f.annotations.len(),
            "{finite} of {}",
            f.annotations.len()
        );
        ego_trailers += f
            .annotations
            .iter()
            .filter(|a| a.category == "vehicle.ego_trailer")
            .count();
        // Sweeps of one radar are 50 ms apart, the radars are out of phase.
        let mut t: Vec<i64> = f.radar.iter().map(|s| s.meta.timestamp % 50_000).collect();
        t.sort();
        t.dedup();
        assert!(t.len() >= 6);
    }
    assert_eq!(
        ego_trailers,
        keys.len(),
        "the ego trailer is annotated at every keyframe"
    );
    // Ego motion at 100 Hz.
    let m = ds.ego_motion().samples();
    assert!(
        m.windows(2)
            .all(|w| w[1].timestamp - w[0].timestamp == 10_000
                || w[1].timestamp - w[0].timestamp > 1_000_000)
    );
    assert_eq!(
        ds.db().tables.ego_motion_cabin.len(),
        ds.db().tables.ego_motion_chassis.len()
    );
    // Every sample_data has its own ego pose.
    let t = &ds.db().tables;
    let poses: std::collections::HashSet<&str> = t
        .sample_data
        .iter()
        .map(|s| s.ego_pose_token.as_str())
        .collect();
    assert_eq!(poses.len(), t.sample_data.len());
}

#[test]
fn bad_output_directories_are_errors_not_panics() {
    let d = tempfile::tempdir().unwrap();
    let p = tiny();
    // A non-empty directory that is not a dataset.
    let busy = d.path().join("busy");
    std::fs::create_dir_all(&busy).unwrap();
    std::fs::write(busy.join("notes.txt"), "keep me").unwrap();
    let e = synth::generate(&busy, &p, OutputPolicy::default(), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("busy") && e.contains("not empty"), "{e}");
    let e = synth::generate(&busy, &p, OutputPolicy { overwrite: true }, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("does not look like a dataset"), "{e}");
    assert!(busy.join("notes.txt").exists());
    // A file where the parent directory should be.
    let file = d.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let e = synth::generate(&file.join("out"), &p, OutputPolicy::default(), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("file"), "{e}");
    // An invalid preset names its key; nothing is written.
    let mut bad = p.clone();
    bad.radar.max_range_m = -1.0;
    let e = synth::generate(&d.path().join("x"), &bad, OutputPolicy::default(), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("radar.max_range_m"), "{e}");
    assert!(!d.path().join("x").exists());
    // Overwriting a dataset written by the tool works; no staging directory is left behind.
    let out = d.path().join("ds");
    generate(&out, &p);
    synth::generate(&out, &p, OutputPolicy { overwrite: true }, &|_| {}).unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains("partial"))
        .collect();
    assert!(leftovers.is_empty());
}
