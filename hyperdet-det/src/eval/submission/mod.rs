//! The submission file: `{"meta": {...}, "results": {sample_token: [box, ...]}}` (FORMATS.md
//! section 2), read and written.
//!
//! Reading follows the devkit's `load_prediction` / `DetectionBox.deserialize`: `meta` and
//! `results` are required; a box needs `sample_token`, `translation`, `size`, `rotation`,
//! `velocity` and `detection_name`; `detection_score` defaults to -1 and `num_pts` to -1 when
//! absent; `attribute_name` defaults to "" and `visibility` (OmniHD only) to visible, as the
//! OmniHD devkit reads them (the TruckScenes devkit requires `attribute_name` and ignores
//! `visibility`); other fields are ignored. Files written by Python's `json`
//! may hold `NaN` (an unknown velocity): it is read as NaN. Writing emits the same schema,
//! with `NaN` for unknown velocities as Python would, so the devkit reads our files.
//!
//! Values are checked by [`validate_predictions`]: the checks of the devkit (known class and
//! attribute, non-NaN score and geometry, the per-sample box limit) and a few it lacks, stated
//! where they are made.
//!
//! Here the [`Submission`] and its reading and writing; in this folder `meta` (the `meta`
//! block), `serde_reader` (the schema and the serde reader), `fast` (a hand-written reader of
//! the same schema, three times faster), `parallel` (large files in pieces), `validate` (the
//! checks before evaluation).

mod fast;
mod meta;
mod parallel;
mod serde_reader;
#[cfg(test)]
mod tests;
mod validate;

pub use meta::Meta;
pub use validate::validate_predictions;

use super::boxes::EvalBoxes;
use super::config::DetectionConfig;
use super::error::EvalError;
use hyperdet_data::mapped::MappedFile;
use parallel::{parse_in_parallel, utf8_in_parallel};
use serde_reader::{ParsedSubmission, RawSubmission, python_literals_to_json};
use std::borrow::Cow;
use std::fmt::Write as _;
use std::path::Path;

/// A detection submission.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Submission {
    pub meta: Meta,
    /// Predicted boxes per sample, in file order.
    pub results: EvalBoxes,
}

/// The whole text in one sequential parse; on failure, again with Python's `NaN` /
/// `Infinity` literals mapped (see [`python_literals_to_json`]).
fn parse_whole(text: &str, source_name: &str) -> Result<ParsedSubmission, EvalError> {
    let parse = |t: &str| serde_json::from_str::<RawSubmission>(t).map(ParsedSubmission::from_raw);
    let first = match parse(text) {
        Ok(r) => return Ok(r),
        Err(e) => e,
    };
    match python_literals_to_json(text) {
        Cow::Owned(s) => match parse_in_parallel(&s) {
            Some(r) => Ok(r),
            None => parse(&s),
        },
        Cow::Borrowed(_) => Err(first),
    }
    .map_err(|e| EvalError::Json {
        source_name: source_name.into(),
        line: e.line(),
        column: e.column(),
        message: e.to_string(),
    })
}

/// The readers side by side, for the fuzz target `fuzz/fuzz_targets/submission.rs` (whose
/// oracle is that they agree) and the tests: not an API.
#[doc(hidden)]
pub mod fuzzing {
    use super::*;

    /// A run of `results` members (`"token": [box, ...], ...`) as the hand-written reader
    /// reads it (`None` where it declines) and as serde reads it after Python's `NaN` /
    /// `Infinity` literals are mapped (as a whole-file parse does), each as `Debug` text.
    pub fn members(run: &str) -> (Option<String>, String) {
        let serde = serde_reader::parse_members_serde(&python_literals_to_json(run));
        (
            fast::parse_members(run).map(|f| format!("{:?}", Some(f))),
            format!("{serde:?}"),
        )
    }

    /// A whole file as [`Submission::from_json_str`] reads it (the fast paths first) and as
    /// serde alone reads it (one sequential parse; again with Python's literals mapped), each as
    /// `Debug` text of the submission or the error.
    pub fn whole(text: &str) -> (String, String) {
        let ours = Submission::from_json_str(text, "fuzz");
        let parse = |t: &str| serde_json::from_str::<RawSubmission>(t);
        let raw = match parse(text) {
            Ok(r) => Ok(r),
            Err(first) => match python_literals_to_json(text) {
                Cow::Owned(s) => parse(&s),
                Cow::Borrowed(_) => Err(first),
            },
        };
        let serde = raw
            .map_err(|e| EvalError::Json {
                source_name: "fuzz".into(),
                line: e.line(),
                column: e.column(),
                message: e.to_string(),
            })
            .and_then(|raw| {
                let parsed = ParsedSubmission::from_raw(raw);
                let mut results = EvalBoxes::new();
                for c in parsed.results {
                    let (token, boxes) = c?;
                    if results.contains(&token) {
                        return Err(EvalError::DuplicateSample {
                            sample_token: token,
                        });
                    }
                    results.add_boxes_vec(token, boxes);
                }
                Ok(Submission {
                    meta: parsed.meta,
                    results,
                })
            });
        (canonical(&ours), canonical(&serde))
    }

    /// A reading as text: the meta, then each sample's token and boxes in file order (not the
    /// token index, a hash map whose `Debug` order varies), or the error.
    fn canonical(r: &Result<Submission, EvalError>) -> String {
        match r {
            Ok(s) => {
                let mut out = format!("{:?}\n", s.meta);
                for (token, boxes) in s.results.iter() {
                    let _ = writeln!(out, "{token:?}: {boxes:?}");
                }
                out
            }
            Err(e) => format!("error: {e:?}"),
        }
    }
}

impl Submission {
    /// A submission with the given meta and no samples.
    pub fn new(meta: Meta) -> Self {
        Self {
            meta,
            results: EvalBoxes::new(),
        }
    }

    /// Parses a submission; `source_name` (a path, say) names it in errors.
    ///
    /// Large files are parsed in parallel, sample by sample (`parse_in_parallel`); whenever
    /// that fast path does not apply or fails, the file is parsed again in one piece, so results
    /// and errors are those of a plain sequential parse.
    pub fn from_json_str(text: &str, source_name: &str) -> Result<Self, EvalError> {
        let parsed = match parse_in_parallel(text) {
            Some(parsed) => parsed,
            None => parse_whole(text, source_name)?,
        };
        // Samples were converted in parallel; the first error in file order is reported.
        let mut results = EvalBoxes::new();
        for c in parsed.results {
            let (token, boxes) = c?;
            if results.contains(&token) {
                return Err(EvalError::DuplicateSample {
                    sample_token: token,
                });
            }
            results.add_boxes_vec(token, boxes);
        }
        Ok(Self {
            meta: parsed.meta,
            results,
        })
    }

    /// Reads a submission file.
    ///
    /// The file is mapped rather than read (`hyperdet_data::mapped`); text that is not UTF-8
    /// is refused with the error `std::fs::read_to_string` gives.
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        let io_err = |source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = MappedFile::open(path).map_err(io_err)?;
        let text = utf8_in_parallel(file.bytes()).ok_or_else(|| {
            io_err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "stream did not contain valid UTF-8",
            ))
        })?;
        Self::from_json_str(text, &path.display().to_string())
    }

    /// The submission as JSON: one line per sample, unknown velocities as `NaN`.
    pub fn to_json_string(&self) -> String {
        let mut s = String::new();
        let num = |s: &mut String, v: f64| {
            if v.is_finite() {
                let _ = write!(s, "{v:?}");
            } else if v.is_nan() {
                s.push_str("NaN");
            } else if v > 0.0 {
                s.push_str("Infinity");
            } else {
                s.push_str("-Infinity");
            }
        };
        let arr = |s: &mut String, v: &[f64]| {
            s.push('[');
            for (k, &x) in v.iter().enumerate() {
                if k > 0 {
                    s.push_str(", ");
                }
                num(s, x);
            }
            s.push(']');
        };
        let string = |v: &str| serde_json::to_string(v).expect("strings serialise");
        s.push_str("{\"meta\": ");
        s.push_str(&serde_json::to_string(&self.meta).expect("meta serialises"));
        s.push_str(",\n\"results\": {");
        for (k, (token, boxes)) in self.results.iter().enumerate() {
            if k > 0 {
                s.push(',');
            }
            let _ = write!(s, "\n{}: [", string(token));
            for (j, b) in boxes.iter().enumerate() {
                if j > 0 {
                    s.push_str(", ");
                }
                let _ = write!(
                    s,
                    "{{\"sample_token\": {}, \"translation\": ",
                    string(&b.sample_token)
                );
                arr(&mut s, &b.translation);
                s.push_str(", \"size\": ");
                arr(&mut s, &b.size);
                s.push_str(", \"rotation\": ");
                arr(&mut s, &b.rotation);
                s.push_str(", \"velocity\": ");
                arr(&mut s, &b.velocity);
                let _ = write!(
                    s,
                    ", \"detection_name\": {}, \"detection_score\": ",
                    string(&b.detection_name)
                );
                num(&mut s, b.detection_score);
                let _ = write!(s, ", \"attribute_name\": {}", string(&b.attribute_name));
                if let Some(v) = b.visibility {
                    let _ = write!(s, ", \"visibility\": {v}");
                }
                s.push('}');
            }
            s.push(']');
        }
        s.push_str("\n}}\n");
        s
    }

    /// Writes the submission atomically.
    pub fn write(&self, path: &Path) -> Result<(), EvalError> {
        hyperdet_data::atomic::write_atomic(path, self.to_json_string().as_bytes()).map_err(
            |source| EvalError::Io {
                path: path.to_path_buf(),
                source,
            },
        )
    }

    /// Checks the predictions against `cfg` ([`validate_predictions`]).
    pub fn validate(&self, cfg: &DetectionConfig) -> Result<(), EvalError> {
        validate_predictions(&self.results, cfg)
    }
}
