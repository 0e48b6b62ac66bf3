//! Loading a TruckScenes version directory: version auto-detection (as the devkit: the latest
//! major.minor, `mini` before `trainval` before `test`), parallel JSON parsing with line and
//! column in errors, token indices and a check that every referenced token exists.

use super::tables::*;
use crate::error::DatasetError;
use crate::mapped::MappedFile;
use serde::de::DeserializeOwned;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Token -> row index of one table. Tokens are keys that we write or read, not adversarial
/// input, so the hash is FxHash (rustc's), several times faster than the default SipHash on
/// 32-character tokens.
pub type TokenMap = HashMap<String, usize, rustc_hash::FxBuildHasher>;

/// Token -> row index, one map per table.
#[derive(Debug, Clone, Default)]
pub struct TokenIndex {
    pub attribute: TokenMap,
    pub calibrated_sensor: TokenMap,
    pub category: TokenMap,
    pub ego_pose: TokenMap,
    pub instance: TokenMap,
    pub sample: TokenMap,
    pub sample_annotation: TokenMap,
    pub sample_data: TokenMap,
    pub scene: TokenMap,
    pub sensor: TokenMap,
    pub visibility: TokenMap,
    pub weather_annotation: TokenMap,
}

/// A loaded, indexed and reference-checked TruckScenes database (tables only; point files are
/// read when a frame is built).
#[derive(Debug, Clone)]
pub struct TruckScenesDb {
    pub root: PathBuf,
    pub version: String,
    pub tables: Tables,
    pub index: TokenIndex,
}

/// Whether a directory name is a TruckScenes version directory; returns (major, minor, split).
pub fn parse_version_dir(name: &str) -> Option<(u32, u32, &str)> {
    let rest = name.strip_prefix('v')?;
    let (num, split) = rest.split_once('-')?;
    let (major, minor) = num.split_once('.')?;
    if major.is_empty()
        || minor.is_empty()
        || !major.bytes().all(|b| b.is_ascii_digit())
        || !minor.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    if !matches!(split, "mini" | "trainval" | "test") {
        return None;
    }
    Some((major.parse().ok()?, minor.parse().ok()?, split))
}

/// The version directory the devkit would pick under `root`.
pub fn detect_version(root: &Path) -> Result<String, DatasetError> {
    let rd = std::fs::read_dir(root).map_err(|source| DatasetError::Io {
        path: root.to_path_buf(),
        source,
    })?;
    let mut best: Option<(u32, u32, u32, String)> = None;
    for entry in rd {
        let entry = entry.map_err(|source| DatasetError::Io {
            path: root.to_path_buf(),
            source,
        })?;
        if !entry.path().is_dir() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some((ma, mi, split)) = parse_version_dir(&name) {
            let prio = match split {
                "mini" => 3,
                "trainval" => 2,
                _ => 1,
            };
            let key = (ma, mi, prio, name.clone());
            if best.as_ref().is_none_or(|b| key > *b) {
                best = Some(key);
            }
        }
    }
    best.map(|b| b.3).ok_or_else(|| DatasetError::NoVersion {
        root: root.to_path_buf(),
    })
}

fn load_table<T: DeserializeOwned>(
    dir: &Path,
    name: &str,
    optional: bool,
) -> Result<Vec<T>, DatasetError> {
    let path = dir.join(format!("{name}.json"));
    let bytes = match MappedFile::open(&path) {
        Ok(b) => b,
        Err(e) if optional && e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(DatasetError::Io { path, source }),
    };
    serde_json::from_slice(bytes.bytes()).map_err(|e| DatasetError::json(&path, &e))
}

fn index_of<T>(
    table: &'static str,
    rows: &[T],
    token: impl Fn(&T) -> &str,
) -> Result<TokenMap, DatasetError> {
    let mut m = TokenMap::with_capacity_and_hasher(rows.len(), Default::default());
    for (i, r) in rows.iter().enumerate() {
        if m.insert(token(r).to_string(), i).is_some() {
            return Err(DatasetError::DuplicateToken {
                table,
                token: token(r).to_string(),
            });
        }
    }
    Ok(m)
}

/// Which tables an open reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenOptions {
    /// Read `ego_motion_chassis` / `ego_motion_cabin` (~30 % of the table bytes; frames need
    /// them, the evaluation does not). When false both tables are left empty, so frames built
    /// from the dataset carry no ego motion.
    pub ego_motion: bool,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self { ego_motion: true }
    }
}

impl OpenOptions {
    /// Only what the detection evaluation reads (no ego-motion tables).
    pub fn annotations_only() -> Self {
        Self { ego_motion: false }
    }
}

impl TruckScenesDb {
    /// Opens `root`, auto-detecting the version directory.
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let version = detect_version(root)?;
        Self::open_version(root, &version)
    }

    /// Opens `root/version`.
    pub fn open_version(root: &Path, version: &str) -> Result<Self, DatasetError> {
        Self::open_version_with(root, version, OpenOptions::default())
    }

    /// Opens `root/version`, reading the tables `opts` selects.
    pub fn open_version_with(
        root: &Path,
        version: &str,
        opts: OpenOptions,
    ) -> Result<Self, DatasetError> {
        let dir = root.join(version);
        if !dir.is_dir() {
            return Err(DatasetError::VersionNotFound { path: dir });
        }
        let tables = load_tables(&dir, opts)?;
        let index = build_index(&tables)?;
        let db = Self {
            root: root.to_path_buf(),
            version: version.to_string(),
            tables,
            index,
        };
        db.check_references()?;
        db.check_values()?;
        Ok(db)
    }

    /// Builds a database from tables in memory (validated as on open).
    pub fn from_tables(root: &Path, version: &str, tables: Tables) -> Result<Self, DatasetError> {
        let index = build_index(&tables)?;
        let db = Self {
            root: root.to_path_buf(),
            version: version.to_string(),
            tables,
            index,
        };
        db.check_references()?;
        db.check_values()?;
        Ok(db)
    }

    pub fn sample(&self, token: &str) -> Option<&Sample> {
        self.index
            .sample
            .get(token)
            .map(|&i| &self.tables.sample[i])
    }
    pub fn sample_data(&self, token: &str) -> Option<&SampleData> {
        self.index
            .sample_data
            .get(token)
            .map(|&i| &self.tables.sample_data[i])
    }
    pub fn ego_pose(&self, token: &str) -> Option<&EgoPose> {
        self.index
            .ego_pose
            .get(token)
            .map(|&i| &self.tables.ego_pose[i])
    }
    pub fn calibrated_sensor(&self, token: &str) -> Option<&CalibratedSensor> {
        self.index
            .calibrated_sensor
            .get(token)
            .map(|&i| &self.tables.calibrated_sensor[i])
    }
    pub fn sensor(&self, token: &str) -> Option<&Sensor> {
        self.index
            .sensor
            .get(token)
            .map(|&i| &self.tables.sensor[i])
    }
    pub fn sample_annotation(&self, token: &str) -> Option<&SampleAnnotation> {
        self.index
            .sample_annotation
            .get(token)
            .map(|&i| &self.tables.sample_annotation[i])
    }
    pub fn instance(&self, token: &str) -> Option<&Instance> {
        self.index
            .instance
            .get(token)
            .map(|&i| &self.tables.instance[i])
    }
    pub fn category(&self, token: &str) -> Option<&Category> {
        self.index
            .category
            .get(token)
            .map(|&i| &self.tables.category[i])
    }
    pub fn attribute(&self, token: &str) -> Option<&Attribute> {
        self.index
            .attribute
            .get(token)
            .map(|&i| &self.tables.attribute[i])
    }
    pub fn visibility(&self, token: &str) -> Option<&Visibility> {
        self.index
            .visibility
            .get(token)
            .map(|&i| &self.tables.visibility[i])
    }
    pub fn scene(&self, token: &str) -> Option<&Scene> {
        self.index.scene.get(token).map(|&i| &self.tables.scene[i])
    }

    /// Every token reference resolves (empty `prev`/`next` and visibility are allowed).
    fn check_references(&self) -> Result<(), DatasetError> {
        self.check_scene_refs()?;
        self.check_sample_refs()?;
        self.check_sample_data_refs()?;
        self.check_calibrated_sensor_refs()?;
        self.check_annotation_refs()?;
        self.check_instance_refs()
    }

    fn check_scene_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for r in &t.scene {
            let at = |field, target| Ref::new("scene", &r.token, field, target);
            at("first_sample_token", "sample").required(&ix.sample, &r.first_sample_token, None)?;
            at("last_sample_token", "sample").required(&ix.sample, &r.last_sample_token, None)?;
            if let Some(w) = &r.weather_annotation_token
                && !t.weather_annotation.is_empty()
            {
                at("weather_annotation_token", "weather_annotation").optional(
                    &ix.weather_annotation,
                    w,
                    None,
                )?;
            }
        }
        Ok(())
    }

    fn check_sample_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for (i, r) in t.sample.iter().enumerate() {
            let prev_row = i.checked_sub(1);
            let at = |field, target| Ref::new("sample", &r.token, field, target);
            at("scene_token", "scene").required(
                &ix.scene,
                &r.scene_token,
                token_at(&t.sample, prev_row, |p| &p.scene_token),
            )?;
            at("prev", "sample").optional(
                &ix.sample,
                &r.prev,
                token_at(&t.sample, prev_row, |p| &p.token),
            )?;
            at("next", "sample").optional(
                &ix.sample,
                &r.next,
                token_at(&t.sample, Some(i + 1), |p| &p.token),
            )?;
        }
        Ok(())
    }

    fn check_sample_data_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for (i, r) in t.sample_data.iter().enumerate() {
            let prev_row = i.checked_sub(1);
            let at = |field, target| Ref::new("sample_data", &r.token, field, target);
            at("sample_token", "sample").required(
                &ix.sample,
                &r.sample_token,
                token_at(&t.sample_data, prev_row, |p| &p.sample_token),
            )?;
            at("ego_pose_token", "ego_pose").required(
                &ix.ego_pose,
                &r.ego_pose_token,
                token_at(&t.ego_pose, Some(i), |p| &p.token),
            )?;
            at("calibrated_sensor_token", "calibrated_sensor").required(
                &ix.calibrated_sensor,
                &r.calibrated_sensor_token,
                token_at(&t.sample_data, prev_row, |p| &p.calibrated_sensor_token),
            )?;
            at("prev", "sample_data").optional(
                &ix.sample_data,
                &r.prev,
                token_at(&t.sample_data, prev_row, |p| &p.token),
            )?;
            at("next", "sample_data").optional(
                &ix.sample_data,
                &r.next,
                token_at(&t.sample_data, Some(i + 1), |p| &p.token),
            )?;
        }
        Ok(())
    }

    fn check_calibrated_sensor_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for r in &t.calibrated_sensor {
            Ref::new("calibrated_sensor", &r.token, "sensor_token", "sensor").required(
                &ix.sensor,
                &r.sensor_token,
                None,
            )?;
        }
        Ok(())
    }

    fn check_annotation_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for (i, r) in t.sample_annotation.iter().enumerate() {
            let at = |field, target| Ref::new("sample_annotation", &r.token, field, target);
            at("sample_token", "sample").required(
                &ix.sample,
                &r.sample_token,
                token_at(&t.sample_annotation, i.checked_sub(1), |p| &p.sample_token),
            )?;
            at("instance_token", "instance").required(&ix.instance, &r.instance_token, None)?;
            at("visibility_token", "visibility").optional(
                &ix.visibility,
                &r.visibility_token,
                None,
            )?;
            for a in &r.attribute_tokens {
                at("attribute_tokens", "attribute").required(&ix.attribute, a, None)?;
            }
            at("prev", "sample_annotation").optional(&ix.sample_annotation, &r.prev, None)?;
            at("next", "sample_annotation").optional(&ix.sample_annotation, &r.next, None)?;
        }
        Ok(())
    }

    fn check_instance_refs(&self) -> Result<(), DatasetError> {
        let (t, ix) = (&self.tables, &self.index);
        for r in &t.instance {
            let at = |field, target| Ref::new("instance", &r.token, field, target);
            at("category_token", "category").required(&ix.category, &r.category_token, None)?;
            at("first_annotation_token", "sample_annotation").required(
                &ix.sample_annotation,
                &r.first_annotation_token,
                None,
            )?;
            at("last_annotation_token", "sample_annotation").required(
                &ix.sample_annotation,
                &r.last_annotation_token,
                None,
            )?;
        }
        Ok(())
    }

    /// Numbers that would poison geometry: non-finite poses, zero quaternions, bad sizes.
    fn check_values(&self) -> Result<(), DatasetError> {
        fn pose_ok(
            table: &'static str,
            token: &str,
            tr: &[f64; 3],
            q: &[f64; 4],
        ) -> Result<(), DatasetError> {
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !tr.iter().chain(q.iter()).all(|v| v.is_finite()) || n < 1e-6 {
                return Err(DatasetError::Invalid {
                    table,
                    token: token.into(),
                    reason: format!(
                        "translation {tr:?} / rotation {q:?} is not a finite pose with a non-zero quaternion"
                    ),
                });
            }
            Ok(())
        }
        let t = &self.tables;
        for r in &t.ego_pose {
            pose_ok("ego_pose", &r.token, &r.translation, &r.rotation)?;
        }
        for r in &t.calibrated_sensor {
            pose_ok("calibrated_sensor", &r.token, &r.translation, &r.rotation)?;
        }
        for r in &t.sample_annotation {
            pose_ok("sample_annotation", &r.token, &r.translation, &r.rotation)?;
            if !r.size.iter().all(|s| s.is_finite() && *s >= 0.0) {
                return Err(DatasetError::Invalid {
                    table: "sample_annotation",
                    token: r.token.clone(),
                    reason: format!("size {:?} is not finite and non-negative", r.size),
                });
            }
        }
        Ok(())
    }
}

fn load_tables(dir: &Path, opts: OpenOptions) -> Result<Tables, DatasetError> {
    // The large tables (sample_data, ego_pose, ego motion, annotations) parse in parallel.
    let ((a, b), (c, d)) = rayon::join(
        || {
            rayon::join(
                || -> Result<_, DatasetError> {
                    Ok((
                        load_table(dir, "sample_data", false)?,
                        load_table(dir, "sample", false)?,
                        load_table(dir, "scene", false)?,
                    ))
                },
                || -> Result<_, DatasetError> {
                    Ok((
                        load_table(dir, "ego_pose", false)?,
                        load_table(dir, "calibrated_sensor", false)?,
                        load_table(dir, "sensor", false)?,
                    ))
                },
            )
        },
        || {
            rayon::join(
                || -> Result<_, DatasetError> {
                    if !opts.ego_motion {
                        return Ok((Vec::new(), Vec::new()));
                    }
                    Ok((
                        load_table(dir, "ego_motion_chassis", false)?,
                        load_table(dir, "ego_motion_cabin", false)?,
                    ))
                },
                || -> Result<_, DatasetError> {
                    Ok((
                        load_table(dir, "sample_annotation", false)?,
                        load_table(dir, "instance", false)?,
                        load_table(dir, "category", false)?,
                        load_table(dir, "attribute", false)?,
                        load_table(dir, "visibility", false)?,
                        load_table(dir, "weather_annotation", true)?,
                    ))
                },
            )
        },
    );
    let (sample_data, sample, scene) = a?;
    let (ego_pose, calibrated_sensor, sensor) = b?;
    let (ego_motion_chassis, ego_motion_cabin) = c?;
    let (sample_annotation, instance, category, attribute, visibility, weather_annotation) = d?;
    Ok(Tables {
        attribute,
        calibrated_sensor,
        category,
        ego_motion_cabin,
        ego_motion_chassis,
        ego_pose,
        instance,
        sample,
        sample_annotation,
        sample_data,
        scene,
        sensor,
        visibility,
        weather_annotation,
    })
}

fn build_index(t: &Tables) -> Result<TokenIndex, DatasetError> {
    Ok(TokenIndex {
        attribute: index_of("attribute", &t.attribute, |r| &r.token)?,
        calibrated_sensor: index_of("calibrated_sensor", &t.calibrated_sensor, |r| &r.token)?,
        category: index_of("category", &t.category, |r| &r.token)?,
        ego_pose: index_of("ego_pose", &t.ego_pose, |r| &r.token)?,
        instance: index_of("instance", &t.instance, |r| &r.token)?,
        sample: index_of("sample", &t.sample, |r| &r.token)?,
        sample_annotation: index_of("sample_annotation", &t.sample_annotation, |r| &r.token)?,
        sample_data: index_of("sample_data", &t.sample_data, |r| &r.token)?,
        scene: index_of("scene", &t.scene, |r| &r.token)?,
        sensor: index_of("sensor", &t.sensor, |r| &r.token)?,
        visibility: index_of("visibility", &t.visibility, |r| &r.token)?,
        weather_annotation: index_of("weather_annotation", &t.weather_annotation, |r| &r.token)?,
    })
}

/// One token reference: row `token` of `table` names, in `field`, a row of `target`.
struct Ref<'a> {
    table: &'static str,
    token: &'a str,
    field: &'static str,
    target: &'static str,
}

impl<'a> Ref<'a> {
    fn new(table: &'static str, token: &'a str, field: &'static str, target: &'static str) -> Self {
        Self {
            table,
            token,
            field,
            target,
        }
    }

    /// `value` must be a token of `map`. `near` is compared first: a token of the target
    /// table, or a value already checked (the previous row's, say), which resolves most
    /// references without a hash lookup (rows are usually written in chain order).
    fn required(
        &self,
        map: &TokenMap,
        value: &str,
        near: Option<&str>,
    ) -> Result<(), DatasetError> {
        if near == Some(value) || map.contains_key(value) {
            Ok(())
        } else {
            Err(DatasetError::DanglingToken {
                table: self.table,
                token: self.token.into(),
                field: self.field,
                target: self.target,
                missing: value.into(),
            })
        }
    }

    /// [`Ref::required`], or empty.
    fn optional(
        &self,
        map: &TokenMap,
        value: &str,
        near: Option<&str>,
    ) -> Result<(), DatasetError> {
        if value.is_empty() {
            Ok(())
        } else {
            self.required(map, value, near)
        }
    }
}

/// Row `i`'s token in `rows` (a neighbour in its own table, or the previous row).
fn token_at<T>(rows: &[T], i: Option<usize>, token: impl Fn(&T) -> &str) -> Option<&str> {
    i.and_then(|i| rows.get(i)).map(token)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_dir_pattern() {
        assert_eq!(parse_version_dir("v1.2-mini"), Some((1, 2, "mini")));
        assert_eq!(
            parse_version_dir("v10.0-trainval"),
            Some((10, 0, "trainval"))
        );
        assert_eq!(parse_version_dir("v1.2-val"), None);
        assert_eq!(parse_version_dir("v1-mini"), None);
        assert_eq!(parse_version_dir("1.2-mini"), None);
    }

    #[test]
    fn detect_prefers_latest_then_mini() {
        let d = tempfile::tempdir().unwrap();
        for v in [
            "v1.0-trainval",
            "v1.2-test",
            "v1.2-trainval",
            "v1.1-mini",
            "notes",
        ] {
            std::fs::create_dir(d.path().join(v)).unwrap();
        }
        assert_eq!(detect_version(d.path()).unwrap(), "v1.2-trainval");
        std::fs::create_dir(d.path().join("v1.2-mini")).unwrap();
        assert_eq!(detect_version(d.path()).unwrap(), "v1.2-mini");
    }
}
