//! Fuzzes the PCD parser and the typed radar/LiDAR views: any byte string must give a value
//! or an error, never a panic, an abort or an unbounded allocation.
//!
//! The body is `hyperdet_fuzz::pcd_parse::run` (`fuzz/src/pcd_parse.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::pcd_parse::run(data));
