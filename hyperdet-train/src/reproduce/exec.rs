//! Running one stage: its config written beside its output, the work done by the same library
//! functions as the stage's own command (which resume from their checkpoints and caches), and
//! a `done.json` record written atomically last. A stage is complete exactly when its record
//! exists with its key.

use super::plan::{Job, Stage};
use crate::det::ExperimentConfig;
use crate::device::DeviceChoice;
use crate::generator::{
    Distill, DistillOptions, EnhanceOptions, GenConfig, GenTrainOptions, Generator, distill,
    enhance, train_gen,
};
use anyhow::{Context, Result};
use hyperdet_data::Dataset;
use hyperdet_data::atomic::write_atomic;
use hyperdet_det::eval::{DetectionConfig, Protocol, Submission};
use serde_json::{Value as Json, json};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The record of a complete stage.
pub fn record_path(dir: &Path) -> PathBuf {
    dir.join("done.json")
}

/// Why a stage must run, or `None` when its record is there with its key.
pub fn status(s: &Stage) -> Option<String> {
    let path = record_path(&s.dir);
    if !s.dir.exists() {
        return Some("new".into());
    }
    match std::fs::read(&path) {
        Err(_) => Some("started before, not finished: resumes".into()),
        Ok(bytes) => match serde_json::from_slice::<Json>(&bytes) {
            Err(e) => Some(format!(
                "its record {} is corrupt ({e}): reruns",
                path.display()
            )),
            Ok(r) if r.get("key") == Some(&s.key) => None,
            Ok(_) => Some("its record has another key: reruns".into()),
        },
    }
}

/// A complete stage's result (`done.json`'s `result`).
pub fn read_result(dir: &Path) -> Result<Json> {
    let path = record_path(dir);
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "reading {} (the stage has not finished: run hyperdet reproduce first)",
            path.display()
        )
    })?;
    let r: Json =
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    Ok(r.get("result").cloned().unwrap_or(Json::Null))
}

fn write_toml(path: &Path, t: &toml::Table) -> Result<()> {
    write_atomic(path, toml::to_string(t)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

fn open(root: &Path) -> Result<Dataset> {
    Dataset::open(root).with_context(|| format!("opening dataset {}", root.display()))
}

/// Runs a stage (resuming what it left) on `device` and writes its record; its result.
pub fn run(s: &Stage, device: DeviceChoice) -> Result<Json> {
    // One run of a stage at a time on a work directory (docs/reproduce.md, "Concurrency").
    let _held = super::lock::StageLock::acquire(&s.dir, &s.label, &mut |m| eprintln!("{m}"))?;
    if status(s).is_none() {
        eprintln!(
            "stage {} was finished by the other run: not run again",
            s.label
        );
        return read_result(&s.dir);
    }
    std::fs::create_dir_all(&s.dir).with_context(|| format!("creating {}", s.dir.display()))?;
    // What a killed run of this stage was writing when it died.
    hyperdet_data::atomic::remove_stale_temps(&s.dir)
        .with_context(|| format!("clearing temporary files in {}", s.dir.display()))?;
    write_atomic(
        &s.dir.join("stage.json"),
        serde_json::to_string_pretty(&json!({ "label": s.label, "key": s.key }))?.as_bytes(),
    )?;
    let t0 = Instant::now();
    let result =
        work(s, device).with_context(|| format!("stage {} ({})", s.label, s.dir.display()))?;
    let wall_s = t0.elapsed().as_secs_f64();
    let rec = json!({ "label": s.label, "key": s.key, "wall_s": wall_s, "result": result });
    write_atomic(
        &record_path(&s.dir),
        serde_json::to_string_pretty(&rec)?.as_bytes(),
    )?;
    Ok(result)
}

/// A stage's config with the device to compute on (not part of any key).
fn on(config: &toml::Table, device: DeviceChoice) -> toml::Table {
    let mut t = config.clone();
    if device != DeviceChoice::Cpu {
        t.insert("device".into(), toml::Value::String(device.name().into()));
    }
    t
}

fn work(s: &Stage, device: DeviceChoice) -> Result<Json> {
    match &s.job {
        Job::Synth { preset } => {
            let tmp = s.dir.join("data.partial");
            let summary = crate::synth_cmd::run(preset, &tmp, true, false)?;
            let data = s.dir.join("data");
            if data.exists() {
                std::fs::remove_dir_all(&data)
                    .with_context(|| format!("removing {}", data.display()))?;
            }
            std::fs::rename(&tmp, &data)
                .with_context(|| format!("renaming {} to {}", tmp.display(), data.display()))?;
            Ok(json!({ "root": data, "preset": preset.name, "scenes": summary.scenes }))
        }
        Job::RealData => {
            let ds = open(&s.root)?;
            Ok(json!({ "root": s.root, "keyframes": ds.keyframes().len() }))
        }
        Job::Refine { cfg, splits } => {
            let ds = open(&s.root)?;
            let out = s.dir.join("cache");
            for split in splits {
                crate::refine_cmd::refine_into(&ds, cfg, Some(split), &out, false)?;
            }
            Ok(json!({ "cache": out, "splits": splits }))
        }
        Job::Quality { cfg, split } => {
            let ds = open(&s.root)?;
            let keys = ds.split_keyframes(split)?;
            let rep = crate::refine_cmd::quality_report(&ds, &keys, cfg, true)?;
            Ok(json!({
                "keyframes": rep.keyframes,
                "split": split,
                "accumulated": rep.accumulated.quality(),
                "validated": rep.validated.quality(),
                "compensated": rep.compensated.quality(),
            }))
        }
        Job::TrainGen { config } => {
            let path = s.dir.join("config.toml");
            write_toml(&path, &on(config, device))?;
            let cfg = GenConfig::load(&path)?;
            let out = train_gen(
                &cfg,
                &GenTrainOptions {
                    resume: true,
                    stop_after_steps: None,
                    quiet: false,
                    device: None,
                },
            )?;
            Ok(json!({
                "run": out.run_dir,
                "steps": out.steps,
                "train_frames": out.train_frames,
                "gflops_per_keyframe": gflops(&cfg, cfg.nfe())?,
                "gflops_per_eval": gflops(&cfg, 1)? / 3.0,
                "nfe": cfg.nfe(),
            }))
        }
        Job::Distill { config } => {
            let path = s.dir.join("config.toml");
            write_toml(&path, &on(config, device))?;
            let d = Distill::load(&path, None, None)?;
            let out = distill(
                &d,
                &DistillOptions {
                    resume: true,
                    stop_after_steps: None,
                    quiet: false,
                    device: None,
                },
            )?;
            let nfe = 1 + d.cfg.sample.taus.len();
            Ok(json!({
                "run": out.run_dir,
                "steps": out.steps,
                "gflops_per_keyframe": gflops(&d.teacher, nfe)?,
                "nfe": nfe,
            }))
        }
        Job::Enhance {
            config,
            teacher,
            splits,
            eval_split,
            sweep,
        } => {
            if let Some(t) = teacher {
                write_toml(&s.dir.join("teacher.toml"), t)?;
            }
            let path = s.dir.join("config.toml");
            write_toml(&path, config)?;
            let g = Generator::load(&path, None, None, None, &crate::device::open(device)?)?;
            let out = s.dir.join("cache");
            let mut reports = serde_json::Map::new();
            for split in splits {
                let scored = split == eval_split;
                let r = enhance(
                    &g,
                    &EnhanceOptions {
                        split: split.clone(),
                        out: out.clone(),
                        max_frames: None,
                        evaluate: scored,
                        sweep: if scored { sweep.clone() } else { Vec::new() },
                        quiet: false,
                    },
                )?;
                reports.insert(split.clone(), serde_json::to_value(&r)?);
            }
            Ok(
                json!({ "cache": out, "model": g.model(), "nfe": g.nfe(), "eval_split": eval_split, "reports": reports }),
            )
        }
        Job::TrainDet { config } => {
            let path = s.dir.join("config.toml");
            write_toml(&path, &on(config, device))?;
            let cfg = ExperimentConfig::load(&path)?;
            let out = crate::det::train(
                &cfg,
                &crate::det::TrainOptions {
                    resume: true,
                    stop_after_steps: None,
                    no_eval: false,
                    quiet: false,
                },
            )?;
            let summary = out.summary.context("the detector run was not evaluated")?;
            let ds = open(&cfg.data.root)?;
            let split = &cfg.data.val_split;
            let sub = Submission::read(&out.run_dir.join(format!("results_{split}.json")))?;
            let bands = RANGE_BANDS;
            let aps = range_ap(&ds, split, &sub, cfg.eval.protocol, &bands)?;
            let arch = config
                .get("model")
                .and_then(|m| m.get("arch"))
                .and_then(|v| v.as_str())
                .unwrap_or("voxelnext");
            Ok(json!({
                "run": out.run_dir,
                "arch": arch,
                "steps": out.steps,
                "protocol": cfg.eval.protocol.name(),
                "mean_ap": summary.mean_ap,
                "score": summary.score,
                "score_name": summary.score_name,
                "summary": serde_json::to_value(&summary)?,
                "range_ap": bands.iter().zip(&aps).map(|((lo, hi), ap)| json!({ "from_m": lo, "to_m": hi, "mean_ap": ap })).collect::<Vec<_>>(),
            }))
        }
        Job::Infer {
            detector,
            checkpoint,
            generator,
            split,
            max_frames,
            period_ms,
        } => {
            let out = s.dir.join("results.json");
            let mut a = crate::infer::InferArgs {
                detector: detector.clone(),
                checkpoint: Some(checkpoint.clone()),
                untrained: false,
                generator: Some(generator.clone()),
                data: Some(s.root.clone()),
                out_dir: None,
                split: split.clone(),
                max_frames: Some(*max_frames),
                period_ms: None,
                out: out.clone(),
                eval: false,
                json: false,
                device: Some(device),
            };
            // Throughput-bound first (every keyframe released at once: each waits behind the
            // previous one), then paced at the sensor's period (release to boxes).
            let (sub, report) = crate::infer::infer(&a)?;
            sub.write(&out)?;
            eprint!("{}", crate::infer::render(&report));
            a.period_ms = Some(*period_ms);
            let (_, paced) = crate::infer::infer(&a)?;
            eprint!("{}", crate::infer::render(&paced));
            Ok(json!({
                "report": serde_json::to_value(&report)?,
                "paced": serde_json::to_value(&paced)?,
                "threads": rayon::current_num_threads(),
                "cpu": crate::run::machine::cpu_model(),
            }))
        }
    }
}

/// The distance bands of the per-range AP chart, m (centre distance from the ego vehicle).
pub const RANGE_BANDS: [(f64, f64); 3] = [(0.0, 25.0), (25.0, 50.0), (50.0, 75.0)];

/// mAP of a submission within each band of ego distance: ground truth and predictions are
/// prepared as the devkit does (TruckScenes: the official class ranges, 75 m or more, so every
/// band is covered; OmniHD: its region), then both are kept only inside the band and scored.
/// A band without ground truth scores NaN.
pub fn range_ap(
    ds: &Dataset,
    split: &str,
    sub: &Submission,
    protocol: Protocol,
    bands: &[(f64, f64)],
) -> Result<Vec<f64>> {
    let (cfg, gt, pred) = if protocol.is_truckscenes() {
        let cfg = DetectionConfig::truckscenes_cvpr_2024();
        let (gt, pred) = hyperdet_det::eval::prepare_truckscenes(ds, split, sub, &cfg)?;
        (cfg, gt, pred)
    } else {
        let cfg = protocol.config();
        let gt = hyperdet_det::eval::load_gt_ego(ds, split)?;
        let (gt, pred) = hyperdet_det::eval::prepare_omnihd_owned(gt, sub.results.clone(), &cfg)?;
        (cfg, gt, pred)
    };
    let dist = |b: &hyperdet_det::eval::EvalBox| {
        if protocol.is_truckscenes() {
            b.ego_dist()
        } else {
            b.translation[0].hypot(b.translation[1])
        }
    };
    bands
        .iter()
        .map(|&(lo, hi)| {
            let keep = |_: usize, b: &hyperdet_det::eval::EvalBox| {
                let d = dist(b);
                d >= lo && d < hi
            };
            let (mut g, mut p) = (gt.clone(), pred.clone());
            g.retain(keep);
            p.retain(keep);
            if g.num_boxes() == 0 {
                return Ok(f64::NAN);
            }
            Ok(hyperdet_det::eval::evaluate(&g, &p, &cfg).mean_ap)
        })
        .collect()
}

/// Analytic GFLOPs of one keyframe (three views) at `nfe` network evaluations per view.
fn gflops(cfg: &GenConfig, nfe: usize) -> Result<f64> {
    let cost = hyperdet_gen::flops::unet_cost(&cfg.net.unet(), cfg.views.resolution, true)?;
    Ok(cost.gflops() * 3.0 * nfe as f64)
}
