//! The canvas every figure draws on: anti-aliased paths (`tiny-skia`), dots and boxes as
//! direct pixel writes, `font8x8` bitmap text.

use super::*;

pub(super) fn text_w(s: &str, scale: u32) -> f32 {
    (s.chars().count() * 8 * scale as usize) as f32
}

/// Truncates `s` so that it fits in `max_px` pixels at `scale`.
pub(super) fn fit(s: &str, max_px: f32, scale: u32) -> String {
    let n = (max_px.max(0.0) / (8 * scale) as f32) as usize;
    s.chars().take(n).collect()
}

pub(super) fn fmt_g(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e5 || v.abs() < 1e-3) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

pub(super) fn paint(c: [u8; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], 255);
    p.anti_alias = true;
    p
}

/// An opaque pixmap (so premultiplied and straight alpha coincide).
pub(super) struct Canvas {
    pub(super) pm: Pixmap,
    pub(super) w: u32,
    pub(super) h: u32,
}

impl Canvas {
    pub(super) fn new(w: u32, h: u32, bg: [u8; 3]) -> Canvas {
        let pm = Pixmap::new(w.max(1), h.max(1))
            .or_else(|| Pixmap::new(1, 1))
            .expect("a 1x1 pixmap always allocates");
        let (w, h) = (pm.width(), pm.height());
        let mut cv = Canvas { pm, w, h };
        cv.fill_box(0, 0, w as i64, h as i64, bg);
        cv
    }

    /// Fills the pixel box `[x0, x1) x [y0, y1)`, clipped, without blending.
    pub(super) fn fill_box(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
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
    pub(super) fn text(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3]) {
        self.glyphs(x, y, s, scale, c, false);
    }

    /// Draws text rotated 90 degrees counter-clockwise (reading upwards),
    /// starting at the bottom-left corner `(x, y)`.
    pub(super) fn text_up(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3]) {
        self.glyphs(x, y, s, scale, c, true);
    }

    pub(super) fn glyphs(&mut self, x: f32, y: f32, s: &str, scale: u32, c: [u8; 3], up: bool) {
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
    pub(super) fn blit(&mut self, src: &Canvas, x: i64, y: i64) {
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

    pub(super) fn stroke(&mut self, path: &Path, c: [u8; 3], width: f32, mask: Option<&Mask>) {
        let stroke = Stroke {
            width,
            line_cap: LineCap::Round,
            line_join: LineJoin::Round,
            ..Stroke::default()
        };
        self.pm
            .stroke_path(path, &paint(c), &stroke, Transform::identity(), mask);
    }

    pub(super) fn fill(&mut self, path: &Path, c: [u8; 3], mask: Option<&Mask>) {
        let p = paint(c);
        self.pm
            .fill_path(path, &p, FillRule::Winding, Transform::identity(), mask);
    }

    pub(super) fn rect(&mut self, r: Rect, c: [u8; 3]) {
        self.pm.fill_rect(r, &paint(c), Transform::identity(), None);
    }

    pub(super) fn into_image(self) -> Image {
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
