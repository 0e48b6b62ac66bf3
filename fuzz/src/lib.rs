//! The bodies of the fuzz targets: each `fuzz_targets/<name>.rs` is
//! `fuzz_target!(|data| hyperdet_fuzz::<name>::run(data))`, and the main workspace's
//! `hyperdet-train/tests/fuzz_seeds.rs` runs the same modules (through `#[path]`) on every seed
//! and crash input under `fuzz/seeds/`, on the stable toolchain (docs/reliability.md,
//! "Fuzzing"). A module may use only its dependencies, never `crate::`.

pub mod cloud_cache;
pub mod pcd_parse;
pub mod truckscenes_tables;

#[cfg(feature = "model")]
pub mod checkpoint;
#[cfg(feature = "model")]
pub mod experiment_config;
#[cfg(feature = "model")]
pub mod submission;
