//! The one training loop skeleton the detector, generator and distillation loops plug their
//! step into: resume from the run's checkpoint, the epoch / batch cursor, each epoch's shuffled
//! order (`ChaCha8(seed, epoch)`) and each batch's RNG (`ChaCha8(seed, epoch, batch)`),
//! `stop_after`, the scalars, the progress bar, and atomic checkpoints (through
//! [`Checkpoint::save`]) every `checkpoint_every` steps, at the end (and, for a loop counted
//! in epochs, at every epoch's end).
//!
//! The cursor: a step takes batch `batch` of epoch `epoch`'s order, then `batch` and `step`
//! advance; when `batch` reaches the batches per epoch, `epoch` advances and `batch` is 0
//! again. A run interrupted anywhere resumes at its last checkpoint's position and, given the
//! same thread count, continues exactly as the run that was not interrupted.

use anyhow::Result;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::path::PathBuf;
use std::time::Instant;

use super::checkpoint::{self, Checkpoint, Position};
use super::progress::bar;
use super::scalars::Scalars;
use super::seed::{batch_rng, epoch_rng};

/// The arguments every training command shares (`train-det`, `train-gen`, `distill`).
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    /// Start from scratch even if the run directory has a checkpoint.
    #[arg(long)]
    pub restart: bool,
    /// Override `data.root` (for a distillation: its teacher's).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override `out_dir` (for a distillation: of both the teacher's run and its own).
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Stop after this many steps in all (a checkpoint is written; rerun to resume).
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Compute on this device (default: the config's `device`, for a distillation else its
    /// teacher's, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<crate::device::DeviceChoice>,
}

/// What a loop runs over and how often it saves.
#[derive(Debug, Clone)]
pub struct LoopPlan<'a> {
    /// The progress bar's label.
    pub name: &'a str,
    /// Training samples (keyframes) of an epoch.
    pub samples: usize,
    /// Samples per batch (the last batch of an epoch may hold fewer).
    pub batch_size: usize,
    /// Optimiser steps in all.
    pub total_steps: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// The run's directory (scalars) and its checkpoint file.
    pub run: &'a Path,
    pub checkpoint: &'a Path,
    /// Counted in epochs (the detector): a checkpoint at every epoch's end, and the resume
    /// line names epoch and batch.
    pub epochs: bool,
    /// Continue from the checkpoint when it exists (under the same `config`).
    pub resume: bool,
    /// Stop (with a checkpoint) after this many steps in all: an interruption, for tests.
    pub stop_after_steps: Option<usize>,
    pub quiet: bool,
}

impl LoopPlan<'_> {
    /// Batches per epoch.
    pub fn per_epoch(&self) -> usize {
        self.samples.div_ceil(self.batch_size.max(1))
    }
}

/// One batch handed to a step: the sample indices, its RNG and the position it starts at.
pub struct Batch<'a> {
    pub indices: &'a [usize],
    pub rng: ChaCha8Rng,
    pub pos: Position,
}

/// What a step reports: its scalars (tag, value) and the progress bar's message.
#[derive(Debug, Clone, Default)]
pub struct StepReport {
    pub scalars: Vec<(&'static str, f64)>,
    pub message: Option<String>,
}

/// A scalar loss's value at optimiser step `step` (NaN there under the test hook,
/// [`super::test_loss`]); a non-finite one is an error naming the last checkpoint, raised
/// before the step changes any weight.
pub fn finite_loss(loss: &burn::tensor::Tensor<1>, step: usize, checkpoint: &Path) -> Result<f64> {
    let value = super::test_loss(f64::from(loss.clone().into_scalar::<f32>()), step);
    if !value.is_finite() {
        anyhow::bail!(
            "step {step}: loss is {value}; last checkpoint: {}",
            checkpoint.display()
        );
    }
    Ok(value)
}

/// What the loop did.
#[derive(Debug, Clone)]
pub struct LoopOutcome {
    /// Where it ended.
    pub pos: Position,
    /// Milliseconds per step of this call.
    pub step_ms: Vec<f64>,
    /// Stopped by `stop_after_steps` before the last step.
    pub stopped: bool,
}

/// Runs the loop over `state` (the models and optimiser state, owned by the loop while it
/// runs): `load` takes the state from a checkpoint to resume from, `step` runs one batch
/// (`None`: the step only advanced the schedule, nothing to report), `checkpoint` writes the
/// state at a position into a checkpoint (saved atomically by the loop). `config` is the
/// checkpoint's key: a checkpoint written under another is an error.
pub fn train_loop<S>(
    plan: &LoopPlan,
    config: &serde_json::Value,
    state: S,
    load: impl FnOnce(S, &Checkpoint) -> Result<S>,
    mut step: impl FnMut(S, Batch) -> Result<(S, Option<StepReport>)>,
    checkpoint: impl Fn(&S, Position) -> Checkpoint,
) -> Result<(S, LoopOutcome)> {
    let mut state = state;
    let mut pos = Position::default();
    if let Some(ck) = checkpoint::resume(plan.checkpoint, config, plan.resume)? {
        state = load(state, &ck)?;
        pos = ck.position;
        if !plan.quiet {
            if plan.epochs {
                eprintln!(
                    "resuming at epoch {} batch {} (step {})",
                    pos.epoch, pos.batch, pos.step
                );
            } else {
                eprintln!("resuming at step {}", pos.step);
            }
        }
    }
    let per_epoch = plan.per_epoch();
    let (n, bs) = (plan.samples, plan.batch_size);
    let mut scalars = Scalars::open(plan.run, pos.step)?;
    let pb = bar(plan.total_steps as u64, plan.quiet, plan.name);
    pb.set_position(pos.step as u64);
    // Where the last checkpoint was written (none yet in this call).
    let mut saved: Option<Position> = None;
    let save = |state: &S, pos: Position, scalars: &mut Scalars| -> Result<Option<Position>> {
        scalars.flush()?;
        checkpoint(state, pos).save(plan.checkpoint)?;
        Ok(Some(pos))
    };
    let mut step_ms = Vec::new();
    let mut order: Vec<usize> = Vec::new();
    let mut order_epoch = usize::MAX;
    let mut stopped = false;
    while pos.step < plan.total_steps {
        if plan.stop_after_steps.is_some_and(|s| pos.step >= s) {
            stopped = true;
            break;
        }
        if pos.batch >= per_epoch {
            pos.epoch += 1;
            pos.batch = 0;
        }
        if order_epoch != pos.epoch {
            order = (0..n).collect();
            order.shuffle(&mut epoch_rng(plan.seed, pos.epoch));
            order_epoch = pos.epoch;
        }
        let ts = Instant::now();
        let batch = Batch {
            indices: &order[pos.batch * bs..((pos.batch + 1) * bs).min(n)],
            rng: batch_rng(plan.seed, pos.epoch, pos.batch),
            pos,
        };
        let (s, report) = step(state, batch)?;
        state = s;
        if let Some(r) = report {
            for (tag, v) in r.scalars {
                scalars.add(tag, v, pos.step)?;
            }
            if let Some(m) = r.message {
                pb.set_message(m);
            }
        }
        pos.batch += 1;
        pos.step += 1;
        let epoch_end = pos.batch >= per_epoch;
        if plan.epochs && epoch_end {
            pos.epoch += 1;
            pos.batch = 0;
        }
        step_ms.push(ts.elapsed().as_secs_f64() * 1e3);
        pb.inc(1);
        if pos.step.is_multiple_of(plan.checkpoint_every)
            || pos.step == plan.total_steps
            || (plan.epochs && epoch_end)
        {
            saved = save(&state, pos, &mut scalars)?;
        }
    }
    if saved != Some(pos) {
        save(&state, pos, &mut scalars)?;
    }
    scalars.flush()?;
    pb.finish_and_clear();
    Ok((
        state,
        LoopOutcome {
            pos,
            step_ms,
            stopped,
        },
    ))
}
