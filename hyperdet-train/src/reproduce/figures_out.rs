//! The runner's figures, drawn with [`crate::figures`] from stored results: the BEV render of a
//! validation keyframe (single sweep / refined / hyper cloud; ground truth green, predictions
//! red, points coloured by Doppler), the training curves (loss and learning rate per step, from
//! each run's `scalars.jsonl`), and the per-range AP bars of the Table 1 rows.

use super::exec::{RANGE_BANDS, read_result};
use super::plan::{PlanRecord, RenderRefs};
use crate::figures::{self, BevBox, BevPanel, BevPoint, BevStyle, Series};
use crate::run::scalars::{jsonl_path, read_jsonl};
use anyhow::{Context, Result};
use hyperdet_data::Dataset;
use hyperdet_data::atomic::write_atomic;
use hyperdet_data::cloud::HyperCloud;
use hyperdet_data::refine::{RefineConfig, refine};
use hyperdet_det::eval::Submission;
use hyperdet_det::eval::measures::quaternion_yaw;
use nalgebra::{Point3, Quaternion, UnitQuaternion};
use serde_json::Value as Json;
use std::path::{Path, PathBuf};

/// Predictions below this score are not drawn: a score a trained detector's output is read at
/// (an untrained one scores hundreds of boxes above 0.3).
pub const MIN_SCORE: f64 = 0.5;

/// Below this validation mAP the figure's title says the detector is barely trained.
pub const BARELY_TRAINED_MAP: f64 = 0.05;

/// The hyper panel's title: the cloud, the boxes drawn, and the detector's mAP (with a warning
/// when it is too low for the boxes to mean anything).
pub fn hyper_title(cloud: &str, points: usize, boxes: usize, map: Option<f64>) -> String {
    let mut t = format!("{cloud} ({points} pts), {boxes} boxes >= {MIN_SCORE}");
    if let Some(m) = map {
        t += &format!(", mAP {m:.3}");
        if m < BARELY_TRAINED_MAP {
            t += ": detector barely trained";
        }
    }
    t
}

fn points(c: &HyperCloud) -> Vec<BevPoint> {
    c.points
        .iter()
        .map(|p| BevPoint {
            x: p.xyz[0],
            y: p.xyz[1],
            doppler: p.v_d,
        })
        .collect()
}

fn write_png(path: &Path, img: &figures::Image) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    write_atomic(path, &img.encode_png()?).with_context(|| format!("writing {}", path.display()))
}

/// Evaluation boxes as BEV boxes in the keyframe ego frame: TruckScenes submissions hold
/// global-frame boxes (`global`), OmniHD ones ego-frame boxes.
pub fn ego_boxes(
    global_from_ego: &hyperdet_data::geometry::Pose,
    boxes: &[&hyperdet_det::eval::EvalBox],
    global: bool,
) -> Vec<BevBox> {
    let ego_from_global = global_from_ego.inverse();
    boxes
        .iter()
        .map(|b| {
            let t = b.translation;
            let (x, y, yaw) = if global {
                let p = ego_from_global * Point3::new(t[0], t[1], t[2]);
                // The whole rotation into the ego frame (the ego pose may roll and pitch).
                let [w, i, j, k] = b.rotation;
                let q = ego_from_global.rotation
                    * UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k));
                let yaw = quaternion_yaw([q.w, q.i, q.j, q.k]);
                (p.x, p.y, yaw)
            } else {
                (t[0], t[1], quaternion_yaw(b.rotation))
            };
            BevBox {
                x,
                y,
                length: b.size[1],
                width: b.size[0],
                yaw,
            }
        })
        .collect()
}

/// The BEV figure of `r.keyframe` into `out`.
pub fn bev(work: &Path, r: &RenderRefs, out: &Path) -> Result<()> {
    let ds =
        Dataset::open(&r.root).with_context(|| format!("opening dataset {}", r.root.display()))?;
    let keys = ds.split_keyframes(&r.split)?;
    let tok = *keys.get(r.keyframe).with_context(|| {
        format!(
            "keyframe index {} is outside the {} keyframes of split {}",
            r.keyframe,
            keys.len(),
            r.split
        )
    })?;
    let single_cfg = RefineConfig::single_sweep();
    let frame = ds
        .frame(tok, &r.refine.frame_options(false))
        .with_context(|| format!("keyframe {tok}"))?;
    let single = refine(&frame, &single_cfg).cloud;
    let refined = refine(&frame, &r.refine).cloud;
    let cache = crate::generator::data::open_enhanced_for(
        &ds,
        &r.refine,
        &work.join("stages").join(&r.enhanced).join("cache"),
    )?;
    let (hyper, _) = cache.read(tok)?;
    let gt: Vec<BevBox> = frame
        .annotations
        .iter()
        .filter(|a| a.class.is_some())
        .map(|a| BevBox {
            x: a.box_ego.center.x,
            y: a.box_ego.center.y,
            length: a.box_ego.wlh.y,
            width: a.box_ego.wlh.x,
            yaw: a.box_ego.yaw,
        })
        .collect();
    let det_dir = work.join("stages").join(&r.detector);
    let det = read_result(&det_dir)?;
    let global = det
        .get("protocol")
        .and_then(Json::as_str)
        .is_none_or(|p| p.starts_with("truckscenes"));
    let sub = Submission::read(
        &det_dir
            .join("model")
            .join(format!("results_{}.json", r.split)),
    )?;
    let mine: Vec<&hyperdet_det::eval::EvalBox> = sub
        .results
        .get(tok)
        .iter()
        .filter(|b| b.detection_score >= MIN_SCORE)
        .collect();
    let pred = ego_boxes(&frame.global_from_ego, &mine, global);
    let panels = vec![
        BevPanel {
            title: format!("single sweep ({} pts)", single.len()),
            points: points(&single),
            gt: gt.clone(),
            pred: Vec::new(),
        },
        BevPanel {
            title: format!("refined ({} pts)", refined.len()),
            points: points(&refined),
            gt: gt.clone(),
            pred: Vec::new(),
        },
        BevPanel {
            title: hyper_title(
                &r.title,
                hyper.len(),
                pred.len(),
                det.get("mean_ap").and_then(Json::as_f64),
            ),
            points: points(&hyper),
            gt,
            pred,
        },
    ];
    let style = BevStyle {
        half_extent_m: r.half_extent_m,
        ..BevStyle::default()
    };
    write_png(out, &figures::render_bev(&panels, &style))
}

fn curve(run: &Path, tag: &str) -> Result<Vec<(f64, f64)>> {
    let path = jsonl_path(run);
    if !path.exists() {
        return Ok(Vec::new());
    }
    Ok(read_jsonl(&path)?
        .into_iter()
        .filter(|s| s.tag == tag)
        .map(|s| (s.step as f64, s.value.unwrap_or(f64::NAN)))
        .collect())
}

/// Every figure of a plan into `dir`; the files written.
pub fn write_all(work: &Path, rec: &PlanRecord, dir: &Path) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let stage = |s: &str| work.join("stages").join(s).join("model");
    // Training curves: generators and detectors, loss (log scale) and learning rate.
    let mut runs: Vec<(String, PathBuf)> = rec
        .base
        .generators
        .iter()
        .map(|(g, s)| (format!("generator {}", g.name()), stage(s)))
        .collect();
    runs.dedup_by(|a, b| a.1 == b.1);
    let dets: Vec<(String, PathBuf)> = rec
        .base
        .table1
        .iter()
        .map(|r| {
            let label = format!("{} / {}", r.detector, r.input.name());
            (label, stage(&r.stages[0]))
        })
        .collect();
    for (name, title, set) in [
        ("curves_generators.png", "generator training loss", &runs),
        ("curves_detectors.png", "detector training loss", &dets),
    ] {
        if set.is_empty() {
            continue;
        }
        let mut loss = Vec::new();
        let mut lr = Vec::new();
        for (label, run) in set {
            loss.push(Series {
                label: label.clone(),
                points: curve(run, "loss/total")?,
            });
            lr.push(Series {
                label: label.clone(),
                points: curve(run, "train/lr")?,
            });
        }
        let p = dir.join(name);
        write_png(
            &p,
            &figures::line_chart(title, "step", "loss", &loss, true, 900, 520),
        )?;
        written.push(p);
        let p = dir.join(name.replace("curves_", "lr_"));
        write_png(
            &p,
            &figures::line_chart(
                &title.replace("loss", "learning rate"),
                "step",
                "lr",
                &lr,
                false,
                900,
                520,
            ),
        )?;
        written.push(p);
    }
    // Per-range AP of the Table 1 rows.
    if !rec.base.table1.is_empty() {
        let cats: Vec<String> = RANGE_BANDS
            .iter()
            .map(|(a, b)| format!("{a:.0}-{b:.0} m"))
            .collect();
        let mut series = Vec::new();
        for row in &rec.base.table1 {
            let (d, i) = (&row.detector, row.input);
            let r = read_result(&work.join("stages").join(&row.stages[0]))?;
            let aps: Vec<f64> = (0..RANGE_BANDS.len())
                .map(|k| {
                    r.pointer(&format!("/range_ap/{k}/mean_ap"))
                        .and_then(Json::as_f64)
                        .unwrap_or(f64::NAN)
                })
                .collect();
            series.push((format!("{d} / {}", i.name()), aps));
        }
        let p = dir.join("range_ap.png");
        write_png(
            &p,
            &figures::bar_chart(
                "mAP by distance from the ego vehicle (validation)",
                "mAP",
                &cats,
                &series,
                900,
                520,
            ),
        )?;
        written.push(p);
    }
    if let Some(r) = &rec.render {
        let p = dir.join("bev.png");
        bev(work, r, &p)?;
        written.push(p);
    }
    Ok(written)
}
