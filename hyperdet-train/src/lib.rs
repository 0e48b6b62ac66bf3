//! # hyperdet-train
//!
//! The top of the house: configs, training loops, checkpoints, logging, the experiment runner
//! and the `hyperdet` command-line interface. Only this crate reads config files, prints
//! progress or picks a backend.

pub mod det;
pub mod eval_cmd;
pub mod info;
pub mod refine_cmd;
pub mod run;
pub mod stats_cmd;
pub mod synth_cmd;
