//! `hyperdet enhance`: the hyper cloud `P^ = P~ (+) F^` of every keyframe of a split, from a
//! trained generator, into a keyed enhanced-cloud cache ([`super::data::EnhancedCache`]); and
//! the Table 3 metrics of the generated foreground against the pseudo-radar target.
//!
//! Per batch of keyframes: condition views of `P~`, the sampler from per-keyframe seeded noise
//! ([`super::train::keyframe_noise`]), recovery ([`hyperdet_gen::recovery`]), one cache entry
//! each. Entries of the same key already in the cache are kept (an interrupted enhance
//! resumes); a cache of another key is rebuilt, said on stderr.

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_data::Dataset;
use hyperdet_data::cloud::{HyperCloud, Origin};
use hyperdet_data::hash::fnv1a_hex;
use hyperdet_data::refine::cache::{DatasetId, Previous, RefineKey};
use hyperdet_gen::quality::{FrameQuality, QualitySummary, frame_quality, summarize};
use hyperdet_gen::recovery::{Filling, RecoveryConfig, recover, recover_batch};
use hyperdet_gen::unet::ViewNets;
use hyperdet_gen::views::condition_batch;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::config::{Formulation, GenConfig};
use super::data::{
    EnhanceEntry, EnhanceKey, EnhancedCache, GenFrame, GeneratorKey, load_frames, measured_only,
};
use super::train::{checkpoint_path, keyframe_noise, load_sampler, sample_with};
use crate::run::progress::bar;

/// Options of one [`enhance`] call.
#[derive(Debug, Clone)]
pub struct EnhanceOptions {
    pub split: String,
    /// The cache directory to write.
    pub out: PathBuf,
    /// Generator checkpoint (default: the run's `checkpoint.hdck`).
    pub checkpoint: Option<PathBuf>,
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

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied()
}

/// The key of the cache `cfg` with `checkpoint` writes for `ds`.
pub fn enhance_key(ds: &Dataset, cfg: &GenConfig, checkpoint: &Path) -> Result<EnhanceKey> {
    let bytes = std::fs::read(checkpoint)
        .with_context(|| format!("reading generator checkpoint {}", checkpoint.display()))?;
    let sampler = match cfg.formulation {
        Formulation::Edm => serde_json::to_value(&cfg.edm)?,
        Formulation::Flow => serde_json::to_value(&cfg.flow)?,
    };
    Ok(EnhanceKey {
        source: RefineKey {
            dataset: DatasetId::of(ds)?,
            refine: cfg.data.refine.clone(),
            targets: None,
        },
        generator: GeneratorKey {
            model: cfg.formulation.name().into(),
            views: cfg.views.clone(),
            nfe: cfg.nfe(),
            sampler,
            recovery: cfg.recovery.clone(),
            sample_seed: cfg.sample.seed,
            ema: cfg.sample.use_ema,
            checkpoint: fnv1a_hex(&bytes),
        },
    })
}

/// Predicted views `[3k, 1, R, R]` of `frames` (their measured points condition).
pub fn predict(
    cfg: &GenConfig,
    net: &ViewNets,
    frames: &[&GenFrame],
    device: &Device,
) -> Result<(Vec<f32>, usize)> {
    let clouds: Vec<&HyperCloud> = frames.iter().map(|f| &f.cloud).collect();
    let cond = condition_batch(&clouds, &cfg.views)?;
    let pixels = cfg.views.pixels();
    let noise: Vec<f32> = frames
        .iter()
        .flat_map(|f| keyframe_noise(&f.token, cfg.sample.seed, pixels))
        .collect();
    let c = Tensor::<4>::from_data(TensorData::new(cond.data, cond.shape), device);
    let s = sample_with(cfg, net, c, noise)?;
    let pred =
        s.x.into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("reading sampled views: {e:?}"))?;
    Ok((pred, s.nfe))
}

/// Runs the generator over a split into the cache at `opts.out`.
pub fn enhance(cfg: &GenConfig, opts: &EnhanceOptions) -> Result<EnhanceReport> {
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    let ck = opts
        .checkpoint
        .clone()
        .unwrap_or_else(|| checkpoint_path(&cfg.run_dir()));
    if !ck.exists() {
        bail!(
            "generator checkpoint {} does not exist (train it: hyperdet train-gen <CONFIG>, or pass --checkpoint)",
            ck.display()
        );
    }
    let device = Device::flex();
    let net = load_sampler(cfg, &ck, &device)?;
    let key = enhance_key(&ds, cfg, &ck)?;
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
    let mut nfe = cfg.nfe();
    // Predictions are kept for the sweep only when asked to evaluate.
    let mut preds: Vec<Option<Vec<f32>>> = vec![None; frames.len()];
    let block = 3 * cfg.views.pixels();
    for chunk in todo.chunks(cfg.sample.batch_size) {
        let batch: Vec<GenFrame> = chunk
            .iter()
            .map(|&i| GenFrame {
                token: frames[i].token.clone(),
                cloud: inputs[i].clone(),
                boxes: Vec::new(),
            })
            .collect();
        let refs: Vec<&GenFrame> = batch.iter().collect();
        let ts = Instant::now();
        let (pred, n) = predict(cfg, &net, &refs, &device)?;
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
        quality.push(score(cfg, &frames, &hyper, &cfg.recovery)?);
        if !opts.sweep.is_empty() {
            // The sweep needs every keyframe's prediction: sample those the cache held.
            let missing: Vec<usize> = (0..frames.len()).filter(|&i| preds[i].is_none()).collect();
            for chunk in missing.chunks(cfg.sample.batch_size) {
                let batch: Vec<GenFrame> = chunk
                    .iter()
                    .map(|&i| GenFrame {
                        token: frames[i].token.clone(),
                        cloud: inputs[i].clone(),
                        boxes: Vec::new(),
                    })
                    .collect();
                let refs: Vec<&GenFrame> = batch.iter().collect();
                let (pred, _) = predict(cfg, &net, &refs, &device)?;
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
                quality.push(score(cfg, &frames, &clouds, rc)?);
            }
        }
    }
    let report = EnhanceReport {
        name: cfg.name.clone(),
        split: opts.split.clone(),
        keyframes: frames.len(),
        sampled: todo.len(),
        resolution: cfg.views.resolution,
        formulation: cfg.formulation.name().into(),
        nfe,
        sample_ms_per_frame: median(sample_ms),
        recovery_ms_per_frame: median(recovery_ms),
        mean_generated: count(Origin::Generated),
        mean_measured: count(Origin::Measured),
        key_hash: cache.manifest().key_hash.clone(),
        quality,
    };
    let run = cfg.run_dir();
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
