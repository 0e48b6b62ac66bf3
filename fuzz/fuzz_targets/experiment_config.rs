//! Fuzzes the detector experiment config (`hyperdet-train`'s `det::config::ExperimentConfig`,
//! the TOML of `hyperdet train-det`): parsing and every check (`ExperimentConfig::check`, which
//! validates the model, refinement and training sections). A config that loads must serialise
//! back to TOML and load again to the same config (compared as JSON, where `NaN` reads as
//! `null`), and give its checkpoint key. Every step gives a value or an error, never a panic.
//!
//! The body is `hyperdet_fuzz::experiment_config::run` (`fuzz/src/experiment_config.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::experiment_config::run(data));
