//! Closed-form cases of the Patchwork++ port.

use super::*;
use crate::pcd::NonFinite;

const H: f32 = 1.723;

/// A ring-sampled plane z = f(x, y) from range `r0` to `r1`, like a spinning LiDAR sees it.
fn ground_rings(r0: f32, r1: f32, f: impl Fn(f32, f32) -> f32) -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    let mut r = r0;
    while r < r1 {
        let n = ((2.0 * std::f32::consts::PI * r / 0.25) as usize).max(64);
        for k in 0..n {
            let a = 2.0 * std::f32::consts::PI * (k as f32 + 0.5) / n as f32;
            let (x, y) = (r * a.cos(), r * a.sin());
            out.push([x, y, f(x, y)]);
        }
        r += 0.3 + 0.01 * r;
    }
    out
}

fn run(points: &[[f32; 3]], intensity: Option<&[f32]>) -> GroundSegmentation {
    let mut pw = Patchwork::new(PatchworkParams::default()).unwrap();
    pw.estimate(points, intensity).unwrap()
}

#[test]
fn a_flat_plane_is_ground_inside_the_zone_model_and_nonground_outside() {
    let pts = ground_rings(1.0, 90.0, |_, _| -H);
    let seg = run(&pts, None);
    for (p, l) in pts.iter().zip(&seg.labels) {
        let r = (p[0] as f64).hypot(p[1] as f64);
        let expected = if r > 2.7 && r <= 80.0 {
            GroundLabel::Ground
        } else {
            GroundLabel::Nonground
        };
        assert_eq!(*l, expected, "point {p:?} at r = {r}");
    }
    assert!(seg.count(GroundLabel::Ground) > 50_000);
}

#[test]
fn a_moderate_slope_is_ground_and_a_steep_one_is_not() {
    // 5 %: the ground stays below the sensor in the rings of interest (first frame: elevation
    // threshold 0), and beyond them any upright plane is ground.
    let gentle = ground_rings(3.0, 60.0, |x, _| -H + 0.05 * x);
    let seg = run(&gentle, None);
    assert_eq!(seg.count(GroundLabel::Ground), gentle.len());
    // 60 degrees: n_z = 0.5 < uprightness 0.707 in every patch.
    let steep: Vec<[f32; 3]> = ground_rings(3.0, 12.0, |x, _| -H + 1.732 * x);
    let seg = run(&steep, None);
    assert_eq!(seg.count(GroundLabel::Ground), 0);
}

#[test]
fn a_vertical_wall_is_nonground_and_the_road_below_it_ground() {
    let mut pts = ground_rings(3.0, 30.0, |_, _| -H);
    let n_ground = pts.len();
    // Wall at x = 8 (zone 0), from the road to 3 m above the sensor.
    for iy in 0..=100 {
        for iz in 0..=60 {
            let y = -5.0 + 0.1 * iy as f32;
            let z = -H + 0.08 * iz as f32;
            pts.push([8.0, y, z]);
        }
    }
    let seg = run(&pts, None);
    assert_eq!(
        seg.labels[..n_ground]
            .iter()
            .filter(|l| **l == GroundLabel::Ground)
            .count(),
        n_ground
    );
    for (p, l) in pts[n_ground..].iter().zip(&seg.labels[n_ground..]) {
        // The wall's foot within th_dist of the road joins the road, as in the reference.
        if p[2] > -H + 0.2 {
            assert_eq!(*l, GroundLabel::Nonground, "wall point {p:?}");
        }
    }
    // A wall alone (no road): R-VPF peels it off.
    let wall: Vec<[f32; 3]> = pts[n_ground..].to_vec();
    let seg = run(&wall, None);
    assert_eq!(seg.count(GroundLabel::Ground), 0);
}

#[test]
fn rnr_drops_weak_returns_far_below_the_road_only() {
    let mut pts = ground_rings(3.0, 20.0, |_, _| -H);
    let mut intensity = vec![0.5f32; pts.len()];
    // Steep (about -35 deg) and 1 m below z = -(H + 0.8): a reflection.
    let low = [4.0, 0.3, -(H + 1.0)];
    pts.push(low);
    intensity.push(0.05);
    let i_noise = pts.len() - 1;
    // The same place with a strong return is not noise: it lies below the ground plane,
    // and R-GPF keeps points below the plane as ground (signed distance < th_dist).
    pts.push([4.0, -0.3, -(H + 1.0)]);
    intensity.push(0.9);
    let i_strong = pts.len() - 1;
    // Weak but not low enough: not noise either.
    pts.push([4.0, 0.5, -(H + 0.5)]);
    intensity.push(0.05);
    let i_high = pts.len() - 1;
    let seg = run(&pts, Some(&intensity));
    assert_eq!(seg.labels[i_noise], GroundLabel::Nonground);
    assert_eq!(seg.labels[i_strong], GroundLabel::Ground);
    assert_eq!(seg.labels[i_high], GroundLabel::Ground);
    // Without intensities RNR is skipped, as in the reference: the weak point is ground too.
    let seg = run(&pts, None);
    assert_eq!(seg.labels[i_noise], GroundLabel::Ground);
    // Switched off: the same.
    let p = PatchworkParams {
        enable_rnr: false,
        ..Default::default()
    };
    let seg = Patchwork::new(p)
        .unwrap()
        .estimate(&pts, Some(&intensity))
        .unwrap();
    assert_eq!(seg.labels[i_noise], GroundLabel::Ground);
}

#[test]
fn sparse_patches_are_nonground() {
    // 9 points (< num_min_pts 10) in one patch of zone 0.
    let pts: Vec<[f32; 3]> = (0..9).map(|i| [5.0 + 0.01 * i as f32, 0.2, -H]).collect();
    let seg = run(&pts, None);
    assert_eq!(seg.count(GroundLabel::Nonground), 9);
    assert!(seg.patches.is_empty());
    let pts: Vec<[f32; 3]> = (0..10)
        .map(|i| [5.0 + 0.01 * i as f32, 0.2 + 0.01 * (i % 3) as f32, -H])
        .collect();
    let seg = run(&pts, None);
    assert_eq!(seg.patches.len(), 1);
}

#[test]
fn non_finite_points_are_rejected_or_skipped() {
    let mut pts = ground_rings(3.0, 20.0, |_, _| -H);
    pts[17][1] = f32::NAN;
    let mut pw = Patchwork::new(PatchworkParams::default()).unwrap();
    match pw.estimate(&pts, None) {
        Err(GroundError::NonFinite {
            index: 17,
            field: "y",
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
    let mut intensity = vec![0.5; pts.len()];
    pts[17][1] = 1.0;
    intensity[23] = f32::INFINITY;
    match pw.estimate(&pts, Some(&intensity)) {
        Err(GroundError::NonFinite {
            index: 23,
            field: "intensity",
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
    pts[17][2] = f32::NEG_INFINITY;
    let p = PatchworkParams {
        non_finite: NonFinite::Drop,
        ..Default::default()
    };
    let seg = Patchwork::new(p)
        .unwrap()
        .estimate(&pts, Some(&intensity))
        .unwrap();
    assert_eq!(seg.labels[17], GroundLabel::Skipped);
    assert_eq!(seg.labels[23], GroundLabel::Skipped);
    assert_eq!(seg.count(GroundLabel::Skipped), 2);
    assert_eq!(seg.count(GroundLabel::Ground), pts.len() - 2);
}

#[test]
fn the_reference_noise_marker_is_in_neither_cloud() {
    let mut pts = ground_rings(3.0, 10.0, |_, _| -H);
    pts.push([5.0, 5.0, f32::MIN_POSITIVE]);
    let seg = run(&pts, None);
    assert_eq!(*seg.labels.last().unwrap(), GroundLabel::Skipped);
}

#[test]
fn input_lengths_are_checked() {
    let pts = vec![[5.0, 0.0, -H]; 4];
    let mut pw = Patchwork::new(PatchworkParams::default()).unwrap();
    assert!(matches!(
        pw.estimate(&pts, Some(&[0.1; 3])),
        Err(GroundError::Length {
            got: 3,
            points: 4,
            ..
        })
    ));
    // Empty input: nothing to label, no panic.
    let seg = pw.estimate(&[], None).unwrap();
    assert!(seg.labels.is_empty());
}

#[test]
fn the_adaptive_state_carries_in_sequence_mode_and_resets_per_frame() {
    let pts = ground_rings(2.0, 40.0, |x, y| {
        -1.9 + 0.02 * (0.7 * x).sin() + 0.01 * (0.9 * y).cos()
    });
    let mut seq = Patchwork::new(PatchworkParams::default()).unwrap();
    let a = seq.estimate(&pts, None).unwrap();
    let s1 = seq.state().clone();
    // Sensor height is re-estimated from ring 0's ground elevation.
    assert!(
        (s1.sensor_height - 1.9).abs() < 0.05,
        "{}",
        s1.sensor_height
    );
    assert!(
        s1.elevation_thr[0] < -1.7 && s1.elevation_thr[0] > -1.95,
        "{:?}",
        s1.elevation_thr
    );
    assert!(s1.flatness_thr[0] > 0.0);
    seq.estimate(&pts, None).unwrap();
    assert_ne!(seq.state(), &s1, "the second frame updates the stores");
    assert_eq!(seq.state().frames, 2);

    let p = PatchworkParams {
        temporal: TemporalMode::PerFrame,
        ..Default::default()
    };
    let mut per = Patchwork::new(p).unwrap();
    let b1 = per.estimate(&pts, None).unwrap();
    let b2 = per.estimate(&pts, None).unwrap();
    assert_eq!(b1, b2);
    assert_eq!(b1, a);
    assert_eq!(per.state().frames, 1);
}

#[test]
fn results_do_not_depend_on_the_number_of_threads() {
    let spec = testkit::LidarSceneSpec {
        columns: 900,
        frames: 3,
        ..Default::default()
    };
    let frames = testkit::lidar_sequence(&spec);
    let run_with = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let p = PatchworkParams {
                sensor_height: spec.sensor_height,
                ..Default::default()
            };
            let mut pw = Patchwork::new(p).unwrap();
            frames
                .iter()
                .map(|f| pw.estimate(&f.xyz, Some(&f.intensity)).unwrap())
                .collect::<Vec<_>>()
        })
    };
    let one = run_with(1);
    let three = run_with(3);
    assert_eq!(one, three);
    // The scene has ground and structure.
    let g = one[0].count(GroundLabel::Ground) as f64 / one[0].labels.len() as f64;
    assert!(g > 0.3 && g < 0.9, "ground fraction {g}");
}

#[test]
fn estimate_from_shifts_to_the_virtual_sensor() {
    // Ego frame: ground at z = 0, sensor 1.723 m above the ego origin.
    let ego: Vec<[f32; 3]> = ground_rings(3.0, 30.0, |_, _| 0.0);
    let mut pw = Patchwork::new(PatchworkParams::default()).unwrap();
    let seg = pw.estimate_from(&ego, None, [0.0, 0.0, H]).unwrap();
    assert_eq!(seg.count(GroundLabel::Ground), ego.len());
}
