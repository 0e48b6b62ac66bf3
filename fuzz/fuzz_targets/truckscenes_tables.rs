//! Fuzzes the TruckScenes table readers and the reference check: the first byte picks a table,
//! the rest is that table's JSON. It is parsed with the reader's types (FORMATS.md section 1);
//! if it parses, it replaces that table of a valid dataset (the devkit-style fixture), which
//! is then indexed, reference-checked and turned into a `Dataset`. Every step must give a value
//! or an error, never a panic, an abort or an unbounded allocation.
//!
//! The body is `hyperdet_fuzz::truckscenes_tables::run` (`fuzz/src/truckscenes_tables.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::truckscenes_tables::run(data));
