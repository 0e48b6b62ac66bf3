//! The `hyperdet` binary end to end: `info` on a dataset, in text and JSON, and its errors.

use std::process::Command;

fn hyperdet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hyperdet"))
}

#[test]
fn info_text_and_json() {
    let d = tempfile::tempdir().unwrap();
    hyperdet_data::truckscenes::testkit::write_tiny(d.path(), &Default::default()).unwrap();
    let out = hyperdet().arg("info").arg(d.path()).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("v1.2-mini")
            && text.contains("RADAR_LEFT_FRONT")
            && text.contains("static_object.bicycle_rack"),
        "{text}"
    );
    let out = hyperdet()
        .args(["info", "--json"])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["scenes"], 2);
    assert_eq!(v["keyframes"], 8);
    // 12 objects per scene (2 of each of 6 categories) x 4 keyframes x 2 scenes.
    assert_eq!(v["annotations"], 96);
    assert_eq!(v["annotations_per_class"]["car"], 16);
    assert_eq!(v["annotations_per_class"]["bus"], 0);
    assert_eq!(v["unmapped_categories"]["static_object.bicycle_rack"], 16);
    assert_eq!(v["sensors"].as_array().unwrap().len(), 12);
    assert_eq!(v["splits"]["train"], 2);
}

#[test]
fn info_errors_are_clear_and_exit_nonzero() {
    let d = tempfile::tempdir().unwrap();
    let out = hyperdet().arg("info").arg(d.path()).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no version directory") && !err.contains("panicked"),
        "{err}"
    );
    hyperdet_data::truckscenes::testkit::write_tiny(d.path(), &Default::default()).unwrap();
    std::fs::write(d.path().join("v1.2-mini/scene.json"), "[{\"token\": 5}]").unwrap();
    let out = hyperdet().arg("info").arg(d.path()).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("scene.json") && err.contains("line 1"),
        "{err}"
    );
}
