//! Pseudo-radar targets (paper Sec. 3.4): LiDAR foreground inside boxes inherits the mean RCS
//! and Doppler of the nearest refined returns of its box, then of nearby returns, then the
//! box's own motion; background returns are untouched.

use hyperdet_data::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use hyperdet_data::dataset::{Annotation, Frame};
use hyperdet_data::geometry::{Box3, pose_from};
use hyperdet_data::refine::TargetConfig;
use hyperdet_data::refine::pseudo_radar::{LidarKey, targets_from_lidar};

fn ann(center: [f64; 3], wlh: [f64; 3], velocity: [f64; 2]) -> Annotation {
    let mut b = Box3::new(center, wlh, 0.0);
    b.velocity = nalgebra::Vector2::new(velocity[0], velocity[1]);
    Annotation {
        token: "a".into(),
        instance_token: "i".into(),
        category: "vehicle.car".into(),
        class: Some("car"),
        attributes: vec![],
        visibility: String::new(),
        num_lidar_pts: 1,
        num_radar_pts: 1,
        box_ego: b,
        translation_global: center,
        size: wlh,
        rotation_global: [1.0, 0.0, 0.0, 0.0],
        velocity_global: [velocity[0], velocity[1], 0.0],
    }
}

fn frame(annotations: Vec<Annotation>) -> Frame {
    Frame {
        sample_token: "s".into(),
        scene_token: "sc".into(),
        scene_name: "scene".into(),
        timestamp: 0,
        global_from_ego: pose_from([0.0; 3], [1.0, 0.0, 0.0, 0.0]),
        radar: vec![],
        lidar: vec![],
        annotations,
        ego_motion: Default::default(),
        missing_channels: vec![],
    }
}

fn ret(xyz: [f32; 3], rcs: f32, v_d: f32, sweep: u32) -> HyperPoint {
    HyperPoint {
        xyz,
        rcs,
        v_d,
        dt: 0.1,
        sweep,
        origin: Origin::Measured,
    }
}

#[test]
fn attribute_transfer_takes_the_neighbours_means() {
    // Box A at (20, 0) with three returns; box B at (40, 10) with none but one return 1.5 m
    // outside it; box C at (0, 30) moving at (0, 5) with nothing near.
    let anns = vec![
        ann([20.0, 0.0, 1.0], [2.0, 4.0, 2.0], [0.0, 0.0]),
        ann([40.0, 10.0, 1.0], [2.0, 4.0, 2.0], [0.0, 0.0]),
        ann([0.0, 30.0, 1.0], [2.0, 4.0, 2.0], [0.0, 5.0]),
    ];
    let refined = HyperCloud {
        timestamp: 0,
        channels: vec!["R0".into(), "R1".into()],
        sweeps: vec![
            SweepInfo {
                channel: 0,
                timestamp: 0,
                dt: 0.0,
                key_from_sensor: pose_from([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]),
                velocity: [0.0, 0.0, 0.0],
            },
            SweepInfo {
                channel: 1,
                timestamp: 0,
                dt: 0.0,
                key_from_sensor: pose_from([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]),
                velocity: [10.0, 0.0, 0.0],
            },
        ],
        points: vec![
            ret([19.0, 0.0, 1.0], 10.0, 1.0, 0),
            ret([20.0, 0.5, 1.0], 20.0, 2.0, 0),
            ret([21.0, -0.5, 1.0], 30.0, 4.0, 0),
            ret([42.2, 10.0, 1.0], -5.0, -3.0, 0), // 0.2 m beyond B's front face
            ret([5.0, 33.0, 1.0], 99.0, 9.0, 1),   // background, nearest to C (5.8 m)
        ],
    };
    let lidar = LidarKey {
        xyz: vec![
            [19.1, 0.0, 1.0],  // in A: its 3 nearest are all three returns -> means
            [40.0, 10.0, 1.0], // in B: no in-box returns (transfer margin 0), one within 2.5 m
            [0.0, 30.0, 1.0],  // in C: nothing within radius -> box motion
            [60.0, 0.0, 1.0],  // no box: not foreground
            [20.0, 0.0, 1.5],  // in A but ground-labelled: dropped
        ],
        nonground: vec![true, true, true, true, false],
    };
    let cfg = TargetConfig {
        transfer_margin: 0.0,
        radius: 2.5,
        k: 3,
        ..Default::default()
    };
    let (target, stats) = targets_from_lidar(&frame(anns), &refined, &lidar, &cfg);
    assert_eq!(stats.foreground_points, 3);
    assert_eq!(
        (
            stats.from_box_returns,
            stats.from_nearby_returns,
            stats.from_box_motion
        ),
        (1, 1, 1)
    );
    // Background untouched, pseudo points appended.
    assert_eq!(&target.points[..5], &refined.points[..]);
    let pseudo: Vec<&HyperPoint> = target.points[5..].iter().collect();
    assert!(
        pseudo
            .iter()
            .all(|p| p.origin == Origin::Pseudo && p.dt == 0.0)
    );
    assert_eq!((pseudo[0].rcs, pseudo[0].v_d), (20.0, 7.0 / 3.0));
    assert_eq!((pseudo[1].rcs, pseudo[1].v_d), (-5.0, -3.0));
    // Box C: v_d = u . (v_box - v_s) from the source radar of the nearest return (sweep 1,
    // at (0, 0, 1) moving at (10, 0, 0)): u = (0, 1, 0), v_box - v_s = (-10, 5, 0) -> 5.
    assert_eq!(pseudo[2].sweep, 1);
    assert!((pseudo[2].v_d - 5.0).abs() < 1e-5, "{}", pseudo[2].v_d);
    // RCS of C falls back to the mean of all in-box returns of class car: (10+20+30)/3 = 20
    // (B's return is outside B with margin 0).
    assert!((pseudo[2].rcs - 20.0).abs() < 1e-5, "{}", pseudo[2].rcs);
    // With k = 1 the first point takes only its nearest return.
    let (t1, _) = targets_from_lidar(
        &frame(vec![ann([20.0, 0.0, 1.0], [2.0, 4.0, 2.0], [0.0, 0.0])]),
        &refined,
        &lidar,
        &TargetConfig {
            k: 1,
            transfer_margin: 0.0,
            ..cfg.clone()
        },
    );
    assert_eq!((t1.points[5].rcs, t1.points[5].v_d), (10.0, 1.0));
}
