//! PNG figures for HyperDet: bird's-eye-view detection panels, line charts
//! (training curves) and grouped bar charts (per-range AP).
//!
//! Drawing is done with `tiny-skia` (anti-aliased paths) plus direct pixel
//! writes for dots and `font8x8` bitmap text; encoding uses `png`. No
//! function here panics on odd input: non-finite values are skipped and image
//! sides are clamped to `1..=8192`.
//!
//! One file per kind of figure: [`image`] (the RGBA image, PNG in and out), [`canvas`] (what
//! all draw with), [`bev`] (detection panels), [`axes`] (a chart's frame and ticks), [`line`]
//! and [`bar`] (the charts).

use anyhow::{Context, Result, bail};
use font8x8::legacy::BASIC_LEGACY;
use tiny_skia::{
    FillRule, LineCap, LineJoin, Mask, Paint, Path, PathBuilder, Pixmap, Rect, Stroke, Transform,
};

mod axes;
mod bar;
mod bev;
mod canvas;
mod image;
mod line;
#[cfg(test)]
mod tests;

use axes::*;
pub use bar::bar_chart;
pub use bev::{BevBox, BevPanel, BevPoint, BevStyle, bev_pixel, render_bev};
use canvas::*;
pub use image::{Image, decode_png};
pub use line::{Series, line_chart};

pub(super) const MAX_SIDE: u32 = 8192;
pub(super) const M: f32 = 8.0; // outer margin in pixels
pub(super) const BEV_GAP: f32 = 8.0;
pub(super) const FIG_BG: [u8; 3] = [12, 13, 17];
pub(super) const PANEL_BG: [u8; 3] = [24, 26, 33];
pub(super) const GRID: [u8; 3] = [42, 45, 56];
pub(super) const GRID_AXIS: [u8; 3] = [64, 68, 82];
pub(super) const LIGHT_TEXT: [u8; 3] = [232, 232, 236];
pub(super) const GT_COLOR: [u8; 3] = [40, 235, 70];
pub(super) const PRED_COLOR: [u8; 3] = [255, 60, 60];
pub(super) const DARK_TEXT: [u8; 3] = [30, 30, 34];
pub(super) const CHART_GRID: [u8; 3] = [228, 228, 232];
pub(super) const AXIS_COLOR: [u8; 3] = [70, 70, 76];
/// Tableau-10 series colours (0xRRGGBB).
pub(super) const PALETTE: [u32; 10] = [
    0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b, 0xe377c2, 0x7f7f7f, 0xbcbd22,
    0x17becf,
];
/// Viridis sampled at 0.125, 0.25, ..., 1.0 (0xRRGGBB; the darkest eighth is
/// dropped so that the low end stays visible on the dark panel background).
pub(super) const VIRIDIS: [u32; 8] = [
    0x472c7a, 0x3b518b, 0x2c718e, 0x21908d, 0x27ad81, 0x5cc863, 0xaadc32, 0xfde725,
];

pub(super) fn rgb(c: u32) -> [u8; 3] {
    [(c >> 16) as u8, (c >> 8) as u8, c as u8]
}

pub(super) fn series_color(i: usize) -> [u8; 3] {
    rgb(PALETTE[i % PALETTE.len()])
}
