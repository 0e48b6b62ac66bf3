//! # hyperdet-gen
//!
//! Generative foreground enhancement (paper Sec. 3.4-3.5): multi-view occupancy projection, the
//! conditional UNet, EDM diffusion, flow matching, consistency distillation and point recovery,
//! written once against burn's backend-agnostic API.
//!
//! Status: the crate is a placeholder until the generative-model issue lands; today it carries
//! the cross-check of burn's dense kernels against candle-core (`tests/burn_vs_candle.rs`) that
//! every model here will rely on.

pub mod consistency;
pub mod edm;
pub mod flops;
pub mod flow;
pub mod noise;
pub mod unet;
