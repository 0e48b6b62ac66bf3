//! `hyperdet info`: a summary of a dataset (TruckScenes or OmniHD-Scenes format; classes and
//! category mapping are the dataset's own protocol's).

use hyperdet_data::Dataset;
use hyperdet_data::dataset::DatasetFormat;
use serde::Serialize;
use std::collections::BTreeMap;

/// One sensor's line in the summary.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SensorInfo {
    pub channel: String,
    pub modality: String,
    pub keyframes: usize,
    pub sweeps: usize,
}

/// The dataset summary printed by `hyperdet info`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DatasetInfo {
    pub root: String,
    /// `truckscenes` or `omnihd`.
    pub format: String,
    pub version: String,
    pub scenes: usize,
    pub keyframes: usize,
    pub sample_data: usize,
    pub ego_poses: usize,
    pub instances: usize,
    pub annotations: usize,
    pub sensors: Vec<SensorInfo>,
    /// Annotations per detection class (all of the protocol's, zeros included: TruckScenes 12,
    /// OmniHD 4).
    pub annotations_per_class: BTreeMap<String, usize>,
    /// Annotations of categories that map to no detection class, per category.
    pub unmapped_categories: BTreeMap<String, usize>,
    /// Split name -> number of its scenes present in this dataset (only non-empty ones).
    pub splits: BTreeMap<String, usize>,
}

/// Summarises `ds`.
pub fn summarize(ds: &Dataset) -> DatasetInfo {
    let t = &ds.db().tables;
    let mut per_sensor: BTreeMap<String, SensorInfo> = BTreeMap::new();
    for s in &t.sensor {
        per_sensor.insert(
            s.token.clone(),
            SensorInfo {
                channel: s.channel.clone(),
                modality: s.modality.clone(),
                keyframes: 0,
                sweeps: 0,
            },
        );
    }
    for sd in &t.sample_data {
        let cs = ds
            .db()
            .calibrated_sensor(&sd.calibrated_sensor_token)
            .expect("checked reference");
        if let Some(e) = per_sensor.get_mut(&cs.sensor_token) {
            if sd.is_key_frame {
                e.keyframes += 1;
            } else {
                e.sweeps += 1;
            }
        }
    }
    let mut sensors: Vec<SensorInfo> = per_sensor.into_values().collect();
    sensors.sort_by(|a, b| (&a.modality, &a.channel).cmp(&(&b.modality, &b.channel)));
    let mut per_class: BTreeMap<String, usize> = ds
        .detection_classes()
        .iter()
        .map(|c| (c.to_string(), 0))
        .collect();
    let mut unmapped: BTreeMap<String, usize> = BTreeMap::new();
    for a in &t.sample_annotation {
        let inst = ds
            .db()
            .instance(&a.instance_token)
            .expect("checked reference");
        let cat = &ds
            .db()
            .category(&inst.category_token)
            .expect("checked reference")
            .name;
        match ds.category_class(cat) {
            Some(c) => *per_class.entry(c.to_string()).or_default() += 1,
            None => *unmapped.entry(cat.clone()).or_default() += 1,
        }
    }
    let present: std::collections::HashSet<&str> =
        t.scene.iter().map(|s| s.name.as_str()).collect();
    let splits = ds
        .splits()
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                v.iter().filter(|n| present.contains(n.as_str())).count(),
            )
        })
        .filter(|(_, n)| *n > 0)
        .collect();
    DatasetInfo {
        root: ds.root().display().to_string(),
        format: match ds.format() {
            DatasetFormat::TruckScenes => "truckscenes",
            DatasetFormat::OmniHd => "omnihd",
        }
        .into(),
        version: ds.version().to_string(),
        scenes: t.scene.len(),
        keyframes: t.sample.len(),
        sample_data: t.sample_data.len(),
        ego_poses: t.ego_pose.len(),
        instances: t.instance.len(),
        annotations: t.sample_annotation.len(),
        sensors,
        annotations_per_class: per_class,
        unmapped_categories: unmapped,
        splits,
    }
}

/// The human-readable form.
pub fn render(info: &DatasetInfo) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "dataset    {}", info.root);
    let _ = writeln!(s, "format     {}", info.format);
    let _ = writeln!(s, "version    {}", info.version);
    let _ = writeln!(s, "scenes     {}", info.scenes);
    let _ = writeln!(s, "keyframes  {}", info.keyframes);
    let _ = writeln!(
        s,
        "records    {} sample_data, {} ego poses, {} instances, {} annotations",
        info.sample_data, info.ego_poses, info.instances, info.annotations
    );
    let _ = writeln!(s, "\nsensors");
    let _ = writeln!(
        s,
        "  {:<20} {:<8} {:>10} {:>10}",
        "channel", "modality", "keyframes", "sweeps"
    );
    for x in &info.sensors {
        let _ = writeln!(
            s,
            "  {:<20} {:<8} {:>10} {:>10}",
            x.channel, x.modality, x.keyframes, x.sweeps
        );
    }
    let _ = writeln!(s, "\nannotations per class");
    let classes: &[&str] = if info.format == "omnihd" {
        &hyperdet_data::omnihd::DETECTION_CLASSES
    } else {
        &hyperdet_data::truckscenes::categories::DETECTION_CLASSES
    };
    for &c in classes {
        let _ = writeln!(
            s,
            "  {:<16} {:>8}",
            c,
            info.annotations_per_class.get(c).copied().unwrap_or(0)
        );
    }
    if !info.unmapped_categories.is_empty() {
        let _ = writeln!(s, "  not evaluated:");
        for (k, v) in &info.unmapped_categories {
            let _ = writeln!(s, "    {k:<30} {v:>8}");
        }
    }
    if !info.splits.is_empty() {
        let _ = writeln!(s, "\nsplits (scenes present)");
        for (k, v) in &info.splits {
            let _ = writeln!(s, "  {k:<16} {v:>8}");
        }
    }
    s
}
