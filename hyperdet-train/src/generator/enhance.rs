//! `hyperdet enhance`: the hyper cloud `P^ = P~ (+) F^` of every keyframe of a split, from a
//! trained generator, into a keyed enhanced-cloud cache ([`super::data::EnhancedCache`]); and
//! the Table 3 metrics of the generated foreground against the pseudo-radar target.
//!
//! Per batch of keyframes: condition views of `P~`, the sampler from per-keyframe seeded noise
//! ([`super::train::keyframe_noise`]), recovery ([`hyperdet_gen::recovery`]), one cache entry
//! each. The generator is a trained model with its own sampler or a distilled one-step student
//! ([`Generator::load`] tells them apart by the config). Entries of the same key already in the cache are kept (an interrupted enhance
//! resumes); a cache of another key is rebuilt, said on stderr.

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_data::Dataset;
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::hash::fnv1a_hex;
use hyperdet_data::refine::cache::{DatasetId, Previous, RefineKey};
use hyperdet_gen::formulation::Formulation;
use hyperdet_gen::quality::{FrameQuality, QualitySummary, frame_quality, summarize};
use hyperdet_gen::recovery::{Filling, RecoveryConfig, recover, recover_batch};
use hyperdet_gen::unet::ViewNets;
use hyperdet_gen::views::{ViewBatch, condition_batch, target_batch};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::config::GenConfig;
use super::data::{
    EnhanceEntry, EnhanceKey, EnhancedCache, GenFrame, GeneratorKey, load_frames, measured_only,
};
use super::distill::{Distill, DistillConfig};
use super::train::{checkpoint_path, init_net, keyframe_noise, load_sampler, view_indices};
use crate::run::progress::bar;

/// Options of one [`enhance`] call.
#[derive(Debug, Clone)]
pub struct EnhanceOptions {
    pub split: String,
    /// The cache directory to write.
    pub out: PathBuf,
    /// At most this many keyframes of the split (the first ones).
    pub max_frames: Option<usize>,
    /// Also compute the Table 3 metrics (needs the LiDAR for the targets).
    pub evaluate: bool,
    /// Extra recovery settings scored on the same samples (threshold / filling sweeps).
    pub sweep: Vec<RecoveryConfig>,
    pub quiet: bool,
}

/// One recovery setting's Table 3 metrics.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    pub recovery: RecoveryConfig,
    pub summary: QualitySummary,
    /// Mean generated points per keyframe (all, not only foreground).
    pub generated_per_frame: f64,
    /// The same recovery from perfect views (each keyframe's own target views `Proj(P_tar)`
    /// under the generator's target setting): the ceiling of this resolution and recovery.
    pub oracle: Option<Box<SweepRow>>,
}

/// What an enhance run did.
#[derive(Debug, Clone, Serialize)]
pub struct EnhanceReport {
    pub name: String,
    pub split: String,
    pub keyframes: usize,
    /// Keyframes sampled by this call (the others were in the cache).
    pub sampled: usize,
    pub resolution: usize,
    pub formulation: String,
    pub nfe: usize,
    /// Median milliseconds per keyframe (three views) of sampling and of recovery.
    pub sample_ms_per_frame: Option<f64>,
    pub recovery_ms_per_frame: Option<f64>,
    pub mean_generated: f64,
    pub mean_measured: f64,
    pub key_hash: String,
    /// The config's recovery first, then the sweep.
    pub quality: Vec<SweepRow>,
}

/// The median of the timings, none without any.
fn median(v: Vec<f64>) -> Option<f64> {
    (!v.is_empty()).then(|| hyperdet_data::stats::median(&v))
}

/// A trained generator ready to sample: the (teacher's) config, the network, how it samples
/// and the checkpoint it came from.
pub struct Generator {
    /// Views, data, recovery, quality and sampling seed / batch (the teacher's for a student).
    pub cfg: GenConfig,
    /// Name of the run reports go to (the student's for a student).
    pub name: String,
    pub run_dir: PathBuf,
    pub net: ViewNets,
    /// How it samples: the trained model's own sampler (EDM Heun or flow-matching Euler) or a
    /// distilled consistency student's.
    pub sampler: Formulation,
    pub checkpoint: PathBuf,
    /// The device the network was loaded on (sampling runs there).
    pub device: Device,
}

impl Generator {
    /// The generator of a `train-gen` config (its EMA weights) or of a `distill` config (its
    /// student), told apart by the file (a distillation config names a `teacher`).
    pub fn load(
        path: &Path,
        checkpoint: Option<&Path>,
        data: Option<&Path>,
        out_dir: Option<&Path>,
        device: &Device,
    ) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        if DistillConfig::is_distill(&text) {
            if checkpoint.is_some() {
                bail!(
                    "--checkpoint is for train-gen configs; a student is read from its distill run"
                );
            }
            let d = Distill::load(path, data, out_dir)?;
            let net = d.load_student(device)?;
            return Ok(Self::student(d, net, device));
        }
        let mut cfg = GenConfig::load(path)?;
        if let Some(d) = data {
            cfg.data.root = d.to_path_buf();
        }
        if let Some(o) = out_dir {
            cfg.out_dir = o.to_path_buf();
        }
        let ck = checkpoint
            .map(Path::to_path_buf)
            .unwrap_or_else(|| checkpoint_path(&cfg.run_dir()));
        if !ck.exists() {
            bail!(
                "generator checkpoint {} does not exist (train it: hyperdet train-gen <CONFIG>, or pass --checkpoint)",
                ck.display()
            );
        }
        let net = load_sampler(&cfg, &ck, device)?;
        Ok(Self::teacher(cfg, net, ck, device))
    }

    /// A distillation run's one-step student with the network `net`.
    fn student(d: Distill, net: ViewNets, device: &Device) -> Self {
        Self {
            name: d.cfg.name.clone(),
            run_dir: d.run_dir(),
            sampler: Formulation::Consistency {
                cm: d.consistency(),
                taus: d.cfg.sample.taus.clone(),
            },
            checkpoint: d.checkpoint(),
            cfg: d.teacher,
            net,
            device: device.clone(),
        }
    }

    /// A `train-gen` config's own sampler with the network `net` (its weights from `checkpoint`).
    fn teacher(cfg: GenConfig, net: ViewNets, checkpoint: PathBuf, device: &Device) -> Self {
        Self {
            name: cfg.name.clone(),
            run_dir: cfg.run_dir(),
            sampler: cfg.formulation(),
            cfg,
            net,
            checkpoint,
            device: device.clone(),
        }
    }

    /// The generator of a config with freshly initialised weights (its `train.seed`), for
    /// latency benchmarks that need no trained checkpoint: a `distill` config gives its
    /// student (one network evaluation per view and tau), a `train-gen` config its sampler.
    pub fn untrained(path: &Path, device: &Device) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        if DistillConfig::is_distill(&text) {
            let d = Distill::load(path, None, None)?;
            let net = init_net(&d.teacher, device)?.valid();
            return Ok(Self::student(d, net, device));
        }
        let cfg = GenConfig::load(path)?;
        let net = init_net(&cfg, device)?.valid();
        let ck = checkpoint_path(&cfg.run_dir());
        Ok(Self::teacher(cfg, net, ck, device))
    }

    /// `edm`, `flow` or `consistency`.
    pub fn model(&self) -> &'static str {
        self.sampler.name()
    }

    /// Network evaluations per view of one sample.
    pub fn nfe(&self) -> usize {
        self.sampler.nfe()
    }

    /// The key of the cache this generator writes for `ds`.
    pub fn key(&self, ds: &Dataset) -> Result<EnhanceKey> {
        let bytes = std::fs::read(&self.checkpoint).with_context(|| {
            format!("reading generator checkpoint {}", self.checkpoint.display())
        })?;
        let cfg = &self.cfg;
        let sampler = match &self.sampler {
            Formulation::Consistency { cm, taus } => {
                serde_json::json!({ "consistency_steps": cm.steps, "ema": cm.ema, "taus": taus })
            }
            Formulation::Edm(_) => serde_json::to_value(&cfg.edm)?,
            Formulation::Flow(_) => serde_json::to_value(&cfg.flow)?,
        };
        Ok(EnhanceKey {
            source: RefineKey {
                dataset: DatasetId::of(ds)?,
                refine: cfg.data.refine.clone(),
                targets: None,
            },
            generator: GeneratorKey {
                model: self.model().into(),
                views: cfg.views.clone(),
                nfe: self.nfe(),
                sampler,
                recovery: cfg.recovery.clone(),
                sample_seed: cfg.sample.seed,
                ema: cfg.sample.use_ema,
                checkpoint: fnv1a_hex(&bytes),
            },
        })
    }

    /// Predicted views `[3k, 1, R, R]` of `frames` (their measured points condition) and the
    /// number of network evaluations per view.
    pub fn predict(&self, frames: &[&GenFrame], device: &Device) -> Result<(Vec<f32>, usize)> {
        let clouds: Vec<&HyperCloud> = frames.iter().map(|f| &f.cloud).collect();
        let cond = condition_batch(&clouds, &self.cfg.views)?;
        let tokens: Vec<&str> = frames.iter().map(|f| f.token.as_str()).collect();
        self.predict_from(cond, &tokens, device)
    }

    /// [`Generator::predict`] from condition views already built (one token per keyframe,
    /// for its noise).
    pub fn predict_from(
        &self,
        cond: ViewBatch,
        tokens: &[&str],
        device: &Device,
    ) -> Result<(Vec<f32>, usize)> {
        let cfg = &self.cfg;
        let pixels = cfg.views.pixels();
        let draws = self.sampler.noise_draws();
        // Per keyframe: `draws` blocks of three views of unit noise.
        let per: Vec<Vec<f32>> = tokens
            .iter()
            .map(|t| keyframe_noise(t, cfg.sample.seed, draws * pixels))
            .collect();
        let block = 3 * pixels;
        let dims = cond.shape;
        // Draw d of the batch: each keyframe's block d, in keyframe order.
        let z: Vec<Tensor<4>> = (0..draws)
            .map(|d| {
                let v: Vec<f32> = per
                    .iter()
                    .flat_map(|v| v[d * block..(d + 1) * block].iter().copied())
                    .collect();
                Tensor::<4>::from_data(TensorData::new(v, dims), device)
            })
            .collect();
        let c = Tensor::<4>::from_data(TensorData::new(cond.data, dims), device);
        let views = view_indices(dims[0] / 3);
        let s = self.sampler.sample_from(&self.net, c, &views, z)?;
        let pred =
            s.x.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .map_err(|e| anyhow::anyhow!("reading sampled views: {e:?}"))?;
        Ok((pred, s.nfe))
    }
}

/// Runs the generator over a split into the cache at `opts.out`.
pub fn enhance(g: &Generator, opts: &EnhanceOptions) -> Result<EnhanceReport> {
    let cfg = &g.cfg;
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    let device = g.device.clone();
    let key = g.key(&ds)?;
    let mut tokens = ds.split_keyframes(&opts.split)?;
    if let Some(n) = opts.max_frames {
        tokens.truncate(n);
    }
    if tokens.is_empty() {
        bail!(
            "split {:?} of {} has no keyframes",
            opts.split,
            cfg.data.root.display()
        );
    }
    // What a killed run was writing when it died.
    hyperdet_data::atomic::remove_stale_temps(&opts.out)
        .with_context(|| format!("clearing temporary files in {}", opts.out.display()))?;
    let (mut cache, previous) = EnhancedCache::create(&opts.out, &key, Some(&opts.split), &tokens)?;
    if let Previous::Replaced(why) = &previous {
        eprintln!("{}: {why}; rebuilding every entry", opts.out.display());
    }
    let t0 = Instant::now();
    let frames = load_frames(&ds, &tokens, &cfg.data, opts.evaluate)?;
    if !opts.quiet {
        eprintln!(
            "{} keyframes of {} loaded in {:.1} s",
            frames.len(),
            opts.split,
            t0.elapsed().as_secs_f64()
        );
    }
    let inputs: Vec<HyperCloud> = frames.iter().map(|f| measured_only(&f.cloud)).collect();
    let todo: Vec<usize> = (0..frames.len())
        .filter(|&i| cache.read(&frames[i].token).is_err())
        .collect();
    let pb = bar(todo.len() as u64, opts.quiet, "enhance");
    let mut sample_ms = Vec::new();
    let mut recovery_ms = Vec::new();
    let mut nfe = g.nfe();
    // Predictions are kept for the sweep only when asked to evaluate.
    let mut preds: Vec<Option<Vec<f32>>> = vec![None; frames.len()];
    let block = 3 * cfg.views.pixels();
    // The predicted views of the keyframes `rows` (their measured points condition).
    let predict_rows = |rows: &[usize]| -> Result<(Vec<f32>, usize)> {
        let clouds: Vec<&HyperCloud> = rows.iter().map(|&i| &inputs[i]).collect();
        let tokens: Vec<&str> = rows.iter().map(|&i| frames[i].token.as_str()).collect();
        g.predict_from(condition_batch(&clouds, &cfg.views)?, &tokens, &device)
    };
    for chunk in todo.chunks(cfg.sample.batch_size) {
        let ts = Instant::now();
        let (pred, n) = predict_rows(chunk)?;
        nfe = n;
        let t1 = Instant::now();
        let clouds: Vec<&HyperCloud> = chunk.iter().map(|&i| &inputs[i]).collect();
        let rec = recover_batch(&pred, &clouds, &cfg.views, &cfg.recovery)?;
        let t2 = Instant::now();
        let k = chunk.len() as f64;
        sample_ms.push((t1 - ts).as_secs_f64() * 1e3 / k);
        recovery_ms.push((t2 - t1).as_secs_f64() * 1e3 / k);
        for ((j, &i), r) in chunk.iter().enumerate().zip(rec) {
            let measured = inputs[i].len();
            cache.write(
                &frames[i].token,
                &r.cloud,
                &EnhanceEntry {
                    measured_points: measured,
                    generated_points: r.cloud.len() - measured,
                    recovery: r.stats,
                },
            )?;
            if opts.evaluate {
                preds[i] = Some(pred[j * block..(j + 1) * block].to_vec());
            }
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    cache.finish()?;
    // Counts and metrics over every keyframe of the split (cached ones read back).
    let mut hyper = Vec::with_capacity(frames.len());
    for f in &frames {
        hyper.push(cache.read(&f.token)?.0);
    }
    let count = |o: Origin| {
        hyper
            .iter()
            .map(|c| c.points.iter().filter(|p| p.origin == o).count())
            .sum::<usize>() as f64
            / hyper.len() as f64
    };
    let mut quality = Vec::new();
    if opts.evaluate {
        // Perfect views: each keyframe's target views, through the same recoveries.
        let targets: Vec<&HyperCloud> = frames.iter().map(|f| &f.cloud).collect();
        let perfect = target_batch(&targets, cfg.target, &cfg.views)?;
        let oracle = |rc: &RecoveryConfig| -> Result<Box<SweepRow>> {
            use rayon::prelude::*;
            let clouds: Vec<HyperCloud> = (0..frames.len())
                .into_par_iter()
                .map(|i| Ok(recover(perfect.keyframe(i), &inputs[i], &cfg.views, rc)?.cloud))
                .collect::<Result<_>>()?;
            Ok(Box::new(score(cfg, &frames, &clouds, rc, None)?))
        };
        quality.push(score(
            cfg,
            &frames,
            &hyper,
            &cfg.recovery,
            Some(oracle(&cfg.recovery)?),
        )?);
        if !opts.sweep.is_empty() {
            // The sweep needs every keyframe's prediction: sample those the cache held.
            let missing: Vec<usize> = (0..frames.len()).filter(|&i| preds[i].is_none()).collect();
            for chunk in missing.chunks(cfg.sample.batch_size) {
                let (pred, _) = predict_rows(chunk)?;
                for (j, &i) in chunk.iter().enumerate() {
                    preds[i] = Some(pred[j * block..(j + 1) * block].to_vec());
                }
            }
            for rc in &opts.sweep {
                rc.check()
                    .map_err(|e| anyhow::anyhow!("sweep recovery: {e}"))?;
                let clouds: Vec<HyperCloud> = preds
                    .iter()
                    .zip(&inputs)
                    .map(|(p, c)| {
                        let p = p.as_ref().expect("every prediction is present");
                        Ok(recover(p, c, &cfg.views, rc)?.cloud)
                    })
                    .collect::<Result<_>>()?;
                quality.push(score(cfg, &frames, &clouds, rc, Some(oracle(rc)?))?);
            }
        }
    }
    let report = EnhanceReport {
        name: g.name.clone(),
        split: opts.split.clone(),
        keyframes: frames.len(),
        sampled: todo.len(),
        resolution: cfg.views.resolution,
        formulation: g.model().into(),
        nfe,
        sample_ms_per_frame: median(sample_ms),
        recovery_ms_per_frame: median(recovery_ms),
        mean_generated: count(Origin::Generated),
        mean_measured: count(Origin::Measured),
        key_hash: cache.manifest().key_hash.clone(),
        quality,
    };
    let run = g.run_dir.clone();
    std::fs::create_dir_all(&run).with_context(|| format!("creating {}", run.display()))?;
    hyperdet_data::atomic::write_atomic(
        &run.join(format!("enhance_{}.json", opts.split)),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    Ok(report)
}

/// Table 3 metrics of hyper clouds against the frames' targets.
fn score(
    cfg: &GenConfig,
    frames: &[GenFrame],
    hyper: &[HyperCloud],
    rc: &RecoveryConfig,
    oracle: Option<Box<SweepRow>>,
) -> Result<SweepRow> {
    use rayon::prelude::*;
    let per: Vec<FrameQuality> = frames
        .par_iter()
        .zip(hyper.par_iter())
        .map(|(f, h)| {
            frame_quality(h, &f.cloud, &f.boxes, &cfg.views, &cfg.quality)
                .with_context(|| format!("Table 3 metrics of keyframe {}", f.token))
        })
        .collect::<Result<_>>()?;
    let generated = hyper
        .iter()
        .map(|c| {
            c.points
                .iter()
                .filter(|p| p.origin == Origin::Generated)
                .count()
        })
        .sum::<usize>() as f64
        / hyper.len().max(1) as f64;
    Ok(SweepRow {
        recovery: rc.clone(),
        summary: summarize(&per, cfg.quality.tau),
        generated_per_frame: generated,
        oracle,
    })
}

/// The recovery settings of a threshold sweep, each without and with filling.
pub fn threshold_sweep(
    base: &RecoveryConfig,
    thresholds: &[f32],
    filling: bool,
) -> Vec<RecoveryConfig> {
    let mut out = Vec::new();
    for &t in thresholds {
        for fill in [Filling::None, Filling::ZRun] {
            if fill == Filling::ZRun && !filling {
                continue;
            }
            out.push(RecoveryConfig {
                threshold: t,
                filling: fill,
                ..base.clone()
            });
        }
    }
    out
}
