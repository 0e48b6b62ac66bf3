//! Cross-crate: a dataset written through `hyperdet-data`'s writer, summarised by
//! `hyperdet-train`, agrees with the tables it was written from.

use hyperdet_data::truckscenes::categories::category_to_detection_name;
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};

#[test]
fn summary_counts_match_the_written_tables() {
    let d = tempfile::tempdir().unwrap();
    let spec = TinySpec {
        scenes: 4,
        keyframes_per_scene: 3,
        ..TinySpec::default()
    };
    let tables = write_tiny(d.path(), &spec).unwrap();
    let ds = hyperdet_data::Dataset::open(d.path()).unwrap();
    let info = hyperdet_train::info::summarize(&ds);
    assert_eq!(info.scenes, 4);
    assert_eq!(info.keyframes, 12);
    assert_eq!(info.sample_data, tables.sample_data.len());
    let mapped = tables
        .sample_annotation
        .iter()
        .filter(|a| {
            let inst = tables
                .instance
                .iter()
                .find(|i| i.token == a.instance_token)
                .unwrap();
            let cat = tables
                .category
                .iter()
                .find(|c| c.token == inst.category_token)
                .unwrap();
            category_to_detection_name(&cat.name).is_some()
        })
        .count();
    assert_eq!(info.annotations_per_class.values().sum::<usize>(), mapped);
    assert_eq!(info.splits["train"] + info.splits["val"], 4);
    let radar_sweeps: usize = info
        .sensors
        .iter()
        .filter(|s| s.modality == "radar")
        .map(|s| s.sweeps + s.keyframes)
        .sum();
    assert_eq!(
        radar_sweeps,
        tables
            .sample_data
            .iter()
            .filter(|sd| sd.filename.contains("RADAR"))
            .count()
    );
}
