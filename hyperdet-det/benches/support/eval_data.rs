//! The data of the eval bench and of the project-written parity fixture: the closed-form
//! testkit world (tables only) and a deterministic submission on it. Shared by
//! `benches/eval.rs` and `examples/eval_testkit_data.rs` through `#[path]`.
//!
//! Predictions per sample: a noisy copy of about 90 % of the ground truth (centre within
//! 0.6 m, size within 10 %, heading within 0.2 rad, velocity within 0.5 m/s, now and then
//! another attribute), 20 boxes of random classes within 3 m of ground truth, the rest random
//! within 80 m of the ego vehicle, every class present; scores rounded to 1e-3 so that ties
//! are common.

use hyperdet_data::Dataset;
use hyperdet_data::truckscenes::REFERENCE_CHANNEL;
use hyperdet_data::truckscenes::categories::{DETECTION_CLASSES, relevant_attributes};
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use hyperdet_det::eval::{EvalBox, Meta, Submission, load_gt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

fn typical_size(class: &str) -> [f64; 3] {
    match class {
        "car" => [1.9, 4.6, 1.6],
        "truck" => [2.5, 9.0, 3.5],
        "bus" => [2.6, 12.0, 3.2],
        "trailer" => [2.5, 12.5, 3.8],
        "other_vehicle" => [2.6, 7.0, 3.0],
        "pedestrian" => [0.7, 0.7, 1.75],
        "motorcycle" => [0.9, 2.2, 1.5],
        "bicycle" => [0.7, 1.8, 1.4],
        "traffic_cone" => [0.4, 0.4, 0.8],
        "barrier" => [0.5, 2.5, 1.0],
        "animal" => [0.5, 1.0, 0.8],
        _ => [0.3, 0.8, 2.5],
    }
}

fn yaw_q(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// Rounded to 1e-3 (ties), in [0, 1].
fn score(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    (rng.random_range(lo..hi) * 1000.0).round() / 1000.0
}

fn random_attr(rng: &mut ChaCha8Rng, class: &str) -> String {
    let rel = relevant_attributes(class).unwrap_or(&[]);
    if rel.is_empty() || rng.random_bool(0.1) {
        String::new()
    } else {
        rel[rng.random_range(0..rel.len())].to_string()
    }
}

/// What to write.
pub struct WorldSpec {
    pub scenes: usize,
    pub keyframes_per_scene: usize,
    /// Version directory, e.g. `v1.2-trainval`.
    pub version: String,
    /// The split (in the world's `splits.json`) that holds every scene, e.g. `val`.
    pub split: String,
    /// Predictions per sample (at least the ground truth kept plus 20).
    pub per_sample: usize,
    pub seed: u64,
}

/// Writes the testkit world (tables only) with `spec.split` = all its scenes, and a submission
/// of `spec.per_sample` boxes per sample to `pred_path`.
pub fn write_world_and_predictions(
    dir: &Path,
    spec: &WorldSpec,
    pred_path: &Path,
) -> Result<(), Box<dyn std::error::Error>> {
    let tiny = TinySpec {
        scenes: spec.scenes,
        keyframes_per_scene: spec.keyframes_per_scene,
        point_scenes: 0,
        lidar_sweeps: false,
        version: spec.version.clone(),
        ..TinySpec::default()
    };
    let tables = write_tiny(dir, &tiny)?;
    let all: Vec<&str> = tables.scene.iter().map(|s| s.name.as_str()).collect();
    let splits = serde_json::json!({ spec.split.as_str(): all });
    std::fs::write(
        dir.join(&spec.version).join("splits.json"),
        format!("{splits:#}\n"),
    )?;

    let ds = Dataset::open(dir)?;
    let db = ds.db();
    let gt = load_gt(&ds, &spec.split)?;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let per_sample = spec.per_sample;
    let mut sub = Submission::new(Meta::radar_only());
    for (token, boxes) in gt.iter() {
        let ego = db
            .tables
            .sample_data
            .iter()
            .find(|sd| {
                sd.sample_token == token
                    && sd.is_key_frame
                    && db
                        .calibrated_sensor(&sd.calibrated_sensor_token)
                        .and_then(|cs| db.sensor(&cs.sensor_token))
                        .is_some_and(|s| s.channel == REFERENCE_CHANNEL)
            })
            .and_then(|sd| db.ego_pose(&sd.ego_pose_token))
            .ok_or_else(|| format!("sample {token}: no {REFERENCE_CHANNEL} keyframe pose"))?
            .translation;
        let mut out = Vec::with_capacity(per_sample);
        for g in boxes {
            if !rng.random_bool(0.9) {
                continue;
            }
            let mut b = g.clone();
            b.translation[0] += rng.random_range(-0.6..0.6);
            b.translation[1] += rng.random_range(-0.6..0.6);
            b.size = g.size.map(|s| s * rng.random_range(0.9..1.1));
            b.rotation = yaw_q(rng.random_range(-0.2..0.2));
            let v = g.velocity.map(|v| if v.is_nan() { 0.0 } else { v });
            b.velocity = v.map(|v| v + rng.random_range(-0.5..0.5));
            b.detection_score = score(&mut rng, 0.3, 1.0);
            b.num_pts = -1;
            if rng.random_bool(0.2) {
                b.attribute_name = random_attr(&mut rng, &g.detection_name).into();
            }
            out.push(b);
        }
        while out.len() < per_sample {
            let class = DETECTION_CLASSES[rng.random_range(0..DETECTION_CLASSES.len())];
            let near = out.len() < boxes.len() + 20 && !boxes.is_empty();
            let [cx, cy] = if near {
                let g = &boxes[rng.random_range(0..boxes.len())];
                [g.translation[0], g.translation[1]]
            } else {
                [ego[0], ego[1]]
            };
            let spread = if near { 3.0 } else { 80.0 };
            let t = [
                cx + rng.random_range(-spread..spread),
                cy + rng.random_range(-spread..spread),
                1.0,
            ];
            let size = typical_size(class).map(|s| s * rng.random_range(0.8..1.2));
            let mut b = EvalBox::new(token, t, size, yaw_q(rng.random_range(-3.1..3.1)), class);
            b.velocity = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
            b.detection_score = score(&mut rng, 0.0, 0.6);
            b.attribute_name = random_attr(&mut rng, class).into();
            out.push(b);
        }
        sub.results.add_boxes(token, out);
    }
    sub.write(pred_path)?;
    Ok(())
}
