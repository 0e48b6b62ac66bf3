//! Parity of the Patchwork++ port with the reference implementation (PyPI `pypatchworkpp`
//! 1.4.1) on ray-cast LiDAR frames.
//!
//! `fixtures/patchwork/<set>/` was made by `tools/fixtures/patchwork_fixtures.py` (see its
//! header for the commands): the reference's ground labels for a sequence of consecutive
//! frames, with one estimator over the whole sequence (the adaptive state carries across
//! frames) and with a fresh estimator per frame. Sets `default` (the reference's default
//! parameters) and `tgr` (the same frames, tighter initial thresholds, so that temporal ground
//! revert decides many points) are ray-cast frames of `hyperdet_data::ground::testkit`
//! (~110k points): not stored, the manifest says how to regenerate each one and the hash of
//! its exact values proves the regenerated input is the one the reference saw. Set
//! `synth_smoke` is 8 consecutive LIDAR_LEFT sweeps of the synthetic world (smoke preset,
//! 16 beams, ~7.5k points), stored as the PCD files the world wrote (`"source": {"pcd": ..}`).

use hyperdet_data::ground::testkit::{LidarFrame, LidarSceneSpec, lidar_frame};
use hyperdet_data::ground::{GroundLabel, Patchwork, PatchworkParams, TemporalMode};
use hyperdet_data::pcd::read_pcd;
use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

// Labels must be equal on every point of every frame (issue 14: measured 100 % on all 36
// frame/mode pairs of the committed sets, 2,331,582 labels; issue 4 had accepted 99.5 %).

/// The committed fixture sets, or the sets under (or the one set at) the directory named by
/// `HYPERDET_PATCHWORK_FIXTURES`, e.g. one made from frames of the synthetic world.
fn set_dirs() -> Vec<PathBuf> {
    let root = match std::env::var_os("HYPERDET_PATCHWORK_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/patchwork"),
    };
    if root.join("manifest.json").exists() {
        return vec![root];
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap_or_else(|e| panic!("{}: {e}", root.display()))
        .map(|e| e.unwrap().path())
        .filter(|d| d.join("manifest.json").exists())
        .collect();
    dirs.sort();
    assert!(!dirs.is_empty(), "no fixture set under {}", root.display());
    dirs
}

struct Set {
    name: String,
    dir: PathBuf,
    manifest: Value,
    frames: Vec<&'static LidarFrame>,
}

/// Regenerated frames, shared by the sets and tests of this binary.
fn frame_for(dir: &Path, e: &Value) -> &'static LidarFrame {
    static CACHE: OnceLock<Mutex<HashMap<String, &'static LidarFrame>>> = OnceLock::new();
    let src = &e["source"];
    let key = match src["pcd"].as_str() {
        Some(pcd) => dir.join(pcd).display().to_string(),
        None => format!("{src}"),
    };
    let mut cache = CACHE.get_or_init(Default::default).lock().unwrap();
    if let Some(f) = cache.get(&key) {
        return f;
    }
    let frame = if let Some(pcd) = src["pcd"].as_str() {
        LidarFrame::from_table(&read_pcd(&dir.join(pcd)).unwrap()).unwrap()
    } else {
        assert_eq!(
            src["generator"], "hyperdet_data::ground::testkit::lidar_frame",
            "frame {}: no way to get its points: {src}",
            e["name"]
        );
        let spec: LidarSceneSpec = serde_json::from_value(src["spec"].clone()).unwrap();
        lidar_frame(&spec, src["index"].as_u64().unwrap() as usize)
    };
    assert_eq!(frame.xyz.len() as u64, e["points"].as_u64().unwrap());
    assert_eq!(
        format!("{:016x}", frame.hash()),
        e["hash"].as_str().unwrap(),
        "frame {}: the regenerated points differ from those the reference labelled; \
         rerun tools/fixtures/patchwork_fixtures.py",
        e["name"]
    );
    let f: &'static LidarFrame = Box::leak(Box::new(frame));
    cache.insert(key, f);
    f
}

fn sets() -> &'static [Set] {
    static SETS: OnceLock<Vec<Set>> = OnceLock::new();
    SETS.get_or_init(|| {
        set_dirs()
            .into_iter()
            .map(|dir| {
                let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
                let manifest: Value = serde_json::from_str(&text).unwrap();
                let frames = manifest["frames"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|e| frame_for(&dir, e))
                    .collect();
                Set {
                    name: dir.file_name().unwrap().to_string_lossy().into_owned(),
                    dir,
                    manifest,
                    frames,
                }
            })
            .collect()
    })
}

/// Our parameters for the manifest's reference parameters. Sensor height and the initial
/// thresholds are taken from it; every other value must be our default (so a change of the
/// reference's defaults shows up here).
fn params(m: &Value, temporal: TemporalMode) -> PatchworkParams {
    let r = &m["params"];
    let f = |k: &str| r[k].as_f64().unwrap();
    let u = |k: &str| r[k].as_u64().unwrap() as usize;
    let b = |k: &str| r[k].as_bool().unwrap();
    let vu = |k: &str| -> Vec<usize> {
        r[k].as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    };
    let vf = |k: &str| -> Vec<f64> {
        r[k].as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let p = PatchworkParams {
        sensor_height: f("sensor_height"),
        elevation_thr: vf("elevation_thr"),
        flatness_thr: vf("flatness_thr"),
        temporal,
        ..Default::default()
    };
    assert_eq!(p.num_iter, u("num_iter"));
    assert_eq!(p.num_lpr, u("num_lpr"));
    assert_eq!(p.num_min_pts, u("num_min_pts"));
    assert_eq!(p.num_zones, u("num_zones"));
    assert_eq!(p.num_sectors_each_zone, vu("num_sectors_each_zone"));
    assert_eq!(p.num_rings_each_zone, vu("num_rings_each_zone"));
    assert_eq!(p.num_rings_of_interest, u("num_rings_of_interest"));
    assert_eq!(p.th_seeds, f("th_seeds"));
    assert_eq!(p.th_dist, f("th_dist"));
    assert_eq!(p.th_seeds_v, f("th_seeds_v"));
    assert_eq!(p.th_dist_v, f("th_dist_v"));
    assert_eq!(p.max_range, f("max_range"));
    assert_eq!(p.min_range, f("min_range"));
    assert_eq!(p.uprightness_thr, f("uprightness_thr"));
    assert_eq!(
        p.adaptive_seed_selection_margin,
        f("adaptive_seed_selection_margin")
    );
    assert_eq!(p.enable_rnr, b("enable_RNR"));
    assert_eq!(p.enable_rvpf, b("enable_RVPF"));
    assert_eq!(p.enable_tgr, b("enable_TGR"));
    assert_eq!(p.rnr_ver_angle_thr, f("RNR_ver_angle_thr"));
    assert_eq!(p.rnr_intensity_thr, f("RNR_intensity_thr"));
    assert_eq!(p.max_elevation_storage, u("max_elevation_storage"));
    assert_eq!(p.max_flatness_storage, u("max_flatness_storage"));
    p
}

/// The reference's labels of one frame in one mode.
fn reference_labels(dir: &Path, entry: &Value, mode: &str) -> Vec<GroundLabel> {
    let n = entry["points"].as_u64().unwrap() as usize;
    let m = &entry[mode];
    let bits = std::fs::read(dir.join(m["ground_bits"].as_str().unwrap())).unwrap();
    assert_eq!(bits.len(), n.div_ceil(8));
    let mut labels: Vec<GroundLabel> = (0..n)
        .map(|i| {
            if bits[i / 8] >> (i % 8) & 1 == 1 {
                GroundLabel::Ground
            } else {
                GroundLabel::Nonground
            }
        })
        .collect();
    for i in m["neither"].as_array().unwrap() {
        labels[i.as_u64().unwrap() as usize] = GroundLabel::Skipped;
    }
    assert_eq!(
        labels.iter().filter(|l| **l == GroundLabel::Ground).count() as u64,
        m["ground"].as_u64().unwrap()
    );
    labels
}

/// Runs the port (with `edit` applied to the parameters) over a set's frames in order;
/// returns (frame name, agreement, points that differ) per frame.
fn agreements(
    set: &Set,
    temporal: TemporalMode,
    mode: &str,
    edit: impl Fn(&mut PatchworkParams),
) -> Vec<(String, f64, usize)> {
    let mut p = params(&set.manifest, temporal);
    edit(&mut p);
    let mut pw = Patchwork::new(p).unwrap();
    let entries = set.manifest["frames"].as_array().unwrap();
    assert!(!entries.is_empty());
    entries
        .iter()
        .zip(&set.frames)
        .map(|(e, f)| {
            let intensity = e["intensity"]
                .as_bool()
                .unwrap()
                .then_some(&f.intensity[..]);
            let ours = pw.estimate(&f.xyz, intensity).unwrap();
            let theirs = reference_labels(&set.dir, e, mode);
            assert_eq!(ours.labels.len(), theirs.len(), "one label per point");
            let differ = ours
                .labels
                .iter()
                .zip(&theirs)
                .filter(|(a, b)| a != b)
                .count();
            let agree = 1.0 - differ as f64 / theirs.len().max(1) as f64;
            let name = format!("{}/{}", set.name, e["name"].as_str().unwrap());
            eprintln!(
                "{mode} {name}: {} points, {} ground (reference {}), {differ} differ, agreement {:.4} %",
                theirs.len(),
                ours.count(GroundLabel::Ground),
                e[mode]["ground"],
                100.0 * agree
            );
            (name, agree, differ)
        })
        .collect()
}

fn check(results: &[(String, f64, usize)]) {
    for (name, agree, differ) in results {
        assert_eq!(
            *differ,
            0,
            "{name}: labels agree on {:.4} % of the points, not on all of them",
            100.0 * agree
        );
    }
}

#[test]
fn sequence_mode_agrees_with_the_reference() {
    for set in sets() {
        let r = agreements(set, TemporalMode::Sequence, "sequence", |_| {});
        assert!(r.len() >= 3, "a sequence needs several frames");
        check(&r);
    }
}

#[test]
fn per_frame_mode_agrees_with_the_reference() {
    for set in sets() {
        check(&agreements(
            set,
            TemporalMode::PerFrame,
            "per_frame",
            |_| {},
        ));
    }
}

#[test]
fn the_adaptive_state_matters_on_these_frames() {
    // Otherwise the sequence fixtures would not test the state at all.
    for set in sets() {
        let e = &set.manifest["frames"].as_array().unwrap()[1];
        let seq = reference_labels(&set.dir, e, "sequence");
        let per = reference_labels(&set.dir, e, "per_frame");
        assert_ne!(seq, per, "{}", set.name);
    }
}

#[test]
fn every_step_is_exercised_by_the_fixtures() {
    // Switching a step off must change labels on the committed fixtures: the parity above
    // then covers it. (Only for the committed sets: other frames may lack, e.g., noise.)
    if std::env::var_os("HYPERDET_PATCHWORK_FIXTURES").is_some() {
        return;
    }
    type Edit = fn(&mut PatchworkParams);
    let steps: [(&str, Edit, usize); 3] = [
        ("RNR", |p| p.enable_rnr = false, 1000),
        ("R-VPF", |p| p.enable_rvpf = false, 300),
        ("TGR", |p| p.enable_tgr = false, 1000),
    ];
    for (step, edit, min_differ) in steps {
        let differ: usize = sets()
            .iter()
            .flat_map(|s| agreements(s, TemporalMode::Sequence, "sequence", edit))
            .map(|r| r.2)
            .sum();
        assert!(
            differ >= min_differ,
            "{step} off changes only {differ} labels: the fixtures do not exercise it"
        );
    }
}
