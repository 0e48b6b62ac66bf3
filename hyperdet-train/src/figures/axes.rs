//! A chart's plot frame and axes: nice ticks on a linear or log scale, grid, labels.

use super::*;

/// Plot rectangle `[l, r) x [t, b)` in pixels.
#[derive(Clone, Copy, Debug)]
pub(super) struct Frame {
    pub(super) l: f32,
    pub(super) t: f32,
    pub(super) r: f32,
    pub(super) b: f32,
}

pub(super) struct Axis {
    pub(super) lo: f64,
    pub(super) hi: f64,
    pub(super) step: f64,
    pub(super) ticks: Vec<f64>,
    pub(super) log: bool,
}

impl Axis {
    pub(super) fn map(&self, v: f64, p0: f32, p1: f32) -> f32 {
        (p0 as f64 + (v - self.lo) / (self.hi - self.lo) * (p1 - p0) as f64) as f32
    }
    pub(super) fn label(&self, v: f64) -> String {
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

pub(super) fn nice_step(x: f64) -> f64 {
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

pub(super) fn linear_axis(lo: f64, hi: f64, target: usize) -> Axis {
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

pub(super) fn log_axis(lo: f64, hi: f64) -> Axis {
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
pub(super) fn draw_axes(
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

pub(super) fn chart_scale(w: u32, h: u32) -> u32 {
    if w >= 480 && h >= 300 { 2 } else { 1 }
}
