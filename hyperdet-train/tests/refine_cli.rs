//! `hyperdet refine`, `quality` and `bench refine` end to end on the closed-form world:
//! the cache holds one readable file per keyframe, a second run resumes, bad configs are
//! errors naming the key.

use hyperdet_data::cloud::Origin;
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use std::process::Command;

fn world() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let spec = TinySpec {
        scenes: 2,
        keyframes_per_scene: 3,
        lidar_ground_points: 3000,
        ..TinySpec::default()
    };
    write_tiny(d.path(), &spec).unwrap();
    d
}

fn hyperdet(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hyperdet"))
        .args(args)
        .output()
        .expect("runs")
}

#[test]
fn refine_writes_a_cache_that_resumes() {
    let w = world();
    let out = tempfile::tempdir().unwrap();
    let root = w.path().to_str().unwrap();
    let dir = out.path().join("cache");
    let dir_s = dir.to_str().unwrap();
    let o = hyperdet(&["refine", root, "--out", dir_s]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("6 written"));
    let ds = hyperdet_data::Dataset::open(w.path()).unwrap();
    for key in ds.keyframes() {
        let (cloud, meta) =
            hyperdet_data::cloud_file::read(&dir.join(format!("{key}.hdcl"))).unwrap();
        assert_eq!(meta["sample_token"], key);
        assert!(cloud.points.iter().any(|p| p.origin == Origin::Measured));
        assert!(
            cloud
                .points
                .iter()
                .all(|p| p.xyz.iter().all(|v| v.is_finite()))
        );
    }
    assert!(dir.join("manifest.json").exists());
    // A second run keeps every entry.
    let o = hyperdet(&["refine", root, "--out", dir_s]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("0 written, 6 reused"));
    // A corrupt entry is rewritten, not trusted.
    let victim = dir.join(format!("{}.hdcl", ds.keyframes()[0]));
    std::fs::write(&victim, b"garbage").unwrap();
    let o = hyperdet(&["refine", root, "--out", dir_s]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("1 written, 5 reused"));
    assert!(hyperdet_data::cloud_file::read(&victim).is_ok());
}

#[test]
fn quality_and_bench_run_and_bad_configs_fail_clearly() {
    let w = world();
    let root = w.path().to_str().unwrap();
    let o = hyperdet(&["quality", root, "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["report"]["keyframes"], 6);
    // The closed-form world's radar returns are exactly its landmarks, which LiDAR sees too.
    assert!(v["accumulated"]["unsupported_ratio"].as_f64().unwrap() < 0.05);
    let o = hyperdet(&["bench", "refine", root, "--keyframes", "2", "--repeat", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("refine total"));

    let cfg = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(cfg.path(), "[refine.validate]\ntau_dd = 3.0\n").unwrap();
    let o = hyperdet(&["quality", root, "--config", cfg.path().to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("tau_dd"), "{err}");
    std::fs::write(cfg.path(), "[refine.validate]\ntau_d = -3.0\n").unwrap();
    let o = hyperdet(&["quality", root, "--config", cfg.path().to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tau_d"));
    for (bad, key) in [
        ("[quality]\nmax_range = -5.0\n", "quality.max_range"),
        ("[quality]\ndelta = 0.0\n", "quality.delta"),
        ("[quality]\nmax_rang = 50.0\n", "max_rang"),
    ] {
        std::fs::write(cfg.path(), bad).unwrap();
        let o = hyperdet(&["quality", root, "--config", cfg.path().to_str().unwrap()]);
        assert!(!o.status.success(), "{bad}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(key), "{bad}: {err}");
    }
    // Default: every range; a configured range is reported.
    let o = hyperdet(&["quality", root]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("delta 2 m, all ranges"));
    std::fs::write(cfg.path(), "[quality]\nmax_range = 50.0\n").unwrap();
    let o = hyperdet(&["quality", root, "--config", cfg.path().to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("within 50 m"));
    let o = hyperdet(&["refine", "/nonexistent/root", "--out", "/tmp/x"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/root"));
}

/// An experiment config training on the tiny world from the cache `cache`, with `refine`
/// lines under `[data.refine]`.
fn experiment(dir: &std::path::Path, root: &str, cache: &std::path::Path, refine: &str) -> String {
    let p = dir.join(format!("exp{}.toml", refine.len()));
    std::fs::write(
        &p,
        format!(
            r#"
name = "cache-check"
out_dir = {runs:?}
[data]
root = {root:?}
train_split = "train"
val_split = "train"
input = "refined"
cache = {cache:?}
[data.refine]
{refine}
[model]
arch = "voxelnext"
[train]
epochs = 1
batch_size = 2
"#,
            runs = dir.join("runs"),
        ),
    )
    .unwrap();
    p.to_str().unwrap().to_string()
}

/// Training reads the refinement cache only under the key it needs: a cache built with other
/// refine parameters, a corrupt entry and a truncated entry are errors naming the cache or the
/// file and the command that rebuilds it; a matching cache gives exactly the clouds refining
/// on the fly gives.
#[test]
fn training_checks_the_refine_cache_key_and_entries() {
    let w = world();
    let out = tempfile::tempdir().unwrap();
    let root = w.path().to_str().unwrap();
    let dir = out.path().join("cache");
    let o = hyperdet(&["refine", root, "--out", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Other refine parameters than the cache's: an error naming both keys and the fix.
    let other = experiment(out.path(), root, &dir, "window_s = 0.3");
    let o = hyperdet(&["train-det", &other, "--no-eval"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    for needle in [
        "was built under key",
        "this run needs key",
        "refine.window_s = 0.5 vs 0.3",
        "hyperdet refine",
        dir.to_str().unwrap(),
    ] {
        assert!(err.contains(needle), "{needle:?} not in: {err}");
    }
    let hexes: Vec<&str> = err
        .split(|c: char| !c.is_ascii_hexdigit())
        .filter(|s| s.len() == 16)
        .collect();
    assert!(hexes.len() >= 2 && hexes[0] != hexes[1], "{err}");

    // The same parameters: the cache is used, and holds what refining on the fly gives.
    let same = experiment(out.path(), root, &dir, "window_s = 0.5");
    let mut cfg = hyperdet_train::det::ExperimentConfig::load(std::path::Path::new(&same)).unwrap();
    let ds = hyperdet_data::Dataset::open(w.path()).unwrap();
    let keys = ds.keyframes();
    let classes = vec!["car".to_string()];
    let cached = hyperdet_train::det::data::load_samples(&ds, &keys, &cfg.data, &classes).unwrap();
    cfg.data.cache = None;
    let fresh = hyperdet_train::det::data::load_samples(&ds, &keys, &cfg.data, &classes).unwrap();
    for ((a, _), (b, _)) in cached.iter().zip(&fresh) {
        assert!(!a.cloud.points.is_empty());
        assert_eq!(a.cloud.points, b.cloud.points, "{}", a.sample_token);
    }

    // A corrupt and a truncated entry: errors naming the file, not a silent re-refinement.
    let victim = dir.join(format!("{}.hdcl", keys[0]));
    let good = std::fs::read(&victim).unwrap();
    for (bad, what) in [
        (b"garbage, not a cloud file".to_vec(), "bad magic"),
        (good[..good.len() - 5].to_vec(), "truncated"),
    ] {
        std::fs::write(&victim, &bad).unwrap();
        let o = hyperdet(&["train-det", &same, "--no-eval"]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(victim.to_str().unwrap()), "{err}");
        assert!(
            err.contains(what) && err.contains("hyperdet refine"),
            "{err}"
        );
    }
}
