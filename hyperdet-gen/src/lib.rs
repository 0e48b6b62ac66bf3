//! # hyperdet-gen
//!
//! Generative foreground enhancement (paper Sec. 3.4-3.5): multi-view occupancy projection, the
//! conditional UNet, EDM diffusion, flow matching, consistency distillation and point recovery,
//! written once against burn's backend-agnostic API.
//!
//!
//! Modules, in the order data flows:
//! - [`views`]: a cloud -> three binary occupancy views (BEV x-y, front y-z, side x-z), batches;
//! - [`unet`]: the conditional ADM-style UNet `F(x, noise label; condition, view)`;
//!   its convolutions and group norms run as host passes on the CPU (`hyperdet_kernels::conv2d`,
//!   `hyperdet_kernels::group_norm`);
//! - [`noise`]: seeded Gaussian draws from a caller-owned RNG;
//! - [`edm`]: EDM preconditioning, loss weighting, Karras schedule, Heun sampler (Karras et al. 2022);
//! - [`flow`]: flow matching on the straight path, Euler sampler (Lipman et al. 2023);
//! - [`consistency`]: consistency distillation to a one-step student (Song et al. 2023);
//! - [`formulation`]: the three behind one type (loss, sampler from given noise, NFE, GFLOPs);
//! - [`flops`]: analytic FLOP count of a UNet evaluation;
//! - [`recovery`]: thresholded views -> voxels -> generated points with inherited attributes;
//! - [`quality`]: generated foreground vs pseudo-radar target foreground (Table 3 metrics).
//!
//! `hyperdet train-gen`, `distill` and `enhance` drive them. `tests/burn_vs_candle.rs`
//! holds burn's dense kernels against candle-core.

pub mod consistency;
pub mod edm;
pub mod flops;
pub mod flow;
pub mod formulation;
pub mod noise;
pub mod quality;
pub mod recovery;
pub mod unet;
pub mod views;
