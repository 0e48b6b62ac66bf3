//! The real-data guide (`docs/real-data.md`) step by step on the devkit-written fixtures: a
//! TruckScenes root written with the official devkit's conventions
//! (`tools/devkit/make_devkit_style_dataset.py`) and an OmniHD-Scenes root written from the
//! public devkit's layout (`tools/omnihd/make_omnihd_tiny.py`). `hyperdet info` reads each, and
//! the paper-scale experiment files plan every stage on them with `--data ROOT --dry-run`
//! (the splits set as the guide says for a root without the official ones).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn hyperdet() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperdet"));
    c.env("RUST_LOG", "off");
    c
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture(name: &str) -> PathBuf {
    repo().join("hyperdet-data/tests/fixtures").join(name)
}

fn ok(o: &Output) -> (String, String) {
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "failed:\n{out}\n{err}");
    (out, err)
}

/// The experiment file with its splits replaced (the guide's other way for a root whose splits
/// are not the ones the file names), written into `dir`.
fn with_splits(exp: &str, train: &str, val: &str, dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("experiments").join(exp)).unwrap();
    let text = text
        .replacen(
            "train_split = \"train\"",
            &format!("train_split = \"{train}\""),
            1,
        )
        .replacen("val_split = \"val\"", &format!("val_split = \"{val}\""), 1);
    let p = dir.join(exp);
    std::fs::write(&p, text).unwrap();
    p
}

fn dry_run(exp: &Path, root: &Path, work: &Path) -> String {
    let o = hyperdet()
        .arg("reproduce")
        .arg(exp)
        .arg("--data")
        .arg(root)
        .arg("--work-dir")
        .arg(work)
        .arg("--dry-run")
        .output()
        .unwrap();
    let (_, err) = ok(&o);
    assert!(
        !work.join("stages").exists(),
        "a dry run computes nothing: {err}"
    );
    err
}

#[test]
fn the_guide_reads_and_plans_a_devkit_written_truckscenes_root() {
    let root = fixture("devkit_style");
    let (out, _) = ok(&hyperdet().arg("info").arg(&root).output().unwrap());
    assert!(out.contains("v1.2-mini"), "{out}");
    for channel in ["RADAR_LEFT_FRONT", "RADAR_LEFT_BACK", "LIDAR_LEFT"] {
        assert!(out.contains(channel), "{channel} listed: {out}");
    }
    let (json, _) = ok(&hyperdet()
        .arg("info")
        .arg(&root)
        .arg("--json")
        .output()
        .unwrap());
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert!(v["keyframes"].as_u64().unwrap() > 0, "{v}");
    // Its one scene is in none of the official splits: the stock experiment file is refused
    // at planning, with one line naming the split and what the root holds.
    let d = tempfile::tempdir().unwrap();
    let o = hyperdet()
        .arg("reproduce")
        .arg(repo().join("experiments/truckscenes.toml"))
        .arg("--data")
        .arg(&root)
        .arg("--work-dir")
        .arg(d.path().join("work"))
        .arg("--dry-run")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    assert!(
        err.contains("dataset.train_split = \"train\" has no keyframes")
            && err.contains("splits with keyframes here: none")
            && err.contains("splits.json"),
        "{err}"
    );
    // With a splits.json beside the tables (the guide's step 3), the same file plans every
    // stage of the paper's experiment.
    let copy = d.path().join("root");
    copy_dir(&root, &copy);
    let scene = "scene-dc1d71bbb5c4d2a5e936db79ef10c19f-3";
    std::fs::write(
        copy.join("v1.2-mini/splits.json"),
        format!(r#"{{"train": ["{scene}"], "val": ["{scene}"]}}"#),
    )
    .unwrap();
    let err = dry_run(
        &repo().join("experiments/truckscenes.toml"),
        &copy,
        &d.path().join("work"),
    );
    for stage in [
        "dataset",
        "refine",
        "train-gen",
        "distill",
        "enhance",
        "train-det",
        "infer",
    ] {
        assert!(err.contains(stage), "{stage} planned: {err}");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &p);
        } else {
            std::fs::copy(e.path(), &p).unwrap();
        }
    }
}

#[test]
fn the_guide_reads_and_plans_an_omnihd_root() {
    let root = fixture("omnihd_tiny");
    let (out, _) = ok(&hyperdet().arg("info").arg(&root).output().unwrap());
    assert!(out.to_lowercase().contains("omnihd"), "{out}");
    assert!(out.contains("radar_front"), "{out}");
    let d = tempfile::tempdir().unwrap();
    let exp = with_splits("omnihd.toml", "train", "train", d.path());
    let err = dry_run(&exp, &root, &d.path().join("work"));
    for stage in ["dataset", "refine", "train-det"] {
        assert!(err.contains(stage), "{stage} planned: {err}");
    }
}
