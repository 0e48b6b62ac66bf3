//! # hyperdet-train
//!
//! The top of the house: configs, training loops, checkpoints, logging, the experiment runner
//! and the `hyperdet` command-line interface. Only this crate reads config files, prints
//! progress or picks a backend.

pub mod info;
