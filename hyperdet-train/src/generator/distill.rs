//! Consistency distillation (`hyperdet distill`; paper Sec. 3.4 / 4.5, Song et al. 2023
//! Algorithm 2): a one-step student from a trained EDM teacher.
//!
//! The student and its EMA target network start as copies of the teacher's sampling (EMA)
//! weights; per step `n ~ U{0..N-2}` over the teacher's N Karras sigmas, one teacher Heun step
//! without gradient, loss against the target network's output at the next sigma
//! ([`hyperdet_gen::consistency::ConsistencyConfig::distillation_loss`]); the target follows the
//! student with `mu = consistency.ema` (Song et al.: 0.95). Seeded like the other loops; the
//! checkpoint (groups `student`, `target`, `optim`) is written atomically and a resumed run
//! continues bit-identically. The student samples in one step, `f(smax z, smax)` (NFE 1), or
//! with `sample.taus` in 1 + taus steps.

use anyhow::{Context, Result, bail};
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use hyperdet_data::Dataset;
use hyperdet_data::hash::fnv1a_hex;
use hyperdet_gen::consistency::ConsistencyConfig;
use hyperdet_gen::unet::ViewNets;
use hyperdet_gen::views::training_batch;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::config::{Formulation, GenConfig, GenTrain};
use super::data::load_frames;
use super::train::{checkpoint_path, gather, init_net, load_sampler, load_weights, view_indices};
use crate::run::checkpoint::{self, Checkpoint};
use crate::run::optim::{AdamState, step};
use crate::run::seed::touch;
use crate::run::train_loop::{LoopPlan, StepReport, finite_loss, train_loop};

/// The checkpoint groups of a distillation run.
pub const STUDENT_GROUP: &str = "student";
pub const TARGET_GROUP: &str = "target";
pub const OPTIM_GROUP: &str = "optim";

/// The consistency model's settings (sigma_data, sigma_min, sigma_max and rho are the
/// teacher's EDM constants).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencySection {
    /// N: the teacher's Karras sigmas the distillation steps between (paper: 40).
    pub steps: usize,
    /// EMA rate of the target network (Song et al. CD: 0.95).
    pub ema: f64,
}

impl Default for ConsistencySection {
    fn default() -> Self {
        Self {
            steps: 40,
            ema: 0.95,
        }
    }
}

/// How the student samples.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StudentSample {
    /// Intermediate sigmas of multi-step consistency sampling (decreasing, inside
    /// (sigma_min, sigma_max)); empty: one step (NFE 1).
    pub taus: Vec<f64>,
}

/// A distillation experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistillConfig {
    /// Run name; outputs go to `<out_dir>/<name>/`.
    pub name: String,
    #[serde(default = "default_out")]
    pub out_dir: PathBuf,
    /// The teacher's generator config (EDM; its data, views, network and constants are used).
    /// A relative path is relative to this config file's directory.
    pub teacher: PathBuf,
    /// The teacher's checkpoint (default: its run's `checkpoint.hdck`).
    #[serde(default)]
    pub teacher_checkpoint: Option<PathBuf>,
    #[serde(default)]
    pub consistency: ConsistencySection,
    /// Optimiser settings of the student (`ema` is unused: the target network's rate is
    /// `consistency.ema`).
    pub train: GenTrain,
    #[serde(default)]
    pub sample: StudentSample,
    /// Where to compute (default: the teacher config's `device`, else `cpu`); `--device`
    /// overrides it. Not part of the student's identity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<crate::device::DeviceChoice>,
}

fn default_out() -> PathBuf {
    "runs".into()
}

/// A distillation config with its teacher resolved.
#[derive(Debug, Clone)]
pub struct Distill {
    pub cfg: DistillConfig,
    /// The teacher's config (with `--data` / `--out-dir` overrides applied).
    pub teacher: GenConfig,
    pub teacher_checkpoint: PathBuf,
}

impl DistillConfig {
    /// Whether a TOML text is a distillation config (it names a teacher).
    pub fn is_distill(text: &str) -> bool {
        toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("teacher"))
    }

    pub fn check(&self) -> Result<()> {
        crate::det::config::check_name(&self.name)?;
        if self.consistency.steps < 2 {
            bail!("consistency.steps must be at least 2");
        }
        if !(0.0..1.0).contains(&self.consistency.ema) {
            bail!("consistency.ema must be in [0, 1)");
        }
        self.train.check()
    }
}

impl Distill {
    /// Reads a distillation config and its teacher's; `data` / `out_dir` override the teacher's
    /// `data.root` and both runs' `out_dir`.
    pub fn load(path: &Path, data: Option<&Path>, out_dir: Option<&Path>) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let mut cfg: DistillConfig =
            toml::from_str(&text).with_context(|| format!("config {}", path.display()))?;
        cfg.check()
            .with_context(|| format!("config {}", path.display()))?;
        let tpath = if cfg.teacher.is_relative() {
            path.parent().unwrap_or(Path::new(".")).join(&cfg.teacher)
        } else {
            cfg.teacher.clone()
        };
        let mut teacher =
            GenConfig::load(&tpath).with_context(|| format!("teacher of {}", path.display()))?;
        if teacher.formulation != Formulation::Edm {
            bail!(
                "config {}: teacher {} is a {} model; consistency distillation needs an EDM teacher",
                path.display(),
                tpath.display(),
                teacher.formulation.name()
            );
        }
        if let Some(d) = data {
            teacher.data.root = d.to_path_buf();
        }
        if let Some(o) = out_dir {
            teacher.out_dir = o.to_path_buf();
            cfg.out_dir = o.to_path_buf();
        }
        let teacher_checkpoint = cfg
            .teacher_checkpoint
            .clone()
            .unwrap_or_else(|| checkpoint_path(&teacher.run_dir()));
        Ok(Self {
            cfg,
            teacher,
            teacher_checkpoint,
        })
    }

    pub fn run_dir(&self) -> PathBuf {
        self.cfg.out_dir.join(&self.cfg.name)
    }

    /// The consistency constants: the teacher's EDM constants with this run's N and EMA.
    pub fn consistency(&self) -> ConsistencyConfig {
        self.teacher
            .edm
            .consistency(self.cfg.consistency.ema)
            .with_steps(self.cfg.consistency.steps)
    }

    /// The student's checkpoint.
    pub fn checkpoint(&self) -> PathBuf {
        checkpoint_path(&self.run_dir())
    }

    /// What the student's weights depend on: the teacher's training identity and checkpoint
    /// bytes, the consistency settings and training.
    pub fn identity(&self) -> Result<serde_json::Value> {
        let bytes = std::fs::read(&self.teacher_checkpoint).with_context(|| {
            format!(
                "reading teacher checkpoint {} (train the teacher first: hyperdet train-gen <TEACHER_CONFIG>)",
                self.teacher_checkpoint.display()
            )
        })?;
        Ok(serde_json::json!({
            "teacher": self.teacher.training_identity()?,
            "teacher_checkpoint": fnv1a_hex(&bytes),
            "consistency": self.cfg.consistency,
            "train": self.cfg.train,
        }))
    }

    /// The student's network (no autodiff) from its checkpoint.
    pub fn load_student(&self, device: &Device) -> Result<ViewNets> {
        let path = self.checkpoint();
        if !path.exists() {
            bail!(
                "student checkpoint {} does not exist (distill it: hyperdet distill <CONFIG>)",
                path.display()
            );
        }
        let ck = Checkpoint::read(&path)?;
        ck.check_config(&self.identity()?, &path)?;
        let net = init_net(&self.teacher, device)?;
        Ok(ck.load_module(STUDENT_GROUP, net)?.valid())
    }
}

/// Options of one [`distill`] call.
#[derive(Debug, Clone, Default)]
pub struct DistillOptions {
    pub resume: bool,
    pub stop_after_steps: Option<usize>,
    pub quiet: bool,
    /// `--device` (default: the config's `device`, else the teacher's, else the CPU).
    pub device: Option<crate::device::DeviceChoice>,
}

/// What a distillation run did.
#[derive(Debug, Clone)]
pub struct DistillOutcome {
    pub run_dir: PathBuf,
    pub steps: usize,
    pub losses: Vec<(usize, f64)>,
    pub step_ms: Vec<f64>,
    pub student_tensors: Vec<Vec<f32>>,
    pub target_tensors: Vec<Vec<f32>>,
}

/// Distils (or resumes distilling) the teacher of `d` into a one-step student.
pub fn distill(d: &Distill, opts: &DistillOptions) -> Result<DistillOutcome> {
    let tcfg = &d.teacher;
    // The device first: a backend this binary lacks is refused before anything is read.
    let choice = crate::device::DeviceChoice::resolve(opts.device, d.cfg.device.or(tcfg.device));
    let plain = crate::device::open(choice)?;
    if !d.teacher_checkpoint.exists() {
        bail!(
            "teacher checkpoint {} does not exist (train the teacher first: hyperdet train-gen <TEACHER_CONFIG>)",
            d.teacher_checkpoint.display()
        );
    }
    let ds = Dataset::open(&tcfg.data.root)
        .with_context(|| format!("opening dataset {}", tcfg.data.root.display()))?;
    // Said once the inputs are read, so that bad input is the one line of its error.
    if !opts.quiet {
        eprintln!("device {}", crate::device::describe(choice, &plain));
    }
    let run = d.run_dir();
    std::fs::create_dir_all(&run).with_context(|| format!("creating {}", run.display()))?;
    hyperdet_data::atomic::write_atomic(
        &run.join("config.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "distill": d.cfg, "teacher": tcfg
        }))?
        .as_bytes(),
    )?;
    let identity = d.identity()?;
    let device = plain.clone().autodiff();
    // The teacher's sampling weights, off the graph.
    let teacher = load_sampler(tcfg, &d.teacher_checkpoint, &plain)?;
    // Student = teacher's weights on the autodiff device; target = the same, off the graph.
    let student = load_weights(tcfg, &d.teacher_checkpoint, &device)?;
    touch(&student);
    let target = student.valid();
    let mut tokens = ds.split_keyframes(&tcfg.data.train_split)?;
    if let Some(n) = tcfg.data.max_train_frames {
        tokens.truncate(n);
    }
    if tokens.is_empty() {
        bail!("split {:?} has no keyframes", tcfg.data.train_split);
    }
    let t0 = Instant::now();
    let frames = load_frames(&ds, &tokens, &tcfg.data, true)?;
    let clouds: Vec<_> = frames.iter().map(|f| &f.cloud).collect();
    let views = training_batch(&clouds, tcfg.target, &tcfg.views)?;
    drop(frames);
    if !opts.quiet {
        eprintln!(
            "{} training keyframes loaded and projected in {:.1} s",
            tokens.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    let n = tokens.len();
    let t = &d.cfg.train;
    let total = t.steps;
    let ck_path = d.checkpoint();
    let plan = LoopPlan {
        name: &d.cfg.name,
        samples: n,
        batch_size: t.batch_size.min(n),
        total_steps: total,
        seed: t.seed,
        checkpoint_every: t.checkpoint_every,
        run: &run,
        checkpoint: &ck_path,
        epochs: false,
        resume: opts.resume,
        stop_after_steps: opts.stop_after_steps,
        quiet: opts.quiet,
    };
    let cm = d.consistency();
    let edm = tcfg.edm.edm();
    let optim = t.optimizer();
    let mut losses = Vec::new();
    let ((student, target, _), out) = train_loop(
        &plan,
        &identity,
        (student, target, AdamState::default()),
        |(student, target, _), ck| {
            Ok((
                ck.load_module(STUDENT_GROUP, student)?,
                ck.load_module(TARGET_GROUP, target)?,
                ck.adam(OPTIM_GROUP)?,
            ))
        },
        |(student, target, mut state), mut b| {
            let step_no = b.pos.step;
            let x0 = gather(&views.target, b.indices, &device);
            let cond = gather(&views.condition, b.indices, &device);
            let l = cm
                .distillation_loss(
                    &edm,
                    &teacher,
                    &student,
                    &target,
                    x0,
                    cond,
                    &view_indices(b.indices.len()),
                    &mut b.rng,
                )
                .with_context(|| format!("step {step_no}"))?;
            let value = finite_loss(&l, step_no, &ck_path)?;
            let grads = GradientsParams::from_grads(l.backward(), &student);
            let (student, lr, _, grad_norm) = step(student, grads, &mut state, &optim, total);
            let target = crate::run::ema::update(target, &student, cm.ema)?;
            losses.push((step_no, value));
            let report = StepReport {
                scalars: vec![
                    ("loss/consistency", value),
                    ("train/lr", lr),
                    ("train/grad_norm", grad_norm),
                ],
                message: Some(format!("{} loss {value:.4}", d.cfg.name)),
            };
            Ok(((student, target, state), Some(report)))
        },
        |(student, target, state), pos| {
            Checkpoint::new(&identity, pos)
                .with_module(STUDENT_GROUP, student)
                .with_module(TARGET_GROUP, target)
                .with_adam(OPTIM_GROUP, state)
        },
    )?;
    let flat = |m: &ViewNets| {
        checkpoint::module_tensors(m)
            .into_iter()
            .map(|f| f.data)
            .collect()
    };
    Ok(DistillOutcome {
        run_dir: run,
        steps: out.pos.step,
        losses,
        step_ms: out.step_ms,
        student_tensors: flat(&student),
        target_tensors: flat(&target),
    })
}
