//! The `hyperdet` command-line interface.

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
}

fn main() -> Result<()> {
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
    }
    Ok(())
}
