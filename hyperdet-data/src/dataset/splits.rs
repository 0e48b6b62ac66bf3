//! Splits: named lists of scene names. TruckScenes' official ones come from the devkit
//! (`utils/splits.py`, committed here as data); other datasets (the synthetic world, custom
//! subsets) put a `splits.json` beside their tables: `{"train": [...], "val": [...]}`.

use crate::error::DatasetError;
use std::collections::BTreeMap;
use std::path::Path;

/// Split name -> scene names.
pub type Splits = BTreeMap<String, Vec<String>>;

/// File name of a dataset's own splits, inside the version directory.
pub const SPLITS_FILE: &str = "splits.json";

/// The official TruckScenes splits (train 523, val 75, test 149, mini_train 8, mini_val 2,
/// train_detect, train_track), as in truckscenes-devkit 1.2.0.
pub fn official_splits() -> Splits {
    serde_json::from_str(include_str!("../truckscenes/official_splits.json"))
        .expect("embedded splits parse")
}

/// Reads a splits file; every value must be a list of scene names.
pub fn read_splits(path: &Path) -> Result<Splits, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|e| DatasetError::json(path, &e))
}

/// Writes a splits file atomically.
pub fn write_splits(path: &Path, splits: &Splits) -> Result<(), DatasetError> {
    let bytes = serde_json::to_vec_pretty(splits).map_err(|e| DatasetError::json(path, &e))?;
    crate::atomic::write_atomic(path, &bytes).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_split_sizes_match_devkit() {
        let s = official_splits();
        assert_eq!(s["train"].len(), 523);
        assert_eq!(s["val"].len(), 75);
        assert_eq!(s["test"].len(), 149);
        assert_eq!(s["mini_train"].len(), 8);
        assert_eq!(s["mini_val"].len(), 2);
        let mut all: Vec<&String> = s["train"]
            .iter()
            .chain(&s["val"])
            .chain(&s["test"])
            .collect();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), 747);
    }

    #[test]
    fn malformed_splits_file_reports_line_and_column() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("splits.json");
        std::fs::write(&p, "{\n  \"train\": [\"a\",\n  ]\n}").unwrap();
        let e = read_splits(&p).unwrap_err().to_string();
        assert!(e.contains("splits.json") && e.contains("line 3"), "{e}");
    }
}
