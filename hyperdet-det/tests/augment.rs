//! Radar-aware augmentation against closed forms: global flip / rotation / scaling keep the
//! static-Doppler identity `v_d = -u . v_s` of every static return and transform boxes and
//! velocities exactly; copy-paste reprojects Doppler as `v_d (u' . u)`, removes the scene points
//! inside the pasted box and never overlaps existing boxes.

use hyperdet_data::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use hyperdet_data::geometry::{Box3, pose_from};
use hyperdet_data::refine::accumulate;
use hyperdet_data::refine::compensate::static_residuals;
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use hyperdet_data::{Dataset, FrameOptions};
use hyperdet_det::augment::bev_overlap;
use hyperdet_det::augment::copy_paste::{CopyPasteConfig, copy_paste, paste, relocated};
use hyperdet_det::augment::global::{flip_y, rotate, scale};
use hyperdet_det::augment::gt_database::GtDatabase;
use hyperdet_det::sample::{DetSample, GtBox};
use rand::SeedableRng;

fn static_sample() -> DetSample {
    let d = tempfile::tempdir().unwrap();
    write_tiny(
        d.path(),
        &TinySpec {
            scenes: 1,
            keyframes_per_scene: 2,
            lidar_sweeps: false,
            ..TinySpec::default()
        },
    )
    .unwrap();
    let ds = Dataset::open(d.path()).unwrap();
    let opts = FrameOptions {
        load_lidar: false,
        ..FrameOptions::default()
    };
    let f = ds.frame(ds.keyframes()[1], &opts).unwrap();
    let mut b = Box3::new([12.0, -3.0, 1.0], [2.0, 4.5, 1.6], 0.4);
    b.velocity = nalgebra::Vector2::new(3.0, -1.0);
    DetSample {
        sample_token: "s".into(),
        cloud: accumulate(&f, 0.5, Default::default()),
        boxes: vec![GtBox { bbox: b, class: 0 }],
    }
}

fn worst_residual(s: &DetSample) -> f32 {
    static_residuals(&s.cloud)
        .iter()
        .map(|r| r.0.abs())
        .fold(0.0, f32::max)
}

#[test]
fn global_augmentations_keep_static_doppler_consistent() {
    let base = static_sample();
    assert!(worst_residual(&base) < 1e-3);
    let mut s = base.clone();
    flip_y(&mut s);
    assert!(worst_residual(&s) < 1e-3, "flip {}", worst_residual(&s));
    rotate(&mut s, 0.7);
    assert!(worst_residual(&s) < 1e-3, "rotate {}", worst_residual(&s));
    scale(&mut s, 1.05);
    assert!(worst_residual(&s) < 1e-3, "scale {}", worst_residual(&s));
    // Closed forms for the box.
    let mut t = base.clone();
    rotate(&mut t, std::f64::consts::FRAC_PI_2);
    let b = t.boxes[0].bbox;
    assert!((b.center.x - 3.0).abs() < 1e-12 && (b.center.y - 12.0).abs() < 1e-12);
    assert!((b.velocity.x - 1.0).abs() < 1e-12 && (b.velocity.y - 3.0).abs() < 1e-12);
    assert!((b.yaw - (0.4 + std::f64::consts::FRAC_PI_2)).abs() < 1e-12);
    let mut t = base.clone();
    flip_y(&mut t);
    let b = t.boxes[0].bbox;
    assert_eq!((b.center.y, b.yaw, b.velocity.y), (3.0, -0.4, 1.0));
    flip_y(&mut t);
    assert_eq!(t.boxes, base.boxes);
    let mut t = base.clone();
    scale(&mut t, 2.0);
    let b = t.boxes[0].bbox;
    assert_eq!((b.center.x, b.wlh.y, b.velocity.x), (24.0, 9.0, 6.0));
    for (p, q) in t.cloud.points.iter().zip(&base.cloud.points) {
        assert_eq!(p.v_d, q.v_d * 2.0);
    }
}

fn one_point_object() -> (DetSample, GtDatabase) {
    // The donor: a car box at (10, 0) with one return at its centre seen from a radar at the
    // origin with v_d = 5.
    let sweep = SweepInfo {
        channel: 0,
        timestamp: 0,
        dt: 0.0,
        key_from_sensor: pose_from([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
        velocity: [0.0; 3],
    };
    let donor = DetSample {
        sample_token: "donor".into(),
        cloud: HyperCloud {
            timestamp: 0,
            channels: vec!["R".into()],
            sweeps: vec![sweep.clone()],
            points: vec![HyperPoint {
                xyz: [10.0, 0.0, 0.0],
                rcs: 7.0,
                v_d: 5.0,
                dt: 0.0,
                sweep: 0,
                origin: Origin::Measured,
            }],
        },
        boxes: vec![GtBox {
            bbox: Box3::new([10.0, 0.0, 0.0], [2.0, 4.0, 2.0], 0.0),
            class: 0,
        }],
    };
    let db = GtDatabase::build(std::slice::from_ref(&donor), 1, 1);
    // The receiving scene: a return exactly where the pasted box will land.
    let scene = DetSample {
        sample_token: "scene".into(),
        cloud: HyperCloud {
            timestamp: 0,
            channels: vec!["R".into()],
            sweeps: vec![sweep],
            points: vec![HyperPoint {
                xyz: [5.0, 8.66, 0.0],
                rcs: 1.0,
                v_d: 0.0,
                dt: 0.0,
                sweep: 0,
                origin: Origin::Measured,
            }],
        },
        boxes: vec![],
    };
    (scene, db)
}

#[test]
fn copy_paste_reprojects_doppler_and_clears_the_box() {
    let (mut scene, db) = one_point_object();
    assert_eq!(db.len(), 1);
    let obj = &db.by_class[0][0];
    let target = relocated(&obj.bbox, 60f64.to_radians());
    assert!(
        (target.center.x - 5.0).abs() < 1e-9
            && (target.center.y - 10.0 * 0.75f64.sqrt()).abs() < 1e-9
    );
    paste(&mut scene, obj, &target);
    // The scene return inside the new box is gone; the pasted one has v_d = 5 cos 60 = 2.5.
    assert_eq!(scene.cloud.points.len(), 1);
    let p = scene.cloud.points[0];
    assert!((p.v_d - 2.5).abs() < 1e-5, "{}", p.v_d);
    assert_eq!(p.rcs, 7.0);
    assert!((p.xyz[0] - 5.0).abs() < 1e-4 && (p.xyz[1] - 8.660254).abs() < 1e-4);
    assert_eq!(scene.boxes.len(), 1);
}

#[test]
fn copy_paste_never_overlaps_and_is_seeded() {
    let (scene, db) = one_point_object();
    let cfg = CopyPasteConfig {
        per_class: vec![6],
        ..Default::default()
    };
    let run = |seed| {
        let mut s = scene.clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = copy_paste(&mut s, &db, &cfg, &mut rng);
        (n, s)
    };
    let (n, s) = run(3);
    assert!(n >= 2, "{n}");
    for (i, a) in s.boxes.iter().enumerate() {
        for b in &s.boxes[i + 1..] {
            assert!(!bev_overlap(&a.bbox, &b.bbox));
        }
    }
    // Same seed, same result (compared as text: the unknown box velocities are NaN).
    assert_eq!(format!("{:?}", run(3).1), format!("{s:?}"));
}
