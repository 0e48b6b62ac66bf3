//! PCD (Point Cloud Data, v0.7) reading and writing.
//!
//! Handles the three encodings (`ascii`, `binary`, `binary_compressed` with LZF), any field
//! order, `TYPE` F/I/U of sizes 1/2/4/8, `COUNT > 1`, organised clouds (`WIDTH x HEIGHT`) and
//! fields the caller does not need. The generic [`PointTable`] keeps every field as a typed
//! column; [`RadarCloud`] and [`LidarCloud`] are the TruckScenes views of it.
//!
//! Why our own parser rather than `pcd-rs` (which the tests keep as an independent reference
//! reader and writer): `pcd-rs` builds one heap-allocated record per point. Measured with
//! `cargo bench -p hyperdet-data --bench pcd` on a 240k-point LiDAR file (2-core machine,
//! criterion medians): binary_compressed 7.2 ms here vs 141 ms with pcd-rs (19.6x), binary
//! 4.6 ms vs 136 ms (29x), ascii 61 ms vs 245 ms (4x). It also allocates buffers of whatever
//! size a corrupt header claims before checking it against the file. Here every size in the
//! header is checked against the bytes actually present before anything is allocated, and
//! every failure is a [`PcdError`] naming the file.

mod header;
mod lzf_stream;
mod read;
mod typed;
mod write;

pub use header::{DataEncoding, FieldSpec, PcdHeader, ScalarKind};
pub use read::{parse_pcd, read_pcd};
pub use typed::{LidarCloud, NonFinite, RadarCloud, RadarPoint};
pub use write::{encode_pcd, write_pcd};

use std::path::PathBuf;

/// Values of one field for every point, in point order (`count` values per point, interleaved).
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    I8(Vec<i8>),
    I16(Vec<i16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

macro_rules! for_each_column {
    ($data:expr, $v:ident => $body:expr) => {
        match $data {
            ColumnData::I8($v) => $body,
            ColumnData::I16($v) => $body,
            ColumnData::I32($v) => $body,
            ColumnData::I64($v) => $body,
            ColumnData::U8($v) => $body,
            ColumnData::U16($v) => $body,
            ColumnData::U32($v) => $body,
            ColumnData::U64($v) => $body,
            ColumnData::F32($v) => $body,
            ColumnData::F64($v) => $body,
        }
    };
}
pub(crate) use for_each_column;

impl ColumnData {
    /// Number of scalar values (points x count).
    pub fn len(&self) -> usize {
        for_each_column!(self, v => v.len())
    }

    /// Whether the column holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The scalar kind of the column.
    pub fn kind(&self) -> ScalarKind {
        match self {
            ColumnData::I8(_) => ScalarKind::I8,
            ColumnData::I16(_) => ScalarKind::I16,
            ColumnData::I32(_) => ScalarKind::I32,
            ColumnData::I64(_) => ScalarKind::I64,
            ColumnData::U8(_) => ScalarKind::U8,
            ColumnData::U16(_) => ScalarKind::U16,
            ColumnData::U32(_) => ScalarKind::U32,
            ColumnData::U64(_) => ScalarKind::U64,
            ColumnData::F32(_) => ScalarKind::F32,
            ColumnData::F64(_) => ScalarKind::F64,
        }
    }

    /// Value `i` converted to f64 (exact for every kind but 64-bit integers above 2^53).
    #[allow(clippy::unnecessary_cast)] // the macro expands over every column type, f64 included
    pub fn get_f64(&self, i: usize) -> f64 {
        for_each_column!(self, v => v[i] as f64)
    }
}

/// One named field of a [`PointTable`].
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    pub name: String,
    /// Values per point (`COUNT`).
    pub count: usize,
    pub data: ColumnData,
}

/// A decoded PCD file: every field as a typed column, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct PointTable {
    pub width: usize,
    pub height: usize,
    /// `VIEWPOINT tx ty tz qw qx qy qz`.
    pub viewpoint: [f64; 7],
    pub columns: Vec<Column>,
}

impl PointTable {
    /// A table of `n` points (`WIDTH n`, `HEIGHT 1`) with the identity viewpoint.
    pub fn unorganized(n: usize, columns: Vec<Column>) -> Self {
        Self {
            width: n,
            height: 1,
            viewpoint: [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            columns,
        }
    }

    /// Number of points (`WIDTH * HEIGHT`).
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Whether the table has no point.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The column called `name`, if any.
    pub fn column(&self, name: &str) -> Option<&Column> {
        self.columns.iter().find(|c| c.name == name)
    }

    /// Field `name` (count 1) as f32 for every point, whatever its stored type.
    pub fn column_f32(&self, name: &str) -> Result<Vec<f32>, PcdError> {
        let c = self.scalar_column(name)?;
        Ok(match &c.data {
            ColumnData::F32(v) => v.clone(),
            other => (0..other.len()).map(|i| other.get_f64(i) as f32).collect(),
        })
    }

    /// Field `name` (count 1, unsigned or non-negative integer) as u64 for every point.
    pub fn column_u64(&self, name: &str) -> Result<Vec<u64>, PcdError> {
        let c = self.scalar_column(name)?;
        let bad = |i: usize| PcdError::Field {
            path: PathBuf::new(),
            field: name.to_string(),
            reason: format!("value at point {i} is not a non-negative integer"),
        };
        match &c.data {
            ColumnData::U64(v) => Ok(v.clone()),
            ColumnData::U32(v) => Ok(v.iter().map(|&x| x as u64).collect()),
            ColumnData::U16(v) => Ok(v.iter().map(|&x| x as u64).collect()),
            ColumnData::U8(v) => Ok(v.iter().map(|&x| x as u64).collect()),
            ColumnData::I64(v) => v
                .iter()
                .enumerate()
                .map(|(i, &x)| u64::try_from(x).map_err(|_| bad(i)))
                .collect(),
            ColumnData::I32(v) => v
                .iter()
                .enumerate()
                .map(|(i, &x)| u64::try_from(x).map_err(|_| bad(i)))
                .collect(),
            ColumnData::I16(v) => v
                .iter()
                .enumerate()
                .map(|(i, &x)| u64::try_from(x).map_err(|_| bad(i)))
                .collect(),
            ColumnData::I8(v) => v
                .iter()
                .enumerate()
                .map(|(i, &x)| u64::try_from(x).map_err(|_| bad(i)))
                .collect(),
            ColumnData::F32(_) | ColumnData::F64(_) => Err(PcdError::Field {
                path: PathBuf::new(),
                field: name.to_string(),
                reason: format!("expected an integer type, found {:?}", c.data.kind()),
            }),
        }
    }

    fn scalar_column(&self, name: &str) -> Result<&Column, PcdError> {
        let c = self.column(name).ok_or_else(|| PcdError::MissingField {
            path: PathBuf::new(),
            field: name.to_string(),
            present: self.columns.iter().map(|c| c.name.clone()).collect(),
        })?;
        if c.count != 1 {
            return Err(PcdError::Field {
                path: PathBuf::new(),
                field: name.to_string(),
                reason: format!("expected COUNT 1, found {}", c.count),
            });
        }
        Ok(c)
    }

    /// Checks that every column holds `len() * count` values.
    pub fn check_consistent(&self) -> Result<(), PcdError> {
        for c in &self.columns {
            if c.count == 0 || c.data.len() != self.len() * c.count {
                return Err(PcdError::Field {
                    path: PathBuf::new(),
                    field: c.name.clone(),
                    reason: format!(
                        "column holds {} values, expected {} points x COUNT {}",
                        c.data.len(),
                        self.len(),
                        c.count
                    ),
                });
            }
        }
        Ok(())
    }
}

/// Everything that can go wrong reading or writing a PCD file. Each variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum PcdError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: header line {line}: {reason}")]
    Header {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error(
        "{path}: unsupported DATA encoding {encoding:?} (expected ascii, binary or binary_compressed)"
    )]
    UnsupportedData { path: PathBuf, encoding: String },
    #[error("{path}: truncated: {reason}")]
    Truncated { path: PathBuf, reason: String },
    #[error("{path}: corrupt data: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path}: ascii data line {line}: {reason}")]
    Ascii {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: field {field:?} missing (fields present: {present:?})")]
    MissingField {
        path: PathBuf,
        field: String,
        present: Vec<String>,
    },
    #[error("{path}: field {field:?}: {reason}")]
    Field {
        path: PathBuf,
        field: String,
        reason: String,
    },
    #[error("{path}: field {field:?} of point {index} is {value} (not finite)")]
    NonFinite {
        path: PathBuf,
        field: String,
        index: usize,
        value: f32,
    },
}

impl PcdError {
    /// Attaches `path` to an error built without one.
    pub fn with_path(mut self, p: &std::path::Path) -> Self {
        let slot = match &mut self {
            PcdError::Io { path, .. }
            | PcdError::Header { path, .. }
            | PcdError::UnsupportedData { path, .. }
            | PcdError::Truncated { path, .. }
            | PcdError::Corrupt { path, .. }
            | PcdError::Ascii { path, .. }
            | PcdError::MissingField { path, .. }
            | PcdError::Field { path, .. }
            | PcdError::NonFinite { path, .. } => path,
        };
        if slot.as_os_str().is_empty() {
            *slot = p.to_path_buf();
        }
        self
    }
}

#[cfg(test)]
mod tests;
