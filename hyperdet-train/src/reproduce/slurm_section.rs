//! The `[slurm]` section of an experiment file: the resources of the jobs of `--executor
//! slurm` per stage kind (docs/reproduce.md), read with the experiment
//! ([`super::experiment`]), used by the executor ([`super::slurm`]).

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// The stage kinds a `[slurm.<kind>]` table may name (`tables`: the last job).
pub const KINDS: [&str; 9] = [
    "dataset",
    "quality",
    "refine",
    "train-gen",
    "distill",
    "enhance",
    "train-det",
    "infer",
    "tables",
];

/// The name of the last job in `--slurm-job`.
pub const TABLES_JOB: &str = "tables";

/// The resources of one stage kind's jobs; unset fields fall back to `[slurm]`'s, then to the
/// kind's defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// `--partition`.
    #[serde(default)]
    pub partition: Option<String>,
    /// `--account`.
    #[serde(default)]
    pub account: Option<String>,
    /// `--time` (Slurm's forms: `MM`, `HH:MM:SS`, `D-HH:MM:SS`).
    #[serde(default)]
    pub time: Option<String>,
    /// `--mem` (per node: `64G`, `4000M`).
    #[serde(default)]
    pub mem: Option<String>,
    /// `--cpus-per-task`, also the job's `RAYON_NUM_THREADS`.
    #[serde(default)]
    pub cpus: Option<u32>,
    /// `--gres=gpu:N` (0: none).
    #[serde(default)]
    pub gpus: Option<u32>,
    /// More `sbatch` arguments (`["--qos=long", "--constraint=a100"]`), after `[slurm]`'s.
    #[serde(default)]
    pub extra: Vec<String>,
}

/// The `[slurm]` table of an experiment file: resources for every job, per-kind tables
/// (`[slurm.train-gen]`, ...) over them, and the `--wait` polling interval.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmSection {
    #[serde(default)]
    pub partition: Option<String>,
    #[serde(default)]
    pub account: Option<String>,
    #[serde(default)]
    pub time: Option<String>,
    #[serde(default)]
    pub mem: Option<String>,
    #[serde(default)]
    pub cpus: Option<u32>,
    #[serde(default)]
    pub gpus: Option<u32>,
    #[serde(default)]
    pub extra: Vec<String>,
    /// Seconds between two looks at the queue with `--wait` (default 30).
    #[serde(default)]
    pub poll_s: Option<f64>,
    #[serde(default)]
    pub dataset: Option<Resources>,
    #[serde(default)]
    pub quality: Option<Resources>,
    #[serde(default)]
    pub refine: Option<Resources>,
    #[serde(default, rename = "train-gen")]
    pub train_gen: Option<Resources>,
    #[serde(default)]
    pub distill: Option<Resources>,
    #[serde(default)]
    pub enhance: Option<Resources>,
    #[serde(default, rename = "train-det")]
    pub train_det: Option<Resources>,
    #[serde(default)]
    pub infer: Option<Resources>,
    #[serde(default)]
    pub tables: Option<Resources>,
}

/// A job's resolved resources.
#[derive(Debug, Clone, PartialEq)]
pub struct JobResources {
    pub partition: Option<String>,
    pub account: Option<String>,
    pub time: String,
    pub mem: String,
    pub cpus: u32,
    pub gpus: u32,
    pub extra: Vec<String>,
}

/// The defaults of a stage kind, sized for the paper-scale experiment
/// (`experiments/truckscenes.toml`); `gpu`: the stages compute on a GPU device.
pub fn defaults(kind: &str, gpu: bool) -> JobResources {
    let (cpus, mem, time, uses_gpu) = match kind {
        "dataset" => (4, "16G", "04:00:00", false),
        "quality" => (8, "32G", "08:00:00", false),
        "refine" => (16, "64G", "1-00:00:00", false),
        "train-gen" => (16, "64G", "7-00:00:00", true),
        "distill" => (16, "64G", "3-00:00:00", true),
        "enhance" => (16, "64G", "1-00:00:00", true),
        "train-det" => (16, "64G", "3-00:00:00", true),
        "infer" => (8, "32G", "02:00:00", true),
        _ => (2, "8G", "01:00:00", false),
    };
    JobResources {
        partition: None,
        account: None,
        time: time.into(),
        mem: mem.into(),
        cpus,
        gpus: u32::from(gpu && uses_gpu),
        extra: Vec::new(),
    }
}

fn one_line(what: &str, v: &str) -> Result<()> {
    if v.is_empty() || v.contains(['\n', '\r', '\0']) {
        bail!("{what} must be a non-empty single line, got {v:?}");
    }
    Ok(())
}

impl Resources {
    fn check(&self, ctx: &str) -> Result<()> {
        for (k, v) in [
            ("partition", &self.partition),
            ("account", &self.account),
            ("time", &self.time),
            ("mem", &self.mem),
        ] {
            if let Some(v) = v {
                one_line(&format!("{ctx}.{k}"), v)?;
            }
        }
        if self.cpus == Some(0) {
            bail!("{ctx}.cpus must be at least 1");
        }
        for x in &self.extra {
            one_line(&format!("{ctx}.extra"), x)?;
            if !x.starts_with('-') {
                bail!("{ctx}.extra: {x:?} is not an sbatch option (it starts with -)");
            }
        }
        Ok(())
    }

    fn over(&self, r: &mut JobResources) {
        if let Some(v) = &self.partition {
            r.partition = Some(v.clone());
        }
        if let Some(v) = &self.account {
            r.account = Some(v.clone());
        }
        if let Some(v) = &self.time {
            r.time = v.clone();
        }
        if let Some(v) = &self.mem {
            r.mem = v.clone();
        }
        if let Some(v) = self.cpus {
            r.cpus = v;
        }
        if let Some(v) = self.gpus {
            r.gpus = v;
        }
        r.extra.extend(self.extra.iter().cloned());
    }
}

impl SlurmSection {
    fn common(&self) -> Resources {
        Resources {
            partition: self.partition.clone(),
            account: self.account.clone(),
            time: self.time.clone(),
            mem: self.mem.clone(),
            cpus: self.cpus,
            gpus: self.gpus,
            extra: self.extra.clone(),
        }
    }

    fn kind(&self, kind: &str) -> Option<&Resources> {
        match kind {
            "dataset" => self.dataset.as_ref(),
            "quality" => self.quality.as_ref(),
            "refine" => self.refine.as_ref(),
            "train-gen" => self.train_gen.as_ref(),
            "distill" => self.distill.as_ref(),
            "enhance" => self.enhance.as_ref(),
            "train-det" => self.train_det.as_ref(),
            "infer" => self.infer.as_ref(),
            "tables" => self.tables.as_ref(),
            _ => None,
        }
    }

    /// Checks every value (the keys are checked when the file is read).
    pub fn check(&self) -> Result<()> {
        self.common().check("slurm")?;
        for k in KINDS {
            if let Some(r) = self.kind(k) {
                r.check(&format!("slurm.{k}"))?;
            }
        }
        if let Some(p) = self.poll_s
            && !(p.is_finite() && p > 0.0)
        {
            bail!("slurm.poll_s must be a positive number of seconds");
        }
        Ok(())
    }

    /// The resources of a job of `kind`: the kind's defaults, then `[slurm]`, then
    /// `[slurm.<kind>]`.
    pub fn resources(&self, kind: &str, gpu: bool) -> JobResources {
        let mut r = defaults(kind, gpu);
        self.common().over(&mut r);
        if let Some(k) = self.kind(kind) {
            k.over(&mut r);
        }
        r
    }
}
