//! `hyperdet stats`: the realism statistics of a TruckScenes-format dataset (SYNTH.md
//! "Realism targets") printed beside the real TruckScenes v1.2-mini figures.

use anyhow::{Context, Result};
use hyperdet_data::Dataset;
use hyperdet_data::stats::{DatasetStats, StatsOptions, compute};
use std::path::{Path, PathBuf};

/// Arguments of `hyperdet stats`.
#[derive(Debug, Clone, clap::Args)]
pub struct StatsArgs {
    /// Dataset root.
    pub root: PathBuf,
    /// Version directory (default: auto-detected as the devkit does).
    #[arg(long)]
    pub version: Option<String>,
    /// Only the scenes of this split.
    #[arg(long)]
    pub split: Option<String>,
    /// At most this many scenes.
    #[arg(long)]
    pub max_scenes: Option<usize>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `hyperdet stats`.
pub fn main(a: &StatsArgs) -> Result<()> {
    let opts = StatsOptions {
        split: a.split.clone(),
        max_scenes: a.max_scenes,
    };
    let s = run(&a.root, a.version.as_deref(), &opts)?;
    if a.json {
        println!("{}", to_json(&s)?);
    } else {
        print!("{}", s.render());
    }
    Ok(())
}

/// Opens `root` and computes its statistics.
pub fn run(root: &Path, version: Option<&str>, opts: &StatsOptions) -> Result<DatasetStats> {
    let ds = match version {
        Some(v) => Dataset::open_version(root, v),
        None => Dataset::open(root),
    }
    .with_context(|| format!("opening dataset {}", root.display()))?;
    compute(&ds, opts).with_context(|| format!("computing statistics of {}", root.display()))
}

/// The JSON form: the statistics plus the comparison rows.
pub fn to_json(s: &DatasetStats) -> Result<String> {
    #[derive(serde::Serialize)]
    struct Out<'a> {
        stats: &'a DatasetStats,
        comparison: Vec<hyperdet_data::stats::Row>,
    }
    Ok(serde_json::to_string_pretty(&Out {
        stats: s,
        comparison: s.rows(),
    })?)
}
