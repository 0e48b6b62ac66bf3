//! # hyperdet-kernels
//!
//! The host kernels the CPU backend (burn's Flex) runs where burn's generic layers were slow,
//! shared by the generator (`hyperdet-gen`) and the detectors (`hyperdet-det`), and the
//! process-wide switches they read:
//!
//! - [`matmul`]: [`gemm_into`](matmul::gemm_into), the one wrapper around the `gemm` crate;
//! - [`conv2d`]: dense 2D convolution (im2col + `gemm`), forward and backward, one autodiff
//!   operation (the UNet's convolutions, CenterPoint's BEV backbone and heads);
//! - [`group_norm`]: the UNet's GroupNorm (+ scale-shift + SiLU) as one host pass in inference;
//! - [`isa`]: the one instruction-set dispatch (`HYPERDET_FUSED`, `HYPERDET_NO_FUSED`, read
//!   once) and [`multiversion!`], a loop compiled once per instruction set;
//! - [`autodiff`]: the glue that records a host kernel as one operation of burn's autodiff
//!   graph ([`record`](autodiff::record), [`host_f32`](autodiff::host_f32));
//! - [`malloc`]: glibc's allocator kept from returning the kernels' buffers between steps
//!   (`HYPERDET_SYSTEM_MALLOC`).
//!
//! Not here: anything that knows a model, a sparse layout or a config. The sparse convolution's
//! rule books and fused pair tiles, and the sparse batch norm, stay in `hyperdet-det` (they
//! read its rule books), built on this crate's dispatch, glue and products. Every kernel here
//! falls back to burn's layer where it does not apply (another device or dtype), and gives the
//! same bits whatever the thread count.

pub mod autodiff;
pub mod conv2d;
pub mod group_norm;
pub mod isa;
pub mod malloc;
pub mod matmul;
pub mod norm_conv;

#[cfg(test)]
mod testing;
