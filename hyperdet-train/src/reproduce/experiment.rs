//! The experiment file of `hyperdet reproduce` (`experiments/smoke.toml` and friends): the
//! dataset, the shared refinement / target / quality parameters, the generator, distillation
//! and detector settings (the same tables as their own commands' configs, less the paths the
//! runner fills in), which rows of Tables 1 and 3 to produce, and `[[sweep]]` ablations.
//! Unknown keys are errors naming the key; sweep keys are dotted paths into this file.

use anyhow::{Context, Result, bail};
use hyperdet_data::refine::{QualityConfig, RefineConfig, TargetConfig};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use toml::{Table, Value};

/// Where the data comes from: a synthetic world generated on demand, or real data at `root`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSection {
    /// A synthetic world: `smoke`, `mini`, or a preset TOML file (relative to the experiment).
    #[serde(default)]
    pub synth: Option<String>,
    /// On-disk format of the synthetic world: `truckscenes` (default) or `omnihd`.
    #[serde(default)]
    pub format: Option<String>,
    /// Overrides of the preset.
    #[serde(default)]
    pub seed: Option<u64>,
    #[serde(default)]
    pub scenes: Option<usize>,
    #[serde(default)]
    pub keyframes: Option<usize>,
    /// Real data (TruckScenes or OmniHD-Scenes layout); `--data` on the command line wins.
    #[serde(default)]
    pub root: Option<PathBuf>,
    /// Which real dataset `root` holds (for the error that says how to obtain it):
    /// `truckscenes` or `omnihd`.
    #[serde(default)]
    pub kind: Option<String>,
    #[serde(default = "default_train")]
    pub train_split: String,
    #[serde(default = "default_val")]
    pub val_split: String,
}

fn default_train() -> String {
    "train".into()
}
fn default_val() -> String {
    "val".into()
}

/// A detector input of Table 1, or a generator of Table 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Input {
    SingleSweep,
    Refined,
    /// The hyper cloud of the EDM generator (Table 1 "+ diffusion").
    Edm,
    /// The hyper cloud of the flow-matching generator.
    Flow,
    /// The hyper cloud of the one-step consistency student.
    Student,
}

impl Input {
    pub fn name(self) -> &'static str {
        match self {
            Input::SingleSweep => "single_sweep",
            Input::Refined => "refined",
            Input::Edm => "edm",
            Input::Flow => "flow",
            Input::Student => "student",
        }
    }
    /// The column heading of Table 1.
    pub fn heading(self) -> &'static str {
        match self {
            Input::SingleSweep => "single sweep",
            Input::Refined => "refined",
            Input::Edm => "+ diffusion",
            Input::Flow => "+ flow matching",
            Input::Student => "+ 1-step student",
        }
    }
    pub fn is_generated(self) -> bool {
        matches!(self, Input::Edm | Input::Flow | Input::Student)
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table1Section {
    /// Names of `[detector.<NAME>]` tables.
    #[serde(default)]
    pub detectors: Vec<String>,
    #[serde(default)]
    pub inputs: Vec<Input>,
    /// Detector training seeds (`train.seed` of each run): a row trained under several seeds
    /// reports the mean and the standard deviation over them, and says whether it differs from
    /// its reference row beyond the seeds' spread. Empty: one run per row with the detector's
    /// own seed.
    #[serde(default)]
    pub seeds: Vec<u64>,
    /// The inputs whose rows run every seed (default: all); the other rows run the first seed.
    #[serde(default)]
    pub seeded_inputs: Option<Vec<Input>>,
    /// The detectors whose rows run every seed (default: all); the others run the first seed.
    #[serde(default)]
    pub seeded_detectors: Option<Vec<String>>,
}

impl Table1Section {
    /// The seeds of one row: `None` keeps the detector's own `train.seed`.
    pub fn row_seeds(&self, detector: &str, input: Input) -> Vec<Option<u64>> {
        let Some(&first) = self.seeds.first() else {
            return vec![None];
        };
        let all_inputs = self
            .seeded_inputs
            .as_ref()
            .is_none_or(|v| v.contains(&input));
        let all_dets = self
            .seeded_detectors
            .as_ref()
            .is_none_or(|v| v.iter().any(|d| d == detector));
        if all_inputs && all_dets {
            self.seeds.iter().map(|&s| Some(s)).collect()
        } else {
            vec![Some(first)]
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table3Section {
    /// Generators scored on the validation split (`edm`, `flow`, `student`).
    #[serde(default)]
    pub generators: Vec<Input>,
}

/// The deployed pipeline's latency (`hyperdet infer`) for the runtime table.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSection {
    /// The detector (a Table 1 row trained on `input`).
    pub detector: String,
    /// The generator whose hyper cloud the detector was trained on (default `student`).
    #[serde(default = "default_runtime_input")]
    pub input: Input,
    /// Keyframes timed (the first ones of the validation split in time order).
    #[serde(default = "default_runtime_frames")]
    pub max_frames: usize,
    /// The paced run releases keyframe k at k times this many milliseconds (a sensor's keyframe
    /// period; TruckScenes' keyframes come at 2 Hz): its release-to-boxes latency is the
    /// table's headline. A second run releases every keyframe at once (throughput-bound).
    #[serde(default = "default_runtime_period")]
    pub period_ms: f64,
}

fn default_runtime_input() -> Input {
    Input::Student
}
fn default_runtime_frames() -> usize {
    8
}
fn default_runtime_period() -> f64 {
    500.0
}

/// The BEV figure (single sweep / refined / hyper cloud of one validation keyframe).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSection {
    /// Index of the keyframe in the validation split.
    #[serde(default)]
    pub keyframe: usize,
    /// The Table 1 row whose predictions are drawn (red) on the hyper panel, and whose
    /// generator gives the hyper cloud.
    pub detector: String,
    pub input: Input,
    /// Half the side of the square view, m.
    #[serde(default = "default_extent")]
    pub half_extent_m: f32,
}

fn default_extent() -> f32 {
    51.2
}

/// The experiment file as written.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    pub name: String,
    /// What this experiment's tables can and cannot show, in a sentence or two: printed at
    /// the end of the run and under the tables (part of no stage's key).
    #[serde(default)]
    pub note: Option<String>,
    /// Where the content-addressed stage outputs and this experiment's tables go.
    #[serde(default = "default_work")]
    pub work_dir: PathBuf,
    pub dataset: DatasetSection,
    #[serde(default)]
    pub refine: RefineConfig,
    #[serde(default)]
    pub targets: TargetConfig,
    #[serde(default)]
    pub quality: QualityConfig,
    /// A generator config less `name`, `out_dir`, `formulation` and the data paths
    /// (`gen.data` may set `max_train_frames`).
    #[serde(default, rename = "gen")]
    pub generator: Option<Table>,
    /// A distillation config less `name`, `out_dir` and `teacher` (the EDM generator).
    #[serde(default)]
    pub distill: Option<Table>,
    /// Detector configs by name, less `name`, `out_dir` and the data paths and input.
    #[serde(default)]
    pub detector: BTreeMap<String, Table>,
    #[serde(default)]
    pub table1: Table1Section,
    #[serde(default)]
    pub table3: Table3Section,
    #[serde(default)]
    pub runtime: Option<RuntimeSection>,
    #[serde(default)]
    pub render: Option<RenderSection>,
    #[serde(default)]
    pub sweep: Vec<Table>,
    /// Where the generator and detector stages compute (`cpu`, `wgpu`, `cuda`; default `cpu`);
    /// `--device` wins. Not part of any stage's key.
    #[serde(default)]
    pub device: Option<crate::device::DeviceChoice>,
    /// Resources of the jobs of `--executor slurm` (docs/reproduce.md); not part of any key.
    #[serde(default)]
    pub slurm: Option<super::slurm_section::SlurmSection>,
}

fn default_work() -> PathBuf {
    "runs/reproduce".into()
}

/// Which table a sweep's runs fill.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepTable {
    Table1,
    Table2,
    Table3,
}

/// One `[[sweep]]`: dotted-key overrides whose values expand (all combinations) into runs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sweep {
    pub name: String,
    pub table: SweepTable,
    /// `(dotted key, values)`, in file order of the keys (sorted).
    pub keys: Vec<(String, Vec<Value>)>,
    /// Restrict the rows computed per run (default: the experiment's).
    pub generators: Option<Vec<Input>>,
    pub detectors: Option<Vec<String>>,
    pub inputs: Option<Vec<Input>>,
}

/// Top-level parts a sweep key may start with.
const SWEEPABLE: [&str; 7] = [
    "dataset", "refine", "targets", "quality", "gen", "distill", "detector",
];

impl Sweep {
    fn parse(i: usize, t: &Table) -> Result<Self> {
        let mut name = None;
        let mut table = None;
        let mut generators = None;
        let mut detectors = None;
        let mut inputs = None;
        let mut keys = Vec::new();
        for (k, v) in t {
            let ctx = || format!("sweep {} key `{k}`", i + 1);
            match k.as_str() {
                "name" => {
                    name = Some(
                        v.as_str()
                            .with_context(|| format!("{}: must be a string", ctx()))?
                            .to_string(),
                    )
                }
                "table" => {
                    table =
                        Some(v.clone().try_into::<SweepTable>().with_context(|| {
                            format!("{}: expected table1, table2 or table3", ctx())
                        })?)
                }
                "generators" => {
                    generators = Some(v.clone().try_into::<Vec<Input>>().with_context(ctx)?)
                }
                "detectors" => {
                    detectors = Some(v.clone().try_into::<Vec<String>>().with_context(ctx)?)
                }
                "inputs" => inputs = Some(v.clone().try_into::<Vec<Input>>().with_context(ctx)?),
                _ => {
                    let first = k.split('.').next().unwrap_or_default();
                    if !k.contains('.') || !SWEEPABLE.contains(&first) {
                        bail!(
                            "{}: unknown key (a sweep holds name, table, generators, detectors, inputs, and dotted keys starting with one of {})",
                            ctx(),
                            SWEEPABLE.join(", ")
                        );
                    }
                    let Some(values) = v.as_array() else {
                        bail!("{}: the values to sweep must be an array", ctx());
                    };
                    if values.is_empty() {
                        bail!("{}: no values to sweep", ctx());
                    }
                    keys.push((k.clone(), values.clone()));
                }
            }
        }
        if keys.is_empty() {
            bail!("sweep {}: no dotted keys to sweep", i + 1);
        }
        let table = table.with_context(|| {
            format!(
                "sweep {}: `table` (table1, table2 or table3) is required",
                i + 1
            )
        })?;
        let name = name.unwrap_or_else(|| {
            keys.iter()
                .map(|(k, _)| k.as_str())
                .collect::<Vec<_>>()
                .join(" x ")
        });
        Ok(Self {
            name,
            table,
            keys,
            generators,
            detectors,
            inputs,
        })
    }

    /// Every combination of the values, in order (the last key varies fastest).
    pub fn variants(&self) -> Vec<Vec<(String, Value)>> {
        let mut out: Vec<Vec<(String, Value)>> = vec![Vec::new()];
        for (k, vs) in &self.keys {
            out = out
                .into_iter()
                .flat_map(|prefix| {
                    vs.iter().map(move |v| {
                        let mut p = prefix.clone();
                        p.push((k.clone(), v.clone()));
                        p
                    })
                })
                .collect();
        }
        out
    }

    /// Whether every key only changes how the generated views become points (so one sampling
    /// pass per generator scores every value).
    pub fn recovery_only(&self) -> bool {
        self.table == SweepTable::Table3
            && self
                .keys
                .iter()
                .all(|(k, _)| k.starts_with("gen.recovery."))
    }
}

/// Sets `dotted` in `t` to `v`, creating tables on the way; a part that exists but is not a
/// table is an error naming the key.
pub fn set_dotted(t: &mut Table, dotted: &str, v: Value) -> Result<()> {
    let parts: Vec<&str> = dotted.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("key `{dotted}`: empty part");
    }
    let mut cur = t;
    for (i, p) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| Value::Table(Table::new()));
        cur = match entry {
            Value::Table(t) => t,
            _ => bail!("key `{dotted}`: `{}` is not a table", parts[..=i].join(".")),
        };
    }
    cur.insert(parts[parts.len() - 1].to_string(), v);
    Ok(())
}

/// A parsed experiment: the file, its raw table (what sweeps override), its directory.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub file: ExperimentFile,
    pub raw: Table,
    pub dir: PathBuf,
    pub sweeps: Vec<Sweep>,
}

impl Experiment {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading experiment {}", path.display()))?;
        let raw: Table =
            toml::from_str(&text).with_context(|| format!("experiment {}", path.display()))?;
        let file: ExperimentFile =
            toml::from_str(&text).with_context(|| format!("experiment {}", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let sweeps = file
            .sweep
            .iter()
            .enumerate()
            .map(|(i, t)| Sweep::parse(i, t))
            .collect::<Result<Vec<_>>>()
            .with_context(|| format!("experiment {}", path.display()))?;
        let e = Self {
            file,
            raw,
            dir,
            sweeps,
        };
        e.check()
            .with_context(|| format!("experiment {}", path.display()))?;
        Ok(e)
    }

    fn check(&self) -> Result<()> {
        let f = &self.file;
        crate::det::config::check_name(&f.name)?;
        if let Some(s) = &f.slurm {
            s.check()?;
        }
        f.refine
            .check()
            .map_err(|e| anyhow::anyhow!("refine: {e}"))?;
        f.targets
            .check()
            .map_err(|e| anyhow::anyhow!("targets: {e}"))?;
        match (&f.dataset.synth, &f.dataset.root) {
            (Some(_), Some(_)) => bail!(
                "dataset: give either `synth` (a synthetic world) or `root` (real data), not both"
            ),
            (None, None) => bail!(
                "dataset: `synth = \"smoke\"` (a synthetic world) or `root = \"PATH\"` (real data) is required"
            ),
            _ => {}
        }
        for d in &f.table1.detectors {
            if !f.detector.contains_key(d) {
                bail!("table1.detectors: no [detector.{d}] table");
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &f.table1.seeds {
            if !seen.insert(*s) {
                bail!("table1.seeds: seed {s} is listed twice");
            }
        }
        let has_seeds = !f.table1.seeds.is_empty();
        if let Some(v) = &f.table1.seeded_inputs {
            if !has_seeds {
                bail!("table1.seeded_inputs needs table1.seeds");
            }
            for i in v {
                if !f.table1.inputs.contains(i) {
                    bail!("table1.seeded_inputs: {} is not in table1.inputs", i.name());
                }
            }
        }
        if let Some(v) = &f.table1.seeded_detectors {
            if !has_seeds {
                bail!("table1.seeded_detectors needs table1.seeds");
            }
            for d in v {
                if !f.table1.detectors.contains(d) {
                    bail!("table1.seeded_detectors: {d} is not in table1.detectors");
                }
            }
        }
        let uses = |i: Input| f.table1.inputs.contains(&i) || f.table3.generators.contains(&i);
        if (uses(Input::Edm) || uses(Input::Flow) || uses(Input::Student)) && f.generator.is_none()
        {
            bail!("a generated input (edm, flow, student) needs a [gen] table");
        }
        if uses(Input::Student) && f.distill.is_none() {
            bail!("the student input needs a [distill] table");
        }
        for g in &f.table3.generators {
            if !g.is_generated() {
                bail!(
                    "table3.generators: {} is not a generator (edm, flow, student)",
                    g.name()
                );
            }
        }
        if let Some(r) = &f.runtime {
            if !f.detector.contains_key(&r.detector) {
                bail!("runtime.detector: no [detector.{}] table", r.detector);
            }
            if r.max_frames == 0 {
                bail!("runtime.max_frames must be positive");
            }
        }
        if let Some(r) = &f.render {
            if !f.detector.contains_key(&r.detector) {
                bail!("render.detector: no [detector.{}] table", r.detector);
            }
            if !(r.half_extent_m.is_finite() && r.half_extent_m > 0.0) {
                bail!("render.half_extent_m must be positive");
            }
        }
        Ok(())
    }

    /// This experiment with one sweep run's overrides applied (re-parsed and checked).
    pub fn with_overrides(&self, overrides: &[(String, Value)], sweep: &str) -> Result<Self> {
        let mut raw = self.raw.clone();
        raw.remove("sweep");
        for (k, v) in overrides {
            set_dotted(&mut raw, k, v.clone()).with_context(|| format!("sweep {sweep:?}"))?;
        }
        let label = overrides
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect::<Vec<_>>()
            .join(", ");
        let file: ExperimentFile = Value::Table(raw.clone())
            .try_into()
            .with_context(|| format!("sweep {sweep:?} run {label}"))?;
        let e = Self {
            file,
            raw,
            dir: self.dir.clone(),
            sweeps: Vec::new(),
        };
        e.check()
            .with_context(|| format!("sweep {sweep:?} run {label}"))?;
        Ok(e)
    }
}
