//! The stage graph of an experiment: each stage's key (everything its output depends on: its
//! parameters and its inputs' keys, never a path), the hash that names its directory
//! (`<work_dir>/stages/<kind>-<hash>`), its dependencies and the job that produces it. Two
//! experiments or sweep runs that share a prefix of the graph share its directories.

use super::experiment::{Experiment, Input, Sweep, SweepTable};
use crate::det::ExperimentConfig;
use crate::generator::{DistillConfig, GenConfig};
use crate::refine_cmd::RefineJobConfig;
use anyhow::{Context, Result, bail};
use hyperdet_data::hash::fnv1a_hex;
use hyperdet_data::synth::{OutputFormat, Preset};
use hyperdet_gen::recovery::RecoveryConfig;
use serde::{Deserialize, Serialize};
use serde_json::{Value as Json, json};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use toml::{Table, Value};

/// Bumped when a stage's output for the same key would change.
pub const RUNNER_VERSION: u32 = 1;

/// What a stage runs.
#[derive(Debug, Clone)]
pub enum Job {
    /// Write the synthetic world into `<dir>/data`.
    Synth { preset: Box<Preset> },
    /// Real data at the dataset root (checked and summarised).
    RealData,
    /// Refinement and pseudo-radar targets of these splits into `<dir>/cache`.
    Refine {
        cfg: RefineJobConfig,
        splits: Vec<String>,
    },
    /// Input quality (Table 2) of a split.
    Quality { cfg: RefineJobConfig, split: String },
    /// `train-gen` with this config (written to `<dir>/config.toml`).
    TrainGen { config: Table },
    /// `distill` with this config (its teacher is the EDM stage's `config.toml`).
    Distill { config: Table },
    /// `enhance` of these splits into `<dir>/cache` (the last one scored, with `sweep`).
    Enhance {
        config: Table,
        /// The teacher's config of a student (written to `<dir>/teacher.toml`).
        teacher: Option<Table>,
        splits: Vec<String>,
        eval_split: String,
        sweep: Vec<RecoveryConfig>,
    },
    /// `train-det` with this config, then its per-range AP.
    TrainDet { config: Table },
    /// `infer` (the deployed pipeline) of a detector and a generator.
    Infer {
        detector: PathBuf,
        checkpoint: PathBuf,
        generator: PathBuf,
        split: String,
        max_frames: usize,
        /// The paced run's release period.
        period_ms: f64,
    },
}

/// One stage of the graph.
#[derive(Debug, Clone)]
pub struct Stage {
    pub kind: &'static str,
    /// A human name (`train-gen edm`, `train-det voxelnext / refined`).
    pub label: String,
    pub key: Json,
    pub hash: String,
    pub deps: Vec<usize>,
    pub dir: PathBuf,
    /// The dataset root the stage reads.
    pub root: PathBuf,
    pub job: Job,
}

impl Stage {
    /// The directory name under `stages/`.
    pub fn dir_name(&self) -> String {
        format!("{}-{}", self.kind, self.hash)
    }
}

/// One Table 1 row: a detector on an input, trained once per seed.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(from = "Table1RowRecord")]
pub struct Table1Row {
    pub detector: String,
    pub input: Input,
    /// The `train-det` stage of each seed (the first one is the row's run for the runtime
    /// table and the figure).
    pub stages: Vec<String>,
    /// The seed of each stage: `None` where the detector kept its own `train.seed`.
    pub seeds: Vec<Option<u64>>,
}

/// A Table 1 row as `plan.json` holds it: the current form, or the `[detector, input, stage]`
/// triple of plans written before rows had seeds (read as one run with the detector's seed).
#[derive(Deserialize)]
#[serde(untagged)]
enum Table1RowRecord {
    Seeded {
        detector: String,
        input: Input,
        stages: Vec<String>,
        seeds: Vec<Option<u64>>,
    },
    Single(String, Input, String),
}

impl From<Table1RowRecord> for Table1Row {
    fn from(r: Table1RowRecord) -> Self {
        match r {
            Table1RowRecord::Seeded {
                detector,
                input,
                stages,
                seeds,
            } => Table1Row {
                detector,
                input,
                stages,
                seeds,
            },
            Table1RowRecord::Single(detector, input, stage) => Table1Row {
                detector,
                input,
                stages: vec![stage],
                seeds: vec![None],
            },
        }
    }
}

/// Where a table's rows come from: stage directory names under `<work_dir>/stages`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Rows {
    #[serde(default)]
    pub table1: Vec<Table1Row>,
    #[serde(default)]
    pub table2: Option<String>,
    /// `(generator, enhance stage, index of the recovery row in its report)`.
    #[serde(default)]
    pub table3: Vec<(Input, String, usize)>,
    #[serde(default)]
    pub runtime: Option<String>,
    /// `(generator, train-gen or distill stage)`: training curves and GFLOPs.
    #[serde(default)]
    pub generators: Vec<(Input, String)>,
}

/// One sweep run: its overrides and rows.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepRun {
    pub values: Vec<(String, Value)>,
    pub rows: Rows,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepRows {
    pub name: String,
    pub table: SweepTable,
    pub runs: Vec<SweepRun>,
}

/// The BEV figure's sources.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RenderRefs {
    pub root: PathBuf,
    pub split: String,
    pub keyframe: usize,
    pub half_extent_m: f32,
    /// The refinement config (the refined panel).
    pub refine: hyperdet_data::refine::RefineConfig,
    /// The enhanced cache of the hyper panel and the detector run whose predictions are drawn.
    pub enhanced: String,
    pub detector: String,
    pub title: String,
}

/// What `hyperdet tables` and `hyperdet render` read back: `<work_dir>/<name>/plan.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanRecord {
    pub experiment: String,
    pub source: PathBuf,
    /// `(directory name, label)` of every stage, in run order.
    pub stages: Vec<(String, String)>,
    pub base: Rows,
    pub sweeps: Vec<SweepRows>,
    pub render: Option<RenderRefs>,
    /// The experiment file's `note`.
    #[serde(default)]
    pub note: Option<String>,
}

/// A JSON value with every object's keys sorted (the form that is hashed).
pub fn canonical(v: &Json) -> Json {
    match v {
        Json::Object(m) => {
            let sorted: BTreeMap<&String, Json> =
                m.iter().map(|(k, v)| (k, canonical(v))).collect();
            Json::Object(sorted.into_iter().map(|(k, v)| (k.clone(), v)).collect())
        }
        Json::Array(a) => Json::Array(a.iter().map(canonical).collect()),
        _ => v.clone(),
    }
}

fn to_toml<T: Serialize>(v: &T) -> Result<Value> {
    Value::try_from(v).context("converting to TOML")
}

fn path_value(p: &Path) -> Value {
    Value::String(p.to_string_lossy().into_owned())
}

/// Removes `keys` from a JSON object at `path` (dotted; the object itself for "").
fn strip(v: &mut Json, path: &str, keys: &[&str]) {
    let mut cur = v;
    if !path.is_empty() {
        for p in path.split('.') {
            match cur.get_mut(p) {
                Some(c) => cur = c,
                None => return,
            }
        }
    }
    if let Some(m) = cur.as_object_mut() {
        for k in keys {
            m.remove(*k);
        }
    }
}

fn take_table(t: &mut Table, key: &str, ctx: &str) -> Result<Table> {
    match t.remove(key) {
        None => Ok(Table::new()),
        Some(Value::Table(d)) => Ok(d),
        Some(_) => bail!("{ctx}.{key} must be a table"),
    }
}

fn forbid(t: &Table, keys: &[&str], ctx: &str, why: &str) -> Result<()> {
    for k in keys {
        if t.contains_key(*k) {
            bail!("{ctx}.{k} is set by the runner ({why}); leave it out");
        }
    }
    Ok(())
}

/// Builds the stage graph of an experiment and its sweeps.
pub struct Planner {
    pub work: PathBuf,
    pub stages: Vec<Stage>,
    by_hash: HashMap<String, usize>,
    /// `--data`: the real dataset's root.
    data_override: Option<PathBuf>,
    /// Appended to the labels of the stages a sweep run adds (` [key = value]`).
    suffix: String,
    /// Dataset stages by their `[dataset]` table: a real dataset's tables are hashed once,
    /// not once per sweep run.
    datasets: HashMap<String, usize>,
}

/// What one run of an experiment (the base or a sweep run) must produce.
#[derive(Debug, Clone, Default)]
pub struct Needs {
    pub quality: bool,
    pub table3: Vec<Input>,
    pub table1: Vec<(String, Input)>,
    pub runtime: bool,
    /// Train the Table 1 rows under `[table1] seeds` (the base run; a sweep run trains once).
    pub seeded: bool,
    /// Score these recovery settings on the same samples (a recovery-only sweep), per generator.
    pub recovery_sweep: Vec<RecoveryConfig>,
}

/// The stages of one run, by role.
#[derive(Debug, Default)]
struct Built {
    dataset: usize,
    gens: BTreeMap<Input, usize>,
    enhance: BTreeMap<Input, usize>,
    det: BTreeMap<(String, Input), usize>,
}

impl Planner {
    pub fn new(work: &Path, data_override: Option<PathBuf>) -> Self {
        Self {
            work: work.to_path_buf(),
            stages: Vec::new(),
            by_hash: HashMap::new(),
            data_override,
            suffix: String::new(),
            datasets: HashMap::new(),
        }
    }

    fn add(
        &mut self,
        kind: &'static str,
        label: String,
        key: Json,
        deps: Vec<usize>,
        root: PathBuf,
        job: Job,
    ) -> usize {
        let key = canonical(&json!({ "kind": kind, "runner": RUNNER_VERSION, "key": key }));
        let hash = fnv1a_hex(key.to_string().as_bytes());
        if let Some(&i) = self.by_hash.get(&hash) {
            return i;
        }
        let dir = self.work.join("stages").join(format!("{kind}-{hash}"));
        self.stages.push(Stage {
            kind,
            label: label + &self.suffix,
            key,
            hash: hash.clone(),
            deps,
            dir,
            root,
            job,
        });
        let i = self.stages.len() - 1;
        self.by_hash.insert(hash, i);
        i
    }

    /// Sets the `out_dir` of stage `i`'s run config to the stage directory (known only once
    /// its key is hashed); the value set.
    fn place(&mut self, i: usize) -> Value {
        let out = path_value(&self.stages[i].dir);
        if let Job::TrainGen { config } | Job::Distill { config } | Job::TrainDet { config } =
            &mut self.stages[i].job
        {
            config.insert("out_dir".into(), out.clone());
        }
        out
    }

    /// The dataset stage.
    fn dataset(&mut self, e: &Experiment) -> Result<usize> {
        let memo = format!(
            "{}\n{}",
            serde_json::to_string(&e.file.dataset)?,
            e.dir.display()
        );
        if let Some(&i) = self.datasets.get(&memo) {
            return Ok(i);
        }
        let i = self.dataset_stage(e)?;
        self.datasets.insert(memo, i);
        Ok(i)
    }

    fn dataset_stage(&mut self, e: &Experiment) -> Result<usize> {
        let d = &e.file.dataset;
        if let Some(spec) = &d.synth {
            let spec: String = if Preset::builtin(spec).is_some() || Path::new(spec).is_absolute() {
                spec.clone()
            } else {
                e.dir.join(spec).to_string_lossy().into_owned()
            };
            let mut preset = crate::synth_cmd::load_preset(&spec).context("dataset.synth")?;
            let format = match &d.format {
                Some(f) => f
                    .parse::<OutputFormat>()
                    .map_err(|e| anyhow::anyhow!("dataset.format: {e}"))?,
                None => preset.format,
            };
            preset = preset.for_format(format);
            let preset = crate::synth_cmd::resolve(
                preset,
                &crate::synth_cmd::Overrides {
                    seed: d.seed,
                    scenes: d.scenes,
                    keyframes: d.keyframes,
                },
            )
            .context("dataset")?;
            let key = json!({ "preset": serde_json::to_value(&preset)? });
            let label = format!("dataset synth {}", preset.name);
            let i = self.add(
                "dataset",
                label,
                key,
                vec![],
                PathBuf::new(),
                Job::Synth {
                    preset: Box::new(preset),
                },
            );
            let root = self.stages[i].dir.join("data");
            self.stages[i].root = root;
            Ok(i)
        } else {
            let root = self
                .data_override
                .clone()
                .or_else(|| d.root.clone())
                .context("dataset.root")?;
            if !root.exists() {
                let how = match d.kind.as_deref() {
                    Some("omnihd") => {
                        "OmniHD-Scenes: obtain it from https://www.2077ai.com/OmniHD-Scenes and unpack it so that the root holds its annotation files and radar / LiDAR folders (layout: docs/omnihd.md)"
                    }
                    _ => {
                        "MAN TruckScenes: download every archive from https://www.man.eu/truckscenes (or the AWS Open Data Registry) and unpack them into the root without overwriting, so that it holds samples/, sweeps/ and v1.0-*/"
                    }
                };
                bail!(
                    "dataset root {} does not exist; give it with --data PATH or dataset.root. {how}",
                    root.display()
                );
            }
            let ds = hyperdet_data::Dataset::open(&root)
                .with_context(|| format!("opening dataset {}", root.display()))?;
            // The splits first: a split this root does not hold would stop the first stage
            // that reads it, after the ones before it ran.
            for (key, split) in [("train_split", &d.train_split), ("val_split", &d.val_split)] {
                let n = ds.split_keyframes(split).map(|k| k.len()).unwrap_or(0);
                if n == 0 {
                    let have: Vec<(&str, usize)> = ds
                        .splits()
                        .keys()
                        .map(|s| {
                            (
                                s.as_str(),
                                ds.split_keyframes(s).map(|k| k.len()).unwrap_or(0),
                            )
                        })
                        .filter(|(_, n)| *n > 0)
                        .collect();
                    let have: Vec<String> =
                        have.iter().map(|(s, n)| format!("{s} ({n})")).collect();
                    bail!(
                        "dataset {}: dataset.{key} = {split:?} has no keyframes in this root; splits with keyframes here: {} (set [dataset] train_split / val_split, or put a splits.json beside the tables)",
                        root.display(),
                        if have.is_empty() {
                            "none".to_string()
                        } else {
                            have.join(", ")
                        }
                    );
                }
            }
            let id = hyperdet_data::refine::cache::DatasetId::of(&ds)?;
            let key = json!({ "dataset": id });
            Ok(self.add(
                "dataset",
                format!("dataset {}", root.display()),
                key,
                vec![],
                root,
                Job::RealData,
            ))
        }
    }

    fn job_cfg(e: &Experiment) -> RefineJobConfig {
        RefineJobConfig {
            refine: e.file.refine.clone(),
            targets: e.file.targets.clone(),
            quality: e.file.quality.clone(),
        }
    }

    fn refine(&mut self, e: &Experiment, ds: usize) -> Result<usize> {
        let d = &e.file.dataset;
        let cfg = Self::job_cfg(e);
        cfg.check()?;
        let splits = vec![d.train_split.clone(), d.val_split.clone()];
        let key = json!({
            "dataset": self.stages[ds].hash,
            "refine": cfg.refine,
            "targets": cfg.targets,
            "splits": splits,
        });
        let root = self.stages[ds].root.clone();
        Ok(self.add(
            "refine",
            "refine + targets".into(),
            key,
            vec![ds],
            root,
            Job::Refine { cfg, splits },
        ))
    }

    fn quality(&mut self, e: &Experiment, ds: usize) -> Result<usize> {
        let cfg = Self::job_cfg(e);
        cfg.check()?;
        let split = e.file.dataset.val_split.clone();
        let key = json!({
            "dataset": self.stages[ds].hash,
            "refine": cfg.refine,
            "targets": cfg.targets,
            "quality": cfg.quality,
            "split": split,
        });
        let root = self.stages[ds].root.clone();
        Ok(self.add(
            "quality",
            "input quality (Table 2)".into(),
            key,
            vec![ds],
            root,
            Job::Quality { cfg, split },
        ))
    }

    /// The generator config of `formulation` with the runner's paths (`out_dir` left as ".").
    fn gen_table(
        e: &Experiment,
        formulation: &str,
        root: &Path,
        cache: &Path,
    ) -> Result<(Table, GenConfig)> {
        let mut t = e.file.generator.clone().context("[gen]")?;
        forbid(
            &t,
            &["name", "out_dir", "formulation"],
            "gen",
            "one run per formulation, in its stage directory",
        )?;
        let mut data = take_table(&mut t, "data", "gen")?;
        forbid(
            &data,
            &[
                "root",
                "cache",
                "train_split",
                "val_split",
                "refine",
                "targets",
            ],
            "gen.data",
            "from [dataset], [refine] and [targets]",
        )?;
        data.insert("root".into(), path_value(root));
        data.insert("cache".into(), path_value(cache));
        data.insert(
            "train_split".into(),
            Value::String(e.file.dataset.train_split.clone()),
        );
        data.insert(
            "val_split".into(),
            Value::String(e.file.dataset.val_split.clone()),
        );
        data.insert("refine".into(), to_toml(&e.file.refine)?);
        data.insert("targets".into(), to_toml(&e.file.targets)?);
        t.insert("data".into(), Value::Table(data));
        t.insert("name".into(), Value::String("model".into()));
        t.insert("out_dir".into(), Value::String(".".into()));
        t.insert("formulation".into(), Value::String(formulation.into()));
        let text = toml::to_string(&t)?;
        let cfg = GenConfig::from_toml(&text, &format!("[gen] ({formulation})"))?;
        Ok((t, cfg))
    }

    /// The train-gen stage of `g` (edm or flow) and its config table (with its `out_dir`).
    fn train_gen(
        &mut self,
        e: &Experiment,
        g: Input,
        ds: usize,
        refine: usize,
    ) -> Result<(usize, Table)> {
        let root = self.stages[ds].root.clone();
        let cache = self.stages[refine].dir.join("cache");
        let (mut t, cfg) = Self::gen_table(e, g.name(), &root, &cache)?;
        let mut identity = cfg.training_identity()?;
        strip(&mut identity, "data", &["root"]);
        let key = json!({
            "dataset": self.stages[ds].hash,
            "refine": self.stages[refine].hash,
            "identity": identity,
        });
        let i = self.add(
            "train-gen",
            format!("train-gen {}", g.name()),
            key,
            vec![ds, refine],
            root,
            Job::TrainGen { config: t.clone() },
        );
        t.insert("out_dir".into(), self.place(i));
        Ok((i, t))
    }

    fn distill(&mut self, e: &Experiment, teacher: usize) -> Result<(usize, Table)> {
        let mut t = e.file.distill.clone().context("[distill]")?;
        forbid(
            &t,
            &["name", "out_dir", "teacher", "teacher_checkpoint"],
            "distill",
            "the teacher is the EDM generator's stage",
        )?;
        t.insert("name".into(), Value::String("model".into()));
        t.insert("out_dir".into(), Value::String(".".into()));
        let teacher_cfg = PathBuf::from("..")
            .join(self.stages[teacher].dir_name())
            .join("config.toml");
        t.insert("teacher".into(), path_value(&teacher_cfg));
        let cfg: DistillConfig = Value::Table(t.clone()).try_into().context("[distill]")?;
        cfg.check().context("[distill]")?;
        let key = json!({
            "teacher": self.stages[teacher].hash,
            "consistency": cfg.consistency,
            "train": cfg.train,
        });
        let root = self.stages[teacher].root.clone();
        let i = self.add(
            "distill",
            "distill student".into(),
            key,
            vec![teacher],
            root,
            Job::Distill { config: t.clone() },
        );
        t.insert("out_dir".into(), self.place(i));
        Ok((i, t))
    }

    /// Builds the stages one run needs.
    fn build(&mut self, e: &Experiment, needs: &Needs) -> Result<(Built, Rows)> {
        let mut b = Built {
            dataset: self.dataset(e)?,
            ..Default::default()
        };
        let mut rows = Rows::default();
        let ds = b.dataset;
        let root = self.stages[ds].root.clone();
        if needs.quality {
            let q = self.quality(e, ds)?;
            rows.table2 = Some(self.stages[q].dir_name());
        }
        let mut generators: Vec<Input> = needs.table3.clone();
        for (_, i) in &needs.table1 {
            if i.is_generated() && !generators.contains(i) {
                generators.push(*i);
            }
        }
        let needs_refine =
            !generators.is_empty() || needs.table1.iter().any(|(_, i)| *i != Input::SingleSweep);
        let refine = if needs_refine {
            Some(self.refine(e, ds)?)
        } else {
            None
        };
        // Generators: train-gen (and distill), then enhance.
        let mut gen_tables: BTreeMap<Input, Table> = BTreeMap::new();
        for &g in &generators {
            let refine = refine.context("refine stage")?;
            let need_edm = matches!(g, Input::Edm | Input::Student);
            if need_edm && !b.gens.contains_key(&Input::Edm) {
                let (i, t) = self.train_gen(e, Input::Edm, ds, refine)?;
                b.gens.insert(Input::Edm, i);
                gen_tables.insert(Input::Edm, t);
            }
            if g == Input::Flow && !b.gens.contains_key(&Input::Flow) {
                let (i, t) = self.train_gen(e, Input::Flow, ds, refine)?;
                b.gens.insert(Input::Flow, i);
                gen_tables.insert(Input::Flow, t);
            }
            if g == Input::Student && !b.gens.contains_key(&Input::Student) {
                let (i, t) = self.distill(e, b.gens[&Input::Edm])?;
                b.gens.insert(Input::Student, i);
                gen_tables.insert(Input::Student, t);
            }
        }
        for &g in &generators {
            let train = needs.table1.iter().any(|(_, i)| *i == g);
            let mut splits = Vec::new();
            if train {
                splits.push(e.file.dataset.train_split.clone());
            }
            let val = e.file.dataset.val_split.clone();
            splits.push(val.clone());
            let gen_stage = b.gens[&g];
            let (config, teacher, config_json) = if g == Input::Student {
                let mut t = gen_tables[&Input::Student].clone();
                t.insert("teacher".into(), Value::String("teacher.toml".into()));
                let teacher = gen_tables[&Input::Edm].clone();
                let tj = serde_json::to_value(GenConfig::from_toml(
                    &toml::to_string(&teacher)?,
                    "teacher",
                )?)?;
                let sample = t
                    .get("sample")
                    .cloned()
                    .map(serde_json::to_value)
                    .transpose()?;
                (t, Some(teacher), json!({ "teacher": tj, "sample": sample }))
            } else {
                let t = gen_tables[&g].clone();
                let cj = serde_json::to_value(GenConfig::from_toml(
                    &toml::to_string(&t)?,
                    "generator",
                )?)?;
                (t, None, cj)
            };
            let mut config_json = config_json;
            for p in ["", "teacher"] {
                strip(&mut config_json, p, &["out_dir", "name"]);
                strip(
                    &mut config_json,
                    &if p.is_empty() {
                        "data".to_string()
                    } else {
                        format!("{p}.data")
                    },
                    &["root", "cache"],
                );
            }
            let sweep = if needs.recovery_sweep.is_empty() || !needs.table3.contains(&g) {
                Vec::new()
            } else {
                needs.recovery_sweep.clone()
            };
            let key = json!({
                "generator": self.stages[gen_stage].hash,
                "config": config_json,
                "splits": splits,
                "sweep": sweep,
            });
            let i = self.add(
                "enhance",
                format!("enhance {} ({})", g.name(), splits.join(" + ")),
                key,
                vec![gen_stage],
                root.clone(),
                Job::Enhance {
                    config,
                    teacher,
                    splits,
                    eval_split: val,
                    sweep,
                },
            );
            b.enhance.insert(g, i);
            if needs.table3.contains(&g) {
                rows.table3.push((g, self.stages[i].dir_name(), 0));
            }
            rows.generators.push((g, self.stages[gen_stage].dir_name()));
        }
        // Detectors: one training per (row, seed).
        for (name, input) in &needs.table1 {
            let seeds = if needs.seeded {
                e.file.table1.row_seeds(name, *input)
            } else {
                vec![None]
            };
            let mut row = Table1Row {
                detector: name.clone(),
                input: *input,
                stages: Vec::new(),
                seeds: seeds.clone(),
            };
            for seed in seeds {
                let mut t = e
                    .file
                    .detector
                    .get(name)
                    .cloned()
                    .with_context(|| format!("[detector.{name}]"))?;
                let ctx = format!("detector.{name}");
                forbid(
                    &t,
                    &["name", "out_dir"],
                    &ctx,
                    "one run per input, in its stage directory",
                )?;
                let mut data = take_table(&mut t, "data", &ctx)?;
                forbid(
                    &data,
                    &[
                        "root",
                        "train_split",
                        "val_split",
                        "input",
                        "cache",
                        "enhanced",
                        "refine",
                    ],
                    &format!("{ctx}.data"),
                    "from [dataset], [refine] and table1.inputs",
                )?;
                data.insert("root".into(), path_value(&root));
                data.insert(
                    "train_split".into(),
                    Value::String(e.file.dataset.train_split.clone()),
                );
                data.insert(
                    "val_split".into(),
                    Value::String(e.file.dataset.val_split.clone()),
                );
                data.insert("refine".into(), to_toml(&e.file.refine)?);
                let (kind, source) = match input {
                    Input::SingleSweep => ("single_sweep", None),
                    Input::Refined => {
                        let r = refine.context("refine stage")?;
                        data.insert(
                            "cache".into(),
                            path_value(&self.stages[r].dir.join("cache")),
                        );
                        ("refined", Some(r))
                    }
                    g => {
                        let en = b.enhance[g];
                        data.insert(
                            "enhanced".into(),
                            path_value(&self.stages[en].dir.join("cache")),
                        );
                        ("hyper", Some(en))
                    }
                };
                data.insert("input".into(), Value::String(kind.into()));
                t.insert("data".into(), Value::Table(data));
                if let Some(seed) = seed {
                    let train = t
                        .entry("train")
                        .or_insert_with(|| Value::Table(Table::new()))
                        .as_table_mut()
                        .with_context(|| format!("{ctx}.train is not a table"))?;
                    train.insert("seed".into(), Value::Integer(seed as i64));
                }
                t.insert("name".into(), Value::String("model".into()));
                t.insert("out_dir".into(), Value::String(".".into()));
                let cfg = ExperimentConfig::from_toml(
                    &toml::to_string(&t)?,
                    &format!("[{ctx}] ({})", input.name()),
                )?;
                let mut cj = cfg.key_json()?;
                strip(&mut cj, "", &["name", "out_dir"]);
                strip(&mut cj, "data", &["root", "cache", "enhanced"]);
                let key = json!({
                    "dataset": self.stages[ds].hash,
                    "source": source.map(|s| self.stages[s].hash.clone()),
                    "config": cj,
                });
                let mut deps = vec![ds];
                deps.extend(source);
                let label = match seed {
                    Some(s) if row.seeds.len() > 1 => {
                        format!("train-det {name} / {} seed {s}", input.name())
                    }
                    _ => format!("train-det {name} / {}", input.name()),
                };
                let i = self.add(
                    "train-det",
                    label,
                    key,
                    deps,
                    root.clone(),
                    Job::TrainDet { config: t },
                );
                self.place(i);
                b.det.entry((name.clone(), *input)).or_insert(i);
                row.stages.push(self.stages[i].dir_name());
            }
            rows.table1.push(row);
        }
        if needs.runtime
            && let Some(r) = &e.file.runtime
        {
            let det = b.det[&(r.detector.clone(), r.input)];
            let en = b.enhance[&r.input];
            let key = json!({
                "detector": self.stages[det].hash,
                "generator": self.stages[en].hash,
                "split": e.file.dataset.val_split,
                "max_frames": r.max_frames,
                "period_ms": r.period_ms,
            });
            let (ddir, edir) = (self.stages[det].dir.clone(), self.stages[en].dir.clone());
            let i = self.add(
                "infer",
                format!("infer {} / {}", r.detector, r.input.name()),
                key,
                vec![det, en],
                root.clone(),
                Job::Infer {
                    detector: ddir.join("config.toml"),
                    checkpoint: ddir.join("model").join("checkpoint.hdck"),
                    generator: edir.join("config.toml"),
                    split: e.file.dataset.val_split.clone(),
                    max_frames: r.max_frames,
                    period_ms: r.period_ms,
                },
            );
            rows.runtime = Some(self.stages[i].dir_name());
        }
        Ok((b, rows))
    }

    /// The whole plan: the base run and every sweep run.
    pub fn plan(&mut self, e: &Experiment, source: &Path) -> Result<PlanRecord> {
        let f = &e.file;
        let mut table1: Vec<(String, Input)> = Vec::new();
        for d in &f.table1.detectors {
            for i in &f.table1.inputs {
                table1.push((d.clone(), *i));
            }
        }
        let mut extra = Vec::new();
        if let Some(r) = &f.runtime {
            extra.push((r.detector.clone(), r.input));
        }
        if let Some(r) = &f.render {
            extra.push((r.detector.clone(), r.input));
        }
        for x in extra {
            if !table1.contains(&x) {
                table1.push(x);
            }
        }
        let base_needs = Needs {
            quality: true,
            table3: f.table3.generators.clone(),
            table1,
            runtime: f.runtime.is_some(),
            seeded: true,
            recovery_sweep: Vec::new(),
        };
        let (built, base) = self.build(e, &base_needs)?;
        let render = match &f.render {
            Some(r) => {
                let det = built.det[&(r.detector.clone(), r.input)];
                let enhanced = match r.input {
                    Input::SingleSweep | Input::Refined => bail!(
                        "render.input must be a generated input (edm, flow, student): it gives the hyper panel"
                    ),
                    g => self.stages[built.enhance[&g]].dir_name(),
                };
                Some(RenderRefs {
                    root: self.stages[built.dataset].root.clone(),
                    split: f.dataset.val_split.clone(),
                    keyframe: r.keyframe,
                    half_extent_m: r.half_extent_m,
                    refine: f.refine.clone(),
                    enhanced,
                    detector: self.stages[det].dir_name(),
                    title: format!("{} hyper", r.input.name()),
                })
            }
            None => None,
        };
        let mut sweeps = Vec::new();
        for s in &e.sweeps {
            let r = self.sweep(e, s);
            self.suffix.clear();
            sweeps.push(r?);
        }
        Ok(PlanRecord {
            experiment: f.name.clone(),
            source: source.to_path_buf(),
            stages: self
                .stages
                .iter()
                .map(|s| (s.dir_name(), s.label.clone()))
                .collect(),
            base,
            sweeps,
            render,
            note: f.note.clone(),
        })
    }

    fn sweep(&mut self, e: &Experiment, s: &Sweep) -> Result<SweepRows> {
        let f = &e.file;
        let variants = s.variants();
        let generators = s
            .generators
            .clone()
            .unwrap_or_else(|| f.table3.generators.clone());
        let mut runs = Vec::new();
        if s.recovery_only() {
            // One sampling pass per generator scores every value.
            let mut recs = Vec::new();
            for v in &variants {
                let ve = e.with_overrides(v, &s.name)?;
                let (_, cfg) = Self::gen_table(&ve, "edm", Path::new("."), Path::new("."))
                    .with_context(|| format!("sweep {:?}", s.name))?;
                recs.push(cfg.recovery);
            }
            let needs = Needs {
                table3: generators,
                recovery_sweep: recs,
                ..Default::default()
            };
            self.suffix = format!(" [{}]", s.name);
            let (_, rows) = self.build(e, &needs)?;
            for (k, v) in variants.into_iter().enumerate() {
                let mut r = rows.clone();
                for t in &mut r.table3 {
                    t.2 = k + 1;
                }
                runs.push(SweepRun { values: v, rows: r });
            }
        } else {
            for v in variants {
                let ve = e.with_overrides(&v, &s.name)?;
                self.suffix = format!(
                    " [{}]",
                    v.iter()
                        .map(|(k, x)| format!("{k} = {x}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                let needs = match s.table {
                    SweepTable::Table2 => Needs {
                        quality: true,
                        ..Default::default()
                    },
                    SweepTable::Table3 => Needs {
                        table3: generators.clone(),
                        ..Default::default()
                    },
                    SweepTable::Table1 => {
                        let dets = s
                            .detectors
                            .clone()
                            .unwrap_or_else(|| ve.file.table1.detectors.clone());
                        let inputs = s
                            .inputs
                            .clone()
                            .unwrap_or_else(|| ve.file.table1.inputs.clone());
                        for d in &dets {
                            if !ve.file.detector.contains_key(d) {
                                bail!("sweep {:?}: detectors: no [detector.{d}] table", s.name);
                            }
                        }
                        Needs {
                            table1: dets
                                .iter()
                                .flat_map(|d| inputs.iter().map(move |i| (d.clone(), *i)))
                                .collect(),
                            ..Default::default()
                        }
                    }
                };
                let (_, rows) = self
                    .build(&ve, &needs)
                    .with_context(|| format!("sweep {:?}", s.name))?;
                runs.push(SweepRun { values: v, rows });
            }
        }
        Ok(SweepRows {
            name: s.name.clone(),
            table: s.table,
            runs,
        })
    }
}
