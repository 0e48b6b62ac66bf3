//! Fuzzes the TruckScenes table readers and the reference check: the first byte picks a table,
//! the rest is that table's JSON. It is parsed with the reader's types (FORMATS.md section 1);
//! if it parses, it replaces that table of a valid dataset (the devkit-style fixture), which
//! is then indexed, reference-checked and turned into a `Dataset`. Every step must give a value
//! or an error, never a panic, an abort or an unbounded allocation.

use hyperdet_data::Dataset;
use hyperdet_data::truckscenes::{TABLE_NAMES, Tables, TruckScenesDb};
use serde::de::DeserializeOwned;
use std::path::Path;
use std::sync::OnceLock;

macro_rules! fixture {
    ($name:literal) => {
        include_str!(concat!(
            "../../hyperdet-data/tests/fixtures/devkit_style/v1.2-mini/",
            $name,
            ".json"
        ))
    };
}

fn parse<T: DeserializeOwned>(text: &str) -> Vec<T> {
    serde_json::from_str(text).expect("the fixture parses")
}

/// The devkit-style fixture's tables (a valid dataset).
fn base() -> &'static Tables {
    static BASE: OnceLock<Tables> = OnceLock::new();
    BASE.get_or_init(|| Tables {
        attribute: parse(fixture!("attribute")),
        calibrated_sensor: parse(fixture!("calibrated_sensor")),
        category: parse(fixture!("category")),
        ego_motion_cabin: parse(fixture!("ego_motion_cabin")),
        ego_motion_chassis: parse(fixture!("ego_motion_chassis")),
        ego_pose: parse(fixture!("ego_pose")),
        instance: parse(fixture!("instance")),
        sample: parse(fixture!("sample")),
        sample_annotation: parse(fixture!("sample_annotation")),
        sample_data: parse(fixture!("sample_data")),
        scene: parse(fixture!("scene")),
        sensor: parse(fixture!("sensor")),
        visibility: parse(fixture!("visibility")),
        weather_annotation: parse(fixture!("weather_annotation")),
    })
}

/// `Some(tables)` with table `which` replaced by `json` when that parses.
fn replaced(which: usize, json: &[u8]) -> Option<Tables> {
    fn p<T: DeserializeOwned>(json: &[u8]) -> Option<Vec<T>> {
        serde_json::from_slice(json).ok()
    }
    let mut t = base().clone();
    match TABLE_NAMES[which] {
        "attribute" => t.attribute = p(json)?,
        "calibrated_sensor" => t.calibrated_sensor = p(json)?,
        "category" => t.category = p(json)?,
        "ego_motion_cabin" => t.ego_motion_cabin = p(json)?,
        "ego_motion_chassis" => t.ego_motion_chassis = p(json)?,
        "ego_pose" => t.ego_pose = p(json)?,
        "instance" => t.instance = p(json)?,
        "sample" => t.sample = p(json)?,
        "sample_annotation" => t.sample_annotation = p(json)?,
        "sample_data" => t.sample_data = p(json)?,
        "scene" => t.scene = p(json)?,
        "sensor" => t.sensor = p(json)?,
        "visibility" => t.visibility = p(json)?,
        "weather_annotation" => t.weather_annotation = p(json)?,
        other => unreachable!("table {other}"),
    }
    Some(t)
}

/// One input of the `truckscenes_tables` target (`fuzz/fuzz_targets/truckscenes_tables.rs`).
pub fn run(data: &[u8]) {
    let Some((&sel, json)) = data.split_first() else {
        return;
    };
    let which = sel as usize % TABLE_NAMES.len();
    if let Some(t) = replaced(which, json)
        && let Ok(db) = TruckScenesDb::from_tables(Path::new("/nonexistent"), "v1.2-mini", t)
        && let Ok(ds) = Dataset::from_db(db)
    {
        let _ = ds.keyframes().len();
    }
}
