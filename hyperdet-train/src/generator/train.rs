//! The generator training loop (`hyperdet train-gen`): EDM diffusion or flow matching over the
//! conditional UNet on the three occupancy views of each keyframe (paper Sec. 3.4).
//!
//! Seeded end to end like the detector loop ([`crate::run::seed`]): the network init, the
//! epoch's keyframe order (`ChaCha8(seed, epoch)`) and each batch's noise and sigmas / times
//! (`ChaCha8(seed, epoch, batch)`). Checkpoints ([`crate::run::checkpoint`], groups `model`,
//! `ema` and `optim`) are written atomically every `checkpoint_every` steps and at the end, so
//! an interrupted run resumes where it stopped. Scalars (loss, lr, gradient norm, EMA decay)
//! go to `<run>/tb` and `<run>/scalars.jsonl`.

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use hyperdet_data::Dataset;
use hyperdet_data::hash::Fnv1a;
use hyperdet_gen::unet::ViewNets;
use hyperdet_gen::views::{ViewBatch, training_batch};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::config::GenConfig;
use super::data::load_frames;
use crate::device::DeviceChoice;
use crate::run::checkpoint::{self, Checkpoint, Position};
use crate::run::optim::{AdamState, step};
use crate::run::seed::seeded_init;
use crate::run::train_loop::{LoopPlan, StepReport, finite_loss, train_loop};

/// The checkpoint group of the raw network.
pub const MODEL_GROUP: &str = "model";
/// The checkpoint group of the EMA weights (what samples).
pub const EMA_GROUP: &str = "ema";
/// The checkpoint group of the optimiser state.
pub const OPTIM_GROUP: &str = "optim";

/// The generator network initialised from `train.seed`.
pub fn init_net(cfg: &GenConfig, device: &Device) -> Result<ViewNets> {
    seeded_init(device, cfg.train.seed, || {
        cfg.net
            .unet()
            .init_views(device)
            .map_err(anyhow::Error::from)
    })
}

/// [`init_net`] for a run on `choice`'s `device`: off the CPU the network is initialised on
/// the CPU and copied, so every device starts from the CPU's weights (as the detectors do).
pub fn init_net_on(cfg: &GenConfig, device: &Device, choice: DeviceChoice) -> Result<ViewNets> {
    if choice == DeviceChoice::Cpu {
        return init_net(cfg, device);
    }
    let host = init_net(cfg, &Device::flex())?;
    let on = init_net(cfg, device)?;
    Checkpoint::new(&serde_json::Value::Null, Position::default())
        .with_module(MODEL_GROUP, &host)
        .load_module(MODEL_GROUP, on)
}

pub fn checkpoint_path(run: &Path) -> PathBuf {
    run.join("checkpoint.hdck")
}

/// Options of one [`train_gen`] call.
#[derive(Debug, Clone, Default)]
pub struct GenTrainOptions {
    /// Continue from `<run>/checkpoint.hdck` when it exists.
    pub resume: bool,
    /// Stop (with a checkpoint) after this many steps in all: an interruption, for tests.
    pub stop_after_steps: Option<usize>,
    /// No progress bar or messages.
    pub quiet: bool,
    /// `--device` (default: the config's `device`, else the CPU).
    pub device: Option<DeviceChoice>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct GenTrainOutcome {
    pub run_dir: PathBuf,
    pub checkpoint: PathBuf,
    /// Steps done in all.
    pub steps: usize,
    pub train_frames: usize,
    /// `(step, loss)` of every step run by this call.
    pub losses: Vec<(usize, f64)>,
    /// Milliseconds per step (this call).
    pub step_ms: Vec<f64>,
    /// The raw and EMA networks' float tensors at the end (for resume tests).
    pub model_tensors: Vec<Vec<f32>>,
    pub ema_tensors: Vec<Vec<f32>>,
}

/// Images `[k, 1, R, R]` of the keyframes `idx` of a view batch (three per keyframe).
pub fn gather(batch: &ViewBatch, idx: &[usize], device: &Device) -> Tensor<4> {
    let r = batch.shape[2];
    let mut v = Vec::with_capacity(idx.len() * 3 * r * r);
    for &i in idx {
        v.extend_from_slice(batch.keyframe(i));
    }
    Tensor::from_data(TensorData::new(v, [idx.len() * 3, 1, r, r]), device)
}

/// The view index of each image of `k` keyframes: 0, 1, 2, 0, 1, 2, ...
pub fn view_indices(k: usize) -> Vec<usize> {
    (0..3 * k).map(|i| i % 3).collect()
}

/// The initial noise of one keyframe's three views: `ChaCha8(seed ^ FNV-1a(token))`, so a
/// keyframe's sample does not depend on which others share its batch.
pub fn keyframe_noise(token: &str, seed: u64, pixels: usize) -> Vec<f32> {
    let mut h = Fnv1a::new();
    h.write(token.as_bytes());
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ h.finish());
    (0..3 * pixels)
        .map(|_| hyperdet_gen::noise::standard_normal(&mut rng) as f32)
        .collect()
}

/// Trains (or resumes) the generator of `cfg`.
pub fn train_gen(cfg: &GenConfig, opts: &GenTrainOptions) -> Result<GenTrainOutcome> {
    // The device first: a backend this binary lacks is refused before anything is read.
    let choice = DeviceChoice::resolve(opts.device, cfg.device);
    let plain = crate::device::open(choice)?;
    let ds = Dataset::open(&cfg.data.root)
        .with_context(|| format!("opening dataset {}", cfg.data.root.display()))?;
    // Said once the inputs are read, so that bad input is the one line of its error.
    if !opts.quiet {
        eprintln!("device {}", crate::device::describe(choice, &plain));
    }
    let run = cfg.run_dir();
    std::fs::create_dir_all(&run).with_context(|| format!("creating {}", run.display()))?;
    hyperdet_data::atomic::write_atomic(
        &run.join("config.json"),
        serde_json::to_string_pretty(&serde_json::to_value(cfg)?)?.as_bytes(),
    )?;
    let config_json = cfg.training_identity()?;
    let device = plain.autodiff();
    let model = init_net_on(cfg, &device, choice)?;
    let ema = model.valid();
    let mut tokens = ds.split_keyframes(&cfg.data.train_split)?;
    if let Some(n) = cfg.data.max_train_frames {
        tokens.truncate(n);
    }
    if tokens.is_empty() {
        bail!(
            "split {:?} of {} has no keyframes (data.train_split)",
            cfg.data.train_split,
            cfg.data.root.display()
        );
    }
    let t0 = Instant::now();
    let frames = load_frames(&ds, &tokens, &cfg.data, true)?;
    let clouds: Vec<_> = frames.iter().map(|f| &f.cloud).collect();
    let views = training_batch(&clouds, cfg.target, &cfg.views)?;
    drop(frames);
    if !opts.quiet {
        eprintln!(
            "{} training keyframes loaded and projected at {} px in {:.1} s",
            tokens.len(),
            cfg.views.resolution,
            t0.elapsed().as_secs_f64()
        );
    }
    let n = tokens.len();
    let total = cfg.train.steps;
    let ck_path = checkpoint_path(&run);
    let plan = LoopPlan {
        name: &cfg.name,
        samples: n,
        batch_size: cfg.train.batch_size.min(n),
        total_steps: total,
        seed: cfg.train.seed,
        checkpoint_every: cfg.train.checkpoint_every,
        run: &run,
        checkpoint: &ck_path,
        epochs: false,
        resume: opts.resume,
        stop_after_steps: opts.stop_after_steps,
        quiet: opts.quiet,
    };
    let optim = cfg.train.optimizer();
    let formulation = cfg.formulation();
    let mut losses = Vec::new();
    let ((model, ema, _), out) = train_loop(
        &plan,
        &config_json,
        (model, ema, AdamState::default()),
        |(model, ema, _), ck| {
            Ok((
                ck.load_module(MODEL_GROUP, model)?,
                ck.load_module(EMA_GROUP, ema)?,
                ck.adam(OPTIM_GROUP)?,
            ))
        },
        |(model, ema, mut state), mut b| {
            let step_no = b.pos.step;
            let x0 = gather(&views.target, b.indices, &device);
            let cond = gather(&views.condition, b.indices, &device);
            let l = formulation
                .loss(&model, x0, cond, &view_indices(b.indices.len()), &mut b.rng)
                .with_context(|| format!("step {step_no}"))?;
            let value = finite_loss(&l, step_no, &ck_path)?;
            let grads = GradientsParams::from_grads(l.backward(), &model);
            let (model, lr, _, grad_norm) = step(model, grads, &mut state, &optim, total);
            let mu = cfg.train.ema_at(step_no);
            let ema = crate::run::ema::update(ema, &model, mu)?;
            losses.push((step_no, value));
            let report = StepReport {
                scalars: vec![
                    ("loss/total", value),
                    ("train/lr", lr),
                    ("train/grad_norm", grad_norm),
                    ("train/ema", mu),
                ],
                message: Some(format!("{} loss {value:.4}", cfg.name)),
            };
            Ok(((model, ema, state), Some(report)))
        },
        |(model, ema, state), pos| {
            Checkpoint::new(&config_json, pos)
                .with_module(MODEL_GROUP, model)
                .with_module(EMA_GROUP, ema)
                .with_adam(OPTIM_GROUP, state)
        },
    )?;
    let flat = |m: &ViewNets| {
        checkpoint::module_tensors(m)
            .into_iter()
            .map(|f| f.data)
            .collect()
    };
    Ok(GenTrainOutcome {
        run_dir: run,
        checkpoint: ck_path,
        steps: out.pos.step,
        train_frames: n,
        losses,
        step_ms: out.step_ms,
        model_tensors: flat(&model),
        ema_tensors: flat(&ema),
    })
}

/// The sampling network of a finished (or interrupted) run: the EMA weights unless
/// `sample.use_ema = false`, on `device` (no autodiff). The checkpoint must have been trained
/// under `cfg`'s [`GenConfig::training_identity`] (an error naming the file otherwise).
pub fn load_sampler(cfg: &GenConfig, checkpoint: &Path, device: &Device) -> Result<ViewNets> {
    Ok(load_weights(cfg, checkpoint, device)?.valid())
}

/// [`load_sampler`]'s weights on `device` as they are (on an autodiff device: trainable, as
/// distillation's student starts).
pub fn load_weights(cfg: &GenConfig, checkpoint: &Path, device: &Device) -> Result<ViewNets> {
    let ck = Checkpoint::read(checkpoint)?;
    ck.check_config(&cfg.training_identity()?, checkpoint)?;
    let net = init_net(cfg, device)?;
    let group = if cfg.sample.use_ema {
        EMA_GROUP
    } else {
        MODEL_GROUP
    };
    ck.load_module(group, net)
}
