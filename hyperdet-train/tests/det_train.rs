//! Detector training end to end: both detectors overfit a few frames to mAP >= 0.9 (targets,
//! losses and decoding agree), two runs of one config (augmentation on) are bit-identical, an
//! interrupted run resumes to bit-identical weights, corrupt checkpoints are errors, and the CPU smoke configs train on the synthetic `smoke` world.

use burn::module::Module;
use burn::tensor::Device;
use hyperdet_data::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use hyperdet_data::geometry::{Box3, Pose};
use hyperdet_det::eval::{DetectionConfig, EvalBox, EvalBoxes, evaluate};
use hyperdet_det::model::{Arch, DetectorConfig};
use hyperdet_det::sample::{DetSample, GtBox};
use hyperdet_train::det::config::ExperimentConfig;
use hyperdet_train::det::train::MODEL_GROUP;
use hyperdet_train::det::train::{TrainOptions, detect_samples, init_model, train, train_step};
use hyperdet_train::run::checkpoint::Checkpoint;
use hyperdet_train::run::optim;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

const CLASSES: [&str; 3] = ["car", "truck", "pedestrian"];
const SIZES: [[f64; 3]; 3] = [[1.9, 4.6, 1.6], [2.5, 9.0, 3.2], [0.7, 0.7, 1.8]];

/// A frame of radar-like points: each box filled with returns, clutter around.
fn frame(seed: u64) -> DetSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut boxes: Vec<GtBox> = Vec::new();
    while boxes.len() < 6 {
        let class = rng.random_range(0..3);
        let c = [
            rng.random_range(-40.0..40.0),
            rng.random_range(-40.0..40.0),
            SIZES[class][2] / 2.0 - 1.0,
        ];
        let mut b = Box3::new(c, SIZES[class], rng.random_range(-3.1..3.1));
        b.velocity = nalgebra::Vector2::new(rng.random_range(-10.0..10.0), 0.0);
        let clear = boxes
            .iter()
            .all(|o| (o.bbox.center.x - c[0]).hypot(o.bbox.center.y - c[1]) > 12.0);
        if clear && c[0].hypot(c[1]) > 6.0 {
            boxes.push(GtBox { bbox: b, class });
        }
    }
    let mut points = Vec::new();
    for g in &boxes {
        let b = &g.bbox;
        let n = [40, 80, 12][g.class];
        let (s, co) = b.yaw.sin_cos();
        for _ in 0..n {
            let u = [
                rng.random_range(-0.5..0.5) * b.wlh.y,
                rng.random_range(-0.5..0.5) * b.wlh.x,
                rng.random_range(-0.5..0.5) * b.wlh.z,
            ];
            let x = b.center.x + co * u[0] - s * u[1];
            let y = b.center.y + s * u[0] + co * u[1];
            points.push(HyperPoint {
                xyz: [x as f32, y as f32, (b.center.z + u[2]) as f32],
                rcs: [10.0, 20.0, -5.0][g.class] + rng.random_range(-2.0..2.0),
                v_d: b.velocity.x as f32 * 0.8,
                dt: rng.random_range(0.0..0.5),
                sweep: 0,
                origin: Origin::Measured,
            });
        }
    }
    for _ in 0..400 {
        points.push(HyperPoint {
            xyz: [
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-1.0..3.0),
            ],
            rcs: rng.random_range(-15.0..0.0),
            v_d: 0.0,
            dt: rng.random_range(0.0..0.5),
            sweep: 0,
            origin: Origin::Measured,
        });
    }
    DetSample {
        sample_token: format!("frame{seed}"),
        cloud: HyperCloud {
            timestamp: 0,
            channels: vec!["RADAR".into()],
            sweeps: vec![SweepInfo {
                channel: 0,
                timestamp: 0,
                dt: 0.0,
                key_from_sensor: Pose::identity(),
                velocity: [0.0; 3],
            }],
            points,
        },
        boxes,
    }
}

fn small_model(arch: Arch) -> DetectorConfig {
    let mut m = DetectorConfig::new(arch);
    m.grid.voxel_size = [0.4, 0.4, 0.25];
    m.class_groups = CLASSES.iter().map(|c| vec![c.to_string()]).collect();
    m.blocks_per_stage = 1;
    m.bn_momentum = 0.1;
    match arch {
        Arch::VoxelNeXt => {
            m.backbone_channels = vec![16, 16, 32, 32, 32, 32];
            m.head_channels = 32;
        }
        Arch::CenterPoint => {
            m.backbone_channels = vec![16, 16, 32, 32];
            m.head_channels = 32;
            m.bev_backbone.layer_nums = vec![1, 1];
            m.bev_backbone.num_filters = vec![32, 64];
            m.bev_backbone.num_upsample_filters = vec![32, 32];
        }
    }
    m
}

fn experiment(model: DetectorConfig, root: &Path, out: &Path, epochs: usize) -> ExperimentConfig {
    let toml = format!(
        r#"
name = "t"
out_dir = {out:?}
[data]
root = {root:?}
train_split = "mini_train"
val_split = "mini_val"
input = "refined"
[model]
arch = "voxelnext"
[train]
epochs = {epochs}
batch_size = 2
lr = 3e-3
"#
    );
    let mut cfg = ExperimentConfig::from_toml(&toml, "test").unwrap();
    cfg.model = model;
    cfg.check().unwrap();
    cfg
}

fn as_eval(token: &str, b: &Box3, class: &str, score: f64) -> EvalBox {
    let q = hyperdet_data::geometry::quat_to_wxyz(&hyperdet_data::geometry::yaw_quat(b.yaw));
    let mut e = EvalBox::new(
        token,
        [b.center.x, b.center.y, b.center.z],
        [b.wlh.x, b.wlh.y, b.wlh.z],
        q,
        class,
    );
    e.ego_translation = e.translation;
    e.detection_score = score;
    e.num_pts = 1;
    e.velocity = [b.velocity.x, b.velocity.y];
    e
}

/// Trains `steps` steps on `frames` (batch 2, no augmentation) and returns the mean AP over the
/// classes present, scored by the project's evaluator on those frames.
fn overfit(arch: Arch, steps: usize) -> f64 {
    let frames: Vec<DetSample> = (0..4).map(frame).collect();
    let mut cfg = experiment(
        small_model(arch),
        Path::new("/nonexistent"),
        Path::new("/tmp"),
        1,
    );
    cfg.train.epochs = steps / 2;
    cfg.train.pct_start = 0.3;
    let dev = Device::flex().autodiff();
    let mut model = init_model(&cfg, &dev).unwrap();
    let mut state = optim::AdamState::default();
    let mut first = None;
    let mut last = 0.0;
    for s in 0..steps {
        let chunk = &frames[(s % 2) * 2..(s % 2) * 2 + 2];
        let (m, log) = train_step(model, chunk, &mut state, &cfg, steps, &dev).unwrap();
        model = m;
        let total = log.unwrap().total;
        first.get_or_insert(total);
        last = total;
    }
    eprintln!("{arch:?}: loss {:.3} -> {last:.3}", first.unwrap());
    let dets = detect_samples(&model.valid(), &frames, 2).unwrap();
    let mut gt = EvalBoxes::new();
    let mut pred = EvalBoxes::new();
    for (f, d) in frames.iter().zip(&dets) {
        gt.add_boxes(
            &f.sample_token,
            f.boxes
                .iter()
                .map(|b| as_eval(&f.sample_token, &b.bbox, CLASSES[b.class], -1.0)),
        );
        pred.add_boxes(
            &f.sample_token,
            d.iter()
                .map(|x| as_eval(&f.sample_token, &x.bbox, &x.class, f64::from(x.score))),
        );
    }
    let summary = evaluate(&gt, &pred, &DetectionConfig::truckscenes_within_50m());
    let aps: Vec<f64> = CLASSES
        .iter()
        .map(|c| summary.class(c).unwrap().mean_ap)
        .collect();
    eprintln!("{arch:?}: per-class mean AP {aps:?}");
    aps.iter().sum::<f64>() / aps.len() as f64
}

#[test]
fn voxelnext_overfits_a_few_frames() {
    let map = overfit(Arch::VoxelNeXt, 160);
    assert!(map >= 0.9, "VoxelNeXt overfit mAP {map}");
}

#[test]
fn centerpoint_overfits_a_few_frames() {
    let map = overfit(Arch::CenterPoint, 160);
    assert!(map >= 0.9, "CenterPoint overfit mAP {map}");
}

fn smoke_world() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("smoke");
    let preset = hyperdet_data::synth::Preset::builtin("smoke").unwrap();
    hyperdet_data::synth::generate(
        &root,
        &preset,
        hyperdet_data::synth::OutputPolicy::default(),
        &|_| {},
    )
    .unwrap();
    (dir, root)
}

/// Every augmentation on (copy-paste, flip, rotation, scaling): the determinism and resume
/// tests must cover the random draws, not only the model.
fn augmented(mut cfg: ExperimentConfig) -> ExperimentConfig {
    cfg.augment.flip = true;
    cfg.augment.rotate_deg = 22.5;
    cfg.augment.scale = Some([0.95, 1.05]);
    cfg.augment.copy_paste = Some(hyperdet_det::augment::copy_paste::CopyPasteConfig {
        per_class: vec![2, 2, 1],
        ..Default::default()
    });
    cfg.check().unwrap();
    cfg
}

/// Bit patterns, so that equality is exact (and NaN equals itself).
fn bits(t: &[Vec<f32>]) -> Vec<Vec<u32>> {
    t.iter()
        .map(|v| v.iter().map(|x| x.to_bits()).collect())
        .collect()
}

fn loss_bits(l: &[(usize, f64, f64, f64)]) -> Vec<(usize, u64, u64, u64)> {
    l.iter()
        .map(|&(s, a, b, c)| (s, a.to_bits(), b.to_bits(), c.to_bits()))
        .collect()
}

#[test]
fn two_runs_with_augmentation_are_bit_identical() {
    let (dir, root) = smoke_world();
    let cfg = augmented(experiment(
        small_model(Arch::VoxelNeXt),
        &root,
        &dir.path().join("a"),
        2,
    ));
    let opts = TrainOptions {
        quiet: true,
        ..Default::default()
    };
    let first = train(&cfg, &opts).unwrap();
    let second = train(
        &cfg,
        &TrainOptions {
            resume: false,
            ..opts
        },
    )
    .unwrap();
    assert_eq!(first.steps, 6);
    assert_eq!(second.steps, 6);
    assert!(first.final_tensors.iter().map(Vec::len).sum::<usize>() > 10_000);
    assert_eq!(
        loss_bits(&first.losses),
        loss_bits(&second.losses),
        "losses"
    );
    assert!(
        bits(&first.final_tensors) == bits(&second.final_tensors),
        "two runs of the same config end with different weights"
    );
    // The metrics: everything but the wall-clock time.
    let metrics = |o: &hyperdet_train::det::TrainOutcome| {
        let mut s = o.summary.clone().unwrap();
        s.eval_time_s = 0.0;
        s.to_json_pretty()
    };
    assert_eq!(metrics(&first), metrics(&second));
}

#[test]
fn interrupted_run_resumes_to_the_same_weights_and_bad_checkpoints_are_errors() {
    let (dir, root) = smoke_world();
    let quiet = |resume, stop| TrainOptions {
        resume,
        stop_after_steps: stop,
        no_eval: true,
        quiet: true,
    };
    let mut a = augmented(experiment(
        small_model(Arch::VoxelNeXt),
        &root,
        &dir.path().join("a"),
        2,
    ));
    a.train.checkpoint_every = 1;
    let straight = train(&a, &quiet(false, None)).unwrap();
    assert_eq!(straight.steps, 6);
    let mut b = a.clone();
    b.out_dir = dir.path().join("b");
    let part = train(&b, &quiet(true, Some(4))).unwrap();
    assert_eq!(part.steps, 4);
    assert_eq!(loss_bits(&part.losses), loss_bits(&straight.losses[..4]));
    let resumed = train(&b, &quiet(true, None)).unwrap();
    assert_eq!(resumed.steps, 6);
    assert_eq!(resumed.step_ms.len(), 2, "only the remaining steps run");
    // The resumed steps are the straight run's last two, bit for bit, and so are the weights.
    assert_eq!(
        loss_bits(&resumed.losses),
        loss_bits(&straight.losses[straight.losses.len() - resumed.losses.len()..])
    );
    assert!(
        bits(&straight.final_tensors) == bits(&resumed.final_tensors),
        "resumed weights differ from the straight run's"
    );
    // the JSON-lines scalars of the interrupted + resumed run hold every step once
    let lines = hyperdet_train::run::scalars::read_jsonl(
        &hyperdet_train::run::scalars::jsonl_path(&b.run_dir()),
    )
    .unwrap();
    let steps: Vec<usize> = lines
        .iter()
        .filter(|l| l.tag == "loss/total")
        .map(|l| l.step)
        .collect();
    assert_eq!(steps, (0..6).collect::<Vec<_>>());

    // corrupt and truncated checkpoints, and another config, are errors
    let ck = hyperdet_train::det::train::checkpoint_path(&b.run_dir());
    let bytes = std::fs::read(&ck).unwrap();
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x40;
    std::fs::write(&ck, &flipped).unwrap();
    let e = Checkpoint::read(&ck).unwrap_err().to_string();
    assert!(e.contains("checksum"), "{e}");
    std::fs::write(&ck, &bytes[..bytes.len() - 100]).unwrap();
    assert!(Checkpoint::read(&ck).is_err());
    std::fs::write(&ck, &bytes).unwrap();
    let mut c = b.clone();
    c.train.lr = 1e-4;
    let e = train(&c, &quiet(true, None)).unwrap_err().to_string();
    assert!(e.contains("another config"), "{e}");
    // a checkpoint of another architecture does not load
    let other = init_model(
        &experiment(small_model(Arch::CenterPoint), &root, dir.path(), 1),
        &Device::flex(),
    )
    .unwrap();
    let ckr = Checkpoint::read(&ck).unwrap();
    assert!(ckr.load_module(MODEL_GROUP, other).is_err());
}

#[test]
fn bad_experiment_configs_are_errors() {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/voxelnext_smoke.toml"),
    )
    .unwrap();
    assert!(ExperimentConfig::from_toml(&base, "smoke").is_ok());
    // train-det evaluates under the OmniHD protocol too (ego-frame boxes).
    let omnihd = base.replace("protocol = \"truckscenes-50m\"", "protocol = \"omnihd\"");
    assert!(ExperimentConfig::from_toml(&omnihd, "omnihd").is_ok());
    for (bad, needle) in [
        (base.replace("epochs = 20", "epochs = 0"), "epochs"),
        (
            base.replace("[train]", "[train]\nlearning_rate = 1"),
            "unknown field",
        ),
        (
            base.replace(
                "voxel_size = [0.4, 0.4, 0.25]",
                "voxel_size = [0.3, 0.4, 0.25]",
            ),
            "whole number",
        ),
        (base.replace("[\"car\"]", "[\"lorry\"]"), "unknown class"),
        (
            base.replace("input = \"refined\"", "input = \"lidar\""),
            "unknown variant",
        ),
        (
            base.replace("input = \"refined\"", "input = \"hyper\""),
            "data.enhanced",
        ),
        (
            base.replace(
                "input = \"refined\"",
                "input = \"refined\"\nenhanced = \"cache/x\"",
            ),
            "only read by data.input = \"hyper\"",
        ),
        (
            base.replace("protocol = \"truckscenes-50m\"", "protocol = \"kitti\""),
            "protocol = \"kitti\"",
        ),
    ] {
        let e = format!("{:#}", ExperimentConfig::from_toml(&bad, "x").unwrap_err());
        assert!(e.contains(needle), "{needle}: {e}");
    }
}

/// The CPU smoke configs of both detectors train on the `smoke` world and evaluate (what CI
/// runs; the figures are in the README).
#[test]
fn smoke_configs_train_and_evaluate() {
    let (dir, root) = smoke_world();
    for name in ["voxelnext_smoke", "centerpoint_smoke"] {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../experiments/{name}.toml"));
        let mut cfg = ExperimentConfig::load(&path).unwrap();
        cfg.data.root = root.clone();
        cfg.out_dir = dir.path().join("runs");
        let t = std::time::Instant::now();
        let out = train(
            &cfg,
            &TrainOptions {
                quiet: true,
                ..Default::default()
            },
        )
        .unwrap();
        let first = out.losses.first().unwrap().1;
        let last = out.losses.iter().rev().take(3).map(|l| l.1).sum::<f64>() / 3.0;
        eprintln!(
            "{name}: {} steps in {:.0} s, loss {first:.3} -> {last:.3}",
            out.steps,
            t.elapsed().as_secs_f64()
        );
        assert!(last < 0.5 * first, "{name}: loss {first} -> {last}");
        let s = out.summary.unwrap();
        assert!(s.score.is_finite() && s.mean_ap >= 0.0);
        assert!(out.run_dir.join("metrics_mini_val.json").exists());
        assert!(out.run_dir.join("results_mini_val.json").exists());
        assert!(out.run_dir.join("tb").exists());
    }
}
