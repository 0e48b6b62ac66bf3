//! Fuzzes the refinement cache's readers: cloud files (`hyperdet-data`'s `cloud_file`, an
//! `HDCL` container) and the cache directory (`refine::cache`: its `manifest.json` and the
//! entries it lists).
//!
//! The first byte picks the case. Even: the rest is a cloud file (bit 1 writes the `HDCL` magic
//! and version over its first 8 bytes, bit 2 appends the right checksum), decoded. Odd: the rest
//! is `manifest.json` and an entry, split at the first `\0`, written to a fresh directory; the
//! cache is opened with the manifest's own key (when it is a refinement key) and every listed
//! keyframe is read (the entry file stands for the first listed token that is a plain file
//! name). Every step gives a value or an error, never a panic, an abort or an unbounded
//! allocation.
//!
//! The body is `hyperdet_fuzz::cloud_cache::run` (`fuzz/src/cloud_cache.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::cloud_cache::run(data));
