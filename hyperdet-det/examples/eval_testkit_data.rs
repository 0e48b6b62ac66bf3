//! Writes the testkit world (tables only) and a deterministic submission on it: the
//! project-written dataset of the devkit parity fixture (`tests/fixtures/eval/testkit`, whose
//! expected numbers come from `tools/fixtures/eval_devkit_fixtures.py --testkit`), or, larger,
//! the eval bench's data.
//!
//! `cargo run --release -p hyperdet-det --example eval_testkit_data -- DATASET_DIR PREDICTIONS_JSON
//! [SCENES KEYFRAMES VERSION SPLIT PER_SAMPLE SEED]` (defaults: 2 4 v1.2-mini mini_val 60 7, the
//! fixture's).

#[path = "../benches/support/eval_data.rs"]
mod eval_data;

use eval_data::{WorldSpec, write_world_and_predictions};
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: eval_testkit_data DATASET_DIR PREDICTIONS_JSON \
                 [SCENES KEYFRAMES VERSION SPLIT PER_SAMPLE SEED]";
    if args.len() < 2 {
        return Err(usage.into());
    }
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.into());
    let spec = WorldSpec {
        scenes: arg(2, "2").parse()?,
        keyframes_per_scene: arg(3, "4").parse()?,
        version: arg(4, "v1.2-mini"),
        split: arg(5, "mini_val"),
        per_sample: arg(6, "60").parse()?,
        seed: arg(7, "7").parse()?,
    };
    write_world_and_predictions(Path::new(&args[0]), &spec, Path::new(&args[1]))?;
    println!("wrote {} and {}", args[0], args[1]);
    Ok(())
}
