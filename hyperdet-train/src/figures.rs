//! PNG figures for HyperDet: bird's-eye-view detection panels, line charts
//! (training curves) and grouped bar charts (per-range AP).
//!
//! Drawing is done with `tiny-skia` (anti-aliased paths) plus direct pixel
//! writes for dots and `font8x8` bitmap text; encoding uses `png`. No
//! function here panics on odd input: non-finite values are skipped and image
//! sides are clamped to `1..=8192`.

use anyhow::{Context, Result, bail};
use font8x8::legacy::BASIC_LEGACY;
use tiny_skia::{
    FillRule, LineCap, LineJoin, Mask, Paint, Path, PathBuilder, Pixmap, Rect, Stroke, Transform,
};

const MAX_SIDE: u32 = 8192;
const M: f32 = 8.0; // outer margin in pixels
const BEV_GAP: f32 = 8.0;
const FIG_BG: [u8; 3] = [12, 13, 17];
const PANEL_BG: [u8; 3] = [24, 26, 33];
const GRID: [u8; 3] = [42, 45, 56];
const GRID_AXIS: [u8; 3] = [64, 68, 82];
const LIGHT_TEXT: [u8; 3] = [232, 232, 236];
const GT_COLOR: [u8; 3] = [40, 235, 70];
const PRED_COLOR: [u8; 3] = [255, 60, 60];
const DARK_TEXT: [u8; 3] = [30, 30, 34];
const CHART_GRID: [u8; 3] = [228, 228, 232];
const AXIS_COLOR: [u8; 3] = [70, 70, 76];
/// Tableau-10 series colours (0xRRGGBB).
const PALETTE: [u32; 10] = [
    0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b, 0xe377c2, 0x7f7f7f, 0xbcbd22,
    0x17becf,
];
/// Viridis sampled at 0.125, 0.25, ..., 1.0 (0xRRGGBB; the darkest eighth is
/// dropped so that the low end stays visible on the dark panel background).
const VIRIDIS: [u32; 8] = [
    0x472c7a, 0x3b518b, 0x2c718e, 0x21908d, 0x27ad81, 0x5cc863, 0xaadc32, 0xfde725,
];

fn rgb(c: u32) -> [u8; 3] {
    [(c >> 16) as u8, (c >> 8) as u8, c as u8]
}

fn series_color(i: usize) -> [u8; 3] {
    rgb(PALETTE[i % PALETTE.len()])
}

/// An RGBA8 image, not premultiplied, row-major, `width * height * 4` bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel bytes, RGBA, row-major.
    pub rgba: Vec<u8>,
}

impl Image {
    /// Encodes the image as an 8-bit RGBA PNG.
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let expected = self.width as usize * self.height as usize * 4;
        if self.width == 0 || self.height == 0 || self.rgba.len() != expected {
            bail!(
                "invalid image: {}x{} with {} bytes",
                self.width,
                self.height,
                self.rgba.len()
            );
        }
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width, self.height);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().context("png header")?;
        writer.write_image_data(&self.rgba).context("png data")?;
        writer.finish().context("png finish")?;
        Ok(out)
    }

    /// The RGBA value at `(x, y)`; `[0, 0, 0, 0]` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 4] {
        if x >= self.width || y >= self.height {
            return [0; 4];
        }
        let i = (y as usize * self.width as usize + x as usize) * 4;
        match self.rgba.get(i..i + 4) {
            Some(p) => [p[0], p[1], p[2], p[3]],
            None => [0; 4],
        }
    }
}

/// Decodes PNG bytes (any bit depth / colour type the `png` crate reads,
/// expanded to 8 bits) into an RGBA8 [`Image`].
pub fn decode_png(bytes: &[u8]) -> Result<Image> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().context("png header")?;
    let size = reader.output_buffer_size().context("png too large")?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).context("png data")?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = match info.color_type {
        png::ColorType::Rgba => 4,
        png::ColorType::Rgb => 3,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Grayscale => 1,
        png::ColorType::Indexed => bail!("unexpanded palette image"),
    };
    if info.bit_depth != png::BitDepth::Eight || info.line_size < w * channels {
        bail!("unsupported png layout");
    }
    let mut rgba = Vec::with_capacity(w * h * 4);
    for row in buf.chunks(info.line_size).take(h) {
        for p in row[..w * channels].chunks_exact(channels) {
            rgba.extend_from_slice(&match channels {
                4 => [p[0], p[1], p[2], p[3]],
                3 => [p[0], p[1], p[2], 255],
                2 => [p[0], p[0], p[0], p[1]],
                _ => [p[0], p[0], p[0], 255],
            });
        }
    }
    if rgba.len() != w * h * 4 {
        bail!("truncated png data");
    }
    Ok(Image {
        width: info.width,
        height: info.height,
        rgba,
    })
}

/// A radar point in the keyframe ego frame (x forward, y left, metres) with
/// its compensated radial (Doppler) velocity in m/s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevPoint {
    /// Forward coordinate, metres.
    pub x: f32,
    /// Leftward coordinate, metres.
    pub y: f32,
    /// Compensated radial velocity, m/s.
    pub doppler: f32,
}

/// A box in the ego frame: centre, length along yaw, width, yaw (radians,
/// counter-clockwise from +x).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevBox {
    /// Centre, forward, metres.
    pub x: f64,
    /// Centre, leftward, metres.
    pub y: f64,
    /// Extent along the heading, metres.
    pub length: f64,
    /// Extent across the heading, metres.
    pub width: f64,
    /// Heading, radians counter-clockwise from +x.
    pub yaw: f64,
}

/// One top-down panel: its title, radar points, ground truth and predictions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BevPanel {
    /// Text drawn above the panel.
    pub title: String,
    /// Points, coloured by Doppler.
    pub points: Vec<BevPoint>,
    /// Ground-truth boxes (green outlines).
    pub gt: Vec<BevBox>,
    /// Predicted boxes (red outlines with a heading tick).
    pub pred: Vec<BevBox>,
}

/// Geometry and colour scaling of [`render_bev`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BevStyle {
    /// Half of the square view's side, metres (the view is `[-h, h]^2`).
    pub half_extent_m: f32,
    /// Side of each square panel, pixels (clamped to `1..=8192`).
    pub panel_px: u32,
    /// Doppler magnitude (m/s) mapped to the ends of the colour map.
    pub doppler_limit: f32,
}

impl Default for BevStyle {
    /// 51.2 m half extent, 512 px panels, +-10 m/s colour range.
    fn default() -> Self {
        Self {
            half_extent_m: 51.2,
            panel_px: 512,
            doppler_limit: 10.0,
        }
    }
}

/// Sanitised BEV geometry shared by [`render_bev`] and [`bev_pixel`].
struct BevGeom {
    px: f32,
    half: f64,
    limit: f32,
    ts: u32,
    title_h: f32,
}

fn bev_geom(style: &BevStyle) -> BevGeom {
    let px = style.panel_px.clamp(1, MAX_SIDE);
    let h = style.half_extent_m;
    let half = if h.is_finite() && h > 0.0 {
        h.clamp(1e-3, 1e7)
    } else {
        51.2
    };
    let l = style.doppler_limit;
    let limit = if l.is_finite() && l > 0.0 { l } else { 10.0 };
    let ts = if px >= 384 { 2 } else { 1 };
    BevGeom {
        px: px as f32,
        half: half as f64,
        limit,
        ts,
        title_h: (8 * ts + 12) as f32,
    }
}

fn clamp_side(v: f64) -> u32 {
    if v.is_finite() {
        v.clamp(1.0, MAX_SIDE as f64) as u32
    } else {
        1
    }
}

fn cmap(t: f32) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.5
    };
    let pos = t * (VIRIDIS.len() - 1) as f32;
    let i = (pos.floor() as usize).min(VIRIDIS.len() - 2);
    let f = pos - i as f32;
    let (a, b) = (rgb(VIRIDIS[i]), rgb(VIRIDIS[i + 1]));
    std::array::from_fn(|c| (a[c] as f32 + (b[c] as f32 - a[c] as f32) * f).round() as u8)
}

/// Maps metres `(x forward, y left)` to the pixel `(px, py)` of panel `panel`
/// in the whole [`render_bev`] image: x points up, y points left, the ego
/// `(0, 0)` sits at the panel centre and `half_extent_m` is half a panel.
pub fn bev_pixel(style: &BevStyle, panel: usize, x: f64, y: f64) -> (f32, f32) {
    let g = bev_geom(style);
    let s = g.px as f64 / 2.0 / g.half;
    let cx = M as f64 + panel as f64 * (g.px + BEV_GAP) as f64 + g.px as f64 / 2.0;
    let cy = g.title_h as f64 + g.px as f64 / 2.0;
    ((cx - y * s) as f32, (cy - x * s) as f32)
}

/// Renders BEV panels side by side (as in a paper's qualitative figure), each
/// a square top-down view centred on the ego vehicle with x pointing up and y
/// pointing left: dark background, a faint 10 m grid, the ego as a white
/// triangle, ground-truth boxes as green outlines, predictions as red outlines
/// with a heading tick, points as dots coloured by Doppler through a
/// viridis-like map clamped to `+-doppler_limit`, a title above each panel and
/// one labelled colour bar on the right. Out-of-view or non-finite points and
/// boxes are skipped; the image is clamped to 8192 px per side.
pub fn render_bev(panels: &[BevPanel], style: &BevStyle) -> Image {
    let g = bev_geom(style);
    let ts = g.ts as f32;
    let cbar_x = M + panels.len() as f32 * (g.px + BEV_GAP);
    let cbar_w = 8.0 * ts + 4.0;
    let width = clamp_side((cbar_x + cbar_w + 8.0 + 9.0 * 8.0 * ts + M) as f64);
    let height = clamp_side((g.title_h + g.px + M) as f64);
    let mut cv = Canvas::new(width, height, FIG_BG);
    let lut: Vec<[u8; 3]> = (0..256).map(|i| cmap(i as f32 / 255.0)).collect();
    for (k, panel) in panels.iter().enumerate() {
        let ox = M + k as f32 * (g.px + BEV_GAP);
        if ox >= width as f32 {
            break;
        }
        let pc = render_panel(panel, &g, &lut);
        cv.blit(&pc, ox as i64, g.title_h as i64);
        // A title too long for the panel at the panel's text scale drops to scale 1 before it
        // is cut.
        let ts = if text_w(&panel.title, g.ts) > g.px {
            1
        } else {
            g.ts
        };
        let title = fit(&panel.title, g.px, ts);
        let tx = ox + (g.px - text_w(&title, ts)) / 2.0;
        cv.text(tx, 6.0, &title, ts, LIGHT_TEXT);
    }
    // Colour bar: +limit at the top, -limit at the bottom.
    let (top, bot) = (g.title_h + g.px * 0.15, g.title_h + g.px * 0.85);
    let (y0, y1) = (top.round() as i64, bot.round() as i64);
    for y in y0..y1 {
        let t = 1.0 - (y - y0) as f32 / (y1 - y0).max(1) as f32;
        let x0 = cbar_x as i64;
        cv.fill_box(x0, y, x0 + cbar_w as i64, y + 1, cmap(t));
    }
    let lx = cbar_x + cbar_w + 6.0;
    let lim = fmt_g(g.limit as f64);
    let half_t = 4.0 * ts;
    cv.text(lx, top - half_t, &format!("+{lim}"), g.ts, LIGHT_TEXT);
    cv.text(lx, (top + bot) / 2.0 - half_t, "0", g.ts, LIGHT_TEXT);
    cv.text(lx, bot - half_t, &format!("-{lim}"), g.ts, LIGHT_TEXT);
    cv.text(cbar_x, top - 16.0 - 16.0 * ts, "Doppler", g.ts, LIGHT_TEXT);
    cv.text(cbar_x, top - 12.0 - 8.0 * ts, "m/s", g.ts, LIGHT_TEXT);
    cv.into_image()
}

fn render_panel(panel: &BevPanel, g: &BevGeom, lut: &[[u8; 3]]) -> Canvas {
    let side = g.px as u32;
    let mut pc = Canvas::new(side, side, PANEL_BG);
    let s = g.px as f64 / 2.0 / g.half;
    let c = g.px as f64 / 2.0;
    let to_px = |x: f64, y: f64| ((c - y * s) as f32, (c - x * s) as f32);
    // Grid: 10 m, coarsened by 10x while there would be more than 25 lines per half.
    let mut step = 10.0f64;
    while g.half / step > 25.0 {
        step *= 10.0;
    }
    let n = (g.half / step).floor() as i64;
    for k in -n..=n {
        let p = (c - k as f64 * step * s).round() as i64;
        let col = if k == 0 { GRID_AXIS } else { GRID };
        pc.fill_box(0, p, side as i64, p + 1, col);
        pc.fill_box(p, 0, p + 1, side as i64, col);
    }
    pc.text(
        4.0,
        g.px - 12.0,
        &format!("grid {} m", fmt_g(step)),
        1,
        GRID_AXIS,
    );
    // Points as small opaque squares.
    let dot = (side / 192).clamp(2, 8) as i64;
    for p in &panel.points {
        let (px, py) = to_px(p.x as f64, p.y as f64);
        if !(px.is_finite() && py.is_finite()) || px < 0.0 || py < 0.0 || px >= g.px || py >= g.px {
            continue;
        }
        let col = if p.doppler.is_nan() {
            [150, 150, 150]
        } else {
            let t = (p.doppler / g.limit).clamp(-1.0, 1.0) * 0.5 + 0.5;
            lut[(t * 255.0).round() as usize]
        };
        let (x0, y0) = (px as i64 - (dot - 1) / 2, py as i64 - (dot - 1) / 2);
        pc.fill_box(x0, y0, x0 + dot, y0 + dot, col);
    }
    // Boxes: GT first, predictions on top.
    let bw = (g.px / 256.0).clamp(1.0, 6.0);
    for (boxes, col, tick) in [
        (&panel.gt, GT_COLOR, false),
        (&panel.pred, PRED_COLOR, true),
    ] {
        let mut pb = PathBuilder::new();
        for b in boxes.iter() {
            let (l, w) = (b.length.abs().min(1e4) / 2.0, b.width.abs().min(1e4) / 2.0);
            if ![b.x, b.y, l, w, b.yaw].iter().all(|v| v.is_finite()) {
                continue;
            }
            let r = l.hypot(w);
            if b.x.abs() > g.half + r || b.y.abs() > g.half + r {
                continue;
            }
            let (sn, cs) = b.yaw.sin_cos();
            let (ux, uy, vx, vy) = (cs * l, sn * l, -sn * w, cs * w);
            let corners = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)];
            for (i, (a, bb)) in corners.iter().enumerate() {
                let (px, py) = to_px(b.x + a * ux + bb * vx, b.y + a * uy + bb * vy);
                if i == 0 {
                    pb.move_to(px, py);
                } else {
                    pb.line_to(px, py);
                }
            }
            pb.close();
            if tick {
                let (px, py) = to_px(b.x, b.y);
                pb.move_to(px, py);
                let (px, py) = to_px(b.x + ux, b.y + uy);
                pb.line_to(px, py);
            }
        }
        if let Some(path) = pb.finish() {
            pc.stroke(&path, col, bw, None);
        }
    }
    // Ego: a triangle pointing along +x (up).
    let e = (g.px / 60.0).clamp(3.0, 20.0);
    let cf = c as f32;
    let mut pb = PathBuilder::new();
    pb.move_to(cf, cf - e);
    pb.line_to(cf - 0.7 * e, cf + 0.6 * e);
    pb.line_to(cf + 0.7 * e, cf + 0.6 * e);
    pb.close();
    if let Some(path) = pb.finish() {
        pc.fill(&path, [245, 245, 245], None);
    }
    pc
}

/// One line of a [`line_chart`]: a legend label and `(x, y)` samples in order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    /// Legend text (empty: no legend entry).
    pub label: String,
    /// Samples; non-finite ones break the line.
    pub points: Vec<(f64, f64)>,
}

/// Renders a line chart (e.g. training curves) on a white background: framed
/// axes with "nice" 1-2-5 ticks and numeric labels, an optional log10 y axis
/// (non-positive values are skipped), a legend in the emptiest plot corner, a
/// title and axis labels, and a distinct colour per series. Non-finite points
/// (and |v| > 1e300) leave a gap. Sides are clamped to `1..=8192`.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
    width: u32,
    height: u32,
) -> Image {
    line_chart_impl(title, x_label, y_label, series, log_y, width, height).0
}

/// Plot rectangle `[l, r) x [t, b)` in pixels.
#[derive(Clone, Copy, Debug)]
struct Frame {
    l: f32,
    t: f32,
    r: f32,
    b: f32,
}

struct Axis {
    lo: f64,
    hi: f64,
    step: f64,
    ticks: Vec<f64>,
    log: bool,
}

impl Axis {
    fn map(&self, v: f64, p0: f32, p1: f32) -> f32 {
        (p0 as f64 + (v - self.lo) / (self.hi - self.lo) * (p1 - p0) as f64) as f32
    }
    fn label(&self, v: f64) -> String {
        if self.log {
            let k = v.round() as i32;
            return if (-4..=5).contains(&k) {
                format!("{:.*}", (-k).max(0) as usize, 10f64.powi(k))
            } else {
                format!("1e{k}")
            };
        }
        let v = if v.abs() < self.step * 1e-6 { 0.0 } else { v };
        if self.lo.abs().max(self.hi.abs()) >= 1e6 || self.step < 1e-4 {
            format!("{v:.2e}")
        } else {
            format!(
                "{v:.*}",
                (-self.step.log10().floor()).clamp(0.0, 6.0) as usize
            )
        }
    }
}

fn nice_step(x: f64) -> f64 {
    if !(x.is_finite() && x > 0.0) {
        return 1.0;
    }
    let p = 10f64.powf(x.log10().floor());
    let f = x / p;
    p * if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    }
}

fn linear_axis(lo: f64, hi: f64, target: usize) -> Axis {
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() && lo <= hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    if hi - lo <= lo.abs().max(hi.abs()) * 1e-12 {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        lo -= d;
        hi += d;
    }
    let step = nice_step((hi - lo) / target.max(1) as f64);
    let a = (lo / step + 1e-9).floor() * step;
    let b = (hi / step - 1e-9).ceil() * step;
    let n = ((b - a) / step).round().clamp(1.0, 200.0) as usize;
    let ticks = (0..=n).map(|i| a + i as f64 * step).collect();
    Axis {
        lo: a,
        hi: a + n as f64 * step,
        step,
        ticks,
        log: false,
    }
}

fn log_axis(lo: f64, hi: f64) -> Axis {
    let (lo, hi) = if lo.is_finite() && hi.is_finite() && lo <= hi {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let step = ((hi.ceil() - lo.floor()) / 8.0).ceil().max(1.0);
    let a = (lo / step).floor() * step;
    let b = ((hi / step).ceil() * step).max(a + step);
    let n = ((b - a) / step).round() as usize;
    let ticks = (0..=n).map(|i| a + i as f64 * step).collect();
    Axis {
        lo: a,
        hi: b,
        step,
        ticks,
        log: true,
    }
}

/// Draws title, framed plot rectangle, grid, ticks and axis labels; returns the
/// plot frame, or `None` when the image is too small for a plot.
#[allow(clippy::too_many_arguments)]
fn draw_axes(
    cv: &mut Canvas,
    title: &str,
    x_label: &str,
    y_label: &str,
    xa: Option<&Axis>,
    ya: &Axis,
    top_extra: f32,
    ts: u32,
) -> Option<Frame> {
    let (w, h) = (cv.w as f32, cv.h as f32);
    let t8 = 8.0 * ts as f32;
    let title = fit(title, w - 2.0 * M, ts);
    cv.text((w - text_w(&title, ts)) / 2.0, M, &title, ts, DARK_TEXT);
    let ylabels: Vec<String> = ya.ticks.iter().map(|&v| ya.label(v)).collect();
    let ylw = ylabels.iter().map(|s| text_w(s, 1)).fold(0.0, f32::max);
    let f = Frame {
        l: (M + t8 + 10.0 + ylw + 6.0).round(),
        t: (M + t8 + 10.0 + top_extra).round(),
        r: (w - 16.0).round(),
        b: (h - M - t8 - 24.0).round(),
    };
    if f.r - f.l < 8.0 || f.b - f.t < 8.0 {
        return None;
    }
    let (l, t, r, b) = (f.l as i64, f.t as i64, f.r as i64, f.b as i64);
    for (v, s) in ya.ticks.iter().zip(&ylabels) {
        let y = ya.map(*v, f.b, f.t).round().min(f.b - 1.0) as i64;
        cv.fill_box(l, y, r, y + 1, CHART_GRID);
        cv.fill_box(l - 5, y, l - 1, y + 1, AXIS_COLOR);
        cv.text(f.l - 8.0 - text_w(s, 1), y as f32 - 4.0, s, 1, DARK_TEXT);
    }
    if ya.log && ya.step == 1.0 {
        for k in ya.lo as i64..ya.hi as i64 {
            for m in 2..10 {
                let y = ya.map(k as f64 + (m as f64).log10(), f.b, f.t).round() as i64;
                cv.fill_box(l - 3, y, l - 1, y + 1, AXIS_COLOR);
            }
        }
    }
    if let Some(xa) = xa {
        for v in &xa.ticks {
            let x = xa.map(*v, f.l, f.r).round().min(f.r - 1.0) as i64;
            cv.fill_box(x, t, x + 1, b, CHART_GRID);
            cv.fill_box(x, b, x + 1, b + 5, AXIS_COLOR);
            let s = xa.label(*v);
            cv.text(x as f32 - text_w(&s, 1) / 2.0, f.b + 8.0, &s, 1, DARK_TEXT);
        }
    }
    cv.fill_box(l - 1, t, l, b + 1, AXIS_COLOR);
    cv.fill_box(l - 1, b, r, b + 1, AXIS_COLOR);
    cv.fill_box(r, t, r + 1, b + 1, AXIS_COLOR);
    cv.fill_box(l - 1, t - 1, r + 1, t, AXIS_COLOR);
    let xl = fit(x_label, f.r - f.l, ts);
    let xlx = (f.l + f.r - text_w(&xl, ts)) / 2.0;
    cv.text(xlx, h - M - t8, &xl, ts, DARK_TEXT);
    let yl = fit(y_label, f.b - f.t, ts);
    cv.text_up(M, (f.t + f.b + text_w(&yl, ts)) / 2.0, &yl, ts, DARK_TEXT);
    Some(f)
}

fn chart_scale(w: u32, h: u32) -> u32 {
    if w >= 480 && h >= 300 { 2 } else { 1 }
}

fn line_chart_impl(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
    width: u32,
    height: u32,
) -> (Image, Option<Frame>) {
    let (w, h) = (width.clamp(1, MAX_SIDE), height.clamp(1, MAX_SIDE));
    let ts = chart_scale(w, h);
    let ok = |v: f64| v.is_finite() && v.abs() <= 1e300;
    let data: Vec<Vec<Option<(f64, f64)>>> = series
        .iter()
        .map(|s| {
            let pt = |&(x, y): &(f64, f64)| {
                let y = if log_y {
                    if y > 0.0 { y.log10() } else { f64::NAN }
                } else {
                    y
                };
                (ok(x) && ok(y)).then_some((x, y))
            };
            s.points.iter().map(pt).collect()
        })
        .collect();
    let mut ext = [
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    ];
    for &(x, y) in data.iter().flatten().flatten() {
        ext = [ext[0].min(x), ext[1].max(x), ext[2].min(y), ext[3].max(y)];
    }
    let xa = linear_axis(ext[0], ext[1], (w / 110).clamp(2, 10) as usize);
    let ya = if log_y {
        log_axis(ext[2], ext[3])
    } else {
        linear_axis(ext[2], ext[3], (h / 70).clamp(2, 10) as usize)
    };
    let mut cv = Canvas::new(w, h, [255, 255, 255]);
    let Some(f) = draw_axes(&mut cv, title, x_label, y_label, Some(&xa), &ya, 0.0, ts) else {
        return (cv.into_image(), None);
    };
    let mut mask = Mask::new(w, h);
    if let (Some(m), Some(rect)) = (mask.as_mut(), Rect::from_ltrb(f.l, f.t, f.r, f.b)) {
        m.fill_path(
            &PathBuilder::from_rect(rect),
            FillRule::Winding,
            false,
            Transform::identity(),
        );
    }
    let to_px = |(x, y): (f64, f64)| (xa.map(x, f.l, f.r), ya.map(y, f.b, f.t));
    let lw = ts as f32 + 0.5;
    for (i, pts) in data.iter().enumerate() {
        let col = series_color(i);
        let mut pb = PathBuilder::new();
        let mut dots = PathBuilder::new();
        for (j, p) in pts.iter().enumerate() {
            let Some(p) = *p else { continue };
            let (x, y) = to_px(p);
            let prev = j > 0 && pts[j - 1].is_some();
            let next = pts.get(j + 1).is_some_and(|q| q.is_some());
            match (prev, next) {
                (true, _) => pb.line_to(x, y),
                (false, true) => pb.move_to(x, y),
                (false, false) => dots.push_circle(x, y, lw * 1.2),
            }
        }
        if let Some(path) = pb.finish() {
            cv.stroke(&path, col, lw, mask.as_ref());
        }
        if let Some(path) = dots.finish() {
            cv.fill(&path, col, mask.as_ref());
        }
    }
    // Legend in the plot corner crossed by the fewest line samples.
    let entries: Vec<(usize, &str)> = series
        .iter()
        .enumerate()
        .filter(|(_, s)| !s.label.is_empty())
        .map(|(i, s)| (i, s.label.as_str()))
        .take(((f.b - f.t - 8.0) / 12.0).max(0.0) as usize)
        .collect();
    if !entries.is_empty() {
        let maxw = entries
            .iter()
            .map(|(_, s)| text_w(s, 1))
            .fold(0.0, f32::max);
        let lw_box = (maxw + 38.0).min(f.r - f.l - 8.0);
        let lh = entries.len() as f32 * 12.0 + 8.0;
        let corners = [
            (f.r - lw_box - 4.0, f.t + 4.0),
            (f.l + 4.0, f.t + 4.0),
            (f.r - lw_box - 4.0, f.b - lh - 4.0),
            (f.l + 4.0, f.b - lh - 4.0),
        ];
        let mut count = [0usize; 4];
        for pts in &data {
            for win in pts.windows(2) {
                let (Some(a), Some(b)) = (win[0], win[1]) else {
                    continue;
                };
                let (a, b) = (to_px(a), to_px(b));
                for k in 0..=8 {
                    let u = k as f32 / 8.0;
                    let (x, y) = (a.0 + (b.0 - a.0) * u, a.1 + (b.1 - a.1) * u);
                    for (c, &(cx, cy)) in corners.iter().enumerate() {
                        if x >= cx && x <= cx + lw_box && y >= cy && y <= cy + lh {
                            count[c] += 1;
                        }
                    }
                }
            }
        }
        let best = (0..4).min_by_key(|&c| count[c]).unwrap_or(0);
        let (lx, ly) = corners[best];
        let (x0, y0) = (lx as i64, ly as i64);
        cv.fill_box(x0, y0, x0 + lw_box as i64, y0 + lh as i64, [200, 200, 205]);
        cv.fill_box(
            x0 + 1,
            y0 + 1,
            x0 + lw_box as i64 - 1,
            y0 + lh as i64 - 1,
            [255, 255, 255],
        );
        for (row, (i, label)) in entries.iter().enumerate() {
            let y = ly + 4.0 + row as f32 * 12.0;
            let col = series_color(*i);
            cv.fill_box(x0 + 6, y as i64 + 3, x0 + 24, y as i64 + 5, col);
            let label = fit(label, lw_box - 34.0, 1);
            cv.text(lx + 30.0, y, &label, 1, DARK_TEXT);
        }
    }
    (cv.into_image(), Some(f))
}

/// Renders a grouped bar chart (e.g. per-range AP) on a white background: one
/// group per category, one bar per series inside each group, a y axis from 0
/// to `max(1e-9, largest value)` rounded up to a nice tick, the value above
/// each bar (3 decimals), a legend row under the title, the title and y
/// label. Non-finite values are drawn as absent bars labelled "n/a"; negative
/// values get a zero-height bar. Sides are clamped to `1..=8192`.
pub fn bar_chart(
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[(String, Vec<f64>)],
    width: u32,
    height: u32,
) -> Image {
    bar_chart_impl(title, y_label, categories, series, width, height).0
}

fn bar_chart_impl(
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[(String, Vec<f64>)],
    width: u32,
    height: u32,
) -> (Image, Option<Frame>) {
    let (w, h) = (width.clamp(1, MAX_SIDE), height.clamp(1, MAX_SIDE));
    let ts = chart_scale(w, h);
    let value = |s: usize, c: usize| series[s].1.get(c).copied().unwrap_or(f64::NAN);
    let vmax = series
        .iter()
        .flat_map(|s| s.1.iter().take(categories.len()))
        .filter(|v| v.is_finite())
        .fold(1e-9f64, |a, &v| a.max(v));
    let ya = linear_axis(0.0, vmax, (h / 70).clamp(2, 10) as usize);
    let mut cv = Canvas::new(w, h, [255, 255, 255]);
    // Legend rows between the title and the plot: entries wrap onto as many rows as they need
    // (laid out on a conservative estimate of the plot's width, at most a third of the height).
    let entry_w = |name: &str| 14.0 + text_w(name, 1) + 16.0;
    let avail = (w as f32 - 96.0).max(60.0);
    let mut rows: Vec<Vec<usize>> = vec![Vec::new()];
    let mut used = 0.0;
    for (i, (name, _)) in series.iter().enumerate() {
        let ew = entry_w(name).min(avail);
        if used + ew > avail && !rows.last().is_some_and(Vec::is_empty) {
            rows.push(Vec::new());
            used = 0.0;
        }
        rows.last_mut().expect("a row").push(i);
        used += ew;
    }
    rows.truncate(((h as f32 / 3.0) / 16.0).max(1.0) as usize);
    let top = 16.0 * rows.len() as f32;
    let Some(f) = draw_axes(&mut cv, title, "", y_label, None, &ya, top, ts) else {
        return (cv.into_image(), None);
    };
    for (r, row) in rows.iter().enumerate() {
        let y = f.t - top + 16.0 * r as f32;
        let mut lx = f.l;
        for &i in row {
            if lx + 40.0 > f.r {
                break;
            }
            let name = fit(&series[i].0, f.r - lx - 16.0, 1);
            cv.fill_box(
                lx as i64,
                y as i64,
                lx as i64 + 10,
                y as i64 + 10,
                series_color(i),
            );
            cv.text(lx + 14.0, y + 1.0, &name, 1, DARK_TEXT);
            lx += entry_w(&name);
        }
    }
    let nc = categories.len();
    let ns = series.len();
    if nc == 0 {
        return (cv.into_image(), Some(f));
    }
    let gw = (f.r - f.l) / nc as f32;
    let bw = gw * 0.8 / ns.max(1) as f32;
    for (c, cat) in categories.iter().enumerate() {
        let gx = f.l + c as f32 * gw;
        if gw >= 8.0 {
            let cat = fit(cat, gw - 2.0, 1);
            cv.text(
                gx + (gw - text_w(&cat, 1)) / 2.0,
                f.b + 8.0,
                &cat,
                1,
                DARK_TEXT,
            );
        }
        for s in 0..ns {
            let x0 = gx + gw * 0.1 + s as f32 * bw;
            let v = value(s, c);
            let (label, y) = if v.is_finite() {
                let y = ya.map(v.max(0.0), f.b, f.t);
                if let Some(rect) = Rect::from_ltrb(x0 + 1.0, y, x0 + bw - 1.0, f.b) {
                    cv.rect(rect, series_color(s));
                }
                (format!("{v:.3}"), y)
            } else {
                ("n/a".to_string(), f.b)
            };
            // Value labels only where they fit over their bar (the tables hold every value).
            if text_w(&label, 1) <= bw + 2.0 {
                let tx = x0 + (bw - text_w(&label, 1)) / 2.0;
                cv.text(tx, y - 11.0, &label, 1, DARK_TEXT);
            }
        }
    }
    (cv.into_image(), Some(f))
}

// ---------------------------------------------------------------- drawing ---

fn text_w(s: &str, scale: u32) -> f32 {
    (s.chars().count() * 8 * scale as usize) as f32
}

/// Truncates `s` so that it fits in `max_px` pixels at `scale`.
fn fit(s: &str, max_px: f32, scale: u32) -> String {
    let n = (max_px.max(0.0) / (8 * scale) as f32) as usize;
    s.chars().take(n).collect()
}

fn fmt_g(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e5 || v.abs() < 1e-3) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn paint(c: [u8; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], 255);
    p.anti_alias = true;
    p
}

/// An opaque pixmap (so premultiplied and straight alpha coincide).
struct Canvas {
    pm: Pixmap,
    w: u32,
    h: u32,
}

impl Canvas {
    fn new(w: u32, h: u32, bg: [u8; 3]) -> Canvas {
        let pm = Pixmap::new(w.max(1), h.max(1))
            .or_else(|| Pixmap::new(1, 1))
            .expect("a 1x1 pixmap always allocates");
        let (w, h) = (pm.width(), pm.height());
        let mut cv = Canvas { pm, w, h };
        cv.fill_box(0, 0, w as i64, h as i64, bg);
        cv
    }

    /// Fills the pixel box `[x0, x1) x [y0, y1)`, clipped, without blending.
    fn fill_box(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
        let (x0, x1) = (
            x0.clamp(0, self.w as i64) as usize,
            x1.clamp(0, self.w as i64) as usize,
        );
        let (y0, y1) = (
            y0.clamp(0, self.h as i64) as usize,
            y1.clamp(0, self.h as i64) as usize,
        );
        if x0 >= x1 {
            return;
        }
        let w = self.w as usize;
        let data = self.pm.data_mut();
        let px = [c[0], c[1], c[2], 255];
        for y in y0..y1 {
            for p in data[(y * w + x0) * 4..(y * w + x1) * 4].chunks_exact_mut(4) {
                p.copy_from_slice(&px);
            }
        }
    }

    /// Draws 8x8 bitmap text with its top-left corner at `(x, y)`.
    fn text(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3]) {
        self.glyphs(x, y, s, scale, c, false);
    }

    /// Draws text rotated 90 degrees counter-clockwise (reading upwards),
    /// starting at the bottom-left corner `(x, y)`.
    fn text_up(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3]) {
        self.glyphs(x, y, s, scale, c, true);
    }

    fn glyphs(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3], up: bool) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let (x, y, k) = (x.round() as i64, y.round() as i64, scale.max(1) as i64);
        for (i, ch) in s.chars().enumerate() {
            let along = i as i64 * 8 * k;
            if along > self.w.max(self.h) as i64 + x.abs() + y.abs() {
                break;
            }
            let glyph = BASIC_LEGACY[if (ch as u32) < 128 {
                ch as usize
            } else {
                b'?' as usize
            }];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 0 {
                        continue;
                    }
                    let (u, v) = (along + col * k, row as i64 * k);
                    let (px, py) = if up {
                        (x + v, y - u - k)
                    } else {
                        (x + u, y + v)
                    };
                    self.fill_box(px, py, px + k, py + k, c);
                }
            }
        }
    }

    /// Copies `src` with its top-left corner at `(x, y)`, clipped.
    fn blit(&mut self, src: &Canvas, x: i64, y: i64) {
        let (sw, dw) = (src.w as usize, self.w as usize);
        let x0 = x.max(0);
        let x1 = (x + src.w as i64).min(self.w as i64);
        if x0 >= x1 {
            return;
        }
        let (sx0, n) = ((x0 - x) as usize, (x1 - x0) as usize);
        let src_data = src.pm.data();
        let dst = self.pm.data_mut();
        for sy in 0..src.h as i64 {
            let dy = y + sy;
            if dy < 0 || dy >= self.h as i64 {
                continue;
            }
            let s = (sy as usize * sw + sx0) * 4;
            let d = (dy as usize * dw + x0 as usize) * 4;
            dst[d..d + n * 4].copy_from_slice(&src_data[s..s + n * 4]);
        }
    }

    fn stroke(&mut self, path: &Path, c: [u8; 3], width: f32, mask: Option<&Mask>) {
        let stroke = Stroke {
            width,
            line_cap: LineCap::Round,
            line_join: LineJoin::Round,
            ..Stroke::default()
        };
        self.pm
            .stroke_path(path, &paint(c), &stroke, Transform::identity(), mask);
    }

    fn fill(&mut self, path: &Path, c: [u8; 3], mask: Option<&Mask>) {
        let p = paint(c);
        self.pm
            .fill_path(path, &p, FillRule::Winding, Transform::identity(), mask);
    }

    fn rect(&mut self, r: Rect, c: [u8; 3]) {
        self.pm.fill_rect(r, &paint(c), Transform::identity(), None);
    }

    fn into_image(self) -> Image {
        let mut rgba = Vec::with_capacity(self.pm.pixels().len() * 4);
        for p in self.pm.pixels() {
            let c = p.demultiply();
            rgba.extend_from_slice(&[c.red(), c.green(), c.blue(), c.alpha()]);
        }
        Image {
            width: self.w,
            height: self.h,
            rgba,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn near(p: [u8; 4], c: [u8; 3], tol: i32) -> bool {
        (0..3).all(|i| (p[i] as i32 - c[i] as i32).abs() <= tol)
    }

    fn at(img: &Image, (x, y): (f32, f32)) -> [u8; 4] {
        img.pixel(x.floor() as u32, y.floor() as u32)
    }

    fn bx(x: f64, y: f64, length: f64, width: f64, yaw: f64) -> BevBox {
        BevBox {
            x,
            y,
            length,
            width,
            yaw,
        }
    }

    fn pt(x: f32, y: f32, doppler: f32) -> BevPoint {
        BevPoint { x, y, doppler }
    }

    #[test]
    fn png_round_trip() {
        let (w, h) = (7u32, 5u32);
        let rgba: Vec<u8> = (0..w * h * 4).map(|i| (i * 37 % 251) as u8).collect();
        let img = Image {
            width: w,
            height: h,
            rgba,
        };
        let bytes = img.encode_png().unwrap();
        assert_eq!(&bytes[..8], &[137, 80, 78, 71, 13, 10, 26, 10]);
        let back = decode_png(&bytes).unwrap();
        assert_eq!(back, img);
        assert_eq!(
            back.pixel(6, 4),
            [img.rgba[136], img.rgba[137], img.rgba[138], img.rgba[139]]
        );
        assert_eq!(back.pixel(7, 0), [0; 4]);
        // RGB8 input decodes with opaque alpha.
        let mut rgb_png = Vec::new();
        let mut enc = png::Encoder::new(&mut rgb_png, 2, 1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(&[1, 2, 3, 4, 5, 6]).unwrap();
        wr.finish().unwrap();
        let rgb = decode_png(&rgb_png).unwrap();
        assert_eq!(rgb.rgba, vec![1, 2, 3, 255, 4, 5, 6, 255]);
        assert!(decode_png(b"not a png").is_err());
        let bad = Image {
            width: 2,
            height: 2,
            rgba: vec![0; 3],
        };
        assert!(bad.encode_png().is_err());
    }

    #[test]
    fn bev_pixel_closed_form_and_ego_marker() {
        let style = BevStyle::default();
        let panels = vec![BevPanel::default(); 3];
        let img = render_bev(&panels, &style);
        let shift = 10.0 / 51.2 * 512.0 / 2.0; // 50 px
        let mut prev_cx = f32::NEG_INFINITY;
        for k in 0..3 {
            let (cx, cy) = bev_pixel(&style, k, 0.0, 0.0);
            // The ego triangle (white) is drawn at the panel centre.
            assert!(near(at(&img, (cx, cy)), [245, 245, 245], 20), "panel {k}");
            assert!(cx - prev_cx >= 512.0, "panels overlap");
            prev_cx = cx;
            // Centre of the panel: equally far from its left and right edges
            // (edges found as the transition to the figure background).
            let row = cy as u32 + 3;
            let bg = |x: u32| near(img.pixel(x, row), FIG_BG, 2);
            let mut left = cx as u32;
            while left > 0 && !bg(left - 1) {
                left -= 1;
            }
            let mut right = cx as u32;
            while right + 1 < img.width && !bg(right + 1) {
                right += 1;
            }
            assert_eq!(right + 1 - left, 512, "panel width");
            assert!((cx - (left as f32 + 256.0)).abs() < 1e-3);
            let (ax, ay) = bev_pixel(&style, k, 10.0, 0.0);
            assert!((ax - cx).abs() < 1e-3 && (cy - ay - shift).abs() < 1e-3);
            let (lx, ly) = bev_pixel(&style, k, 0.0, 10.0);
            assert!((cx - lx - shift).abs() < 1e-3 && (ly - cy).abs() < 1e-3);
        }
    }

    #[test]
    fn bev_boxes_and_doppler_colours() {
        let style = BevStyle::default();
        let (yaw_g, yaw_p) = (0.4f64, -0.7f64);
        let gt = bx(-25.0, 25.0, 4.5, 2.0, yaw_g);
        let pred = bx(32.0, -15.0, 4.5, 2.0, yaw_p);
        let panels = vec![
            BevPanel {
                title: "refined".into(),
                points: vec![
                    pt(15.0, 5.0, 10.0),
                    pt(-15.0, -5.0, -10.0),
                    pt(5.0, -60.0, 10.0),
                ],
                gt: vec![],
                pred: vec![pred],
            },
            BevPanel {
                title: "gt".into(),
                points: vec![],
                gt: vec![gt],
                pred: vec![],
            },
        ];
        let img = render_bev(&panels, &style);
        // GT (panel 1): midpoint of the left side edge = centre + (W/2)(-sin, cos).
        let (s, c) = yaw_g.sin_cos();
        let p = at(&img, bev_pixel(&style, 1, gt.x - s, gt.y + c));
        assert!(
            p[1] as i32 > p[0] as i32 + 60 && p[1] as i32 > p[2] as i32 + 60,
            "{p:?}"
        );
        assert_eq!(
            at(&img, bev_pixel(&style, 1, gt.x, gt.y)),
            [24, 26, 33, 255]
        );
        // Prediction (panel 0): side edge and front-edge midpoint are red; the
        // rear half of the interior is background.
        let (s, c) = yaw_p.sin_cos();
        let red = |p: [u8; 4]| p[0] as i32 > p[1] as i32 + 60 && p[0] as i32 > p[2] as i32 + 60;
        assert!(red(at(&img, bev_pixel(&style, 0, pred.x + s, pred.y - c))));
        assert!(red(at(
            &img,
            bev_pixel(&style, 0, pred.x + 2.25 * c, pred.y + 2.25 * s)
        )));
        let rear = bev_pixel(&style, 0, pred.x - 1.1 * c, pred.y - 1.1 * s);
        assert_eq!(at(&img, rear), [24, 26, 33, 255]);
        // Doppler +limit is yellow-ish, -limit violet-ish, both not background.
        let hi = at(&img, bev_pixel(&style, 0, 15.0, 5.0));
        let lo = at(&img, bev_pixel(&style, 0, -15.0, -5.0));
        let diff: i32 = (0..3).map(|i| (hi[i] as i32 - lo[i] as i32).abs()).sum();
        assert!(diff > 150, "{hi:?} vs {lo:?}");
        assert!(hi[0] > 200 && hi[1] > 200 && hi[2] < 100, "{hi:?}");
        assert!(lo[2] > lo[1] && lo[2] > 90, "{lo:?}");
        // A point outside panel 0 must not bleed into panel 1.
        let out = at(&img, bev_pixel(&style, 0, 5.0, -60.0));
        assert_eq!(out, [24, 26, 33, 255]);
    }

    fn count_outside(img: &Image, f: Frame, col: [u8; 3]) -> usize {
        let mut n = 0;
        for y in 0..img.height {
            for x in 0..img.width {
                let inside =
                    (x as f32) >= f.l && (x as f32) < f.r && (y as f32) >= f.t && (y as f32) < f.b;
                if !inside && near(img.pixel(x, y), col, 40) {
                    n += 1;
                }
            }
        }
        n
    }

    fn any_in(img: &Image, x0: f32, x1: f32, y0: f32, y1: f32, col: [u8; 3], tol: i32) -> bool {
        (y0.max(0.0) as u32..y1.max(0.0) as u32).any(|y| {
            (x0.max(0.0) as u32..x1.max(0.0) as u32).any(|x| near(img.pixel(x, y), col, tol))
        })
    }

    #[test]
    fn line_chart_corners_and_clipping() {
        let up = Series {
            label: "mAP".into(),
            points: (0..=20)
                .map(|i| (i as f64, 0.3 + i as f64 * 0.02))
                .collect(),
        };
        let down = Series {
            label: "loss".into(),
            points: vec![(0.0, 0.7), (f64::NAN, 1.0), (20.0, 0.3)],
        };
        let (img, f) = line_chart_impl("t", "step", "value", &[up, down], false, 640, 400);
        let f = f.unwrap();
        let c0 = series_color(0);
        assert!(
            any_in(&img, f.l, f.l + 15.0, f.b - 15.0, f.b, c0, 30),
            "lower-left"
        );
        assert!(
            any_in(&img, f.r - 15.0, f.r, f.t, f.t + 15.0, c0, 30),
            "upper-right"
        );
        assert!(
            any_in(&img, f.l, f.r, f.t, f.b, series_color(1), 30),
            "second series"
        );
        assert_eq!(count_outside(&img, f, c0), 0);
        assert_eq!(count_outside(&img, f, series_color(1)), 0);
        // The middle of the plot is not crossed by the gap series (NaN breaks it)
        // and the first series passes through the centre.
        let (cx, cy) = ((f.l + f.r) / 2.0, (f.t + f.b) / 2.0);
        assert!(any_in(&img, cx - 3.0, cx + 3.0, cy - 3.0, cy + 3.0, c0, 30));
        assert!(!any_in(
            &img,
            cx - 20.0,
            cx + 20.0,
            f.t,
            f.b,
            series_color(1),
            40
        ));
    }

    #[test]
    fn line_chart_log_y_skips_non_positive() {
        let s = Series {
            label: "loss".into(),
            points: vec![
                (0.0, 100.0),
                (1.0, 0.0),
                (2.0, -1.0),
                (3.0, 10.0),
                (4.0, 1.0),
            ],
        };
        let (img, f) = line_chart_impl("loss", "epoch", "loss", &[s], true, 500, 320);
        let f = f.unwrap();
        // Decades 1..100: y=10 sits in the vertical middle at x=3 (3/4 across).
        let (x, y) = (f.l + 0.75 * (f.r - f.l), (f.t + f.b) / 2.0);
        assert!(any_in(
            &img,
            x - 3.0,
            x + 3.0,
            y - 3.0,
            y + 3.0,
            series_color(0),
            30
        ));
        let only_bad = Series {
            label: String::new(),
            points: vec![(0.0, 0.0), (1.0, -5.0)],
        };
        let img = line_chart("x", "", "", &[only_bad], true, 300, 200);
        assert_eq!((img.width, img.height), (300, 200));
    }

    fn top_of(img: &Image, x: f32, f: Frame, col: [u8; 3]) -> Option<f32> {
        (f.t as u32..f.b as u32)
            .find(|&y| near(img.pixel(x as u32, y), col, 30))
            .map(|y| y as f32)
    }

    #[test]
    fn bar_chart_heights_and_nan() {
        let cats = vec!["0-25 m".to_string(), "25-50 m".to_string()];
        let series = vec![("AP".to_string(), vec![1.0, 0.25])];
        let (img, f) = bar_chart_impl("AP", "AP", &cats, &series, 600, 400);
        let f = f.unwrap();
        let gw = (f.r - f.l) / 2.0;
        // Axis tops at 1.0 (1.0 is a multiple of every 1-2-5 step below it).
        let top0 = top_of(&img, f.l + 0.5 * gw, f, series_color(0)).unwrap();
        let top1 = top_of(&img, f.l + 1.5 * gw, f, series_color(0)).unwrap();
        assert!((top0 - f.t).abs() <= 2.0, "{top0} vs {}", f.t);
        let want = f.b - 0.25 * (f.b - f.t);
        assert!((top1 - want).abs() <= 2.0, "{top1} vs {want}");

        let series = vec![("AP".to_string(), vec![f64::NAN, 0.5])];
        let (img, f) = bar_chart_impl("AP", "AP", &cats, &series, 600, 400);
        let f = f.unwrap();
        let gw = (f.r - f.l) / 2.0;
        assert!(
            !any_in(&img, f.l, f.l + gw, f.t, f.b, series_color(0), 60),
            "NaN bar drawn"
        );
        assert!(
            any_in(&img, f.l, f.l + gw, f.b - 14.0, f.b, DARK_TEXT, 10),
            "n/a label"
        );
        assert!(any_in(&img, f.l + gw, f.r, f.t, f.b, series_color(0), 30));
    }

    /// Ten series with long names (a Table 1 of two detectors x five inputs): the legend wraps
    /// onto more rows so every series' swatch is drawn above the plot.
    #[test]
    fn bar_chart_legend_wraps_to_show_every_series() {
        let cats = vec!["0-25 m".to_string(), "25-50 m".to_string()];
        let series: Vec<(String, Vec<f64>)> = (0..10)
            .map(|i| (format!("centerpoint / input number {i}"), vec![0.1, 0.05]))
            .collect();
        let (img, f) = bar_chart_impl("AP", "AP", &cats, &series, 900, 500);
        let f = f.unwrap();
        for i in 0..10 {
            assert!(
                any_in(&img, f.l, f.r, 0.0, f.t, series_color(i), 20),
                "legend entry {i} missing"
            );
        }
    }

    #[test]
    fn no_panics_on_degenerate_input() {
        let nan = f64::NAN;
        let inf = f64::INFINITY;
        let weird = BevPanel {
            title: "é\u{1F600} very long title ".repeat(50),
            points: vec![
                pt(f32::NAN, 0.0, 1.0),
                pt(0.0, f32::INFINITY, 1.0),
                pt(1.0, 1.0, f32::NAN),
                pt(1e30, -1e30, 1e30),
            ],
            gt: vec![
                bx(nan, 0.0, 1.0, 1.0, 0.0),
                bx(0.0, 0.0, 1e308, 1e308, 0.3),
                bx(1e30, 1e30, 1.0, 1.0, inf),
            ],
            pred: vec![
                bx(0.0, 0.0, -4.0, 2.0, 1e20),
                bx(500.0, -500.0, 4.0, 2.0, 0.0),
                bx(0.0, 0.0, 0.0, 0.0, 0.0),
            ],
        };
        let styles = [
            BevStyle::default(),
            BevStyle {
                half_extent_m: 0.0,
                panel_px: 0,
                doppler_limit: f32::NAN,
            },
            BevStyle {
                half_extent_m: f32::INFINITY,
                panel_px: 3,
                doppler_limit: -1.0,
            },
            BevStyle {
                half_extent_m: 1e30,
                panel_px: 64,
                doppler_limit: 1e-30,
            },
        ];
        for st in &styles {
            for panels in [vec![], vec![weird.clone()], vec![weird.clone(); 40]] {
                let img = render_bev(&panels, st);
                assert!(
                    img.width >= 1 && img.width <= 8192 && img.height >= 1 && img.height <= 8192
                );
                assert_eq!(img.rgba.len(), (img.width * img.height * 4) as usize);
                let _ = bev_pixel(st, usize::MAX, f64::NAN, inf);
            }
        }
        let big = render_bev(
            &[weird],
            &BevStyle {
                panel_px: 100_000,
                ..BevStyle::default()
            },
        );
        assert_eq!(big.width, 8192);

        let bad = vec![
            Series::default(),
            Series {
                label: "s".into(),
                points: vec![(nan, nan), (inf, 1.0), (1.0, -inf)],
            },
            Series {
                label: "one".into(),
                points: vec![(1.0, 1.0)],
            },
            Series {
                label: "huge".into(),
                points: vec![(-1e300, 1e300), (1e300, -1e300), (0.0, 1e-300)],
            },
        ];
        for (w, h) in [(0, 0), (1, 1), (100_000, 300), (300, 100_000), (40, 30)] {
            for log in [false, true] {
                let img = line_chart("t", "x", "y", &bad, log, w, h);
                assert_eq!(
                    (img.width, img.height),
                    (w.clamp(1, 8192), h.clamp(1, 8192))
                );
                let _ = line_chart("", "", "", &[], log, w, h);
            }
            let cats: Vec<String> = vec!["a".into(), String::new(), "c".repeat(300)];
            let sers = vec![
                ("x".to_string(), vec![nan, inf, -1.0]),
                ("y".to_string(), vec![]),
                ("z".to_string(), vec![1e300, 0.0, 5.0, 7.0]),
            ];
            let img = bar_chart("t", "y", &cats, &sers, w, h);
            assert_eq!(
                (img.width, img.height),
                (w.clamp(1, 8192), h.clamp(1, 8192))
            );
            let _ = bar_chart("", "", &[], &[], w, h);
            let _ = bar_chart("", "", &cats, &[], w, h);
            let _ = bar_chart("", "", &[], &sers, w, h);
        }
        let _ = bar_chart(
            "many",
            "",
            &vec!["c".to_string(); 5000],
            &[("s".into(), vec![0.5; 5000])],
            300,
            200,
        );
    }

    fn demo_panels(n: usize) -> Vec<BevPanel> {
        // Deterministic pseudo-random points (LCG), no external crates.
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32) / (1u64 << 31) as f32
        };
        let names = ["single sweep", "refined", "hyper cloud"];
        (0..3)
            .map(|k| BevPanel {
                title: names[k].into(),
                points: (0..n)
                    .map(|_| {
                        let r = 2.0 + 60.0 * rnd() * rnd();
                        let a = rnd() * std::f32::consts::TAU;
                        pt(r * a.cos(), r * a.sin(), (rnd() - 0.5) * 24.0)
                    })
                    .collect(),
                gt: vec![
                    bx(12.0, 3.5, 4.6, 1.9, 0.1),
                    bx(-20.0, -8.0, 4.2, 1.8, 1.6),
                    bx(30.0, -4.0, 10.0, 2.6, 0.0),
                ],
                pred: vec![
                    bx(12.4, 3.3, 4.4, 1.9, 0.15),
                    bx(-19.0, -8.5, 4.0, 1.8, 1.5),
                ],
            })
            .collect()
    }

    #[test]
    fn render_bev_is_fast() {
        let panels = demo_panels(20_000);
        let style = BevStyle::default();
        let mut times: Vec<f64> = (0..5)
            .map(|_| {
                let t = std::time::Instant::now();
                let img = render_bev(&panels, &style);
                assert!(img.width > 3 * 512);
                t.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        println!("render_bev 3x20k @512px: median {:.1} ms", times[2] * 1e3);
        assert!(times[2] < 2.0, "render_bev took {:.3} s", times[2]);
    }

    /// Writes one sample of each figure kind to `$HYPERDET_FIG_SAMPLES` when set.
    #[test]
    fn write_samples_when_requested() {
        let Some(dir) = std::env::var_os("HYPERDET_FIG_SAMPLES") else {
            return;
        };
        let dir = std::path::PathBuf::from(dir);
        std::fs::create_dir_all(&dir).unwrap();
        let bev = render_bev(&demo_panels(20_000), &BevStyle::default());
        let curves: Vec<Series> = ["train loss", "val loss"]
            .iter()
            .enumerate()
            .map(|(i, l)| Series {
                label: l.to_string(),
                points: (1..=200)
                    .map(|e| (e as f64, 3.0 / (e as f64).powf(0.5 + 0.1 * i as f64) + 0.05))
                    .collect(),
            })
            .collect();
        let line = line_chart("Training curves", "step", "loss", &curves, true, 800, 500);
        let cats: Vec<String> = ["0-25 m", "25-50 m", "50-75 m", "75+ m"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let bars = bar_chart(
            "AP by range",
            "AP",
            &cats,
            &[
                ("single sweep".into(), vec![0.412, 0.285, 0.121, f64::NAN]),
                ("hyper cloud".into(), vec![0.503, 0.361, 0.198, 0.074]),
            ],
            800,
            500,
        );
        for (name, img) in [
            ("bev.png", bev),
            ("line_chart.png", line),
            ("bar_chart.png", bars),
        ] {
            std::fs::write(dir.join(name), img.encode_png().unwrap()).unwrap();
        }
    }
}
