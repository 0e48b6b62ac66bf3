//! Statistics of any dataset the project reads (TruckScenes or OmniHD-Scenes format), real or
//! synthetic: the "Realism targets" of SYNTH.md, with the real TruckScenes v1.2-mini figures of
//! FORMATS.md section 1 alongside ([`REFERENCE`]; on an OmniHD-Scenes root the real column is
//! left empty: no figures of the real OmniHD data are published). Point files are read through
//! the dataset (PCD or OmniHD `.bin`), classes are the dataset's own.
//!
//! Definitions (all computed from the point files, not from the annotation tables):
//! - *returns per sensor per sweep*: over every radar `sample_data` (keyframes and sweeps);
//!   *per sweep over all sensors* is that times the number of radar channels.
//! - *range*: distance of a return from its radar, over the same sweeps; histogram in 5 m bins.
//! - *returns inside boxes*: over each keyframe's radar keyframe readings (one per radar), the
//!   share of returns that lie in at least one annotated box; likewise for LiDAR over the
//!   keyframe LiDAR readings. A point is taken to the global frame with its own reading's ego
//!   pose and calibration and tested against the global boxes.
//! - *returns per box*: points of the six radar keyframe readings inside the box, summed over
//!   radars (the definition of `num_radar_pts`), i.e. one sweep per radar at the keyframe.
//! - *box range band*: BEV distance of the box centre from the ego pose of the reference
//!   channel's keyframe (`LIDAR_LEFT`; `lidar_top_compensation` on an OmniHD-Scenes root), as
//!   the evaluation measures it; bands 0-50, 50-100,
//!   100-150 m. Medians per class take the boxes within 50 m, boxes without returns included
//!   (numpy's median: the mean of the two middle values for an even count).

use crate::box_index::BoxIndex;
use crate::dataset::Dataset;
use crate::error::DatasetError;
use crate::geometry::{Box3, pose_from, quat_wxyz, yaw_of};
use crate::pcd::{LidarCloud, NonFinite, RadarCloud};
use crate::truckscenes::{SampleData, TruckScenesDb};
use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;

/// Width of a range-histogram bin, metres.
pub const RANGE_BIN_M: f64 = 5.0;
/// Classes whose median returns per box are reported.
pub const MEDIAN_CLASSES: [&str; 6] = ["car", "truck", "trailer", "bus", "pedestrian", "bicycle"];
/// The same on an OmniHD-Scenes root (its four classes).
pub const MEDIAN_CLASSES_OMNIHD: [&str; 4] = ["car", "large_vehicle", "rider", "pedestrian"];

/// What to compute over.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StatsOptions {
    /// Only the scenes of this split.
    pub split: Option<String>,
    /// At most this many scenes (in table order, after the split filter).
    pub max_scenes: Option<usize>,
}

/// Shares of boxes with at least one radar return, by range band.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct BandShares {
    pub all: f64,
    pub r0_50: f64,
    pub r50_100: f64,
    pub r100_150: f64,
    /// Number of boxes in each band (all, 0-50, 50-100, 100-150).
    pub boxes: [usize; 4],
}

/// Returns per box of one class within 50 m.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ClassReturns {
    pub boxes: usize,
    pub median: f64,
    pub mean: f64,
    pub share_with_return: f64,
}

/// The statistics of a dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DatasetStats {
    pub root: String,
    pub version: String,
    /// `truckscenes` or `omnihd`.
    pub format: String,
    pub scenes: usize,
    pub keyframes: usize,
    pub radar_channels: usize,
    pub radar_sweeps: usize,
    pub radar_returns: u64,
    pub returns_per_sensor_per_sweep: f64,
    pub returns_per_sweep_all_sensors: f64,
    pub returns_per_channel_per_sweep: BTreeMap<String, f64>,
    /// Returns per 5 m range bin, from 0 m.
    pub range_histogram: Vec<u64>,
    pub range_share_under_50m: f64,
    pub range_share_under_100m: f64,
    pub range_share_under_150m: f64,
    pub range_median_m: f64,
    pub range_max_m: f64,
    pub radar_share_inside_boxes: f64,
    pub lidar_share_inside_boxes: f64,
    pub lidar_points_per_keyframe: f64,
    pub lidar_share_under_50m: f64,
    pub boxes_per_keyframe: f64,
    pub boxes_with_radar_return: BandShares,
    /// Detection class -> returns per box within 50 m.
    pub returns_per_box_within_50m: BTreeMap<String, ClassReturns>,
}

/// The real-data figures (TruckScenes v1.2-mini, FORMATS.md section 1; the share of radar
/// returns inside boxes from the paper: "fewer than 2 %"; LiDAR "~10 %").
pub const REFERENCE: &[(&str, f64)] = &[
    ("returns_per_sensor_per_sweep", 500.0),
    ("returns_per_sweep_all_sensors", 2900.0),
    ("range_median_m", 75.0),
    ("range_share_under_50m", 0.33),
    ("range_share_under_100m", 0.71),
    ("range_share_under_150m", 0.92),
    ("range_max_m", 190.0),
    ("radar_share_inside_boxes", 0.02),
    ("lidar_share_inside_boxes", 0.10),
    ("lidar_points_per_keyframe", 240_000.0),
    ("lidar_share_under_50m", 0.90),
    ("boxes_per_keyframe", 64.0),
    ("boxes_with_radar_return.all", 0.47),
    ("boxes_with_radar_return.0-50m", 0.66),
    ("boxes_with_radar_return.50-100m", 0.42),
    ("boxes_with_radar_return.100-150m", 0.27),
    ("median_returns_per_box_50m.car", 2.0),
    ("median_returns_per_box_50m.truck", 9.0),
    ("median_returns_per_box_50m.trailer", 12.0),
    ("median_returns_per_box_50m.bus", 3.0),
    ("median_returns_per_box_50m.pedestrian", 0.0),
    ("median_returns_per_box_50m.bicycle", 1.0),
];

/// One line of the comparison table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    pub key: String,
    pub value: Option<f64>,
    pub real: Option<f64>,
}

impl DatasetStats {
    /// The statistics as (key, value, real) rows, in [`REFERENCE`] order.
    pub fn rows(&self) -> Vec<Row> {
        let med = |c: &str| {
            self.returns_per_box_within_50m
                .get(c)
                .filter(|r| r.boxes > 0)
                .map(|r| r.median)
        };
        let b = &self.boxes_with_radar_return;
        let band = |share: f64, n: usize| (n > 0).then_some(share);
        REFERENCE
            .iter()
            .map(|&(key, real)| {
                let value = match key {
                    "returns_per_sensor_per_sweep" => Some(self.returns_per_sensor_per_sweep),
                    "returns_per_sweep_all_sensors" => Some(self.returns_per_sweep_all_sensors),
                    "range_median_m" => Some(self.range_median_m),
                    "range_share_under_50m" => Some(self.range_share_under_50m),
                    "range_share_under_100m" => Some(self.range_share_under_100m),
                    "range_share_under_150m" => Some(self.range_share_under_150m),
                    "range_max_m" => Some(self.range_max_m),
                    "radar_share_inside_boxes" => Some(self.radar_share_inside_boxes),
                    "lidar_share_inside_boxes" => Some(self.lidar_share_inside_boxes),
                    "lidar_points_per_keyframe" => Some(self.lidar_points_per_keyframe),
                    "lidar_share_under_50m" => Some(self.lidar_share_under_50m),
                    "boxes_per_keyframe" => Some(self.boxes_per_keyframe),
                    "boxes_with_radar_return.all" => band(b.all, b.boxes[0]),
                    "boxes_with_radar_return.0-50m" => band(b.r0_50, b.boxes[1]),
                    "boxes_with_radar_return.50-100m" => band(b.r50_100, b.boxes[2]),
                    "boxes_with_radar_return.100-150m" => band(b.r100_150, b.boxes[3]),
                    k => k.strip_prefix("median_returns_per_box_50m.").and_then(med),
                };
                Row {
                    key: key.to_string(),
                    value,
                    real: (self.format != "omnihd").then_some(real),
                }
            })
            .collect()
    }

    /// A two-column text table (this dataset vs the real data, with the ratio).
    pub fn render(&self) -> String {
        let mut s = format!(
            "dataset {} ({}): {} scenes, {} keyframes, {} radar sweeps over {} channels\n\n",
            self.root,
            self.version,
            self.scenes,
            self.keyframes,
            self.radar_sweeps,
            self.radar_channels
        );
        s.push_str(&format!(
            "{:<42} {:>12} {:>12} {:>7}\n",
            "statistic", "this", "real (mini)", "ratio"
        ));
        let fmt = |v: f64| {
            if v.abs() >= 1000.0 {
                format!("{v:.0}")
            } else if v.abs() >= 10.0 {
                format!("{v:.1}")
            } else {
                format!("{v:.3}")
            }
        };
        for r in self.rows() {
            let v = r.value.map_or("-".to_string(), fmt);
            let real = r.real.map_or("-".to_string(), fmt);
            let ratio = match (r.value, r.real) {
                (Some(a), Some(b)) if b != 0.0 => format!("{:.2}", a / b),
                _ => "-".into(),
            };
            s.push_str(&format!(
                "{:<42} {:>12} {:>12} {:>7}\n",
                r.key, v, real, ratio
            ));
        }
        s.push_str("\nreturns per box within 50 m (boxes / median / mean / share with >= 1):\n");
        for (c, r) in &self.returns_per_box_within_50m {
            s.push_str(&format!(
                "  {:<16} {:>6} {:>7.1} {:>7.2} {:>6.2}\n",
                c, r.boxes, r.median, r.mean, r.share_with_return
            ));
        }
        s.push_str("\nradar returns per sweep by channel:\n");
        for (c, v) in &self.returns_per_channel_per_sweep {
            s.push_str(&format!("  {c:<20} {v:>8.1}\n"));
        }
        s.push_str("\nradar range histogram (5 m bins, share of returns):\n");
        let total: u64 = self.range_histogram.iter().sum::<u64>().max(1);
        for (i, n) in self.range_histogram.iter().enumerate() {
            let share = *n as f64 / total as f64;
            s.push_str(&format!(
                "  {:>3}-{:<3} m {:>6.3} {}\n",
                i * 5,
                i * 5 + 5,
                share,
                "#".repeat((share * 400.0).round() as usize)
            ));
        }
        s
    }
}

/// The median, the one definition every reported median uses: the middle value of the sorted
/// values, the mean of the two middle ones for an even count (numpy's `median`), NaN for none.
/// NaNs sort last (`f64::total_cmp`).
pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[derive(Default)]
struct KeyAcc {
    radar_total: u64,
    radar_inside: u64,
    lidar_total: u64,
    lidar_inside: u64,
    lidar_under_50: u64,
    boxes: usize,
    /// (distance, detection class, radar returns, is the ego trailer)
    per_box: Vec<(f64, Option<&'static str>, usize, bool)>,
}

impl KeyAcc {
    fn merge(&mut self, a: KeyAcc) {
        self.radar_total += a.radar_total;
        self.radar_inside += a.radar_inside;
        self.lidar_total += a.lidar_total;
        self.lidar_inside += a.lidar_inside;
        self.lidar_under_50 += a.lidar_under_50;
        self.boxes += a.boxes;
        self.per_box.extend(a.per_box);
    }
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

/// The scenes in scope (rows of the scene table): the split's, at most `max_scenes`.
fn scenes_in_scope(ds: &Dataset, opts: &StatsOptions) -> Result<Vec<usize>, DatasetError> {
    let t = &ds.db().tables;
    let mut scene_rows: Vec<usize> = match &opts.split {
        Some(split) => {
            let names: HashSet<&str> = ds
                .splits()
                .get(split)
                .ok_or_else(|| DatasetError::Unknown {
                    kind: "split",
                    name: split.clone(),
                })?
                .iter()
                .map(String::as_str)
                .collect();
            (0..t.scene.len())
                .filter(|&i| names.contains(t.scene[i].name.as_str()))
                .collect()
        }
        None => (0..t.scene.len()).collect(),
    };
    if let Some(m) = opts.max_scenes {
        scene_rows.truncate(m);
    }
    Ok(scene_rows)
}

/// The dataset restricted to the scenes in scope, and how to read its readings.
struct Scope<'a> {
    ds: &'a Dataset,
    db: &'a TruckScenesDb,
    /// Tokens of the scenes in scope.
    scenes: HashSet<&'a str>,
}

impl<'a> Scope<'a> {
    fn sample_in_scope(&self, sample_token: &str) -> bool {
        self.db
            .sample(sample_token)
            .is_some_and(|s| self.scenes.contains(s.scene_token.as_str()))
    }

    /// Channel and modality of a sample_data.
    fn sensor_of(&self, sd: &SampleData) -> (&'a str, &'a str) {
        let cs = self
            .db
            .calibrated_sensor(&sd.calibrated_sensor_token)
            .expect("checked reference");
        let s = self.db.sensor(&cs.sensor_token).expect("checked reference");
        (s.channel.as_str(), s.modality.as_str())
    }

    /// The point file of sample_data row `i`, which must exist.
    fn existing_path(&self, i: usize) -> Result<PathBuf, DatasetError> {
        let sd = &self.db.tables.sample_data[i];
        let p = self.ds.root().join(&sd.filename);
        if !p.exists() {
            return Err(DatasetError::MissingFile {
                token: sd.token.clone(),
                path: p,
            });
        }
        Ok(p)
    }

    fn read_radar(&self, i: usize) -> Result<RadarCloud, DatasetError> {
        Ok(self
            .ds
            .read_radar(i, &self.existing_path(i)?, NonFinite::Drop)?
            .0)
    }

    fn read_lidar(&self, i: usize) -> Result<LidarCloud, DatasetError> {
        Ok(self
            .ds
            .read_lidar(i, &self.existing_path(i)?, NonFinite::Drop)?
            .0)
    }
}

/// Ranges go into 0.1 m bins (exact shares at 50/100/150 m, median to 0.1 m) so that memory
/// does not grow with the dataset.
const FINE: f64 = 0.1;
const NFINE: usize = 4000;

/// The ranges of every return of some radar sweeps, and the sweeps and returns per channel.
struct SweepRanges {
    /// Returns per [`FINE`] range bin.
    fine: Vec<u64>,
    /// Channel -> (sweeps, returns).
    per_channel: BTreeMap<String, (u64, u64)>,
    range_max: f64,
}

impl SweepRanges {
    /// Reads the sweeps of `radar_rows` in parallel, folded per thread: one histogram per
    /// worker, not per sweep.
    fn of(scope: &Scope, radar_rows: &[usize]) -> Result<Self, DatasetError> {
        let t = &scope.db.tables;
        type Acc = (Vec<u64>, BTreeMap<String, (u64, u64)>, f64);
        let empty = || -> Acc { (vec![0u64; NFINE], BTreeMap::new(), 0.0) };
        let (fine, per_channel, range_max) = radar_rows
            .par_iter()
            .try_fold(empty, |mut acc: Acc, &i| -> Result<Acc, DatasetError> {
                let c = scope.read_radar(i)?;
                for p in &c.points {
                    let r = (p.xyz[0].powi(2) + p.xyz[1].powi(2) + p.xyz[2].powi(2)).sqrt();
                    acc.0[((r as f64 / FINE) as usize).min(NFINE - 1)] += 1;
                    acc.2 = acc.2.max(r as f64);
                }
                let e = acc
                    .1
                    .entry(scope.sensor_of(&t.sample_data[i]).0.to_string())
                    .or_default();
                e.0 += 1;
                e.1 += c.points.len() as u64;
                Ok(acc)
            })
            .try_reduce(empty, |mut a, b| {
                for (x, y) in a.0.iter_mut().zip(b.0) {
                    *x += y;
                }
                for (k, v) in b.1 {
                    let e = a.1.entry(k).or_default();
                    e.0 += v.0;
                    e.1 += v.1;
                }
                a.2 = a.2.max(b.2);
                Ok(a)
            })?;
        Ok(Self {
            fine,
            per_channel,
            range_max,
        })
    }

    fn total(&self) -> u64 {
        self.fine.iter().sum()
    }

    /// Share of the returns closer than `x` metres.
    fn share_under(&self, x: f64) -> f64 {
        let total_r = self.total();
        let k = (x / FINE).round() as usize;
        if total_r == 0 {
            0.0
        } else {
            self.fine[..k.min(NFINE)].iter().sum::<u64>() as f64 / total_r as f64
        }
    }

    /// The median range, to a bin's centre.
    fn median(&self) -> f64 {
        let total_r = self.total();
        let mut acc = 0u64;
        let mut m = f64::NAN;
        for (i, &n) in self.fine.iter().enumerate() {
            acc += n;
            if total_r > 0 && 2 * acc >= total_r {
                m = (i as f64 + 0.5) * FINE;
                break;
            }
        }
        m
    }

    /// Returns per [`RANGE_BIN_M`] bin, trailing empty bins dropped.
    fn histogram(&self) -> Vec<u64> {
        let per_bin = (RANGE_BIN_M / FINE).round() as usize;
        let mut hist: Vec<u64> = self.fine.chunks(per_bin).map(|c| c.iter().sum()).collect();
        while hist.len() > 1 && *hist.last().expect("non-empty") == 0 {
            hist.pop();
        }
        hist
    }
}

/// One keyframe: its boxes, the points of its keyframe readings (`rows`) inside them, and per
/// box its distance, class and radar returns.
fn keyframe(scope: &Scope, rows: &[usize], ann_rows: &[usize]) -> Result<KeyAcc, DatasetError> {
    let db = scope.db;
    let t = &db.tables;
    let boxes: Vec<Box3> = ann_rows
        .iter()
        .map(|&a| {
            let r = &t.sample_annotation[a];
            Box3::new(r.translation, r.size, yaw_of(&quat_wxyz(r.rotation)))
        })
        .collect();
    let index = BoxIndex::new(boxes.clone());
    let mut acc = KeyAcc {
        boxes: boxes.len(),
        ..KeyAcc::default()
    };
    let mut radar_per_box = vec![0usize; boxes.len()];
    let mut ref_xy: Option<[f64; 2]> = None;
    for &r in rows {
        let sd = &t.sample_data[r];
        let (channel, modality) = scope.sensor_of(sd);
        let pose = db.ego_pose(&sd.ego_pose_token).expect("checked reference");
        let cs = db
            .calibrated_sensor(&sd.calibrated_sensor_token)
            .expect("checked reference");
        let g = pose_from(pose.translation, pose.rotation) * pose_from(cs.translation, cs.rotation);
        if channel == scope.ds.reference_lidar_channel() {
            ref_xy = Some([pose.translation[0], pose.translation[1]]);
        }
        let to_global = |p: &[f32; 3]| {
            let q = g.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            [q.x, q.y, q.z]
        };
        match modality {
            "radar" => {
                let c = scope.read_radar(r)?;
                let (per_box, inside) = index.count(c.points.iter().map(|p| to_global(&p.xyz)));
                for (a, b) in radar_per_box.iter_mut().zip(per_box) {
                    *a += b;
                }
                acc.radar_total += c.points.len() as u64;
                acc.radar_inside += inside as u64;
            }
            "lidar" => {
                let c = scope.read_lidar(r)?;
                let (_, inside) = index.count(c.xyz.iter().map(to_global));
                acc.lidar_total += c.len() as u64;
                acc.lidar_inside += inside as u64;
                acc.lidar_under_50 += c
                    .xyz
                    .iter()
                    .filter(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < 2500.0)
                    .count() as u64;
            }
            _ => {}
        }
    }
    let origin = ref_xy.unwrap_or_else(|| {
        // Without the reference channel: the closest ego pose of any keyframe reading.
        rows.first()
            .and_then(|&r| db.ego_pose(&t.sample_data[r].ego_pose_token))
            .map_or([f64::NAN; 2], |p| [p.translation[0], p.translation[1]])
    });
    for (k, &a) in ann_rows.iter().enumerate() {
        let r = &t.sample_annotation[a];
        let inst = db.instance(&r.instance_token).expect("checked reference");
        let cat = &db
            .category(&inst.category_token)
            .expect("checked reference")
            .name;
        let dist = (r.translation[0] - origin[0]).hypot(r.translation[1] - origin[1]);
        acc.per_box.push((
            dist,
            scope.ds.category_class(cat),
            radar_per_box[k],
            cat == "vehicle.ego_trailer",
        ));
    }
    Ok(acc)
}

/// The share of boxes with at least one radar return, over all boxes and per range band.
fn band_shares(per_box: &[(f64, Option<&'static str>, usize, bool)]) -> BandShares {
    let mut bands = [(0usize, 0usize); 4];
    for &(d, _, n, _) in per_box {
        let b = if d < 50.0 {
            Some(1)
        } else if d < 100.0 {
            Some(2)
        } else if d < 150.0 {
            Some(3)
        } else {
            None
        };
        bands[0].0 += 1;
        bands[0].1 += usize::from(n > 0);
        if let Some(b) = b {
            bands[b].0 += 1;
            bands[b].1 += usize::from(n > 0);
        }
    }
    let share = |b: (usize, usize)| ratio(b.1 as u64, b.0 as u64);
    BandShares {
        all: share(bands[0]),
        r0_50: share(bands[1]),
        r50_100: share(bands[2]),
        r100_150: share(bands[3]),
        boxes: [bands[0].0, bands[1].0, bands[2].0, bands[3].0],
    }
}

/// Radar returns per box within 50 m, per reference class, plus the ego trailer and the other
/// trailers on their own (the ego trailer is a `trailer` for the evaluation, but always near
/// and seen by the rear radars).
fn returns_per_box_within_50m(
    per_box: &[(f64, Option<&'static str>, usize, bool)],
    classes: &[&str],
) -> BTreeMap<String, ClassReturns> {
    let mut per_class: BTreeMap<String, ClassReturns> = BTreeMap::new();
    for &c in classes {
        let v: Vec<usize> = per_box
            .iter()
            .filter(|(d, cl, _, ego)| {
                *d < 50.0
                    && match c {
                        "trailer (ego)" => *ego,
                        "trailer (others)" => *cl == Some("trailer") && !*ego,
                        _ => *cl == Some(c),
                    }
            })
            .map(|x| x.2)
            .collect();
        let n = v.len();
        let mean = if n == 0 {
            f64::NAN
        } else {
            v.iter().sum::<usize>() as f64 / n as f64
        };
        let with = v.iter().filter(|&&x| x > 0).count();
        per_class.insert(
            c.to_string(),
            ClassReturns {
                boxes: n,
                median: median(&v.iter().map(|&x| x as f64).collect::<Vec<_>>()),
                mean,
                share_with_return: ratio(with as u64, n as u64),
            },
        );
    }
    per_class
}

/// Computes the statistics of `ds`.
pub fn compute(ds: &Dataset, opts: &StatsOptions) -> Result<DatasetStats, DatasetError> {
    let db = ds.db();
    let t = &db.tables;
    let scene_rows = scenes_in_scope(ds, opts)?;
    let scope = Scope {
        ds,
        db,
        scenes: scene_rows
            .iter()
            .map(|&i| t.scene[i].token.as_str())
            .collect(),
    };
    let radar_rows: Vec<usize> = (0..t.sample_data.len())
        .filter(|&i| {
            scope.sensor_of(&t.sample_data[i]).1 == "radar"
                && scope.sample_in_scope(&t.sample_data[i].sample_token)
        })
        .collect();
    let radar_channels: HashSet<&str> = t
        .sensor
        .iter()
        .filter(|s| s.modality == "radar")
        .map(|s| s.channel.as_str())
        .collect();

    // All radar sweeps: counts per channel and ranges.
    let ranges = SweepRanges::of(&scope, &radar_rows)?;
    let radar_returns: u64 = ranges.per_channel.values().map(|v| v.1).sum();
    let radar_sweeps = radar_rows.len();

    // Keyframes: boxes and the keyframe readings of every sensor.
    let mut key_rows: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, sd) in t.sample_data.iter().enumerate() {
        if sd.is_key_frame && scope.sample_in_scope(&sd.sample_token) {
            key_rows
                .entry(sd.sample_token.as_str())
                .or_default()
                .push(i);
        }
    }
    let mut anns: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, a) in t.sample_annotation.iter().enumerate() {
        anns.entry(a.sample_token.as_str()).or_default().push(i);
    }
    let samples: Vec<usize> = (0..t.sample.len())
        .filter(|&i| scope.scenes.contains(t.sample[i].scene_token.as_str()))
        .collect();
    let accs: Vec<KeyAcc> = samples
        .par_iter()
        .map(|&si| {
            let s = &t.sample[si];
            let rows = key_rows.get(s.token.as_str()).cloned().unwrap_or_default();
            let ann_rows = anns.get(s.token.as_str()).cloned().unwrap_or_default();
            keyframe(&scope, &rows, &ann_rows)
        })
        .collect::<Result<_, DatasetError>>()?;
    let mut k = KeyAcc::default();
    for a in accs {
        k.merge(a);
    }

    let n_key = samples.len();
    let per_sensor = ratio(radar_returns, radar_sweeps as u64);
    let omnihd = ds.format() == crate::dataset::DatasetFormat::OmniHd;
    let classes: Vec<&str> = if omnihd {
        MEDIAN_CLASSES_OMNIHD.to_vec()
    } else {
        MEDIAN_CLASSES
            .iter()
            .copied()
            .chain(["trailer (ego)", "trailer (others)"])
            .collect()
    };
    Ok(DatasetStats {
        root: ds.root().display().to_string(),
        version: ds.version().to_string(),
        format: if omnihd { "omnihd" } else { "truckscenes" }.into(),
        scenes: scene_rows.len(),
        keyframes: n_key,
        radar_channels: radar_channels.len(),
        radar_sweeps,
        radar_returns,
        returns_per_sensor_per_sweep: per_sensor,
        returns_per_sweep_all_sensors: per_sensor * radar_channels.len() as f64,
        range_histogram: ranges.histogram(),
        range_share_under_50m: ranges.share_under(50.0),
        range_share_under_100m: ranges.share_under(100.0),
        range_share_under_150m: ranges.share_under(150.0),
        range_median_m: ranges.median(),
        range_max_m: ranges.range_max,
        returns_per_channel_per_sweep: ranges
            .per_channel
            .into_iter()
            .map(|(c, (n, r))| (c, ratio(r, n)))
            .collect(),
        radar_share_inside_boxes: ratio(k.radar_inside, k.radar_total),
        lidar_share_inside_boxes: ratio(k.lidar_inside, k.lidar_total),
        lidar_points_per_keyframe: ratio(k.lidar_total, n_key as u64),
        lidar_share_under_50m: ratio(k.lidar_under_50, k.lidar_total),
        boxes_per_keyframe: ratio(k.boxes as u64, n_key as u64),
        boxes_with_radar_return: band_shares(&k.per_box),
        returns_per_box_within_50m: returns_per_box_within_50m(&k.per_box, &classes),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_is_numpy_like() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[7.5]), 7.5);
        assert_eq!(median(&[-1.0, 9.0]), 4.0);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn testkit_stats_match_its_closed_form() {
        use crate::truckscenes::testkit::{TinySpec, write_tiny};
        let d = tempfile::tempdir().unwrap();
        let spec = TinySpec::default();
        let tables = write_tiny(d.path(), &spec).unwrap();
        let ds = Dataset::open(d.path()).unwrap();
        let s = compute(&ds, &StatsOptions::default()).unwrap();
        assert_eq!(s.keyframes, tables.sample.len());
        assert_eq!(s.radar_channels, 6);
        let radar_sd = tables
            .sample_data
            .iter()
            .filter(|sd| sd.filename.contains("RADAR"))
            .count();
        assert_eq!(s.radar_sweeps, radar_sd);
        // Every testkit radar return lies within 100 m (its closed-form field of view).
        assert!(s.range_share_under_100m == 1.0 && s.range_max_m < 100.0);
        assert_eq!(s.boxes_per_keyframe, 12.0);
        assert!(s.rows().iter().all(|r| r.real.is_some()));
    }
}
