//! Errors of the evaluation: each names the file, sample token, box index or field at fault.

use hyperdet_data::DatasetError;
use std::path::PathBuf;

/// Everything that can go wrong loading a submission, loading ground truth or checking a
/// configuration. The evaluation itself, on validated inputs, cannot fail.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{source_name}: malformed submission JSON at line {line}, column {column}: {message}")]
    Json {
        source_name: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("results: sample {sample_token:?} appears more than once")]
    DuplicateSample { sample_token: String },
    #[error(
        "results[{sample_token:?}][{index}]: box names sample {box_token:?}, not the sample it is listed under"
    )]
    TokenMismatch {
        sample_token: String,
        index: usize,
        box_token: String,
    },
    #[error(
        "results[{sample_token:?}][{index}].{field}: expected {expected} elements, found {found}"
    )]
    BadLength {
        sample_token: String,
        index: usize,
        field: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("results[{sample_token:?}][{index}].{field}: {value} is not a finite number")]
    NonFinite {
        sample_token: String,
        index: usize,
        field: &'static str,
        value: f64,
    },
    #[error("results[{sample_token:?}][{index}].size: {size:?} has a side that is not > 0")]
    NonPositiveSize {
        sample_token: String,
        index: usize,
        size: [f64; 3],
    },
    #[error("results[{sample_token:?}][{index}].detection_name: unknown class {name:?}")]
    UnknownClass {
        sample_token: String,
        index: usize,
        name: String,
    },
    #[error("results[{sample_token:?}][{index}].attribute_name: unknown attribute {name:?}")]
    UnknownAttribute {
        sample_token: String,
        index: usize,
        name: String,
    },
    #[error("results[{sample_token:?}]: {count} boxes, at most {max} per sample are allowed")]
    TooManyBoxes {
        sample_token: String,
        count: usize,
        max: usize,
    },
    #[error(
        "the predicted samples differ from the evaluated samples: {missing_count} not predicted \
         (e.g. {missing:?}), {extra_count} not in the evaluated set (e.g. {extra:?})"
    )]
    SampleSetMismatch {
        missing_count: usize,
        missing: Vec<String>,
        extra_count: usize,
        extra: Vec<String>,
    },
    #[error("unknown split {split:?}")]
    UnknownSplit { split: String },
    #[error("split {split:?} cannot be evaluated on dataset version {version:?}")]
    SplitVersionMismatch { split: String, version: String },
    #[error("the dataset has no {what}")]
    Empty { what: &'static str },
    #[error("sample {sample_token:?}: no keyframe data of reference channel {channel}")]
    MissingReferenceChannel {
        sample_token: String,
        channel: String,
    },
    #[error("sample_annotation {token:?}: {count} attributes, the evaluation allows at most one")]
    MultipleAttributes { token: String, count: usize },
    #[error("evaluation config, {field}: {reason}")]
    Config { field: String, reason: String },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
}
