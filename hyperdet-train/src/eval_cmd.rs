//! `hyperdet eval`: scores a detection submission on a split of a dataset with one of the
//! evaluation protocols of `hyperdet_det::eval` (FORMATS.md sections 2-3), prints the summary
//! as a table (or JSON) and optionally writes it as JSON.
//!
//! Protocols:
//! - `truckscenes`: truckscenes-devkit 1.2.0 `detection_cvpr_2024` (150 m / 75 m class ranges);
//!   boxes in the global frame.
//! - `truckscenes-50m`: the same with every class range 50 m (the paper's setting).
//! - `omnihd`: OmniHD-Scenes mAP / ODS. On an **OmniHD-format** root the ground truth is the
//!   OmniHD annotations themselves, in the ego frame, with their visibility flag
//!   (`hyperdet_det::eval::load_gt_omnihd`). On a **TruckScenes-format** root (the synthetic
//!   world, say) it is every annotation of the split's samples whose category has an OmniHD
//!   class (see
//!   `hyperdet_det::eval::omnihd::truckscenes_category_to_class`: car, large_vehicle, pedestrian,
//!   and cycles with a rider as rider), moved into the ego frame of the sample's `LIDAR_LEFT`
//!   keyframe pose (centre, rotation and velocity), all counted as visible. Predictions must be
//!   in that same ego frame; the protocol keeps boxes with `|x| <= 60`, `|y| <= 40` m.
//!
//! The JSON written has the shape of the devkit's `metrics_summary.json` (plus `score_name`,
//! `score`, and the submission's `meta`), NaN as `null`.

use anyhow::{Context, Result};
use clap::builder::TypedValueParser as _;
use hyperdet_data::Dataset;
use hyperdet_data::truckscenes::OpenOptions;
use hyperdet_det::eval::{
    EvalBoxes, Protocol, Submission, Summary, load_gt_ego, prepare_omnihd_owned,
    prepare_truckscenes_owned,
};
use std::path::{Path, PathBuf};

/// The `--protocol` parser: one of [`Protocol::NAMES`] (clap lists them on a bad value).
fn protocol_parser() -> impl clap::builder::TypedValueParser<Value = Protocol> {
    clap::builder::PossibleValuesParser::new(Protocol::NAMES)
        .map(|s| s.parse::<Protocol>().expect("one of the possible values"))
}

/// Arguments of `hyperdet eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Dataset root, TruckScenes or OmniHD-Scenes format (the folder holding `v1.x-<split>/`).
    #[arg(long)]
    pub data: PathBuf,
    /// Version directory (default: auto-detected as the devkit does).
    #[arg(long)]
    pub version: Option<String>,
    /// Split to evaluate (`val`, `mini_val`, or a split of the dataset's `splits.json`).
    #[arg(long)]
    pub split: String,
    /// Submission JSON: `{"meta": {...}, "results": {sample_token: [box, ...]}}`; boxes in the
    /// global frame for the TruckScenes protocols, in the keyframe ego frame for `omnihd`.
    #[arg(long)]
    pub results: PathBuf,
    /// Evaluation protocol.
    #[arg(long, value_parser = protocol_parser())]
    pub protocol: Protocol,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also write the summary JSON to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the wall-clock time of each phase (tables, submission, filters, evaluation) to
    /// stderr.
    #[arg(long)]
    pub timings: bool,
}

/// What an evaluation produced.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    pub summary: Summary,
    /// The summary JSON with the submission's `meta` added.
    pub json: serde_json::Value,
}

/// What an evaluation loaded: the dataset tables and the filtered ground truth and
/// predictions.
struct Loaded {
    _dataset: Dataset,
    _boxes: (EvalBoxes, EvalBoxes),
}

/// Evaluates `args.results` on `args.split` of `args.data` under `args.protocol`.
pub fn evaluate(args: &EvalArgs) -> Result<EvalOutcome> {
    evaluate_keeping(args).map(|(outcome, _loaded)| outcome)
}

/// [`evaluate`], also handing back what it loaded (for [`main`] to leave to the OS at exit).
fn evaluate_keeping(args: &EvalArgs) -> Result<(EvalOutcome, Loaded)> {
    // The tables and the submission are read at the same time (neither needs the other). The
    // evaluation reads annotations, samples and poses; not the ego-motion tables.
    let t0 = std::time::Instant::now();
    let timed = |what: &str, t: std::time::Instant| {
        if args.timings {
            eprintln!(
                "{what}: {:.1} ms (at {:.1} ms)",
                t.elapsed().as_secs_f64() * 1e3,
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
    };
    let (ds, sub) = rayon::join(
        || {
            let t = std::time::Instant::now();
            let ds = Dataset::open_with(
                &args.data,
                args.version.as_deref(),
                OpenOptions::annotations_only(),
            );
            timed("tables", t);
            ds
        },
        || {
            let t = std::time::Instant::now();
            let sub = Submission::read(&args.results);
            timed("submission", t);
            sub
        },
    );
    let ds = ds.with_context(|| format!("opening dataset {}", args.data.display()))?;
    let Submission { meta, results } =
        sub.with_context(|| format!("reading results {}", args.results.display()))?;
    let cfg = args.protocol.config();
    let t = std::time::Instant::now();
    let (gt, pred) = match args.protocol {
        Protocol::TruckScenes | Protocol::TruckScenes50m => {
            prepare_truckscenes_owned(&ds, &args.split, results, &cfg)
        }
        Protocol::OmniHd => {
            load_gt_ego(&ds, &args.split).and_then(|gt| prepare_omnihd_owned(gt, results, &cfg))
        }
    }
    .with_context(|| {
        format!(
            "evaluating {} on split {:?} of {} ({} protocol)",
            args.results.display(),
            args.split,
            args.data.display(),
            args.protocol.name()
        )
    })?;
    timed("ground truth and filters", t);
    let t = std::time::Instant::now();
    let summary = hyperdet_det::eval::evaluate(&gt, &pred, &cfg);
    timed("evaluation", t);
    let mut json: serde_json::Value =
        serde_json::from_str(&summary.to_json_pretty()).context("re-reading the summary JSON")?;
    if let serde_json::Value::Object(m) = &mut json {
        m.insert(
            "meta".into(),
            serde_json::to_value(&meta).context("submission meta")?,
        );
    }
    Ok((
        EvalOutcome { summary, json },
        Loaded {
            _dataset: ds,
            _boxes: (gt, pred),
        },
    ))
}

/// Writes the summary JSON atomically.
pub fn write_summary(path: &Path, json: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(json).context("serialising the summary")?;
    hyperdet_data::atomic::write_atomic(path, format!("{text}\n").as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The whole subcommand: evaluate, print, write.
///
/// The tables and boxes are not freed: the process ends right after, and freeing some
/// million allocations would take longer than the OS reclaiming the memory.
pub fn main(args: &EvalArgs) -> Result<()> {
    let (out, loaded) = evaluate_keeping(args)?;
    std::mem::forget(loaded);
    if let Some(path) = &args.out {
        write_summary(path, &out.json)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out.json)?);
    } else {
        println!(
            "{} on split {} ({} protocol)",
            args.results.display(),
            args.split,
            args.protocol.name()
        );
        print!("{}", out.summary.render());
    }
    Ok(())
}
