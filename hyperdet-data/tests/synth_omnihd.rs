//! The synthetic world written in the OmniHD-Scenes layout (`synth --format omnihd`), checked
//! against the layout itself (docs/omnihd.md, FORMATS.md section 3) with plain byte reads and
//! untyped JSON, not through the project's reader: a mistake shared by reader and writer fails
//! here. Then the reader opens it like any OmniHD root.

use hyperdet_data::synth::{self, OutputFormat, OutputPolicy, Preset};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

const RADARS: [&str; 6] = [
    "radar_front",
    "radar_left_front",
    "radar_right_front",
    "radar_back",
    "radar_left_back",
    "radar_right_back",
];
const LIDAR: &str = "lidar_top_compensation";

fn world() -> (tempfile::TempDir, PathBuf, Preset) {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("omnihd");
    let p = Preset::smoke().for_format(OutputFormat::Omnihd);
    synth::generate(&root, &p, OutputPolicy::default(), &|_| {}).unwrap();
    (d, root, p)
}

fn table(root: &Path, name: &str) -> Value {
    let path = root.join("v1.0-trainval").join(format!("{name}.json"));
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

/// Little-endian float32 records of `n` floats.
fn records(path: &Path, n: usize) -> Vec<Vec<f32>> {
    let b = std::fs::read(path).unwrap();
    assert_eq!(
        b.len() % (4 * n),
        0,
        "{}: {} bytes",
        path.display(),
        b.len()
    );
    b.chunks_exact(4 * n)
        .map(|r| {
            r.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
        .collect()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

fn mat(v: &Value) -> [[f64; 4]; 4] {
    let a: Vec<f64> = v.as_array().unwrap().iter().map(f).collect();
    assert_eq!(a.len(), 16);
    std::array::from_fn(|i| std::array::from_fn(|j| a[4 * i + j]))
}

fn rot_t(m: &[[f64; 4]; 4], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|j| (0..3).map(|i| m[i][j] * v[i]).sum())
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[test]
fn written_layout_matches_the_documented_omnihd_layout() {
    let (_d, root, p) = world();
    let names: BTreeSet<String> = std::fs::read_dir(root.join("v1.0-trainval"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let want: BTreeSet<String> = [
        "sample",
        "sample_data",
        "annotations",
        "ego_pose",
        "imu_data",
        "sensor_calibration",
        "scene_split",
        "meta",
    ]
    .iter()
    .map(|n| format!("{n}.json"))
    .collect();
    assert_eq!(names, want);

    // Splits: every clip once, 30 % (rounded, at least one) in val.
    let split = table(&root, "scene_split");
    let train: Vec<&str> = split["train"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let val: Vec<&str> = split["val"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!((train.len(), val.len()), (1, 1));
    let clips: BTreeSet<&str> = train.iter().chain(&val).copied().collect();
    assert_eq!(clips.len(), p.scenes);
    for c in &clips {
        assert!(root.join(c).join("radars").is_dir() && root.join(c).join("lidar").is_dir());
        assert!(c.parse::<i64>().is_ok(), "clip token {c} is a timestamp");
    }

    // Calibration: the documented mounts (docs/omnihd.md), rigid, per clip.
    let cal = table(&root, "sensor_calibration");
    let mounts: BTreeMap<&str, ([f64; 3], f64)> = [
        ("radar_front", ([3.85, 0.0, 0.55], 0.0)),
        ("radar_left_front", ([3.55, 0.8, 0.55], 45.0)),
        ("radar_right_front", ([3.55, -0.8, 0.55], -45.0)),
        ("radar_back", ([-0.95, 0.0, 0.55], 180.0)),
        ("radar_left_back", ([-0.7, 0.85, 0.55], 135.0)),
        ("radar_right_back", ([-0.7, -0.85, 0.55], -135.0)),
    ]
    .into_iter()
    .collect();
    let mut radar2ego: HashMap<(String, String), [[f64; 4]; 4]> = HashMap::new();
    for c in cal.as_array().unwrap() {
        let clip = c["token"].as_str().unwrap();
        for r in RADARS {
            let m = mat(&c["calib"][r]["radar2ego"]);
            let (t, yaw) = mounts[r];
            let yaw = yaw.to_radians();
            for k in 0..3 {
                assert!((m[k][3] - t[k]).abs() < 1e-12, "{r} translation");
            }
            assert!((m[0][0] - yaw.cos()).abs() < 1e-9 && (m[1][0] - yaw.sin()).abs() < 1e-9);
            assert_eq!(m[3], [0.0, 0.0, 0.0, 1.0]);
            radar2ego.insert((clip.into(), r.into()), m);
        }
    }

    // Ego poses and IMU records: same keys, 4x4 rigid poses, the car drives forward.
    let poses: HashMap<String, [[f64; 4]; 4]> = table(&root, "ego_pose")
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                format!(
                    "{}_{}",
                    e["scene_token"].as_str().unwrap(),
                    e["token"].as_str().unwrap()
                ),
                mat(&e["pose"]),
            )
        })
        .collect();
    let imu_table = table(&root, "imu_data");
    let mut imu: HashMap<String, &Value> = HashMap::new();
    for e in imu_table.as_array().unwrap() {
        let key = format!(
            "{}_{}",
            e["scene_token"].as_str().unwrap(),
            e["token"].as_str().unwrap()
        );
        assert!(poses.contains_key(&key), "imu {key} has a pose");
        let v = &e["velocity_ego"];
        assert!(f(&v[0]) > 1.0 && f(&v[1]).abs() < 0.1, "{v}");
        // At rest on a near-level road the specific force is about g, up.
        assert!((f(&e["acc_xyz"][2]) - 9.80665).abs() < 0.05);
        imu.insert(key, e);
    }
    assert_eq!(imu.len(), poses.len());

    // Sync records: linked chains, one reading per sensor, keyed ego poses, files that exist.
    let sd = table(&root, "sample_data");
    let sd = sd.as_array().unwrap();
    let tokens: HashMap<&str, &Value> = sd
        .iter()
        .map(|r| (r["token"].as_str().unwrap(), r))
        .collect();
    assert_eq!(tokens.len(), sd.len());
    let mut referenced: BTreeSet<PathBuf> = BTreeSet::new();
    let (mut n_points, mut n_invalid, mut n_moving, mut n_checked) =
        (0usize, 0usize, 0usize, 0usize);
    let mut power_minus_snr: Vec<f64> = Vec::new();
    let mut lidar_z: Vec<f64> = Vec::new();
    for r in sd {
        for link in ["prev", "next"] {
            let t = r[link].as_str().unwrap();
            assert!(t.is_empty() || tokens.contains_key(t), "{link} {t}");
        }
        let clip = r["radars"]
            .as_object()
            .unwrap()
            .values()
            .chain(r["lidar"].as_object().unwrap().values())
            .map(|p| p.as_str().unwrap().split('/').next().unwrap().to_string())
            .next()
            .unwrap();
        for (ch, path) in r["radars"].as_object().unwrap() {
            assert!(RADARS.contains(&ch.as_str()));
            let path = path.as_str().unwrap();
            assert!(path.starts_with(&format!("{clip}/radars/{ch}/")) && path.ends_with(".bin"));
            let stem = Path::new(path).file_stem().unwrap().to_str().unwrap();
            // The radar's ego pose is keyed by its own time, the file stem.
            assert_eq!(r["ego_pose"][ch].as_str().unwrap(), stem);
            // Within half a LiDAR cycle of the record's (LiDAR) time.
            let dt =
                stem.parse::<i64>().unwrap() - r["token"].as_str().unwrap().parse::<i64>().unwrap();
            assert!(dt.abs() <= 50_000, "{path}: {dt} us from its record");
            let key = format!("{clip}_{stem}");
            let (m_cal, imu) = (&radar2ego[&(clip.clone(), ch.clone())], imu[&key]);
            assert!(referenced.insert(root.join(path)), "{path} twice");
            // The radar's velocity in its own frame from the IMU and the lever arm.
            let v = |k: &str| -> [f64; 3] { std::array::from_fn(|i| f(&imu[k][i])) };
            let (v_ego, w) = (v("velocity_ego"), v("gyro_xyz"));
            let lever = [m_cal[0][3], m_cal[1][3], m_cal[2][3]];
            let c = cross(w, lever);
            let v_sensor = rot_t(m_cal, [v_ego[0] + c[0], v_ego[1] + c[1], v_ego[2] + c[2]]);
            for rec in records(&root.join(path), 8) {
                n_points += 1;
                assert!(rec.iter().all(|x| x.is_finite()));
                let (valid, motion) = (rec[7], rec[5]);
                assert!(valid == 0.0 || valid == 1.0, "valid_flag {valid}");
                assert!(motion == 0.0 || motion == 1.0, "motion_state {motion}");
                n_invalid += usize::from(valid == 0.0);
                n_moving += usize::from(motion == 1.0);
                power_minus_snr.push((rec[4] - rec[6]) as f64);
                // motion_state: |v_r - static expectation| > 0.5 m/s, from the file alone.
                let pr: [f64; 3] = std::array::from_fn(|i| rec[i] as f64);
                let n = (pr[0] * pr[0] + pr[1] * pr[1] + pr[2] * pr[2]).sqrt();
                let v_static =
                    -(pr[0] * v_sensor[0] + pr[1] * v_sensor[1] + pr[2] * v_sensor[2]) / n;
                let res = (rec[3] as f64 - v_static).abs();
                if (res - 0.5).abs() > 1e-3 {
                    assert_eq!(motion == 1.0, res > 0.5, "{path}: residual {res}");
                    n_checked += 1;
                }
            }
        }
        for (ch, path) in r["lidar"].as_object().unwrap() {
            assert_eq!(ch, LIDAR);
            let path = path.as_str().unwrap();
            assert_eq!(
                path,
                format!("{clip}/lidar/{LIDAR}/{}.bin", r["token"].as_str().unwrap())
            );
            assert!(referenced.insert(root.join(path)), "{path} twice");
            for rec in records(&root.join(path), 6) {
                assert!(rec.iter().all(|x| x.is_finite()));
                assert_eq!((rec[4], rec[5]), (0.0, 0.0));
                if (rec[0] as f64).hypot(rec[1] as f64) < 15.0 {
                    lidar_z.push(rec[2] as f64);
                }
            }
        }
        for (ch, pose) in r["ego_pose"].as_object().unwrap() {
            assert!(
                poses.contains_key(&format!("{clip}_{}", pose.as_str().unwrap())),
                "{ch}"
            );
        }
    }
    // Every point file on disk is referenced exactly once.
    let mut on_disk = BTreeSet::new();
    for c in &clips {
        for sub in ["radars", "lidar"] {
            for ch in std::fs::read_dir(root.join(c).join(sub)).unwrap() {
                for file in std::fs::read_dir(ch.unwrap().path()).unwrap() {
                    on_disk.insert(file.unwrap().path());
                }
            }
        }
    }
    assert_eq!(on_disk, referenced);
    // valid_flag = 0 on 3 % of the points (binomial: within 4.5 standard deviations).
    let q = p.omnihd.invalid_fraction;
    let sd_n = (n_points as f64 * q * (1.0 - q)).sqrt();
    assert!(n_points > 2000, "{n_points} radar points");
    assert!(
        (n_invalid as f64 - q * n_points as f64).abs() < 4.5 * sd_n,
        "{n_invalid} of {n_points} invalid"
    );
    // Moving traffic exists, but most returns are of the static world.
    assert!(
        n_moving > 0 && n_moving < n_points / 2,
        "{n_moving} of {n_points} moving"
    );
    assert!(n_checked > n_points * 99 / 100);
    // power = measured radar equation + 40 dB noise floor, SNR = the detection's: they differ
    // by the measurement noise (median within 2 dB of the floor).
    power_minus_snr.sort_by(f64::total_cmp);
    let med = power_minus_snr[power_minus_snr.len() / 2];
    assert!(
        (med - p.omnihd.noise_floor_db).abs() < 2.0,
        "median power - SNR {med}"
    );
    // The LiDAR is in the ego frame (origin on the ground), not the sensor frame (1.9 m up):
    // the lowest nearby returns are the ground at z ~ 0.
    lidar_z.sort_by(f64::total_cmp);
    let low = lidar_z[lidar_z.len() / 20];
    assert!(low.abs() < 0.3, "5th percentile of nearby LiDAR z: {low}");

    // Samples and annotations: keyframes are sync records; boxes in the ego frame with
    // size {x: length, y: width, z: height}.
    let samples = table(&root, "sample");
    let samples = samples.as_array().unwrap();
    assert_eq!(samples.len(), p.scenes * p.keyframes);
    for s in samples {
        let tok = s["token"].as_str().unwrap();
        assert_eq!(
            tok.parse::<i64>().unwrap(),
            s["timestamp"].as_i64().unwrap()
        );
        assert!(
            tokens[tok]["lidar"].get(LIDAR).is_some(),
            "keyframe {tok} has its LiDAR"
        );
    }
    let anns = table(&root, "annotations");
    let mut n_boxes = 0;
    let mut classes = BTreeSet::new();
    for a in anns.as_array().unwrap() {
        let mut ids = BTreeSet::new();
        for b in a["annotations"].as_array().unwrap() {
            n_boxes += 1;
            let (c, s) = (&b["center"], &b["size"]);
            assert!(f(&c["x"]).hypot(f(&c["y"])) <= 150.0, "ego frame: {c}");
            assert!(f(&c["z"]).abs() < 8.0, "{b}");
            let cat = b["category"].as_str().unwrap();
            classes.insert(cat.to_string());
            if ["car", "truck", "bus", "trailer", "van", "light_truck"].contains(&cat) {
                assert!(f(&s["x"]) > f(&s["y"]), "{cat}: length x > width y: {s}");
                // On the road: the centre half its height above the ego frame's ground plane
                // (within the 2 % grade's and the roughness' reach).
                assert!(
                    (f(&c["z"]) - f(&s["z"]) / 2.0).abs()
                        < 0.1 + 0.02 * f(&c["x"]).hypot(f(&c["y"])),
                    "{b}"
                );
            }
            let vis = b["visibility"].as_i64().unwrap();
            assert!(vis == 0 || vis == 1);
            assert!(ids.insert(b["id"].as_i64().unwrap()), "track id twice");
            assert!(
                b["num_lidar_pts"].as_i64().unwrap() + b["num_radar_pts"].as_i64().unwrap() > 0
            );
            assert!(f(&b["rotation"]["z"]).abs() <= std::f64::consts::PI + 1e-9);
        }
    }
    assert!(n_boxes > 20, "{n_boxes} boxes");
    assert!(classes.contains("car"), "{classes:?}");
}

#[test]
fn the_reader_opens_the_synthetic_omnihd_world() {
    let (_d, root, p) = world();
    let ds = hyperdet_data::Dataset::open(&root).unwrap();
    assert_eq!(ds.format(), hyperdet_data::dataset::DatasetFormat::OmniHd);
    assert_eq!(ds.keyframes().len(), p.scenes * p.keyframes);
    assert_eq!(ds.detection_classes().len(), 4);
    assert_eq!(ds.split_keyframes("val").unwrap().len(), p.keyframes);
    let opts = hyperdet_data::FrameOptions::default();
    let key = ds.split_keyframes("train").unwrap()[3];
    let fr = ds.frame(key, &opts).unwrap();
    // Six radars, 0.5 s of sweeps at 10 Hz each, the invalid points dropped and counted.
    let channels: BTreeSet<&str> = fr.radar.iter().map(|s| s.meta.channel.as_str()).collect();
    assert_eq!(channels.len(), 6);
    assert!(
        fr.radar
            .iter()
            .map(|s| s.meta.dropped_invalid)
            .sum::<usize>()
            > 0
    );
    assert!(fr.lidar.iter().map(|l| l.cloud.len()).sum::<usize>() > 1000);
    assert!(!fr.annotations.is_empty());
    // Sweeps of the window: about 0.5 s at 10 Hz per radar.
    let per_radar = fr.radar.len() as f64 / 6.0;
    assert!(
        (4.0..=7.0).contains(&per_radar),
        "{per_radar} sweeps per radar"
    );
}

/// Ground removal on the OmniHD LiDAR (ego frame, identity calibration, mount unknown to the
/// reader): Patchwork++ sees it from the virtual 1.9 m sensor, and separates the ground plane
/// of the ego frame (z = 0 on the synthetic world's plane ground) from what stands on it.
#[test]
fn ground_removal_works_on_the_ego_frame_lidar() {
    use hyperdet_data::refine::TargetConfig;
    use hyperdet_data::refine::pseudo_radar::lidar_nonground;
    let (_d, root, _p) = world();
    let ds = hyperdet_data::Dataset::open(&root).unwrap();
    let key = ds.split_keyframes("train").unwrap()[2];
    let fr = ds
        .frame(key, &hyperdet_data::FrameOptions::default())
        .unwrap();
    let lk = lidar_nonground(&fr, &TargetConfig::default()).unwrap();
    let (mut low, mut low_ground, mut high, mut high_nonground) = (0, 0, 0, 0);
    for (p, ng) in lk.xyz.iter().zip(&lk.nonground) {
        let r = (p[0] as f64).hypot(p[1] as f64);
        if !(5.0..40.0).contains(&r) {
            continue;
        }
        if p[2].abs() < 0.1 {
            low += 1;
            low_ground += usize::from(!ng);
        } else if p[2] > 1.0 {
            high += 1;
            high_nonground += usize::from(*ng);
        }
    }
    assert!(
        low > 500 && high > 20,
        "{low} ground-level, {high} high points"
    );
    assert!(
        low_ground as f64 > 0.8 * low as f64,
        "{low_ground} of {low} ground-level points are ground"
    );
    assert!(
        high_nonground as f64 > 0.9 * high as f64,
        "{high_nonground} of {high} high points are nonground"
    );
}
