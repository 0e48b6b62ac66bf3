//! Errors of dataset access. Each names the file, table, field or token at fault.

use crate::pcd::PcdError;
use std::path::PathBuf;

/// Everything that can go wrong opening a dataset or building a frame.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: malformed JSON at line {line}, column {column}: {message}")]
    Json {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    /// A table that is JSON but not of its shape: the record (index from 0, and its token
    /// where it has one) and the field at fault.
    #[error("{path}: record {record}{}, field {field}: {message}", token.as_ref().map(|t| format!(" (token {t:?})")).unwrap_or_default())]
    Record {
        path: PathBuf,
        record: usize,
        token: Option<String>,
        field: String,
        message: String,
    },
    #[error("{root}: no version directory matching v<major>.<minor>-(mini|trainval|test) found")]
    NoVersion { root: PathBuf },
    #[error("{path}: version directory not found")]
    VersionNotFound { path: PathBuf },
    #[error("table {table}: duplicate token {token:?}")]
    DuplicateToken { table: &'static str, token: String },
    #[error(
        "table {table}, record {token:?}: field {field} references {target} token {missing:?}, which does not exist"
    )]
    DanglingToken {
        table: &'static str,
        token: String,
        field: &'static str,
        target: &'static str,
        missing: String,
    },
    #[error("table {table}, record {token:?}: {reason}")]
    Invalid {
        table: &'static str,
        token: String,
        reason: String,
    },
    #[error("unknown {kind} {name:?}")]
    Unknown { kind: &'static str, name: String },
    #[error("sample {sample:?}: sensor channel {channel} has no keyframe data")]
    MissingChannel { sample: String, channel: String },
    #[error("sample_data {token:?} names {path}, which is missing")]
    MissingFile { token: String, path: PathBuf },
    #[error(transparent)]
    Pcd(#[from] PcdError),
    #[error("{path}: {reason}")]
    Splits { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    PointFile { path: PathBuf, reason: String },
}

impl DatasetError {
    /// A JSON parse error with line and column.
    pub fn json(path: &std::path::Path, e: &serde_json::Error) -> Self {
        DatasetError::Json {
            path: path.to_path_buf(),
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        }
    }
}
