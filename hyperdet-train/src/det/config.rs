//! The detector experiment config (`hyperdet train-det <CONFIG.toml>`): data, model, training,
//! augmentation, evaluation. Every table rejects unknown keys; [`ExperimentConfig::load`]
//! checks every value and names the key at fault.

use anyhow::{Context, Result, bail};
use hyperdet_data::refine::RefineConfig;
use hyperdet_det::augment::copy_paste::CopyPasteConfig;
use hyperdet_det::eval::Protocol;
use hyperdet_det::model::DetectorConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which radar cloud the detector sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    /// Each radar's keyframe sweep, in the keyframe ego frame (Table 1 "single sweep").
    SingleSweep,
    /// Accumulated, cross-sensor validated, Doppler-compensated (Table 1 "refined").
    Refined,
    /// The hyper cloud `P^ = P~ (+) F^`: refined returns plus generated foreground, read from
    /// the enhanced-cloud cache `data.enhanced` (`hyperdet enhance`; Table 1 "+ diffusion",
    /// "+ flow matching").
    Hyper,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Dataset root (relative paths are relative to the working directory).
    pub root: PathBuf,
    #[serde(default = "default_train")]
    pub train_split: String,
    #[serde(default = "default_val")]
    pub val_split: String,
    pub input: InputKind,
    /// A refinement cache written by `hyperdet refine` (refined input only). Its key must match
    /// this dataset and `refine` (an error naming both keys otherwise); keyframes it does not
    /// list are refined on the fly; a corrupt listed entry is an error (docs/cache.md).
    #[serde(default)]
    pub cache: Option<PathBuf>,
    /// The enhanced-cloud cache of the hyper input (`hyperdet enhance --out DIR`, one per
    /// split or one holding both): its source refinement must equal this dataset and
    /// `refine`; a keyframe it does not list is an error naming the command that writes it.
    #[serde(default)]
    pub enhanced: Option<PathBuf>,
    /// Refinement parameters for the refined and hyper inputs (defaults: the paper's).
    #[serde(default)]
    pub refine: RefineConfig,
    /// Use at most this many keyframes of the training split (the first ones).
    #[serde(default)]
    pub max_train_frames: Option<usize>,
    /// Ground-truth boxes need at least this many LiDAR + radar points to be trained on.
    #[serde(default = "default_min_points")]
    pub min_box_points: i64,
}

fn default_train() -> String {
    "train".into()
}
fn default_val() -> String {
    "val".into()
}
fn default_min_points() -> i64 {
    1
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch_size: usize,
    /// One-cycle peak learning rate.
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Decoupled weight decay.
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
    #[serde(default = "default_div")]
    pub div_factor: f64,
    #[serde(default = "default_pct")]
    pub pct_start: f64,
    /// Adam beta1 cycles between these (start/end of warm-up).
    #[serde(default = "default_moms")]
    pub moms: [f64; 2],
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    /// Global gradient-norm clip.
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    #[serde(default)]
    pub seed: u64,
    /// Write a checkpoint every this many steps (and at every epoch end).
    #[serde(default = "default_ckpt")]
    pub checkpoint_every: usize,
}

impl TrainConfig {
    /// The optimiser settings of this section.
    pub fn optimizer(&self) -> crate::run::optim::AdamOneCycle {
        crate::run::optim::AdamOneCycle {
            lr: self.lr,
            weight_decay: self.weight_decay,
            div_factor: self.div_factor,
            pct_start: self.pct_start,
            moms: self.moms,
            beta2: self.beta2,
            grad_clip: self.grad_clip,
        }
    }
}

fn default_lr() -> f64 {
    1e-3
}
fn default_wd() -> f64 {
    0.01
}
fn default_div() -> f64 {
    10.0
}
fn default_pct() -> f64 {
    0.4
}
fn default_moms() -> [f64; 2] {
    [0.95, 0.85]
}
fn default_beta2() -> f64 {
    0.99
}
fn default_clip() -> f64 {
    10.0
}
fn default_ckpt() -> usize {
    200
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Ground-truth copy-paste (objects per class from `copy_paste.per_class`, indexed by the
    /// flattened class groups).
    #[serde(default)]
    pub copy_paste: Option<CopyPasteConfig>,
    /// Objects need this many radar points to enter the database.
    #[serde(default = "default_db_min")]
    pub db_min_points: usize,
    /// Random flip across the x axis (y -> -y) with probability 0.5.
    #[serde(default)]
    pub flip: bool,
    /// Uniform global rotation in +-this many degrees.
    #[serde(default)]
    pub rotate_deg: f64,
    /// Uniform global scaling in `[lo, hi]`.
    #[serde(default)]
    pub scale: Option<[f64; 2]>,
}

fn default_db_min() -> usize {
    1
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            copy_paste: None,
            db_min_points: 1,
            flip: false,
            rotate_deg: 0.0,
            scale: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSection {
    /// `truckscenes-50m` (the paper's), `truckscenes` (both score global-frame boxes) or
    /// `omnihd` (keyframe ego-frame boxes, mAP / ODS; `detect` then writes ego-frame boxes).
    #[serde(default = "default_protocol")]
    pub protocol: Protocol,
    /// Evaluate on this split at the end (default: `data.val_split`).
    #[serde(default)]
    pub split: Option<String>,
}

fn default_protocol() -> Protocol {
    Protocol::TruckScenes50m
}

impl Default for EvalSection {
    fn default() -> Self {
        Self {
            protocol: default_protocol(),
            split: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Run name; outputs go to `<out_dir>/<name>/`.
    pub name: String,
    #[serde(default = "default_out")]
    pub out_dir: PathBuf,
    pub data: DataConfig,
    pub model: DetectorConfig,
    pub train: TrainConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub eval: EvalSection,
    /// Where to compute (`cpu`, `wgpu`, `cuda`; default `cpu`); `--device` overrides it. Not
    /// part of the checkpoint key: a run may resume on another device ([`crate::device`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<crate::device::DeviceChoice>,
}

fn default_out() -> PathBuf {
    "runs".into()
}

/// A run name: non-empty ASCII letters, digits, `-`, `_`, `.` (it names a directory).
pub fn check_name(name: &str) -> Result<()> {
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        bail!("name: {name:?} must be non-empty ASCII letters, digits, - _ .");
    }
    Ok(())
}

impl ExperimentConfig {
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

    pub fn check(&self) -> Result<()> {
        check_name(&self.name)?;
        self.model.validate()?;
        self.data
            .refine
            .check()
            .map_err(|e| anyhow::anyhow!("data.refine: {e}"))?;
        let t = &self.train;
        if t.epochs == 0 || t.batch_size == 0 {
            bail!("train.epochs and train.batch_size must be positive");
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(t.lr) || !pos(t.div_factor) || !pos(t.grad_clip) {
            bail!("train.lr, train.div_factor and train.grad_clip must be positive");
        }
        if !(t.weight_decay.is_finite() && t.weight_decay >= 0.0) {
            bail!("train.weight_decay must be finite and non-negative");
        }
        if !(t.pct_start > 0.0 && t.pct_start < 1.0) {
            bail!("train.pct_start must be in (0, 1)");
        }
        if t.moms
            .iter()
            .chain([&t.beta2])
            .any(|m| !(*m > 0.0 && *m < 1.0))
        {
            bail!("train.moms and train.beta2 must be in (0, 1)");
        }
        if t.checkpoint_every == 0 {
            bail!("train.checkpoint_every must be positive");
        }
        let a = &self.augment;
        if !(a.rotate_deg.is_finite() && (0.0..=180.0).contains(&a.rotate_deg)) {
            bail!("augment.rotate_deg must be in [0, 180]");
        }
        if let Some([lo, hi]) = a.scale
            && !(lo > 0.0 && lo <= hi && hi.is_finite())
        {
            bail!("augment.scale must be [lo, hi] with 0 < lo <= hi");
        }
        if let Some(cp) = &a.copy_paste {
            let n = self.model.class_groups.iter().map(Vec::len).sum::<usize>();
            if cp.per_class.len() > n {
                bail!(
                    "augment.copy_paste.per_class has {} entries for {n} training classes",
                    cp.per_class.len()
                );
            }
        }
        match (self.data.input, &self.data.enhanced) {
            (InputKind::Hyper, None) => bail!(
                "data.enhanced: the hyper input needs the enhanced-cloud cache (hyperdet enhance <GEN_CONFIG> --split <S> --out <DIR>)"
            ),
            (InputKind::SingleSweep | InputKind::Refined, Some(_)) => bail!(
                "data.enhanced is only read by data.input = \"hyper\" (this config's input is {:?})",
                self.data.input
            ),
            _ => {}
        }
        if self.data.min_box_points < 0 {
            bail!("data.min_box_points must be >= 0");
        }
        Ok(())
    }

    /// The config as the checkpoint key sees it: everything but `device` (which changes where
    /// the run computes, not what).
    pub fn key_json(&self) -> Result<serde_json::Value> {
        let mut key = self.clone();
        key.device = None;
        Ok(serde_json::to_value(&key)?)
    }

    /// The device choice of a command: its `--device` flag, else this config's `device`, else
    /// `cpu`.
    pub fn device_choice(
        &self,
        flag: Option<crate::device::DeviceChoice>,
    ) -> crate::device::DeviceChoice {
        crate::device::DeviceChoice::resolve(flag, self.device)
    }

    /// The run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }
}
