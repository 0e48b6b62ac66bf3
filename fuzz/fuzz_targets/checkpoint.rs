//! Fuzzes the checkpoint reader (`hyperdet-train`'s `run::checkpoint`, an `HDCK` container).
//!
//! The first byte says how the rest becomes a file: bit 0 writes the `HDCK` magic and version 2
//! over its first 8 bytes, bit 1 appends the right FNV-1a checksum (so that the fuzzer reaches
//! the header and the payload instead of stopping at the checksum). The file is decoded; where
//! it decodes, every group is read back as a module's tensors and as Adam moments, and the
//! checkpoint must survive `encode` and `decode` unchanged (its encoding is a fixed point).
//! Every step gives a value or an error, never a panic, an abort or an unbounded allocation.
//!
//! The body is `hyperdet_fuzz::checkpoint::run` (`fuzz/src/checkpoint.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::checkpoint::run(data));
