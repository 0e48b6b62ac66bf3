//! Line charts (training curves): [`line_chart`], linear or log y.

use super::*;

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

pub(super) fn line_chart_impl(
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
