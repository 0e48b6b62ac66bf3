//! Grouped bar charts (per-range AP): [`bar_chart`].

use super::*;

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

pub(super) fn bar_chart_impl(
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
