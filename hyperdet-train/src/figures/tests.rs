//! The figures drawn and read back pixel by pixel.

use super::bar::*;
use super::bev::*;
use super::line::*;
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
    (y0.max(0.0) as u32..y1.max(0.0) as u32)
        .any(|y| (x0.max(0.0) as u32..x1.max(0.0) as u32).any(|x| near(img.pixel(x, y), col, tol)))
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
            assert!(img.width >= 1 && img.width <= 8192 && img.height >= 1 && img.height <= 8192);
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
