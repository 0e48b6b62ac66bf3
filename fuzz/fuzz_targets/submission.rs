//! Fuzzes the submission reader (`hyperdet-det`'s `eval::submission`). The oracle is that its
//! two readers agree: the hand-written reader of `results` members (where it answers) gives
//! what serde gives, and a whole file read through `Submission::from_json_str` (fast paths
//! first) gives the submission, or the error, of one sequential serde parse.
//!
//! The first byte picks the case: even, the rest is a run of `results` members; odd, a whole
//! file. Inputs that are not UTF-8 are skipped (the file reader refuses them before parsing).
//!
//! The body is `hyperdet_fuzz::submission::run` (`fuzz/src/submission.rs`), which
//! `hyperdet-train/tests/fuzz_seeds.rs` also runs on every seed, on the stable toolchain.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hyperdet_fuzz::submission::run(data));
