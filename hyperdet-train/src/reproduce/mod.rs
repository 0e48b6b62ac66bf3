//! `hyperdet reproduce`, `hyperdet tables` and `hyperdet render`: the experiment runner.
//!
//! An experiment file ([`experiment`]) becomes a stage graph ([`plan`]): dataset -> refine +
//! pseudo-radar targets -> input quality -> train-gen (EDM, flow matching) -> distill ->
//! enhance -> train-det for every (detector x input) row -> infer. Each stage's output lives
//! in `<work_dir>/stages/<kind>-<hash>/`, the hash of its key (its parameters and its inputs'
//! keys), so experiments and sweep runs that share a prefix share its outputs. A stage is
//! complete when its `done.json` holds its key; an interrupted one resumes from its own
//! checkpoint or cache ([`exec`]). The tables ([`tables`]) and figures ([`figures_out`]) are
//! rendered from the stored results into `<work_dir>/<name>/`.

pub mod exec;
pub mod experiment;
pub mod figures_out;
pub mod lock;
pub mod plan;
pub mod slurm;
pub mod slurm_section;
pub mod tables;

use anyhow::{Context, Result, bail};
use experiment::Experiment;
use plan::{PlanRecord, Planner};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct ReproduceArgs {
    /// Experiment file (TOML; see `experiments/smoke.toml`).
    pub experiment: PathBuf,
    /// Print the plan (each stage: cached or to run, and why) and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Real data: the dataset root (overrides `dataset.root`).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override `work_dir`.
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// Skip the figures (tables only).
    #[arg(long)]
    pub no_figures: bool,
    /// Compute the generator and detector stages on this device (default: the file's
    /// `device`, else cpu).
    #[arg(long, value_enum)]
    pub device: Option<crate::device::DeviceChoice>,
    /// Where the stages run: `local` (here, one after another) or `slurm` (one `sbatch` job
    /// per stage not done, dependent on its inputs' jobs, and a last job for the tables).
    #[arg(long, value_enum, default_value_t = Executor::Local)]
    pub executor: Executor,
    /// With `--executor slurm`: follow the queue (a line per stage change) until the tables
    /// are written.
    #[arg(long)]
    pub wait: bool,
    /// Inside a Slurm job: run this one stage (its directory name) or `tables`.
    #[arg(long, hide = true)]
    pub slurm_job: Option<String>,
}

/// Where `reproduce` runs the stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Executor {
    Local,
    Slurm,
}

/// The experiment's own directory (plan, tables, figures).
pub fn run_dir(work: &Path, name: &str) -> PathBuf {
    work.join(name)
}

/// The plan of an experiment file.
pub fn plan_of(a: &ReproduceArgs) -> Result<(Experiment, Planner, PlanRecord)> {
    let e = Experiment::load(&a.experiment)?;
    let work = a
        .work_dir
        .clone()
        .unwrap_or_else(|| e.file.work_dir.clone());
    let mut p = Planner::new(&work, a.data.clone());
    let rec = p
        .plan(&e, &a.experiment)
        .with_context(|| format!("experiment {}", a.experiment.display()))?;
    Ok((e, p, rec))
}

/// One line per stage: its number, label, state and directory.
pub fn render_plan(p: &Planner) -> String {
    let n = p.stages.len();
    let w = p.stages.iter().map(|s| s.label.len()).max().unwrap_or(0);
    let mut s = String::new();
    for (i, st) in p.stages.iter().enumerate() {
        let state = match exec::status(st) {
            None => "cached".to_string(),
            Some(why) => format!("to run ({why})"),
        };
        s += &format!(
            "[{:>2}/{n}] {:<w$}  {:<50}  {}\n",
            i + 1,
            st.label,
            state,
            st.dir.display()
        );
    }
    s
}

pub fn reproduce_main(a: &ReproduceArgs) -> Result<()> {
    if a.executor == Executor::Slurm || a.slurm_job.is_some() {
        return slurm::main(a);
    }
    if a.wait {
        bail!("--wait goes with --executor slurm (the local executor always waits)");
    }
    let (e, p, rec) = plan_of(a)?;
    // The device first: a backend this binary lacks is refused before any stage runs.
    let device = crate::device::DeviceChoice::resolve(a.device, e.file.device);
    crate::device::open(device)?;
    let n = p.stages.len();
    eprintln!(
        "experiment {} ({}): {n} stages, {} sweep(s), work dir {}",
        e.file.name,
        a.experiment.display(),
        rec.sweeps.len(),
        p.work.display()
    );
    eprint!("{}", render_plan(&p));
    if a.dry_run {
        // Stages submitted to Slurm earlier: where their jobs stand.
        let run = run_dir(&p.work, &e.file.name);
        if let Some(states) = slurm::tables_report(&p.work, &run, &rec)? {
            eprint!("slurm jobs:\n{states}");
        }
        return Ok(());
    }
    // The plan first, so that `hyperdet tables` shows a run's finished rows while it runs (or
    // after it was killed).
    let out = run_dir(&p.work, &e.file.name);
    write_plan(&out, &rec)?;
    let t0 = Instant::now();
    let mut summary: Vec<(String, bool, f64)> = Vec::new();
    for (i, st) in p.stages.iter().enumerate() {
        let why = exec::status(st);
        match why {
            None => {
                summary.push((st.label.clone(), false, 0.0));
            }
            Some(why) => {
                eprintln!(
                    "[{:>2}/{n}] {} ({why}) -> {}  [{:.0} s elapsed]",
                    i + 1,
                    st.label,
                    st.dir.display(),
                    t0.elapsed().as_secs_f64()
                );
                let ts = Instant::now();
                exec::run(st, device)?;
                let secs = ts.elapsed().as_secs_f64();
                eprintln!("[{:>2}/{n}] {} done in {secs:.1} s", i + 1, st.label);
                summary.push((st.label.clone(), true, secs));
            }
        }
    }
    let md = render_outputs(&p.work, &rec, &out, !a.no_figures)?;
    println!("{md}");
    let ran = summary.iter().filter(|s| s.1).count();
    let mut s = format!(
        "run summary: {ran} of {n} stages ran, {} cached, {:.1} s in all\n",
        n - ran,
        t0.elapsed().as_secs_f64()
    );
    for (label, did, secs) in &summary {
        s += &format!(
            "  {label:<40} {}\n",
            if *did {
                format!("{secs:>8.1} s")
            } else {
                "  cached".into()
            }
        );
    }
    s += &format!("tables and figures in {}\n", out.display());
    let verdict = tables::verdict(&p.work, &rec)?;
    if !verdict.is_empty() {
        s += &format!("{verdict}\n");
    }
    eprint!("{s}");
    hyperdet_data::atomic::write_atomic(&out.join("summary.txt"), s.as_bytes())?;
    Ok(())
}

/// Writes `<out>/plan.json`.
fn write_plan(out: &Path, rec: &PlanRecord) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("plan.json");
    hyperdet_data::atomic::write_atomic(&path, serde_json::to_string_pretty(rec)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Tables (and figures) of a plan into `out`; the tables' Markdown.
fn render_outputs(work: &Path, rec: &PlanRecord, out: &Path, figures: bool) -> Result<String> {
    let tables = tables::build_all(work, rec)?;
    let verdict = tables::verdict(work, rec)?;
    let md = tables::write_all_with(&out.join("tables"), &tables, &verdict)?;
    if figures {
        let written = figures_out::write_all(work, rec, &out.join("figures"))?;
        for f in written {
            eprintln!("figure {}", f.display());
        }
    }
    Ok(md)
}

/// Reads `<RUN_DIR>/plan.json` and its work dir (the run dir's parent).
fn read_plan(run: &Path) -> Result<(PathBuf, PlanRecord)> {
    let path = run.join("plan.json");
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "reading {} (a run directory of hyperdet reproduce: <work_dir>/<experiment name>)",
            path.display()
        )
    })?;
    let rec: PlanRecord =
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    let work = run
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    Ok((work, rec))
}

#[derive(clap::Args)]
pub struct TablesArgs {
    /// A run directory of `hyperdet reproduce` (`<work_dir>/<experiment name>`), or an
    /// experiment file (planned as `reproduce` would plan it; nothing runs).
    pub run: PathBuf,
    /// With an experiment file: its work dir (default: the file's `work_dir`).
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// With an experiment file: a real dataset's root (as `reproduce --data`).
    #[arg(long)]
    pub data: Option<PathBuf>,
}

/// `hyperdet tables`: re-renders the tables from stored results (nothing is recomputed); rows
/// whose stages have not finished yet say `pending`.
pub fn tables_main(a: &TablesArgs) -> Result<()> {
    let (work, rec, out) = if a.run.is_file() {
        let (e, p, rec) = plan_of(&ReproduceArgs {
            experiment: a.run.clone(),
            dry_run: true,
            data: a.data.clone(),
            work_dir: a.work_dir.clone(),
            no_figures: true,
            device: None,
            executor: Executor::Local,
            wait: false,
            slurm_job: None,
        })?;
        let out = run_dir(&p.work, &e.file.name);
        (p.work.clone(), rec, out)
    } else {
        if a.run.extension().is_some_and(|e| e == "toml") {
            bail!(
                "experiment file {} does not exist (or pass a run directory of hyperdet reproduce)",
                a.run.display()
            );
        }
        if a.work_dir.is_some() || a.data.is_some() {
            bail!("--work-dir and --data go with an experiment file, not a run directory");
        }
        let (work, rec) = read_plan(&a.run)?;
        (work, rec, a.run.clone())
    };
    let tables = tables::build_all(&work, &rec)?;
    let verdict = tables::verdict(&work, &rec)?;
    let md = tables::write_all_with(&out.join("tables"), &tables, &verdict)?;
    println!("{md}");
    if let Some(states) = slurm::tables_report(&work, &out, &rec)? {
        eprint!("{states}");
    }
    let pending = tables::pending_rows(&tables);
    if pending > 0 {
        eprintln!(
            "{pending} row(s) pending: their stages have not finished (hyperdet reproduce resumes them)"
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A run directory of `hyperdet reproduce`.
    pub run: PathBuf,
    /// Index of the validation keyframe (default: the experiment's `render.keyframe`).
    #[arg(long)]
    pub keyframe: Option<usize>,
    /// PNG to write (default: `<RUN_DIR>/figures/bev.png`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `hyperdet render`: the BEV figure of one keyframe from a run's stored clouds and predictions.
pub fn render_main(a: &RenderArgs) -> Result<()> {
    let (work, rec) = read_plan(&a.run)?;
    let Some(mut r) = rec.render.clone() else {
        bail!(
            "{}: the experiment has no [render] table (render.detector and render.input name the row to draw)",
            a.run.display()
        );
    };
    if let Some(k) = a.keyframe {
        r.keyframe = k;
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| a.run.join("figures").join("bev.png"));
    figures_out::bev(&work, &r, &out)?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use plan::Stage;
    use std::collections::BTreeSet;

    fn smoke() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/smoke.toml")
    }

    fn plan_text(text: &str) -> Result<(Planner, PlanRecord)> {
        let d = tempfile::tempdir()?;
        let p = d.path().join("e.toml");
        std::fs::write(&p, text)?;
        let e = Experiment::load(&p)?;
        let mut pl = Planner::new(&d.path().join("work"), None);
        let rec = pl.plan(&e, &p)?;
        Ok((pl, rec))
    }

    fn hashes(p: &Planner) -> BTreeSet<String> {
        p.stages.iter().map(|s| s.dir_name()).collect()
    }

    /// Tables of a run whose stages have not all finished: every unfinished row says pending
    /// (no error), Table 2 waits for its stage, and a finished stage's row shows its result.
    #[test]
    fn unfinished_stages_give_pending_rows() {
        let d = tempfile::tempdir().unwrap();
        let e = Experiment::load(&smoke()).unwrap();
        let mut pl = Planner::new(&d.path().join("work"), None);
        let rec = pl.plan(&e, &smoke()).unwrap();
        let none = tables::build_all(&pl.work, &rec).unwrap();
        assert!(none.iter().all(|t| t.name != "table2"));
        let t1 = none.iter().find(|t| t.name == "table1").unwrap();
        assert_eq!(t1.rows.len(), 10);
        // Table 1's ten rows, Table 3's three, the two runs of the recovery sweep.
        assert_eq!(tables::pending_rows(&none), 10 + 3 + 2);
        // A row of one run (VoxelNeXt on the diffusion input); a row of three seeds stays
        // pending until all three have finished.
        let stage = &rec.base.table1[2].stages[0];
        let dir = pl.work.join("stages").join(stage);
        std::fs::create_dir_all(&dir).unwrap();
        let record = serde_json::json!({"key": null, "result": {
            "mean_ap": 0.25, "score": 0.5, "score_name": "NDS", "arch": "VoxelNeXt"}});
        std::fs::write(exec::record_path(&dir), record.to_string()).unwrap();
        let some = tables::build_all(&pl.work, &rec).unwrap();
        assert_eq!(tables::pending_rows(&some), 10 + 3 + 2 - 1);
        let md = some.iter().find(|t| t.name == "table1").unwrap().markdown();
        assert!(md.contains("| 1 | 0.2500 | - | 0.5000 | - | NDS |"), "{md}");
        // A record that cannot be read is an error, not a pending row.
        std::fs::write(exec::record_path(&dir), "{not json").unwrap();
        let err = tables::build_all(&pl.work, &rec).unwrap_err();
        assert!(format!("{err:#}").contains("parsing"), "{err:#}");
    }

    #[test]
    fn the_smoke_plan_has_every_stage_once_in_dependency_order() {
        let text = std::fs::read_to_string(smoke()).unwrap();
        let (p, rec) = plan_text(&text).unwrap();
        let kinds: Vec<&str> = p.stages.iter().map(|s| s.kind).collect();
        // dataset, quality, refine, 2 generators, distill, 3 enhance, 10 detector rows (two of
        // them under 3 seeds: 14 trainings), infer, and the recovery sweep's one extra enhance
        // (one sampling pass for both thresholds).
        assert_eq!(kinds.iter().filter(|k| **k == "train-det").count(), 14);
        assert_eq!(kinds.iter().filter(|k| **k == "train-gen").count(), 2);
        assert_eq!(kinds.iter().filter(|k| **k == "enhance").count(), 4);
        assert_eq!(p.stages.len(), 25);
        let seeds: Vec<usize> = rec.base.table1.iter().map(|r| r.stages.len()).collect();
        assert_eq!(seeds, [3, 3, 1, 1, 1, 1, 1, 1, 1, 1]);
        for (i, s) in p.stages.iter().enumerate() {
            assert!(
                s.deps.iter().all(|d| *d < i),
                "{} depends on a later stage",
                s.label
            );
            // Every run writes into its own stage directory.
            if let plan::Job::TrainGen { config }
            | plan::Job::Distill { config }
            | plan::Job::TrainDet { config } = &s.job
            {
                let out = config["out_dir"].as_str().unwrap();
                assert_eq!(Path::new(out), s.dir, "{}", s.label);
            }
        }
        assert_eq!(rec.sweeps[0].runs.len(), 2);
        // Both runs of the recovery sweep read rows 1 and 2 of one enhance stage.
        let r: Vec<(String, usize)> = rec.sweeps[0]
            .runs
            .iter()
            .map(|r| (r.rows.table3[0].1.clone(), r.rows.table3[0].2))
            .collect();
        assert_eq!(r[0].0, r[1].0);
        assert_eq!((r[0].1, r[1].1), (1, 2));
    }

    #[test]
    fn a_change_reruns_only_the_stages_it_reaches() {
        let text = std::fs::read_to_string(smoke()).unwrap();
        let (base, _) = plan_text(&text).unwrap();
        // VoxelNeXt's learning rate: only its five rows (nine trainings: two rows under three
        // seeds) and the infer stage change.
        let lr = text.replacen("lr = 3e-3", "lr = 2e-3", 1);
        let (p, _) = plan_text(&lr).unwrap();
        let changed: Vec<&str> = p
            .stages
            .iter()
            .filter(|s| !hashes(&base).contains(&s.dir_name()))
            .map(|s| s.kind)
            .collect();
        assert_eq!(
            changed,
            vec!["train-det"; 9]
                .into_iter()
                .chain(["infer"])
                .collect::<Vec<_>>()
        );
        // The recovery threshold: the generators' training is kept, their enhance stages and
        // everything downstream of them rerun.
        let th = text.replace(
            "[gen.sample]",
            "[gen.recovery]\nthreshold = 50.0\n\n[gen.sample]",
        );
        let (p, _) = plan_text(&th).unwrap();
        let changed: BTreeSet<&str> = p
            .stages
            .iter()
            .filter(|s| !hashes(&base).contains(&s.dir_name()))
            .map(|s| s.kind)
            .collect();
        assert_eq!(
            changed,
            ["enhance", "train-det", "infer"].into_iter().collect()
        );
        let kept: BTreeSet<&str> = p
            .stages
            .iter()
            .filter(|s| hashes(&base).contains(&s.dir_name()))
            .map(|s| s.kind)
            .collect();
        assert!(kept.contains("train-gen") && kept.contains("distill"));
        // Key order and spelling of defaults do not change a hash.
        let defaulted = text.replace("target = \"fg_plus_radar\"\n", "");
        assert_ne!(defaulted, text);
        let (p, _) = plan_text(&defaulted).unwrap();
        assert_eq!(
            hashes(&p),
            hashes(&base),
            "fg_plus_radar is the default target"
        );
    }

    #[test]
    fn a_sweep_value_equal_to_the_base_shares_its_stage() {
        let text = std::fs::read_to_string(smoke()).unwrap()
            + "\n[[sweep]]\ntable = \"table2\"\n\"refine.validate.tau_d\" = [5.0, 10.0]\n";
        let (p, rec) = plan_text(&text).unwrap();
        let q: Vec<&Stage> = p.stages.iter().filter(|s| s.kind == "quality").collect();
        assert_eq!(
            q.len(),
            2,
            "10 m is the paper's default: one new quality stage"
        );
        assert_eq!(rec.sweeps[1].runs[1].rows.table2, rec.base.table2);
        assert_ne!(rec.sweeps[1].runs[0].rows.table2, rec.base.table2);
    }

    #[test]
    fn bad_experiments_are_errors_naming_the_key() {
        let text = std::fs::read_to_string(smoke()).unwrap();
        let err = |t: String| format!("{:#}", plan_text(&t).err().expect("must fail"));
        let e = err(text.replace("[gen.views]", "[gen.views]\nresolutoin = 3"));
        assert!(e.contains("resolutoin"), "{e}");
        let e =
            err(text.clone()
                + "\n[[sweep]]\ntable = \"table3\"\n\"gen.recovery.treshold\" = [1.0]\n");
        assert!(e.contains("treshold"), "{e}");
        let e =
            err(text.clone()
                + "\n[[sweep]]\ntable = \"table3\"\n\"genn.views.resolution\" = [16]\n");
        assert!(
            e.contains("genn.views.resolution") && e.contains("unknown key"),
            "{e}"
        );
        let e = err(text.replace("[gen.views]", "[gen.data]\nroot = \"x\"\n\n[gen.views]"));
        assert!(e.contains("gen.data.root is set by the runner"), "{e}");
        let e = err(text.replace(
            "detectors = [\"voxelnext\", \"centerpoint\"]",
            "detectors = [\"pointpillars\"]",
        ));
        assert!(e.contains("no [detector.pointpillars] table"), "{e}");
        let e = err(text.replace("name = \"smoke\"", "name = \"smoke\"\nworkdir = \"x\""));
        assert!(e.contains("workdir"), "{e}");
        let e = err(text.replace("synth = \"smoke\"", "root = \"/nonexistent/truckscenes\""));
        assert!(
            e.contains("/nonexistent/truckscenes does not exist") && e.contains("--data"),
            "{e}"
        );
        let e = err(text.replace("seeds = [0, 1, 2]", "seeds = [0, 1, 1]"));
        assert!(e.contains("table1.seeds: seed 1 is listed twice"), "{e}");
        let e = err(text.replace(
            "seeded_inputs = [\"single_sweep\", \"refined\"]",
            "seeded_inputs = [\"single_sweep\", \"refined\"]\nseeded_inpts = []",
        ));
        assert!(e.contains("seeded_inpts"), "{e}");
        let e = err(text.replace(
            "seeded_detectors = [\"voxelnext\"]",
            "seeded_detectors = [\"pointpillars\"]",
        ));
        assert!(
            e.contains("table1.seeded_detectors: pointpillars is not in table1.detectors"),
            "{e}"
        );
        let e = err(text.replace("seeds = [0, 1, 2]\n", ""));
        assert!(e.contains("table1.seeded_inputs needs table1.seeds"), "{e}");
    }

    /// A seed equal to the detector's own `train.seed` is the unseeded run (same stage); the
    /// other seeds are new stages whose config differs only in `train.seed`.
    #[test]
    fn a_seeded_row_shares_its_first_seed_with_the_unseeded_run() {
        let text = std::fs::read_to_string(smoke()).unwrap();
        let (seeded, rec) = plan_text(&text).unwrap();
        let plain = text.replace("seeds = [0, 1, 2]\n", "").replace(
            "seeded_inputs = [\"single_sweep\", \"refined\"]\nseeded_detectors = [\"voxelnext\"]\n",
            "",
        );
        let (unseeded, plain_rec) = plan_text(&plain).unwrap();
        assert_eq!(plain_rec.base.table1.len(), rec.base.table1.len());
        for (a, b) in rec.base.table1.iter().zip(&plain_rec.base.table1) {
            assert_eq!(a.stages[0], b.stages[0], "{} / {:?}", a.detector, a.input);
        }
        let row = &rec.base.table1[0];
        assert_eq!(row.seeds, [Some(0), Some(1), Some(2)]);
        let seed_of = |p: &Planner, dir: &str| {
            let st = p.stages.iter().find(|s| s.dir_name() == dir).unwrap();
            let plan::Job::TrainDet { config } = &st.job else {
                panic!("not a detector stage")
            };
            config["train"]["seed"].as_integer().unwrap()
        };
        let seeds: Vec<i64> = row.stages.iter().map(|d| seed_of(&seeded, d)).collect();
        assert_eq!(seeds, [0, 1, 2]);
        assert_eq!(seed_of(&unseeded, &plain_rec.base.table1[0].stages[0]), 0);
        assert_eq!(hashes(&seeded).len(), hashes(&unseeded).len() + 4);
    }

    /// Mean and sample std against hand values; the separation rule (every seed beats every
    /// seed of the reference) on overlapping and disjoint ranges.
    #[test]
    fn seed_statistics_and_separation() {
        use tables::{Separation, mean_std, separation};
        let (m, s) = mean_std(&[0.1, 0.2, 0.6]);
        assert!((m - 0.3).abs() < 1e-12);
        // deviations -0.2, -0.1, 0.3: squares 0.04 + 0.01 + 0.09 = 0.14, / 2 = 0.07
        assert!((s - 0.07f64.sqrt()).abs() < 1e-12, "{s}");
        assert!(mean_std(&[0.5]).1.is_nan());
        assert_eq!(separation(&[0.3, 0.4], &[0.1, 0.29]), Separation::Higher);
        assert_eq!(separation(&[0.1, 0.2], &[0.25, 0.3]), Separation::Lower);
        assert_eq!(separation(&[0.1, 0.3], &[0.25, 0.4]), Separation::Within);
        assert_eq!(
            separation(&[0.3, 0.4], &[0.3, 0.1]),
            Separation::Within,
            "a tie overlaps"
        );
        assert_eq!(separation(&[0.9], &[0.1, 0.2]), Separation::Unknown);
    }
}
