//! The fuzz corpora in the suite, on the stable toolchain: every seed and crash input under
//! `fuzz/seeds/` goes through the very function its fuzz target calls (`fuzz/src/<target>.rs`,
//! loaded here with `#[path]`; the target in `fuzz/fuzz_targets/` is one line calling it), so
//! the oracles of the fuzzers (no panic, the round trips, the two submission readers agreeing)
//! hold on every recorded input, `fuzz/seeds/submission/regression_form_feed` (the crash the
//! `submission` fuzzer found) included. A target without a replay here fails
//! `every_fuzz_target_is_replayed`.

use std::path::{Path, PathBuf};

#[path = "../../fuzz/src/checkpoint.rs"]
mod checkpoint;
#[path = "../../fuzz/src/cloud_cache.rs"]
mod cloud_cache;
#[path = "../../fuzz/src/experiment_config.rs"]
mod experiment_config;
#[path = "../../fuzz/src/pcd_parse.rs"]
mod pcd_parse;
#[path = "../../fuzz/src/submission.rs"]
mod submission;
#[path = "../../fuzz/src/truckscenes_tables.rs"]
mod truckscenes_tables;

/// The targets replayed below, with the directory of their inputs under `fuzz/seeds/`
/// (`pcd_parse`'s seeds are the `.pcd` files at its top).
const REPLAYED: [&str; 6] = [
    "checkpoint",
    "cloud_cache",
    "experiment_config",
    "pcd_parse",
    "submission",
    "truckscenes_tables",
];

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

/// The files of `dir`, sorted; at least one.
fn inputs(dir: &Path, ext: Option<&str>) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .filter(|p| ext.is_none_or(|x| p.extension().is_some_and(|e| e == x)))
        .collect();
    v.sort();
    assert!(!v.is_empty(), "no inputs in {}", dir.display());
    v
}

/// Runs `run` on every input, naming the one that panics.
fn replay(files: &[PathBuf], run: fn(&[u8])) {
    for f in files {
        let bytes = std::fs::read(f).unwrap();
        if std::panic::catch_unwind(|| run(&bytes)).is_err() {
            panic!("{} fails its fuzz target's oracle", f.display());
        }
    }
    eprintln!("{} inputs replayed", files.len());
}

fn seeds(target: &str) -> Vec<PathBuf> {
    inputs(&fuzz_dir().join("seeds").join(target), None)
}

#[test]
fn pcd_parse_seeds() {
    replay(
        &inputs(&fuzz_dir().join("seeds"), Some("pcd")),
        pcd_parse::run,
    );
}

#[test]
fn truckscenes_tables_seeds() {
    replay(&seeds("truckscenes_tables"), truckscenes_tables::run);
}

#[test]
fn cloud_cache_seeds() {
    replay(&seeds("cloud_cache"), cloud_cache::run);
    // the target's scratch directory of this process
    for base in [PathBuf::from("/dev/shm"), std::env::temp_dir()] {
        let _ = std::fs::remove_dir_all(
            base.join(format!("hyperdet-fuzz-cache-{}", std::process::id())),
        );
    }
}

#[test]
fn checkpoint_seeds() {
    replay(&seeds("checkpoint"), checkpoint::run);
}

#[test]
fn submission_seeds_and_crash_inputs() {
    let files = seeds("submission");
    assert!(
        files.iter().any(|f| f.ends_with("regression_form_feed")),
        "the form-feed crash input is missing"
    );
    replay(&files, submission::run);
}

#[test]
fn experiment_config_seeds() {
    replay(&seeds("experiment_config"), experiment_config::run);
}

#[test]
fn every_fuzz_target_is_replayed() {
    let mut targets: Vec<String> = inputs(&fuzz_dir().join("fuzz_targets"), Some("rs"))
        .iter()
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    targets.sort();
    assert_eq!(
        targets, REPLAYED,
        "a fuzz target without a replay test here"
    );
    // and each target is the one-line call of the body replayed here
    for t in &targets {
        let text =
            std::fs::read_to_string(fuzz_dir().join(format!("fuzz_targets/{t}.rs"))).unwrap();
        let call = format!("fuzz_target!(|data: &[u8]| hyperdet_fuzz::{t}::run(data));");
        assert!(
            text.contains(&call),
            "fuzz_targets/{t}.rs does not call {t}::run"
        );
    }
}
