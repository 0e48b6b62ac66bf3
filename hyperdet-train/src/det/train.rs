//! The detector training loop (`hyperdet train-det`) and inference (`hyperdet detect`).
//!
//! Training is seeded end to end ([`crate::run::seed`]): the model init (burn's RNG, seeded
//! under a process-wide lock), the epoch's sample order (`ChaCha8(seed, epoch)`) and each
//! batch's augmentation (`ChaCha8(seed, epoch, batch)`), so a run interrupted after any
//! checkpoint and resumed continues exactly where it stopped. Checkpoints
//! ([`crate::run::checkpoint`]: groups `model` and `optim`) are written atomically every
//! `checkpoint_every` steps and at the end of each epoch; scalars (losses, lr, beta1, gradient
//! norm) go to `<run>/tb` and `<run>/scalars.jsonl` ([`crate::run::scalars`]).

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use hyperdet_data::Dataset;
use hyperdet_data::geometry::{Pose, quat_to_wxyz, yaw_quat};
use hyperdet_det::augment::copy_paste::copy_paste;
use hyperdet_det::augment::global::{flip_y, rotate, scale};
use hyperdet_det::augment::gt_database::GtDatabase;
use hyperdet_det::eval::{
    EvalBox, Meta, Protocol, Submission, Summary, evaluate_omnihd_owned, evaluate_truckscenes,
    load_gt_ego,
};
use hyperdet_det::model::{Detection, DetectorNet, decode};
use hyperdet_det::sample::{DetSample, GtBox, PointFeatures};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::config::ExperimentConfig;
use super::data::load_samples;
use crate::device::DeviceChoice;
use crate::run::checkpoint::{self, Checkpoint, Position};
use crate::run::optim::{AdamState, step};
use crate::run::progress::bar;
use crate::run::seed::seeded_init;
use crate::run::train_loop::{LoopPlan, StepReport, train_loop};

/// The checkpoint group of the detector's tensors.
pub const MODEL_GROUP: &str = "model";
/// The checkpoint group of its optimiser state.
pub const OPTIM_GROUP: &str = "optim";

/// A network initialised from `cfg.train.seed` ([`seeded_init`]) on `device`.
///
/// The initial weights do not depend on the device: on another device than the CPU the network
/// is initialised on the CPU (same seed, same draws) and its tensors are copied onto a network
/// built on `device` (every backend has its own RNG).
pub fn init_model(cfg: &ExperimentConfig, device: &Device) -> Result<DetectorNet> {
    let host = Device::flex();
    let init = |d: &Device| {
        seeded_init(d, cfg.train.seed, || {
            cfg.model.init(d).map_err(anyhow::Error::from)
        })
    };
    if *device == host {
        return init(device);
    }
    let on_host = init(&host)?;
    let on_device = init(device)?;
    Checkpoint::new(&serde_json::Value::Null, Position::default())
        .with_module(MODEL_GROUP, &on_host)
        .load_module(MODEL_GROUP, on_device)
}

/// Options of one `train` call.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Continue from `<run>/checkpoint.hdck` when it exists.
    pub resume: bool,
    /// Stop (with a checkpoint) after this many steps in all: an interruption, for tests.
    pub stop_after_steps: Option<usize>,
    /// Skip the evaluation at the end.
    pub no_eval: bool,
    /// No progress bar.
    pub quiet: bool,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    pub run_dir: PathBuf,
    pub steps: usize,
    /// `(step, total, heatmap, loc)` losses of every step run by this call.
    pub losses: Vec<(usize, f64, f64, f64)>,
    /// Milliseconds per step (this call).
    pub step_ms: Vec<f64>,
    pub summary: Option<Summary>,
    /// The model's float tensors at the end (for resume tests).
    pub final_tensors: Vec<Vec<f32>>,
}

pub fn checkpoint_path(run: &Path) -> PathBuf {
    run.join("checkpoint.hdck")
}

fn augment(
    s: &mut DetSample,
    cfg: &ExperimentConfig,
    db: Option<&GtDatabase>,
    rng: &mut ChaCha8Rng,
) {
    let a = &cfg.augment;
    if let (Some(cp), Some(db)) = (&a.copy_paste, db) {
        copy_paste(s, db, cp, rng);
    }
    if a.flip && rng.random_bool(0.5) {
        flip_y(s);
    }
    if a.rotate_deg > 0.0 {
        let r = a.rotate_deg.to_radians();
        rotate(s, rng.random_range(-r..=r));
    }
    if let Some([lo, hi]) = a.scale
        && hi > lo
    {
        scale(s, rng.random_range(lo..=hi));
    }
}

/// Trains (or resumes) the experiment; evaluates at the end unless told not to.
pub fn train(cfg: &ExperimentConfig, opts: &TrainOptions) -> Result<TrainOutcome> {
    let choice = cfg.device_choice(None);
    let plain = crate::device::open(choice)?;
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    let run = cfg.run_dir();
    std::fs::create_dir_all(&run).with_context(|| format!("creating {}", run.display()))?;
    // The checkpoint key leaves the device out: a run may resume on another device.
    let config_json = cfg.key_json()?;
    hyperdet_data::atomic::write_atomic(
        &run.join("config.json"),
        serde_json::to_string_pretty(cfg)?.as_bytes(),
    )?;
    if !opts.quiet {
        eprintln!("device {}", crate::device::describe(choice, &plain));
    }
    let device = plain.autodiff();
    let model = init_model(cfg, &device)?;
    let classes = model.classes();
    if let Some(c) = classes
        .iter()
        .find(|c| !ds.detection_classes().contains(&c.as_str()))
    {
        bail!(
            "model.class_groups: {c:?} is not a detection class of {} (its classes: {})",
            cfg.data.root.display(),
            ds.detection_classes().join(", ")
        );
    }
    let mut tokens = ds.split_keyframes(&cfg.data.train_split)?;
    if let Some(n) = cfg.data.max_train_frames {
        tokens.truncate(n);
    }
    if tokens.is_empty() {
        bail!("split {:?} has no keyframes", cfg.data.train_split);
    }
    let t0 = Instant::now();
    let samples: Vec<DetSample> = load_samples(&ds, &tokens, &cfg.data, &classes)?
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    if !opts.quiet {
        eprintln!(
            "{} training keyframes loaded in {:.1} s ({} points, {} boxes)",
            samples.len(),
            t0.elapsed().as_secs_f64(),
            samples.iter().map(|s| s.cloud.len()).sum::<usize>(),
            samples.iter().map(|s| s.boxes.len()).sum::<usize>()
        );
    }
    let db = cfg
        .augment
        .copy_paste
        .as_ref()
        .map(|_| GtDatabase::build(&samples, classes.len(), cfg.augment.db_min_points));
    let bs = cfg.train.batch_size;
    let per_epoch = samples.len().div_ceil(bs);
    let total = per_epoch * cfg.train.epochs;
    let ck_path = checkpoint_path(&run);
    let plan = LoopPlan {
        name: &cfg.name,
        samples: samples.len(),
        batch_size: bs,
        total_steps: total,
        seed: cfg.train.seed,
        checkpoint_every: cfg.train.checkpoint_every,
        run: &run,
        checkpoint: &ck_path,
        epochs: true,
        resume: opts.resume,
        stop_after_steps: opts.stop_after_steps,
        quiet: opts.quiet,
    };
    let mut losses = Vec::new();
    let ((model, _), out) = train_loop(
        &plan,
        &config_json,
        (model, AdamState::default()),
        |(model, _), ck| Ok((ck.load_module(MODEL_GROUP, model)?, ck.adam(OPTIM_GROUP)?)),
        |(model, mut state), mut b| {
            let pos = b.pos;
            let mut batch: Vec<DetSample> = b.indices.iter().map(|&i| samples[i].clone()).collect();
            for s in &mut batch {
                augment(s, cfg, db.as_ref(), &mut b.rng);
            }
            let (model, log) = train_step(model, &batch, &mut state, cfg, total, &device)
                .with_context(|| {
                    format!(
                        "epoch {} batch {} (step {}); last checkpoint: {}",
                        pos.epoch,
                        pos.batch,
                        pos.step,
                        ck_path.display()
                    )
                })?;
            let report = log.map(|l| {
                losses.push((pos.step, l.total, l.hm, l.loc));
                StepReport {
                    scalars: vec![
                        ("loss/total", l.total),
                        ("loss/heatmap", l.hm),
                        ("loss/loc", l.loc),
                        ("train/lr", l.lr),
                        ("train/beta1", l.beta1),
                        ("train/grad_norm", l.grad_norm),
                    ],
                    message: Some(format!("{} loss {:.3}", cfg.name, l.total)),
                }
            });
            Ok(((model, state), report))
        },
        |(model, state), pos| {
            Checkpoint::new(&config_json, pos)
                .with_module(MODEL_GROUP, model)
                .with_adam(OPTIM_GROUP, state)
        },
    )?;
    let (pos, step_ms, stopped) = (out.pos, out.step_ms, out.stopped);
    let final_tensors = checkpoint::module_tensors(&model)
        .into_iter()
        .map(|f| f.data)
        .collect();
    let summary = if opts.no_eval || stopped {
        None
    } else {
        let split = cfg.eval.split.clone().unwrap_or(cfg.data.val_split.clone());
        let sub = detect_split(&ds, &model.valid(), cfg, &split, opts.quiet)?;
        sub.write(&run.join(format!("results_{split}.json")))?;
        let summary = evaluate_protocol(&ds, &split, &sub, cfg.eval.protocol)?;
        hyperdet_data::atomic::write_atomic(
            &run.join(format!("metrics_{split}.json")),
            summary.to_json_pretty().as_bytes(),
        )?;
        Some(summary)
    };
    Ok(TrainOutcome {
        run_dir: run,
        steps: pos.step,
        losses,
        step_ms,
        summary,
        final_tensors,
    })
}

/// What one optimiser step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLog {
    /// `hm_weight * hm + loc_weight * loc`.
    pub total: f64,
    pub hm: f64,
    pub loc: f64,
    pub lr: f64,
    pub beta1: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

/// One training step on a batch of (augmented) samples: voxelize, forward, loss, backward,
/// optimiser step at position `state.step` of `total_steps`. A batch without voxels only
/// advances the schedule (`None`); a non-finite loss is an error before any update.
pub fn train_step(
    model: DetectorNet,
    batch: &[DetSample],
    state: &mut AdamState,
    cfg: &ExperimentConfig,
    total_steps: usize,
    device: &Device,
) -> Result<(DetectorNet, Option<StepLog>)> {
    let feats: Vec<Vec<PointFeatures>> = batch.iter().map(DetSample::point_features).collect();
    let refs: Vec<&[PointFeatures]> = feats.iter().map(Vec::as_slice).collect();
    let voxels = model.voxelize(&refs)?;
    if voxels.is_empty() {
        state.step += 1;
        return Ok((model, None));
    }
    let boxes: Vec<Vec<GtBox>> = batch.iter().map(|s| s.boxes.clone()).collect();
    let out = model.forward(&voxels, device)?;
    let l = model.loss(&out, &boxes, device)?;
    let total = l.hm * cfg.model.loss.hm_weight + l.loc * cfg.model.loss.loc_weight;
    let total = crate::run::test_loss(total, state.step);
    if !total.is_finite() {
        bail!("loss is {total} (heatmap {}, loc {})", l.hm, l.loc);
    }
    let grads = GradientsParams::from_grads(l.total.backward(), &model);
    let (model, lr, beta1, grad_norm) =
        step(model, grads, state, &cfg.train.optimizer(), total_steps);
    Ok((
        model,
        Some(StepLog {
            total,
            hm: l.hm,
            loc: l.loc,
            lr,
            beta1,
            grad_norm,
        }),
    ))
}

/// The submission attribute of a detection (CenterPoint's rule: moving above 0.2 m/s).
pub fn attribute_of(class: &str, speed: f64) -> &'static str {
    let moving = speed > 0.2;
    match class {
        "car" | "truck" | "bus" | "trailer" | "other_vehicle" => {
            if moving {
                "vehicle.moving"
            } else {
                "vehicle.parked"
            }
        }
        "bicycle" | "motorcycle" => {
            if moving {
                "cycle.with_rider"
            } else {
                "cycle.without_rider"
            }
        }
        "pedestrian" => {
            if moving {
                "pedestrian.moving"
            } else {
                "pedestrian.standing"
            }
        }
        "traffic_sign" => "traffic_sign.pole_mounted",
        _ => "",
    }
}

/// A detection as a submission box in the global frame.
pub fn to_eval_box(token: &str, d: &Detection, global_from_ego: &Pose) -> EvalBox {
    let g = d.bbox.transformed(global_from_ego);
    let q = quat_to_wxyz(&yaw_quat(g.yaw));
    let mut b = EvalBox::new(
        token,
        [g.center.x, g.center.y, g.center.z],
        [g.wlh.x, g.wlh.y, g.wlh.z],
        q,
        &d.class,
    );
    let v = [g.velocity.x, g.velocity.y];
    b.velocity = if v.iter().all(|x| x.is_finite()) {
        v
    } else {
        [0.0, 0.0]
    };
    b.detection_score = f64::from(d.score);
    b.attribute_name = attribute_of(&d.class, v[0].hypot(v[1])).into();
    b
}

/// Runs a (validation-mode) model over frames in batches, on the model's device; detections
/// per frame.
pub fn detect_samples(
    model: &DetectorNet,
    samples: &[DetSample],
    batch_size: usize,
) -> Result<Vec<Vec<Detection>>> {
    let device = model_device(model);
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(batch_size.max(1)) {
        let feats: Vec<Vec<PointFeatures>> = chunk.iter().map(DetSample::point_features).collect();
        let refs: Vec<&[PointFeatures]> = feats.iter().map(Vec::as_slice).collect();
        let voxels = model.voxelize(&refs)?;
        if voxels.is_empty() {
            out.extend(chunk.iter().map(|_| Vec::new()));
            continue;
        }
        let o = model.forward(&voxels, &device)?;
        let mut d = decode(&model.config, &o)?;
        d.resize(chunk.len(), Vec::new());
        out.extend(d);
    }
    Ok(out)
}

/// The device a model's parameters live on (the CPU for a model without parameters).
pub fn model_device(model: &DetectorNet) -> Device {
    model
        .devices()
        .into_iter()
        .next()
        .map(Device::without_autodiff)
        .unwrap_or_else(Device::flex)
}

/// Detects every keyframe of `split` into a submission.
pub fn detect_split(
    ds: &Dataset,
    model: &DetectorNet,
    cfg: &ExperimentConfig,
    split: &str,
    quiet: bool,
) -> Result<Submission> {
    let tokens = ds.split_keyframes(split)?;
    let classes = model.classes();
    let loaded = load_samples(ds, &tokens, &cfg.data, &classes)?;
    let pb = bar(loaded.len() as u64, quiet, "detect");
    let mut sub = Submission::new(Meta::radar_only());
    // The TruckScenes protocols score global-frame boxes; OmniHD's keyframe ego-frame boxes
    // without attributes.
    let ego_frame = !cfg.eval.protocol.is_truckscenes();
    let identity = Pose::identity();
    for chunk in loaded.chunks(cfg.train.batch_size.max(1)) {
        let samples: Vec<DetSample> = chunk.iter().map(|(s, _)| s.clone()).collect();
        let dets = detect_samples(model, &samples, samples.len())?;
        for ((s, pose), d) in chunk.iter().zip(dets) {
            let pose = if ego_frame { &identity } else { pose };
            let boxes: Vec<EvalBox> = d
                .iter()
                .map(|x| {
                    let mut b = to_eval_box(&s.sample_token, x, pose);
                    if ego_frame {
                        b.attribute_name = "".into();
                    }
                    b
                })
                .collect();
            sub.results.add_boxes(&s.sample_token, boxes);
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    Ok(sub)
}

/// Scores a submission of `split` under `protocol`: the TruckScenes protocols on global-frame
/// boxes, `omnihd` on keyframe ego-frame boxes against `load_gt_ego` (the OmniHD annotations on
/// an OmniHD root).
pub fn evaluate_protocol(
    ds: &Dataset,
    split: &str,
    sub: &Submission,
    protocol: Protocol,
) -> Result<Summary> {
    let cfg = protocol.config();
    Ok(if protocol.is_truckscenes() {
        evaluate_truckscenes(ds, split, sub, &cfg)?
    } else {
        evaluate_omnihd_owned(load_gt_ego(ds, split)?, sub.results.clone(), &cfg)?
    })
}

/// `hyperdet detect`: a checkpoint's model over a split, written as a submission, on the
/// device `device` (else the config's `device`, else the CPU).
pub fn detect_main(
    config: &Path,
    checkpoint: &Path,
    data: Option<&Path>,
    split: &str,
    out: &Path,
    evaluate: bool,
    device: Option<DeviceChoice>,
) -> Result<Option<Summary>> {
    let mut cfg = ExperimentConfig::load(config)?;
    if let Some(d) = data {
        cfg.data.root = d.to_path_buf();
    }
    let choice = cfg.device_choice(device);
    let device = crate::device::open(choice)?;
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    let ck = Checkpoint::read(checkpoint)?;
    let model = init_model(&cfg, &device)?;
    let model = ck.load_module(MODEL_GROUP, model)?.valid();
    eprintln!("device {}", crate::device::describe(choice, &device));
    let t0 = Instant::now();
    let sub = detect_split(&ds, &model, &cfg, split, false)?;
    eprintln!(
        "{} keyframes detected in {:.1} s",
        sub.results.len(),
        t0.elapsed().as_secs_f64()
    );
    sub.write(out)?;
    if !evaluate {
        return Ok(None);
    }
    let summary = evaluate_protocol(&ds, split, &sub, cfg.eval.protocol)?;
    Ok(Some(summary))
}
