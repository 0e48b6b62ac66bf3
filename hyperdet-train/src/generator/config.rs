//! The generator experiment config (`hyperdet train-gen <CONFIG.toml>`, `hyperdet enhance`):
//! data, views, target setting, network, formulation, training, sampling, recovery, quality.
//! Every table rejects unknown keys; [`GenConfig::load`] checks every value and names the key
//! at fault. CPU configs shrink resolution, channels and steps here, never in code; the paper's
//! settings are the defaults (`experiments/gen_paper.toml` spells them out).

use anyhow::{Context, Result, bail};
use hyperdet_data::refine::{RefineConfig, TargetConfig};
use hyperdet_gen::consistency::ConsistencyConfig;
use hyperdet_gen::edm::EdmConfig;
use hyperdet_gen::flow::FlowConfig;
use hyperdet_gen::quality::QualityConfig;
use hyperdet_gen::recovery::RecoveryConfig;
use hyperdet_gen::unet::UNetConfig;
use hyperdet_gen::views::{TargetSetting, ViewConfig};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::run::optim::AdamOneCycle;

/// Where the keyframes come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenData {
    /// Dataset root (relative paths are relative to the working directory).
    pub root: PathBuf,
    #[serde(default = "default_train")]
    pub train_split: String,
    #[serde(default = "default_val")]
    pub val_split: String,
    /// A refinement cache with pseudo-radar targets (`hyperdet refine`, without
    /// `--no-targets`): its whole key must equal this dataset, `refine` and `targets`. Keyframes
    /// it does not list are refined (and their targets built) on the fly.
    #[serde(default)]
    pub cache: Option<PathBuf>,
    /// Refinement parameters (defaults: the paper's).
    #[serde(default)]
    pub refine: RefineConfig,
    /// Pseudo-radar target parameters (defaults: the paper's).
    #[serde(default)]
    pub targets: TargetConfig,
    /// Train on at most this many keyframes of the training split (the first ones).
    #[serde(default)]
    pub max_train_frames: Option<usize>,
}

fn default_train() -> String {
    "train".into()
}
fn default_val() -> String {
    "val".into()
}

/// The UNet (`hyperdet_gen::unet::UNetConfig`, every field; defaults: the paper's network).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetSection {
    pub base_channels: usize,
    pub channel_mult: Vec<usize>,
    pub res_blocks: usize,
    pub attention_levels: Vec<usize>,
    pub mid_attention: bool,
    pub head_channels: usize,
    pub groups: usize,
    pub dropout: f64,
    pub view_embedding: bool,
    pub per_view_networks: bool,
}

impl Default for NetSection {
    fn default() -> Self {
        Self::from(&UNetConfig::paper())
    }
}

impl From<&UNetConfig> for NetSection {
    fn from(c: &UNetConfig) -> Self {
        Self {
            base_channels: c.base_channels,
            channel_mult: c.channel_mult.clone(),
            res_blocks: c.res_blocks,
            attention_levels: c.attention_levels.clone(),
            mid_attention: c.mid_attention,
            head_channels: c.head_channels,
            groups: c.groups,
            dropout: c.dropout,
            view_embedding: c.view_embedding,
            per_view_networks: c.per_view_networks,
        }
    }
}

impl NetSection {
    pub fn unet(&self) -> UNetConfig {
        UNetConfig::new()
            .with_base_channels(self.base_channels)
            .with_channel_mult(self.channel_mult.clone())
            .with_res_blocks(self.res_blocks)
            .with_attention_levels(self.attention_levels.clone())
            .with_mid_attention(self.mid_attention)
            .with_head_channels(self.head_channels)
            .with_groups(self.groups)
            .with_dropout(self.dropout)
            .with_view_embedding(self.view_embedding)
            .with_per_view_networks(self.per_view_networks)
    }
}

/// The generative formulation the network is trained under.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Formulation {
    /// EDM diffusion (Karras et al. 2022): Heun sampling, NFE = 2 steps - 1.
    Edm,
    /// Flow matching (OT path): Euler sampling, NFE = steps.
    Flow,
}

impl Formulation {
    pub fn name(self) -> &'static str {
        match self {
            Formulation::Edm => "edm",
            Formulation::Flow => "flow",
        }
    }
}

/// EDM's constants (`hyperdet_gen::edm::EdmConfig`; defaults EDM's and the paper's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EdmSection {
    pub sigma_data: f64,
    pub p_mean: f64,
    pub p_std: f64,
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub rho: f64,
    /// Sampling steps N (paper: 40, NFE 79).
    pub steps: usize,
}

impl Default for EdmSection {
    fn default() -> Self {
        let e = EdmConfig::new();
        Self {
            sigma_data: e.sigma_data,
            p_mean: e.p_mean,
            p_std: e.p_std,
            sigma_min: e.sigma_min,
            sigma_max: e.sigma_max,
            rho: e.rho,
            steps: e.steps,
        }
    }
}

impl EdmSection {
    pub fn edm(&self) -> EdmConfig {
        EdmConfig::new()
            .with_sigma_data(self.sigma_data)
            .with_p_mean(self.p_mean)
            .with_p_std(self.p_std)
            .with_sigma_min(self.sigma_min)
            .with_sigma_max(self.sigma_max)
            .with_rho(self.rho)
            .with_steps(self.steps)
    }

    /// The consistency constants that share this teacher's schedule (distillation).
    pub fn consistency(&self, ema: f64) -> ConsistencyConfig {
        ConsistencyConfig::new()
            .with_sigma_data(self.sigma_data)
            .with_sigma_min(self.sigma_min)
            .with_sigma_max(self.sigma_max)
            .with_rho(self.rho)
            .with_steps(self.steps)
            .with_ema(ema)
    }
}

/// Flow matching's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowSection {
    /// Euler steps N (NFE = N).
    pub steps: usize,
}

impl Default for FlowSection {
    fn default() -> Self {
        Self { steps: 40 }
    }
}

impl FlowSection {
    pub fn flow(&self) -> FlowConfig {
        FlowConfig::new().with_steps(self.steps)
    }
}

/// Training: Adam with decoupled weight decay and a one-cycle schedule (the shared optimiser
/// of `run::optim`), EMA weights for sampling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenTrain {
    /// Optimiser steps in all.
    pub steps: usize,
    /// Keyframes per step (each gives three views: 3 x batch_size images).
    pub batch_size: usize,
    #[serde(default = "default_lr")]
    pub lr: f64,
    #[serde(default)]
    pub weight_decay: f64,
    #[serde(default = "default_div")]
    pub div_factor: f64,
    #[serde(default = "default_pct")]
    pub pct_start: f64,
    /// Adam beta1 (held constant: both ends of the one-cycle range).
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    /// EMA decay of the sampling weights; the effective decay at step k is
    /// `min(ema, (1 + k) / (10 + k))` so short runs are not dominated by the initial weights.
    #[serde(default = "default_ema")]
    pub ema: f64,
    #[serde(default)]
    pub seed: u64,
    /// Write a checkpoint every this many steps (and at the end).
    #[serde(default = "default_ckpt")]
    pub checkpoint_every: usize,
}

fn default_lr() -> f64 {
    1e-4
}
fn default_div() -> f64 {
    10.0
}
fn default_pct() -> f64 {
    0.05
}
fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_clip() -> f64 {
    1.0
}
fn default_ema() -> f64 {
    0.999
}
fn default_ckpt() -> usize {
    100
}

impl GenTrain {
    pub fn optimizer(&self) -> AdamOneCycle {
        AdamOneCycle {
            lr: self.lr,
            weight_decay: self.weight_decay,
            div_factor: self.div_factor,
            pct_start: self.pct_start,
            moms: [self.beta1, self.beta1],
            beta2: self.beta2,
            grad_clip: self.grad_clip,
        }
    }

    /// Checks every value; the error names the key (`train.<field>`).
    pub fn check(&self) -> Result<()> {
        let t = self;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if t.steps == 0 || t.batch_size == 0 {
            bail!("train.steps and train.batch_size must be positive");
        }
        if !pos(t.lr) || !pos(t.div_factor) || !pos(t.grad_clip) {
            bail!("train.lr, train.div_factor and train.grad_clip must be positive");
        }
        if !(t.weight_decay.is_finite() && t.weight_decay >= 0.0) {
            bail!("train.weight_decay must be finite and non-negative");
        }
        if !(t.pct_start > 0.0 && t.pct_start < 1.0) {
            bail!("train.pct_start must be in (0, 1)");
        }
        if !(t.beta1 > 0.0 && t.beta1 < 1.0 && t.beta2 > 0.0 && t.beta2 < 1.0) {
            bail!("train.beta1 and train.beta2 must be in (0, 1)");
        }
        if !(0.0..1.0).contains(&t.ema) {
            bail!("train.ema must be in [0, 1), got {}", t.ema);
        }
        if t.checkpoint_every == 0 {
            bail!("train.checkpoint_every must be positive");
        }
        Ok(())
    }

    /// The EMA decay used after `step` optimiser steps.
    pub fn ema_at(&self, step: usize) -> f64 {
        self.ema.min((1.0 + step as f64) / (10.0 + step as f64))
    }
}

/// Sampling (`hyperdet enhance`, the evaluation at the end of training).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SampleSection {
    /// Seed of the initial noise (per keyframe: `ChaCha8(seed)` on the keyframe's index).
    pub seed: u64,
    /// Keyframes sampled together (3 x images per network evaluation).
    pub batch_size: usize,
    /// Sample with the EMA weights (else the raw weights).
    pub use_ema: bool,
    /// Evaluate (Table 3 metrics) on at most this many validation keyframes after training.
    pub eval_frames: Option<usize>,
}

impl Default for SampleSection {
    fn default() -> Self {
        Self {
            seed: 0,
            batch_size: 4,
            use_ema: true,
            eval_frames: None,
        }
    }
}

/// A generator experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenConfig {
    /// Run name; outputs go to `<out_dir>/<name>/`.
    pub name: String,
    #[serde(default = "default_out")]
    pub out_dir: PathBuf,
    pub data: GenData,
    #[serde(default)]
    pub views: ViewConfig,
    /// Which points of `P_tar` the target views hold (paper: foreground + radar).
    #[serde(default)]
    pub target: TargetSetting,
    #[serde(default)]
    pub net: NetSection,
    pub formulation: Formulation,
    #[serde(default)]
    pub edm: EdmSection,
    #[serde(default)]
    pub flow: FlowSection,
    pub train: GenTrain,
    #[serde(default)]
    pub sample: SampleSection,
    #[serde(default)]
    pub recovery: RecoveryConfig,
    #[serde(default)]
    pub quality: QualityConfig,
    /// Where to compute (`cpu`, `wgpu`, `cuda`; default `cpu`); `--device` overrides it. Not
    /// part of the training identity: a run may resume on another device.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<crate::device::DeviceChoice>,
}

fn default_out() -> PathBuf {
    "runs".into()
}

impl GenConfig {
    pub fn from_toml(text: &str, source: &str) -> Result<Self> {
        let cfg: Self = toml::from_str(text).with_context(|| format!("config {source}"))?;
        cfg.check().with_context(|| format!("config {source}"))?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks every value; the error names the key.
    pub fn check(&self) -> Result<()> {
        crate::det::config::check_name(&self.name)?;
        self.data
            .refine
            .check()
            .map_err(|e| anyhow::anyhow!("data.refine: {e}"))?;
        self.data
            .targets
            .check()
            .map_err(|e| anyhow::anyhow!("data.targets: {e}"))?;
        self.views
            .check()
            .map_err(|e| anyhow::anyhow!("views: {e}"))?;
        let unet = self.net.unet();
        unet.validate().map_err(|e| anyhow::anyhow!("net: {e}"))?;
        let m = unet.resolution_multiple();
        if !self.views.resolution.is_multiple_of(m) {
            bail!(
                "views.resolution = {} must be a multiple of {m} (2^(levels - 1) for net.channel_mult of {} levels)",
                self.views.resolution,
                unet.levels()
            );
        }
        let e = &self.edm;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(e.sigma_data) || !pos(e.sigma_min) || !pos(e.rho) || !pos(e.p_std) {
            bail!("edm.sigma_data, edm.sigma_min, edm.rho and edm.p_std must be positive");
        }
        if !(e.sigma_max.is_finite() && e.sigma_max > e.sigma_min) {
            bail!(
                "edm.sigma_max = {} must exceed edm.sigma_min = {}",
                e.sigma_max,
                e.sigma_min
            );
        }
        if !e.p_mean.is_finite() {
            bail!("edm.p_mean must be finite");
        }
        if e.steps < 1 {
            bail!("edm.steps must be at least 1");
        }
        if self.flow.steps < 1 {
            bail!("flow.steps must be at least 1");
        }
        self.train.check()?;
        if self.sample.batch_size == 0 {
            bail!("sample.batch_size must be positive");
        }
        self.recovery
            .check()
            .map_err(|e| anyhow::anyhow!("recovery: {e}"))?;
        self.quality
            .check()
            .map_err(|e| anyhow::anyhow!("quality: {e}"))?;
        Ok(())
    }

    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }

    /// What the trained weights depend on (the checkpoint's config): data (less the cache
    /// path, whose key is checked anyway), views, target, network, formulation, EDM's training
    /// constants and training. Sampling, recovery and quality settings are left out, so a sweep
    /// over them reuses one trained network.
    pub fn training_identity(&self) -> Result<serde_json::Value> {
        let mut data = serde_json::to_value(&self.data)?;
        if let Some(m) = data.as_object_mut() {
            m.remove("cache");
        }
        let mut edm = serde_json::to_value(&self.edm)?;
        if let Some(m) = edm.as_object_mut() {
            m.remove("steps");
        }
        Ok(serde_json::json!({
            "data": data,
            "views": self.views,
            "target": self.target,
            "net": self.net,
            "formulation": self.formulation,
            "edm": if self.formulation == Formulation::Edm { edm } else { serde_json::Value::Null },
            "train": self.train,
        }))
    }

    /// The formulation with its constants: what trains (its loss) and samples.
    pub fn formulation(&self) -> hyperdet_gen::formulation::Formulation {
        use hyperdet_gen::formulation::Formulation as F;
        match self.formulation {
            Formulation::Edm => F::Edm(self.edm.edm()),
            Formulation::Flow => F::Flow(self.flow.flow()),
        }
    }

    /// Network evaluations per keyframe view for one sample.
    pub fn nfe(&self) -> usize {
        self.formulation().nfe()
    }
}
