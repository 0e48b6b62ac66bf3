//! Cross-crate: `hyperdet synth` writes a dataset that `hyperdet info` and `hyperdet stats` read.

use hyperdet_data::synth::Preset;
use hyperdet_train::synth_cmd::{Overrides, load_preset, resolve};

#[test]
fn synth_then_info_and_stats() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("smoke");
    let preset = resolve(
        load_preset("smoke").unwrap(),
        &Overrides {
            scenes: Some(2),
            keyframes: Some(3),
            ..Default::default()
        },
    )
    .unwrap();
    let summary = hyperdet_train::synth_cmd::run(&preset, &out, false, true).unwrap();
    assert_eq!(summary.keyframes, 6);
    let ds = hyperdet_data::Dataset::open(&out).unwrap();
    let info = hyperdet_train::info::summarize(&ds);
    assert_eq!(info.scenes, 2);
    assert_eq!(info.keyframes, 6);
    assert_eq!(info.annotations, summary.annotations);
    assert!(
        info.annotations_per_class["trailer"] >= 6,
        "the ego trailer is a trailer"
    );
    let stats = hyperdet_train::stats_cmd::run(&out, None, &Default::default()).unwrap();
    assert_eq!(stats.keyframes, 6);
    assert!(stats.returns_per_sensor_per_sweep > 100.0);
    let json: serde_json::Value =
        serde_json::from_str(&hyperdet_train::stats_cmd::to_json(&stats).unwrap()).unwrap();
    assert!(json["comparison"].as_array().unwrap().len() > 10);
    assert!(stats.render().contains("returns_per_sensor_per_sweep"));
    // A second run into the same directory is refused without --force.
    let e = hyperdet_train::synth_cmd::run(&preset, &out, false, true).unwrap_err();
    assert!(format!("{e:#}").contains("not empty"), "{e:#}");
    let _ = Preset::smoke();
}
