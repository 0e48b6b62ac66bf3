//! Writing a TruckScenes version directory (the synthetic world writes through this).

use super::tables::Tables;
use crate::error::DatasetError;
use serde::Serialize;
use std::path::Path;

/// Writes every table of `tables` as `<root>/<version>/<table>.json`, each atomically.
pub fn write_tables(root: &Path, version: &str, tables: &Tables) -> Result<(), DatasetError> {
    if super::db::parse_version_dir(version).is_none() {
        return Err(DatasetError::Unknown {
            kind: "version directory name (expected v<major>.<minor>-(mini|trainval|test))",
            name: version.into(),
        });
    }
    let dir = root.join(version);
    fn put<T: Serialize>(dir: &Path, name: &str, rows: &[T]) -> Result<(), DatasetError> {
        let path = dir.join(format!("{name}.json"));
        let bytes = serde_json::to_vec_pretty(rows).map_err(|e| DatasetError::json(&path, &e))?;
        crate::atomic::write_atomic(&path, &bytes)
            .map_err(|source| DatasetError::Io { path, source })
    }
    put(&dir, "attribute", &tables.attribute)?;
    put(&dir, "calibrated_sensor", &tables.calibrated_sensor)?;
    put(&dir, "category", &tables.category)?;
    put(&dir, "ego_motion_cabin", &tables.ego_motion_cabin)?;
    put(&dir, "ego_motion_chassis", &tables.ego_motion_chassis)?;
    put(&dir, "ego_pose", &tables.ego_pose)?;
    put(&dir, "instance", &tables.instance)?;
    put(&dir, "sample", &tables.sample)?;
    put(&dir, "sample_annotation", &tables.sample_annotation)?;
    put(&dir, "sample_data", &tables.sample_data)?;
    put(&dir, "scene", &tables.scene)?;
    put(&dir, "sensor", &tables.sensor)?;
    put(&dir, "visibility", &tables.visibility)?;
    put(&dir, "weather_annotation", &tables.weather_annotation)?;
    Ok(())
}

/// A deterministic 32-hex-digit token from its parts (two independent 64-bit FNV-1a hashes,
/// finalised with splitmix64), so that the same world always gets the same tokens.
pub fn make_token(parts: &[&str]) -> String {
    use crate::hash::{FNV_PRIME, Fnv1a};
    let mut h1 = Fnv1a::new();
    let mut h2 = Fnv1a::with_params(0x8422_2325_cbf2_9ce4, FNV_PRIME ^ 0x10);
    for (k, p) in parts.iter().enumerate() {
        for b in p.bytes().chain(std::iter::once(0xff ^ k as u8)) {
            h1.mix(u64::from(b));
            h2.mix(u64::from(b).rotate_left(3));
        }
    }
    format!(
        "{:016x}{:016x}",
        splitmix(h1.finish()),
        splitmix(h2.finish() ^ 0x9e37_79b9_7f4a_7c15)
    )
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_32_hex_and_distinct() {
        let a = make_token(&["scene", "0"]);
        let b = make_token(&["scene", "1"]);
        let c = make_token(&["scene0", ""]);
        assert_eq!(a.len(), 32);
        assert!(a.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_ne!(a, b);
        assert_ne!(a, c);
        assert_eq!(a, make_token(&["scene", "0"]));
    }

    /// The tokens of existing worlds do not change: the value of the definition before the
    /// hash was shared, computed by an independent Python transcription of it.
    #[test]
    fn token_value_is_pinned() {
        assert_eq!(
            make_token(&["scene", "0003", "sample"]),
            "1a86c70ddd15e0f25e562c981dffbcc6"
        );
    }
}
