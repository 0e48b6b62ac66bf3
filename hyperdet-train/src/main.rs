//! The `hyperdet` command-line interface.
//!
//! Exit codes: 0 on success; 2 when the command cannot do its work: a bad argument (clap's
//! own code), a missing or corrupt file, an unknown or impossible config key, a dataset that
//! fails its checks. The reason is one line on stderr, `error: ` then the error chain joined
//! by `: ` (TOML's source snippets dropped), naming the file, key or token. A panic (exit
//! code 101) is a bug.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "hyperdet",
    version,
    about = "HyperDet: radar-only 3D detection with hyper 4D radar point clouds"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Summarise a TruckScenes-format dataset: version, scenes, keyframes, sensors, classes.
    Info {
        /// Dataset root (the folder holding `v1.x-<split>/`, `samples/`, `sweeps/`).
        root: PathBuf,
        /// Version directory (default: auto-detected as the devkit does).
        #[arg(long)]
        version: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Write the synthetic world: `--preset smoke|mini|FILE.toml --out DIR [--format omnihd]`.
    Synth(hyperdet_train::synth_cmd::SynthArgs),
    /// Realism statistics of a TruckScenes-format dataset beside the real-data figures.
    Stats(hyperdet_train::stats_cmd::StatsArgs),
    /// Refine radar (accumulate, validate, compensate) and build pseudo-radar targets for every keyframe into a cache.
    Refine(hyperdet_train::refine_cmd::RefineArgs),
    /// Input quality (paper Table 2): accumulated vs +validation vs +compensation.
    Quality(hyperdet_train::refine_cmd::QualityArgs),
    /// Score a detection submission: `--data ROOT --split S --results FILE --protocol truckscenes-50m|truckscenes|omnihd [--json] [--out FILE]`.
    Eval(hyperdet_train::eval_cmd::EvalArgs),
    /// Train the generator (EDM diffusion or flow matching) from a config; resumes from the run's checkpoint.
    TrainGen(hyperdet_train::generator::TrainGenArgs),
    /// Distil a trained EDM generator into a one-step consistency student; resumes from the run's checkpoint.
    Distill(hyperdet_train::generator::DistillArgs),
    /// Write the hyper cloud of every keyframe of a split with a trained generator (and score it: --eval).
    Enhance(hyperdet_train::generator::EnhanceArgs),
    /// Train a detector (VoxelNeXt or CenterPoint) from an experiment config; resumes from the run's checkpoint.
    TrainDet(hyperdet_train::det::TrainDetArgs),
    /// Run a trained detector over a split and write a submission JSON.
    Detect(hyperdet_train::det::DetectArgs),
    /// The deployed radar-only pipeline: raw radar sweeps -> refinement -> generator -> detector -> submission, with per-stage latency.
    Infer(hyperdet_train::infer::InferArgs),
    /// Run an experiment file: every stage (content-addressed, resumable), then its tables and figures.
    Reproduce(hyperdet_train::reproduce::ReproduceArgs),
    /// Re-render the tables of a `reproduce` run directory from its stored results.
    Tables(hyperdet_train::reproduce::TablesArgs),
    /// Draw the BEV figure (single sweep / refined / hyper cloud) of a `reproduce` run's keyframe.
    Render(hyperdet_train::reproduce::RenderArgs),
    /// Benchmarks of the hot paths.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Milliseconds per keyframe of each refinement step, ground removal and targets (one thread).
    Refine(hyperdet_train::refine_cmd::BenchRefineArgs),
    /// Detector forward latency per keyframe and training step time.
    Det(hyperdet_train::det::BenchDetArgs),
    /// Generator: one denoiser evaluation, training step, sampling per keyframe, GFLOPs, peak RSS.
    Gen(hyperdet_train::generator::BenchGenArgs),
}

fn main() -> std::process::ExitCode {
    // Before any thread or large buffer: glibc keeps large blocks for reuse.
    hyperdet_kernels::malloc::configure();
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            std::process::ExitCode::from(2)
        }
    }
}

/// An error chain on one line: the causes joined by `: `, and of multi-line messages (TOML's
/// errors quote the offending line between `|` gutters) only the text lines.
fn one_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let msg: String = cause
            .to_string()
            .lines()
            .map(str::trim)
            .filter(|l| {
                let gutter = l
                    .trim_start_matches(|c: char| c.is_ascii_digit())
                    .trim_start();
                !l.is_empty() && !gutter.starts_with('|')
            })
            .collect::<Vec<_>>()
            .join(" ");
        // anyhow's context often repeats its source's text; keep each piece once.
        if !parts.last().is_some_and(|p| p.ends_with(&msg)) {
            parts.push(msg);
        }
    }
    parts.join(": ")
}

fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Info {
            root,
            version,
            json,
        } => {
            let ds = match &version {
                Some(v) => hyperdet_data::Dataset::open_version(&root, v),
                None => hyperdet_data::Dataset::open(&root),
            }
            .with_context(|| format!("opening dataset {}", root.display()))?;
            let info = hyperdet_train::info::summarize(&ds);
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                print!("{}", hyperdet_train::info::render(&info));
            }
        }
        Command::Synth(a) => hyperdet_train::synth_cmd::main(&a)?,
        Command::Eval(a) => hyperdet_train::eval_cmd::main(&a)?,
        Command::Stats(a) => hyperdet_train::stats_cmd::main(&a)?,
        Command::Refine(a) => hyperdet_train::refine_cmd::refine_main(&a)?,
        Command::Quality(a) => hyperdet_train::refine_cmd::quality_main(&a)?,
        Command::TrainGen(a) => hyperdet_train::generator::train_gen_main(&a)?,
        Command::Distill(a) => hyperdet_train::generator::distill_main(&a)?,
        Command::Enhance(a) => hyperdet_train::generator::enhance_main(&a)?,
        Command::TrainDet(a) => hyperdet_train::det::train_det_main(&a)?,
        Command::Infer(a) => hyperdet_train::infer::infer_main(&a)?,
        Command::Detect(a) => hyperdet_train::det::detect_cmd(&a)?,
        Command::Reproduce(a) => hyperdet_train::reproduce::reproduce_main(&a)?,
        Command::Tables(a) => hyperdet_train::reproduce::tables_main(&a)?,
        Command::Render(a) => hyperdet_train::reproduce::render_main(&a)?,
        Command::Bench(BenchCommand::Det(a)) => hyperdet_train::det::bench_det_main(&a)?,
        Command::Bench(BenchCommand::Gen(a)) => hyperdet_train::generator::bench_gen_main(&a)?,
        Command::Bench(BenchCommand::Refine(a)) => {
            hyperdet_train::refine_cmd::bench_refine_main(&a)?
        }
    }
    Ok(())
}
