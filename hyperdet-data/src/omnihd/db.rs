//! Loading an OmniHD-Scenes version directory: the JSON tables (line and column in parse
//! errors), token indices (ego poses and IMU records keyed `scene_token + "_" + token`, as the
//! devkit's `NewScenes.getind`), and checks that every reference resolves and every pose,
//! calibration and box is finite and rigid.

use super::tables::*;
use crate::error::DatasetError;
use crate::mapped::MappedFile;
use crate::truckscenes::OpenOptions;
use crate::truckscenes::db::TokenMap;
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// Token -> row of every table.
#[derive(Debug, Clone, Default)]
pub struct OmniHdIndex {
    pub sample: TokenMap,
    pub sample_data: TokenMap,
    pub annotations: TokenMap,
    /// Keyed `scene_token + "_" + token`.
    pub ego_pose: TokenMap,
    /// Keyed `scene_token + "_" + token`.
    pub imu_data: TokenMap,
    /// Keyed by scene token.
    pub sensor_calibration: TokenMap,
    pub meta: TokenMap,
}

/// A loaded, indexed and checked OmniHD database (tables only).
#[derive(Debug, Clone)]
pub struct OmniHdDb {
    pub root: PathBuf,
    pub version: String,
    pub tables: OmniHdTables,
    pub index: OmniHdIndex,
}

/// The table files whose presence marks an OmniHD version directory (TruckScenes has a
/// `scene.json` and neither of these).
pub fn is_omnihd_dir(dir: &Path) -> bool {
    dir.join("annotations.json").is_file()
        && dir.join("sensor_calibration.json").is_file()
        && !dir.join("scene.json").exists()
}

/// The key of an ego pose or IMU record.
pub fn pose_key(scene_token: &str, token: &str) -> String {
    format!("{scene_token}_{token}")
}

fn load<T: DeserializeOwned>(path: &Path) -> Result<T, DatasetError> {
    let bytes = MappedFile::open(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(bytes.bytes()).map_err(|e| locate(path, bytes.bytes(), &e))
}

/// The error of a table that is JSON but not of the table's shape, naming the record (its
/// index and token) and the field; malformed JSON keeps its line and column.
fn locate(path: &Path, bytes: &[u8], e: &serde_json::Error) -> DatasetError {
    use serde_json::Value;
    if !e.is_data() {
        return DatasetError::json(path, e);
    }
    let Ok(Value::Array(rows)) = serde_json::from_slice::<Value>(bytes) else {
        return DatasetError::json(path, e);
    };
    // The record: the last one that starts before the error's position.
    let (line, column) = (e.line(), e.column());
    let offset = bytes
        .split_inclusive(|&b| b == b'\n')
        .take(line.saturating_sub(1))
        .map(<[u8]>::len)
        .sum::<usize>()
        + column.saturating_sub(1);
    let starts = record_starts(bytes);
    let record = starts.iter().rposition(|&s| s <= offset).unwrap_or(0);
    let Some(row) = rows.get(record) else {
        return DatasetError::json(path, e);
    };
    let token = row.get("token").map(|t| match t {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    });
    let message = e.to_string();
    let message = match message.rfind(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message,
    };
    let start = starts.get(record).copied().unwrap_or(0).min(bytes.len());
    let mut field = field_at(&bytes[start..offset.clamp(start, bytes.len())]);
    if let Some(name) = message
        .strip_prefix("missing field `")
        .and_then(|m| m.split('`').next())
    {
        field = match field.rsplit_once('.') {
            Some((parent, _)) => format!("{parent}.{name}"),
            None => name.to_string(),
        };
    }
    DatasetError::Record {
        path: path.to_path_buf(),
        record,
        token,
        field,
        message,
    }
}

/// The byte offsets where the top-level array's elements start.
fn record_starts(bytes: &[u8]) -> Vec<usize> {
    let (mut depth, mut in_str, mut esc) = (0usize, false, false);
    let mut out = Vec::new();
    let mut expect = false;
    for (i, &b) in bytes.iter().enumerate() {
        if in_str {
            match (esc, b) {
                (true, _) => esc = false,
                (false, b'\\') => esc = true,
                (false, b'"') => in_str = false,
                _ => {}
            }
            continue;
        }
        if expect && !b.is_ascii_whitespace() {
            out.push(i);
            expect = false;
        }
        match b {
            b'"' => in_str = true,
            b'[' | b'{' => {
                depth += 1;
                if depth == 1 && b == b'[' {
                    expect = true;
                }
            }
            b']' | b'}' => depth = depth.saturating_sub(1),
            b',' if depth == 1 => expect = true,
            _ => {}
        }
    }
    out
}

/// The path of keys open at the end of `text` (one record's JSON up to the error), e.g.
/// `annotations[1].center` or `timestamp`: the innermost object keys and array indices.
fn field_at(text: &[u8]) -> String {
    enum Open {
        Object(Option<String>),
        Array(usize),
    }
    let mut stack: Vec<Open> = Vec::new();
    let (mut in_str, mut esc) = (false, false);
    let mut s = String::new();
    let mut last_str: Option<String> = None;
    for &b in text {
        if in_str {
            match (esc, b) {
                (true, _) => {
                    esc = false;
                    s.push(b as char);
                }
                (false, b'\\') => esc = true,
                (false, b'"') => {
                    in_str = false;
                    last_str = Some(std::mem::take(&mut s));
                }
                _ => s.push(b as char),
            }
            continue;
        }
        match b {
            b'"' => in_str = true,
            b':' => {
                if let Some(Open::Object(k)) = stack.last_mut() {
                    *k = last_str.take();
                }
            }
            b'{' => stack.push(Open::Object(None)),
            b'[' => stack.push(Open::Array(0)),
            b'}' | b']' => {
                stack.pop();
            }
            b',' => match stack.last_mut() {
                Some(Open::Array(i)) => *i += 1,
                Some(Open::Object(k)) => *k = None,
                None => {}
            },
            _ => {}
        }
    }
    let mut out = String::new();
    for (depth, o) in stack.iter().enumerate() {
        match o {
            Open::Object(Some(k)) => {
                if !out.is_empty() {
                    out.push('.');
                }
                out.push_str(k);
            }
            Open::Object(None) => {}
            Open::Array(i) if depth > 0 => out.push_str(&format!("[{i}]")),
            Open::Array(_) => {}
        }
    }
    if out.is_empty() {
        "(the record)".into()
    } else {
        out
    }
}

fn index_of<T>(
    table: &'static str,
    rows: &[T],
    key: impl Fn(&T) -> String,
) -> Result<TokenMap, DatasetError> {
    let mut m = TokenMap::with_capacity_and_hasher(rows.len(), Default::default());
    for (i, r) in rows.iter().enumerate() {
        let k = key(r);
        if m.contains_key(&k) {
            return Err(DatasetError::DuplicateToken { table, token: k });
        }
        m.insert(k, i);
    }
    Ok(m)
}

/// A rigid transform from a 4x4 matrix: translation and w, x, y, z quaternion. The rotation
/// block must be orthonormal within 1e-4 (pyquaternion's tolerance in the devkit's
/// `RT_transform_to_quaternion`) with determinant +1, the last row `0 0 0 1`.
pub fn rigid_from_matrix(m: &Matrix4) -> Result<([f64; 3], [f64; 4]), String> {
    let r = m
        .rows()
        .ok_or_else(|| "is not a 4x4 matrix (16 numbers)".to_string())?;
    if !r.iter().flatten().all(|v| v.is_finite()) {
        return Err(format!("{r:?} is not finite"));
    }
    let last = r[3];
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-6 {
        return Err(format!("last row {last:?} is not 0 0 0 1"));
    }
    let rot = nalgebra::Matrix3::from_fn(|i, j| r[i][j]);
    let err = (rot.transpose() * rot - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if err > 1e-4 || rot.determinant() < 0.0 {
        return Err(format!(
            "rotation block {rot:?} is not a rotation (|R^T R - I| = {err:.2e}, det {:.4})",
            rot.determinant()
        ));
    }
    // The closed form (as pyquaternion's), not nalgebra's iterative `from_matrix`, whose
    // tolerance shows up as micrometres at the box centres.
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(
        &nalgebra::Rotation3::from_matrix_unchecked(rot),
    );
    Ok(([r[0][3], r[1][3], r[2][3]], [q.w, q.i, q.j, q.k]))
}

/// A record's time: its `timestamp` field, else its token read as microseconds (the devkit
/// does `int(token)`).
pub fn record_time(
    table: &'static str,
    token: &str,
    explicit: Option<i64>,
) -> Result<i64, DatasetError> {
    match explicit {
        Some(t) => Ok(t),
        None => python_int(&serde_json::Value::String(token.into())).map_err(|_| {
            DatasetError::Invalid {
                table,
                token: token.into(),
                reason: "has no timestamp and its token is not an integer (microseconds)".into(),
            }
        }),
    }
}

impl OmniHdDb {
    /// Opens `root/version`, reading the tables `opts` selects (`imu_data` only with
    /// `opts.ego_motion`).
    pub fn open_version_with(
        root: &Path,
        version: &str,
        opts: OpenOptions,
    ) -> Result<Self, DatasetError> {
        let dir = root.join(version);
        if !dir.is_dir() {
            return Err(DatasetError::VersionNotFound { path: dir });
        }
        let p = |name: &str| dir.join(format!("{name}.json"));
        let ((sample, sample_data), (annotations, (ego_pose, rest))) = rayon::join(
            || (load(&p("sample")), load(&p("sample_data"))),
            || {
                rayon::join(
                    || load(&p("annotations")),
                    || {
                        rayon::join(
                            || load(&p("ego_pose")),
                            || -> Result<_, DatasetError> {
                                // The devkit opens imu_data.json; its README's tree says
                                // imu.json, which is read when imu_data.json is absent.
                                let imu = if !opts.ego_motion {
                                    Vec::new()
                                } else if !p("imu_data").exists() && p("imu").exists() {
                                    load(&p("imu"))?
                                } else {
                                    load(&p("imu_data"))?
                                };
                                // Required, as by the devkit (`NewScenes` opens it).
                                let meta = load(&p("meta"))?;
                                Ok((
                                    imu,
                                    load(&p("sensor_calibration"))?,
                                    meta,
                                    load(&p("scene_split"))?,
                                ))
                            },
                        )
                    },
                )
            },
        );
        let (imu_data, sensor_calibration, meta, scene_split) = rest?;
        let tables = OmniHdTables {
            sample: sample?,
            sample_data: sample_data?,
            annotations: annotations?,
            ego_pose: ego_pose?,
            imu_data,
            sensor_calibration,
            meta,
            scene_split,
        };
        Self::from_tables(root, version, tables)
    }

    /// Indexes and checks tables held in memory.
    pub fn from_tables(
        root: &Path,
        version: &str,
        tables: OmniHdTables,
    ) -> Result<Self, DatasetError> {
        let t = &tables;
        let index = OmniHdIndex {
            sample: index_of("sample", &t.sample, |r| r.token.clone())?,
            sample_data: index_of("sample_data", &t.sample_data, |r| r.token.clone())?,
            annotations: index_of("annotations", &t.annotations, |r| r.token.clone())?,
            ego_pose: index_of("ego_pose", &t.ego_pose, |r| {
                pose_key(&r.scene_token, &r.token)
            })?,
            imu_data: index_of("imu_data", &t.imu_data, |r| {
                pose_key(&r.scene_token, &r.token)
            })?,
            sensor_calibration: index_of("sensor_calibration", &t.sensor_calibration, |r| {
                r.token.clone()
            })?,
            meta: index_of("meta", &t.meta, |r| r.token.clone())?,
        };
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

    fn check_references(&self) -> Result<(), DatasetError> {
        let ix = &self.index;
        let dangling = |table, token: &str, field, target, missing: &str| {
            Err(DatasetError::DanglingToken {
                table,
                token: token.into(),
                field,
                target,
                missing: missing.into(),
            })
        };
        for s in &self.tables.sample {
            if !ix.sensor_calibration.contains_key(&s.scene_token) {
                return dangling(
                    "sample",
                    &s.token,
                    "scene_token",
                    "sensor_calibration",
                    &s.scene_token,
                );
            }
            for (field, v) in [("prev", &s.prev), ("next", &s.next)] {
                if !v.is_empty() && !ix.sample.contains_key(v) {
                    return dangling("sample", &s.token, field, "sample", v);
                }
            }
            if !ix.sample_data.contains_key(&s.token) {
                return dangling("sample", &s.token, "token", "sample_data", &s.token);
            }
        }
        for r in &self.tables.sample_data {
            for (field, v) in [("prev", &r.prev), ("next", &r.next)] {
                if !v.is_empty() && !ix.sample_data.contains_key(v) {
                    return dangling("sample_data", &r.token, field, "sample_data", v);
                }
            }
        }
        for a in &self.tables.annotations {
            if !ix.sample.contains_key(&a.token) {
                return dangling("annotations", &a.token, "token", "sample", &a.token);
            }
        }
        Ok(())
    }

    fn check_values(&self) -> Result<(), DatasetError> {
        for p in &self.tables.ego_pose {
            rigid_from_matrix(&p.pose).map_err(|reason| DatasetError::Invalid {
                table: "ego_pose",
                token: pose_key(&p.scene_token, &p.token),
                reason: format!("pose {reason}"),
            })?;
        }
        for c in &self.tables.sensor_calibration {
            for (sensor, cal) in &c.calib {
                if let Some(m) = &cal.radar2ego {
                    rigid_from_matrix(m).map_err(|reason| DatasetError::Invalid {
                        table: "sensor_calibration",
                        token: c.token.clone(),
                        reason: format!("calib.{sensor}.radar2ego {reason}"),
                    })?;
                }
            }
        }
        for a in &self.tables.annotations {
            for (i, b) in a.annotations.iter().enumerate() {
                let c = [b.center.x, b.center.y, b.center.z, b.rotation.z];
                let s = [b.size.x, b.size.y, b.size.z];
                if !c.iter().all(|v| v.is_finite()) || !s.iter().all(|v| v.is_finite() && *v >= 0.0)
                {
                    return Err(DatasetError::Invalid {
                        table: "annotations",
                        token: a.token.clone(),
                        reason: format!(
                            "box {i} (id {}): center {:?} / yaw {} / size {s:?} is not finite \
                             with a non-negative size",
                            b.id.as_string(),
                            [c[0], c[1], c[2]],
                            c[3]
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    pub fn sample(&self, token: &str) -> Option<&Sample> {
        self.index
            .sample
            .get(token)
            .map(|&i| &self.tables.sample[i])
    }
    pub fn sync(&self, token: &str) -> Option<&SyncRecord> {
        self.index
            .sample_data
            .get(token)
            .map(|&i| &self.tables.sample_data[i])
    }
    pub fn ego_pose(&self, scene_token: &str, token: &str) -> Option<&EgoPose> {
        self.index
            .ego_pose
            .get(&pose_key(scene_token, token))
            .map(|&i| &self.tables.ego_pose[i])
    }
    /// The boxes of sample `token` (empty when it has no `annotations` record).
    pub fn boxes(&self, token: &str) -> &[BoxRecord] {
        self.index
            .annotations
            .get(token)
            .map(|&i| self.tables.annotations[i].annotations.as_slice())
            .unwrap_or(&[])
    }
}
