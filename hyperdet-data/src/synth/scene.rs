//! Simulating one scene: the sensor timelines (radars at 20 Hz with per-radar phase, LiDARs at
//! 10 Hz, keyframes at 2 Hz on `LIDAR_LEFT`), every reading simulated and written as it is made
//! (in parallel; nothing but point counts is kept), then the scene's tables: samples,
//! sample_data with one ego pose each, ego motion at 100 Hz (chassis and cabin), instances and
//! annotations with point counts and visibility.
//!
//! **Point counts.** `num_lidar_pts` / `num_radar_pts` of an annotation count the points of the
//! written keyframe files (the `is_key_frame` reading of each LiDAR, resp. each radar, summed over
//! sensors) that lie inside the annotated box, each point taken to the global frame with its own
//! reading's ego pose and calibration, exactly as a reader of the files computes it
//! (`global_from_ego * ego_from_sensor`, from the written records). Intermediate sweeps do not
//! count, as in the devkits.
//!
//! **Visibility.** The share of 27 points spread through the object (a 3 x 3 x 3 grid at
//! +-70 % of its half extents) that at least one LiDAR sees, inside its field of view and with
//! nothing else on the line of sight, binned into the four TruckScenes levels.

use super::annotate::{self, KeyBox};
use super::calibration::{Calibration, calibrations};
use super::clock::{reading_times, reference_lidar, scene_t0};
use super::lidar::{LidarSweep, ray_directions};
use super::preset::{OutputFormat, Preset};
use super::radar::RadarSweep;
use super::raycast::Occluders;
use super::sampling::stream;
use super::{SynthError, World};
use crate::box_index::BoxIndex;
use crate::geometry::{pose_from, quat_to_wxyz};
use crate::pcd::{DataEncoding, RadarCloud, encode_pcd};
use crate::truckscenes::tables::*;
use crate::truckscenes::writer::make_token;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use std::path::Path;

/// Global (UTM zone 32U-like) origin of scene 0; scene `i` sits 5 km further east per index.
pub const ORIGIN: [f64; 3] = [690_000.0, 5_335_000.0, 150.0];
/// Actors farther than this from the ego are left out of a reading's occluders.
const DYNAMIC_RADIUS: f64 = 260.0;

/// Global origin of scene `scene`.
pub fn scene_origin(scene: usize) -> [f64; 3] {
    [
        ORIGIN[0] + 5_000.0 * (scene % 40) as f64,
        ORIGIN[1] + 5_000.0 * (scene / 40 % 40) as f64,
        ORIGIN[2],
    ]
}

/// Token helper: every token of a scene is derived from (seed, scene, parts).
pub struct Tokens {
    seed: String,
    scene: String,
}

impl Tokens {
    pub fn new(seed: u64, scene: usize) -> Self {
        Self {
            seed: seed.to_string(),
            scene: scene.to_string(),
        }
    }
    pub fn get(&self, parts: &[&str]) -> String {
        let mut v: Vec<&str> = vec!["synth", &self.seed, &self.scene];
        v.extend_from_slice(parts);
        make_token(&v)
    }
}

/// One sensor reading to simulate.
#[derive(Debug, Clone, Copy)]
struct Job {
    sensor: usize,
    index: usize,
    /// Microseconds from the scene start.
    offset: i64,
    key: Option<usize>,
}

struct JobOut {
    ego_translation: [f64; 3],
    ego_rotation: [f64; 4],
    counts: Option<(usize, Vec<usize>)>,
    points: u64,
    bytes: u64,
}

/// What one scene contributes.
#[derive(Debug, Clone)]
pub struct SceneOutput {
    pub tables: Tables,
    pub name: String,
    /// Scene-description area tag, e.g. `area.highway`.
    pub area: &'static str,
    pub radar_points: u64,
    pub lidar_points: u64,
    pub bytes: u64,
}

/// Number of sensor readings of one scene (for progress bars).
pub fn readings_per_scene(p: &Preset) -> u64 {
    timelines(p).iter().map(|t| t.0.len() as u64).sum()
}

/// Per sensor (calibration order): reading offsets (us from the scene start) and, per
/// keyframe, the index of the keyframe reading.
fn timelines(p: &Preset) -> Vec<(Vec<i64>, Vec<usize>)> {
    let end = (World::duration_of(p) * 1e6).round() as i64;
    let key_period = (1e6 / p.keyframe_hz).round() as i64;
    let lead = (p.lead_in_s * 1e6).round() as i64;
    let key_t: Vec<i64> = (0..p.keyframes)
        .map(|k| lead + k as i64 * key_period)
        .collect();
    let nearest = |times: &[i64], t: i64| -> usize {
        let mut best = 0;
        for (i, &x) in times.iter().enumerate() {
            if (x - t).abs() < (times[best] - t).abs() {
                best = i;
            }
        }
        best
    };
    let mut out = Vec::new();
    let make = |phase_ms: f64, rate: f64| reading_times(phase_ms, rate, end);
    // The reference LiDAR's keyframe readings define the sample timestamps.
    let ref_lidar = reference_lidar(p);
    let ref_times = make(ref_lidar.phase_ms, p.lidar.rate_hz);
    let sample_t: Vec<i64> = key_t
        .iter()
        .map(|&t| ref_times[nearest(&ref_times, t)])
        .collect();
    for m in &p.radar.sensors {
        let mut times = make(m.phase_ms, p.radar.rate_hz);
        if p.format == OutputFormat::Omnihd {
            // Only readings that fall into a sync record of the LiDAR's cycle are written.
            times.retain(|&t| super::omnihd_readings::sync_slot(p, t).is_some());
        }
        let keys = sample_t.iter().map(|&t| nearest(&times, t)).collect();
        out.push((times, keys));
    }
    for m in &p.lidar.sensors {
        let times = make(m.phase_ms, p.lidar.rate_hz);
        let keys: Vec<usize> = sample_t.iter().map(|&t| nearest(&times, t)).collect();
        if p.lidar.sweeps {
            out.push((times, keys));
        } else {
            let kt: Vec<i64> = keys.iter().map(|&i| times[i]).collect();
            out.push((kt, (0..keys.len()).collect()));
        }
    }
    out
}

/// Simulates scene `scene` of `world` and writes its point files under `root`.
pub fn simulate(
    preset: &Preset,
    scene: usize,
    world: &World,
    root: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<SceneOutput, SynthError> {
    let tok = Tokens::new(preset.seed, scene);
    let cal = calibrations(preset);
    if preset.format == OutputFormat::Omnihd {
        super::omnihd_readings::create_dirs(root, &cal, scene)?;
    }
    let n_radar = preset.radar.sensors.len();
    let lines = timelines(preset);
    let t0 = scene_t0(scene);
    let origin = scene_origin(scene);
    let ref_idx = n_radar
        + preset
            .lidar
            .sensors
            .iter()
            .position(|m| m.channel == preset.reference_channel())
            .expect("validated");
    let n_key = preset.keyframes;
    let sample_off: Vec<i64> = (0..n_key)
        .map(|k| lines[ref_idx].0[lines[ref_idx].1[k]])
        .collect();
    let lidar_dirs: Vec<Vec<[f64; 3]>> = preset.lidar.sensors.iter().map(ray_directions).collect();

    // Keyframe boxes: every actor within annotation range, with its visibility.
    let keyboxes: Vec<Vec<KeyBox>> = (0..n_key)
        .into_par_iter()
        .map(|k| {
            annotate::key_boxes(
                world,
                preset,
                &cal[n_radar..],
                sample_off[k] as f64 * 1e-6,
                origin,
            )
        })
        .collect();
    let indices: Vec<BoxIndex> = keyboxes
        .iter()
        .map(|v| BoxIndex::new(v.iter().map(|b| b.global).collect()))
        .collect();

    let mut jobs = Vec::new();
    for (si, (times, keys)) in lines.iter().enumerate() {
        for (i, &off) in times.iter().enumerate() {
            jobs.push(Job {
                sensor: si,
                index: i,
                offset: off,
                key: keys.iter().position(|&k| k == i),
            });
        }
    }

    let outs: Vec<JobOut> = jobs
        .par_iter()
        .map(|job| {
            let out = run_job(
                preset,
                scene,
                world,
                root,
                &cal,
                n_radar,
                &lidar_dirs,
                &indices,
                t0,
                origin,
                job,
            );
            progress(1);
            out
        })
        .collect::<Result<_, SynthError>>()?;

    // Tables.
    let mut t = Tables::default();
    let sample_tokens: Vec<String> = (0..n_key)
        .map(|k| tok.get(&["sample", &k.to_string()]))
        .collect();
    let keys = SceneKeys {
        tok: &tok,
        t0,
        sample_off: &sample_off,
        sample_tokens: &sample_tokens,
    };
    let name = sample_rows(&keys, preset, scene, world, &mut t);
    let counts = reading_rows(
        &keys,
        preset,
        scene,
        &cal,
        &lines,
        (&jobs, &outs),
        &keyboxes,
        &mut t,
    );
    ego_motion_rows(&keys, world, &mut t);
    annotation_rows(&keys, world, &keyboxes, &counts, &mut t);
    let PointCounts {
        radar_points,
        lidar_points,
        bytes,
        ..
    } = counts;
    Ok(SceneOutput {
        tables: t,
        name,
        area: world.area.tag(),
        radar_points,
        lidar_points,
        bytes,
    })
}

/// The tokens and times of one scene that its table rows share.
struct SceneKeys<'a> {
    tok: &'a Tokens,
    /// Scene start, us.
    t0: i64,
    /// Per keyframe: its offset from `t0` (us) and its sample token.
    sample_off: &'a [i64],
    sample_tokens: &'a [String],
}

/// The points of a scene's readings: per keyframe box, the points of the keyframe readings
/// inside it (radar, LiDAR), and the totals of every reading.
struct PointCounts {
    radar: Vec<Vec<usize>>,
    lidar: Vec<Vec<usize>>,
    radar_points: u64,
    lidar_points: u64,
    bytes: u64,
}

/// The scene's samples (linked in time order) and its scene row; returns the scene's name.
fn sample_rows(
    keys: &SceneKeys,
    preset: &Preset,
    scene: usize,
    world: &World,
    t: &mut Tables,
) -> String {
    let (tok, sample_tokens) = (keys.tok, keys.sample_tokens);
    let n_key = sample_tokens.len();
    let scene_token = tok.get(&["scene"]);
    for k in 0..n_key {
        t.sample.push(Sample {
            token: sample_tokens[k].clone(),
            timestamp: keys.t0 + keys.sample_off[k],
            scene_token: scene_token.clone(),
            prev: if k > 0 {
                sample_tokens[k - 1].clone()
            } else {
                String::new()
            },
            next: if k + 1 < n_key {
                sample_tokens[k + 1].clone()
            } else {
                String::new()
            },
        });
    }
    let name = format!(
        "scene-{}-{scene}",
        make_token(&["synth-scene", &preset.seed.to_string(), &scene.to_string()])
    );
    t.scene.push(Scene {
        token: scene_token.clone(),
        name: name.clone(),
        description: format!(
            "weather.clear;{};daytime;season.summer;lighting.illuminated;structure.regular;construction.unchanged",
            world.area.tag()
        ),
        log_token: String::new(),
        nbr_samples: n_key,
        first_sample_token: sample_tokens[0].clone(),
        last_sample_token: sample_tokens[n_key - 1].clone(),
        weather_annotation_token: None,
    });
    name
}

/// The sample_data and ego_pose rows of every reading (`jobs` and their outputs, in timeline
/// order), and the points they gave.
#[allow(clippy::too_many_arguments)]
fn reading_rows(
    keys: &SceneKeys,
    preset: &Preset,
    scene: usize,
    cal: &[Calibration],
    lines: &[(Vec<i64>, Vec<usize>)],
    (jobs, outs): (&[Job], &[JobOut]),
    keyboxes: &[Vec<KeyBox>],
    t: &mut Tables,
) -> PointCounts {
    let (tok, t0) = (keys.tok, keys.t0);
    let (sample_off, sample_tokens) = (keys.sample_off, keys.sample_tokens);
    let n_key = sample_tokens.len();
    let mut radar_counts = vec![vec![0usize; 0]; n_key];
    let mut lidar_counts = vec![vec![0usize; 0]; n_key];
    for k in 0..n_key {
        radar_counts[k] = vec![0; keyboxes[k].len()];
        lidar_counts[k] = vec![0; keyboxes[k].len()];
    }
    let (mut radar_points, mut lidar_points, mut bytes) = (0u64, 0u64, 0u64);
    let mut job_at = 0usize;
    for (si, (times, keys)) in lines.iter().enumerate() {
        let c = &cal[si];
        let is_radar = c.modality == "radar";
        let sd_tok: Vec<String> = (0..times.len())
            .map(|i| tok.get(&["sd", &c.channel, &i.to_string()]))
            .collect();
        for i in 0..times.len() {
            let o = &outs[job_at];
            let job = &jobs[job_at];
            job_at += 1;
            debug_assert_eq!((job.sensor, job.index), (si, i));
            if let Some((k, counts)) = &o.counts {
                let target = if is_radar {
                    &mut radar_counts[*k]
                } else {
                    &mut lidar_counts[*k]
                };
                for (a, b) in target.iter_mut().zip(counts) {
                    *a += b;
                }
            }
            if is_radar {
                radar_points += o.points;
            } else {
                lidar_points += o.points;
            }
            bytes += o.bytes;
            let ts = t0 + times[i];
            let is_key = keys.contains(&i);
            let owner = if let Some(k) = keys.iter().position(|&x| x == i) {
                k
            } else {
                sample_off
                    .iter()
                    .position(|&s| s >= times[i])
                    .unwrap_or(n_key - 1)
            };
            let pose_token = tok.get(&["pose", &c.channel, &i.to_string()]);
            t.ego_pose.push(EgoPose {
                token: pose_token.clone(),
                translation: o.ego_translation,
                rotation: o.ego_rotation,
                timestamp: ts,
            });
            t.sample_data.push(SampleData {
                token: sd_tok[i].clone(),
                sample_token: sample_tokens[owner].clone(),
                ego_pose_token: pose_token,
                calibrated_sensor_token: make_token(&["calib", &c.channel]),
                filename: reading_path(preset, scene, c, is_key, ts),
                fileformat: match preset.format {
                    OutputFormat::Truckscenes => "pcd",
                    OutputFormat::Omnihd => "bin",
                }
                .into(),
                width: 0,
                height: 0,
                timestamp: ts,
                is_key_frame: is_key,
                prev: if i > 0 {
                    sd_tok[i - 1].clone()
                } else {
                    String::new()
                },
                next: if i + 1 < times.len() {
                    sd_tok[i + 1].clone()
                } else {
                    String::new()
                },
            });
        }
    }
    PointCounts {
        radar: radar_counts,
        lidar: lidar_counts,
        radar_points,
        lidar_points,
        bytes,
    }
}

/// Ego motion (chassis and cabin) at 100 Hz over the scene.
fn ego_motion_rows(keys: &SceneKeys, world: &World, t: &mut Tables) {
    let (tok, t0) = (keys.tok, keys.t0);
    let end = (world.duration * 1e6).round() as i64;
    let mut off = 0;
    while off <= end {
        let (chassis, cabin) = annotate::ego_motion_records(world, off as f64 * 1e-6);
        t.ego_motion_chassis.push(EgoMotion {
            token: tok.get(&["chassis", &off.to_string()]),
            timestamp: t0 + off,
            ..chassis
        });
        t.ego_motion_cabin.push(EgoMotion {
            token: tok.get(&["cabin", &off.to_string()]),
            timestamp: t0 + off,
            ..cabin
        });
        off += 10_000;
    }
}

/// Annotations of the boxes with at least one point; instances link them in time order.
fn annotation_rows(
    keys: &SceneKeys,
    world: &World,
    keyboxes: &[Vec<KeyBox>],
    counts: &PointCounts,
    t: &mut Tables,
) {
    let (tok, sample_tokens) = (keys.tok, keys.sample_tokens);
    let n_key = sample_tokens.len();
    let (radar_counts, lidar_counts) = (&counts.radar, &counts.lidar);
    let mut per_actor: std::collections::BTreeMap<usize, Vec<(usize, usize)>> = Default::default();
    for k in 0..n_key {
        for (j, b) in keyboxes[k].iter().enumerate() {
            if radar_counts[k][j] + lidar_counts[k][j] > 0 {
                per_actor.entry(b.actor).or_default().push((k, j));
            }
        }
    }
    for (actor, list) in &per_actor {
        let inst = tok.get(&["instance", &actor.to_string()]);
        let ann_tok: Vec<String> = list
            .iter()
            .map(|(k, _)| tok.get(&["ann", &actor.to_string(), &k.to_string()]))
            .collect();
        let category = world.actors[*actor].class.category;
        t.instance.push(Instance {
            token: inst.clone(),
            category_token: make_token(&["category", category]),
            nbr_annotations: list.len(),
            first_annotation_token: ann_tok[0].clone(),
            last_annotation_token: ann_tok[list.len() - 1].clone(),
        });
        for (n, &(k, j)) in list.iter().enumerate() {
            let b = &keyboxes[k][j];
            t.sample_annotation.push(SampleAnnotation {
                token: ann_tok[n].clone(),
                sample_token: sample_tokens[k].clone(),
                instance_token: inst.clone(),
                attribute_tokens: b
                    .attributes
                    .iter()
                    .map(|a| make_token(&["attribute", a]))
                    .collect(),
                visibility_token: annotate::visibility_token(b.visible),
                translation: b.translation,
                size: b.size,
                rotation: b.rotation,
                num_lidar_pts: lidar_counts[k][j] as i64,
                num_radar_pts: radar_counts[k][j] as i64,
                prev: if n > 0 {
                    ann_tok[n - 1].clone()
                } else {
                    String::new()
                },
                next: if n + 1 < list.len() {
                    ann_tok[n + 1].clone()
                } else {
                    String::new()
                },
            });
        }
    }
}

/// The point file of a reading, relative to the root: [`file_name`] (TruckScenes) or
/// [`super::omnihd_readings::reading_path`] (OmniHD-Scenes).
pub fn reading_path(
    preset: &Preset,
    scene: usize,
    c: &Calibration,
    is_key: bool,
    ts: i64,
) -> String {
    match preset.format {
        OutputFormat::Truckscenes => file_name(&c.channel, is_key, ts),
        OutputFormat::Omnihd => super::omnihd_readings::reading_path(
            &super::omnihd_readings::clip_token(scene),
            &c.channel,
            c.modality,
            ts,
        ),
    }
}

/// `samples/<CH>/<CH>_<ts>.pcd` for keyframe data, `sweeps/...` otherwise.
pub fn file_name(channel: &str, is_key: bool, ts: i64) -> String {
    let folder = if is_key { "samples" } else { "sweeps" };
    format!("{folder}/{channel}/{channel}_{ts}.pcd")
}

#[allow(clippy::too_many_arguments)]
fn run_job(
    preset: &Preset,
    scene: usize,
    world: &World,
    root: &Path,
    cal: &[Calibration],
    n_radar: usize,
    lidar_dirs: &[Vec<[f64; 3]>],
    indices: &[BoxIndex],
    t0: i64,
    origin: [f64; 3],
    job: &Job,
) -> Result<JobOut, SynthError> {
    let t = job.offset as f64 * 1e-6;
    let ts = t0 + job.offset;
    let ego = world.ego.state(t);
    let c = &cal[job.sensor];
    let ego_from_sensor = c.ego_from_sensor();
    let sensor_pose = ego.pose * ego_from_sensor;
    let ego_xy = [ego.pose.translation.x, ego.pose.translation.y];
    let (dynamic, states) = world.dynamic_solids(t, ego_xy, DYNAMIC_RADIUS);
    let occ = Occluders::new(&world.structures, &world.static_grid, dynamic);
    let mut rng = stream(&[
        preset.seed,
        scene as u64,
        0x5e45,
        job.sensor as u64,
        job.index as u64,
    ]);
    let is_key = job.key.is_some();
    let path = root.join(reading_path(preset, scene, c, is_key, ts));
    let omnihd = preset.format == OutputFormat::Omnihd;

    // The points as a reader gets them (for the box counts), whether they are in the ego frame
    // (else the sensor frame), the encoded file and the number of points written.
    let (xyz, in_ego, encoded, written): (Vec<[f32; 3]>, bool, Vec<u8>, usize) = if job.sensor
        < n_radar
    {
        let mount = &preset.radar.sensors[job.sensor];
        let lever = Vector3::new(c.translation[0], c.translation[1], c.translation[2]);
        let sweep = RadarSweep {
            cfg: &preset.radar,
            mount,
            world,
            occ: &occ,
            states: &states,
            sensor_pose,
            v_sensor: ego.point_velocity(&lever),
            s_hint: world.ego.motion.s(t),
            scene_seed: [preset.seed, scene as u64],
        };
        let det = sweep.run(&mut rng);
        if omnihd {
            let v = sensor_pose.rotation.inverse() * Vector3::from(sweep.v_sensor);
            let enc = super::omnihd_readings::encode_radar(
                &det,
                preset,
                mount,
                [v.x, v.y, v.z],
                &mut rng,
            );
            (enc.valid_xyz, false, enc.bytes, det.len())
        } else {
            let cloud = RadarCloud {
                points: det.into_iter().map(|d| d.point).collect(),
            };
            let bytes = encode_pcd(&cloud.to_table(), DataEncoding::from(preset.radar.encoding))?;
            let n = cloud.points.len();
            (
                cloud.points.iter().map(|p| p.xyz).collect(),
                false,
                bytes,
                n,
            )
        }
    } else {
        let li = job.sensor - n_radar;
        let sweep = LidarSweep {
            cfg: &preset.lidar,
            mount: &preset.lidar.sensors[li],
            world,
            occ: &occ,
            sensor_pose,
            dirs: &lidar_dirs[li],
            timestamp: ts as u64,
        };
        let cloud = sweep.run(&mut rng);
        if omnihd {
            let (xyz, bytes) = super::omnihd_readings::encode_lidar(&cloud, &ego_from_sensor);
            let n = xyz.len();
            (xyz, true, bytes, n)
        } else {
            let bytes = encode_pcd(&cloud.to_table(), DataEncoding::from(preset.lidar.encoding))?;
            let n = cloud.xyz.len();
            (cloud.xyz, false, bytes, n)
        }
    };
    std::fs::write(&path, &encoded).map_err(|source| SynthError::Io {
        path: path.clone(),
        source,
    })?;

    let ego_translation = [
        origin[0] + ego.pose.translation.x,
        origin[1] + ego.pose.translation.y,
        origin[2] + ego.pose.translation.z,
    ];
    let ego_rotation = quat_to_wxyz(&ego.pose.rotation);
    let counts = job.key.map(|k| {
        // Exactly what a reader computes from the written records and file.
        let g = if in_ego {
            pose_from(ego_translation, ego_rotation)
        } else {
            pose_from(ego_translation, ego_rotation) * ego_from_sensor
        };
        let pts = xyz.iter().map(|p| {
            let q = g.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            [q.x, q.y, q.z]
        });
        (k, indices[k].count(pts).0)
    });
    Ok(JobOut {
        ego_translation,
        ego_rotation,
        counts,
        points: written as u64,
        bytes: encoded.len() as u64,
    })
}
