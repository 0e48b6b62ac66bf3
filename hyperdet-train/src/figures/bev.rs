//! Bird's-eye-view detection panels: points coloured by Doppler, ground-truth and predicted
//! boxes ([`render_bev`]).

use super::*;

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
pub(super) struct BevGeom {
    pub(super) px: f32,
    pub(super) half: f64,
    pub(super) limit: f32,
    pub(super) ts: u32,
    pub(super) title_h: f32,
}

pub(super) fn bev_geom(style: &BevStyle) -> BevGeom {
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

pub(super) fn clamp_side(v: f64) -> u32 {
    if v.is_finite() {
        v.clamp(1.0, MAX_SIDE as f64) as u32
    } else {
        1
    }
}

pub(super) fn cmap(t: f32) -> [u8; 3] {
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

pub(super) fn render_panel(panel: &BevPanel, g: &BevGeom, lut: &[[u8; 3]]) -> Canvas {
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
