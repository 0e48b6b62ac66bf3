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

use super::boxes::{EvalBox, EvalBoxes};
use super::config::DetectionConfig;
use super::error::EvalError;
use hyperdet_data::mapped::MappedFile;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// The submission's `meta` block: which inputs the method used.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    #[serde(default)]
    pub use_camera: bool,
    #[serde(default)]
    pub use_lidar: bool,
    #[serde(default)]
    pub use_radar: bool,
    #[serde(default)]
    pub use_map: bool,
    #[serde(default)]
    pub use_external: bool,
    /// Any other entries, kept verbatim.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Meta {
    /// The meta of a radar-only method.
    pub fn radar_only() -> Self {
        Self {
            use_radar: true,
            ..Self::default()
        }
    }
}

/// A detection submission.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Submission {
    pub meta: Meta,
    /// Predicted boxes per sample, in file order.
    pub results: EvalBoxes,
}

#[derive(Deserialize)]
pub(crate) struct RawSubmission {
    meta: Meta,
    #[serde(with = "super::ordered_map")]
    results: Vec<(String, Vec<RawBox>)>,
}

/// A number or `null` (our reading of Python's `NaN`).
type Num = Option<f64>;

#[derive(Deserialize)]
struct RawBox {
    sample_token: String,
    translation: NumArray<3>,
    size: NumArray<3>,
    rotation: NumArray<4>,
    velocity: NumArray<2>,
    detection_name: String,
    #[serde(default, deserialize_with = "present")]
    detection_score: Option<Num>,
    #[serde(default)]
    attribute_name: String,
    #[serde(default)]
    num_pts: Option<f64>,
    #[serde(default, deserialize_with = "visibility_flag")]
    visibility: Option<i64>,
}

/// OmniHD's optional `visibility` of a prediction: the devkit keeps a box when
/// `visibility == 1` in Python's sense (`1`, `1.0` and `true` are 1; anything else present,
/// `null` included, is not). Absent stays `None` (visible).
fn visibility_flag<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    let v = serde_json::Value::deserialize(d)?;
    let one = match &v {
        serde_json::Value::Bool(b) => *b,
        serde_json::Value::Number(n) => n.as_f64() == Some(1.0),
        _ => false,
    };
    Ok(Some(if one { 1 } else { 0 }))
}

/// A JSON array of numbers or `null`s (NaN) read without allocating: the first `N` values and
/// the array's length, so that a wrong length is reported with the box it belongs to.
struct NumArray<const N: usize> {
    values: [f64; N],
    len: usize,
}

impl<'de, const N: usize> Deserialize<'de> for NumArray<N> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<const N: usize>;
        impl<'de, const N: usize> serde::de::Visitor<'de> for V<N> {
            type Value = NumArray<N>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                write!(f, "an array of {N} numbers")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Self::Value, A::Error> {
                let mut out = NumArray {
                    values: [f64::NAN; N],
                    len: 0,
                };
                while let Some(v) = a.next_element::<Num>()? {
                    if out.len < N {
                        out.values[out.len] = v.unwrap_or(f64::NAN);
                    }
                    out.len += 1;
                }
                Ok(out)
            }
        }
        d.deserialize_seq(V::<N>)
    }
}

/// A field that is present, possibly `null` (plain `Option` would read `null` as absent).
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Num>, D::Error> {
    Ok(Some(Num::deserialize(d)?))
}

/// Python's `json` writes and reads the non-standard tokens `NaN`, `Infinity` and
/// `-Infinity`; map them (outside strings) to `null` and to an out-of-range literal that
/// serde_json rejects with its position, so only NaN passes.
fn python_literals_to_json(text: &str) -> Cow<'_, str> {
    if !(text.contains("NaN") || text.contains("Infinity")) {
        return Cow::Borrowed(text);
    }
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len() + 16);
    let mut i = 0;
    let mut in_str = false;
    let mut start = 0;
    while i < b.len() {
        let c = b[i];
        if in_str {
            if c == b'\\' {
                i += 2;
                continue;
            }
            if c == b'"' {
                in_str = false;
            }
            i += 1;
            continue;
        }
        match c {
            b'"' => in_str = true,
            b'N' if b[i..].starts_with(b"NaN") => {
                out.push_str(&text[start..i]);
                out.push_str("null");
                i += 3;
                start = i;
                continue;
            }
            b'I' if b[i..].starts_with(b"Infinity") => {
                out.push_str(&text[start..i]);
                out.push_str("1e999   ");
                i += 8;
                start = i;
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    out.push_str(&text[start..]);
    Cow::Owned(out)
}

fn array<const N: usize>(
    v: &NumArray<N>,
    sample_token: &str,
    index: usize,
    field: &'static str,
) -> Result<[f64; N], EvalError> {
    if v.len != N {
        return Err(EvalError::BadLength {
            sample_token: sample_token.into(),
            index,
            field,
            expected: N,
            found: v.len,
        });
    }
    Ok(v.values)
}

/// The boxes of one sample, checked for their token and array lengths.
fn convert_sample(token: String, boxes: Vec<RawBox>) -> Result<(String, Vec<EvalBox>), EvalError> {
    let mut out = Vec::with_capacity(boxes.len());
    for (index, r) in boxes.into_iter().enumerate() {
        if r.sample_token != token {
            return Err(EvalError::TokenMismatch {
                sample_token: token,
                index,
                box_token: r.sample_token,
            });
        }
        let score = match r.detection_score {
            None => -1.0,
            Some(v) => v.unwrap_or(f64::NAN),
        };
        out.push(EvalBox {
            translation: array(&r.translation, &token, index, "translation")?,
            size: array(&r.size, &token, index, "size")?,
            rotation: array(&r.rotation, &token, index, "rotation")?,
            velocity: array(&r.velocity, &token, index, "velocity")?,
            ego_translation: [0.0; 3],
            // Python's int() truncates toward zero.
            num_pts: r.num_pts.map(|n| n.trunc() as i64).unwrap_or(-1),
            detection_name: r.detection_name.into(),
            detection_score: score,
            attribute_name: r.attribute_name.into(),
            visibility: r.visibility,
            sample_token: r.sample_token.into(),
        });
    }
    Ok((token, out))
}

/// One sample of a submission after conversion: its token and boxes, or the first error of
/// its boxes.
pub(super) type Converted = Result<(String, Vec<EvalBox>), EvalError>;

/// A parsed submission, every sample converted ([`convert_sample`]), in file order.
pub(crate) struct ParsedSubmission {
    meta: Meta,
    results: Vec<Converted>,
}

impl ParsedSubmission {
    /// Converts the samples of a raw parse, in parallel.
    fn from_raw(raw: RawSubmission) -> Self {
        Self {
            meta: raw.meta,
            results: raw
                .results
                .into_par_iter()
                .map(|(token, boxes)| convert_sample(token, boxes))
                .collect(),
        }
    }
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

/// JSON's insignificant whitespace (RFC 8259; serde_json's set).
fn is_json_ws(c: u8) -> bool {
    matches!(c, b' ' | b'\n' | b'\t' | b'\r')
}

/// The one JSON value at the start of `text` (a string or an array: values that end
/// themselves) and the number of bytes it spans.
fn leading_value<'de, T: Deserialize<'de>>(text: &'de str) -> Option<(T, usize)> {
    let mut stream = serde_json::Deserializer::from_str(text).into_iter::<T>();
    let value = stream.next()?.ok()?;
    Some((value, stream.byte_offset()))
}

/// A run of `results` members, `"<token>": [<box>, ...], ...` (the object's braces left out),
/// parsed in place, each sample converted as soon as it is read (so the raw boxes of only one
/// sample are alive at a time). Returns (token, converted sample) pairs in order, or `None`
/// unless the run is exactly such a list, as the one-piece parse would read it.
fn parse_members_serde(run: &str) -> Option<Vec<(String, Converted)>> {
    let b = run.as_bytes();
    let skip_ws = |mut i: usize| {
        while i < b.len() && is_json_ws(b[i]) {
            i += 1;
        }
        i
    };
    let mut out = Vec::new();
    let mut i = skip_ws(0);
    if i == b.len() {
        return Some(out);
    }
    loop {
        if b[i] != b'"' {
            return None;
        }
        let (token, n) = leading_value::<String>(&run[i..])?;
        i = skip_ws(i + n);
        if b.get(i) != Some(&b':') {
            return None;
        }
        i = skip_ws(i + 1);
        if b.get(i) != Some(&b'[') {
            return None;
        }
        let (boxes, n) = leading_value::<Vec<RawBox>>(&run[i..])?;
        i = skip_ws(i + n);
        out.push((token.clone(), convert_sample(token, boxes)));
        match b.get(i) {
            None => return Some(out),
            Some(b',') => i = skip_ws(i + 1),
            Some(_) => return None,
        }
        if i == b.len() {
            return None;
        }
    }
}

/// Files below this size are read as one run.
const PARALLEL_MIN_BYTES: usize = 1 << 20;

/// The parallel fast path for the usual layout `{..., "results": {<members>}}` (`results` the
/// last key, as the devkits and our writer put it): the text before `"results"` is parsed with
/// an empty `results` object (this also proves that the first `"results"` is the top-level key),
/// and the members are cut into runs at sample boundaries (`}]` or `[]`, then `,` and a key)
/// that are parsed in parallel, in place, samples converted as they are read: by the
/// hand-written reader of `submission_fast`, or where it declines, by serde
/// ([`parse_members_serde`]). A cut at any other place, inside a string or a box, leaves a run
/// with an unclosed string, array or object, which fails to parse; so when every run parses
/// (and no token repeats) the result is exactly the one piece's. Small files, and any file
/// without a second thread, are one run. Returns `None` whenever anything does not fit; the
/// caller then parses in one piece.
pub(crate) fn parse_in_parallel(text: &str) -> Option<ParsedSubmission> {
    let threads = rayon::current_num_threads();
    let b = text.as_bytes();
    let skip_ws = |mut i: usize| {
        while i < b.len() && b[i].is_ascii_whitespace() {
            i += 1;
        }
        i
    };
    let key = text.find("\"results\"")?;
    let colon = skip_ws(key + "\"results\"".len());
    if b.get(colon) != Some(&b':') {
        return None;
    }
    let open = skip_ws(colon + 1);
    if b.get(open) != Some(&b'{') {
        return None;
    }
    let outer = text.trim_end().strip_suffix('}')?.trim_end();
    let close = outer.len().checked_sub(1)?;
    if b.get(close) != Some(&b'}') || close <= open {
        return None;
    }
    let head: RawSubmission =
        serde_json::from_str(&format!("{}\"results\": {{}}}}", &text[..key])).ok()?;
    if !head.results.is_empty() {
        return None;
    }
    let body = &text[open + 1..close];
    let bb = body.as_bytes();
    // A cut is the index of the `,` that follows a sample's closing `]`.
    let boundary_after = |from: usize| -> Option<usize> {
        let mut i = from;
        while let Some(k) = bb[i..].iter().position(|&c| c == b']') {
            let j = i + k;
            let before = bb[..j].iter().rposition(|c| !c.is_ascii_whitespace());
            let comma = (j + 1..bb.len()).find(|&m| !bb[m].is_ascii_whitespace());
            if let (Some(p), Some(c)) = (before, comma)
                && matches!(bb[p], b'}' | b'[')
                && bb[c] == b','
                && (c + 1..bb.len())
                    .find(|&m| !bb[m].is_ascii_whitespace())
                    .is_some_and(|m| bb[m] == b'"')
            {
                return Some(c);
            }
            i = j + 1;
        }
        None
    };
    let pieces = if text.len() < PARALLEL_MIN_BYTES || threads < 2 {
        1
    } else {
        threads * 4
    };
    let mut cuts = Vec::with_capacity(pieces);
    for k in 1..pieces {
        let from = (body.len() * k / pieces).max(cuts.last().map_or(0, |&c: &usize| c + 1));
        if from >= body.len() {
            break;
        }
        match boundary_after(from) {
            Some(c) => cuts.push(c),
            None => break,
        }
    }
    let mut runs = Vec::with_capacity(cuts.len() + 1);
    let mut start = 0;
    for &c in &cuts {
        runs.push(&body[start..c]);
        start = c + 1;
    }
    runs.push(&body[start..]);
    let parsed: Vec<Option<Vec<(String, Converted)>>> = runs
        .par_iter()
        .map(|r| super::submission_fast::parse_members(r).or_else(|| parse_members_serde(r)))
        .collect();
    let mut results = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for run in parsed {
        for (token, sample) in run? {
            if !seen.insert(token) {
                return None;
            }
            results.push(sample);
        }
    }
    Some(ParsedSubmission {
        meta: head.meta,
        results,
    })
}

/// `std::str::from_utf8` (`None` where it fails), validating large texts in pieces in
/// parallel: each piece starts at an ASCII byte, which is always a character boundary, so the
/// text is valid exactly when every piece is.
fn utf8_in_parallel(bytes: &[u8]) -> Option<&str> {
    utf8_in_pieces(bytes, 4 << 20)
}

fn utf8_in_pieces(bytes: &[u8], piece: usize) -> Option<&str> {
    if bytes.len() < 2 * piece {
        return std::str::from_utf8(bytes).ok();
    }
    let mut cuts = vec![0];
    let mut at = piece;
    while at < bytes.len() {
        // The next ASCII byte at or after `at` (UTF-8 text has one within 4 bytes).
        match bytes[at..].iter().position(|&b| b < 0x80) {
            Some(k) => cuts.push(at + k),
            None => break,
        }
        at = cuts[cuts.len() - 1] + piece;
    }
    cuts.push(bytes.len());
    let valid = cuts
        .par_windows(2)
        .all(|w| std::str::from_utf8(&bytes[w[0]..w[1]]).is_ok());
    // SAFETY: every piece is valid UTF-8 and every cut is at an ASCII byte (a character
    // boundary), so the concatenation, `bytes`, is valid UTF-8.
    valid.then(|| unsafe { std::str::from_utf8_unchecked(bytes) })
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

/// Checks predicted boxes before evaluation, naming the sample, box and field at fault:
/// at most `cfg.max_boxes_per_sample` boxes per sample, a class of `cfg`, an attribute of `cfg`
/// or "", each box listed under its own sample token, and finite score, translation, size and
/// rotation (the devkit rejects NaN only; infinities are rejected here too). Sizes must be
/// positive (the devkit asserts this only when such a box is matched). Velocities may be NaN
/// (unknown), as in the devkit, but not infinite.
pub fn validate_predictions(pred: &EvalBoxes, cfg: &DetectionConfig) -> Result<(), EvalError> {
    // Samples in parallel; the first failing sample in order is reported.
    match pred
        .samples()
        .par_iter()
        .find_map_first(|(token, boxes)| validate_sample(token, boxes, cfg).err())
    {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

fn validate_sample(token: &str, boxes: &[EvalBox], cfg: &DetectionConfig) -> Result<(), EvalError> {
    if boxes.len() > cfg.max_boxes_per_sample {
        return Err(EvalError::TooManyBoxes {
            sample_token: token.into(),
            count: boxes.len(),
            max: cfg.max_boxes_per_sample,
        });
    }
    for (index, b) in boxes.iter().enumerate() {
        let at = |field: &'static str, value: f64| EvalError::NonFinite {
            sample_token: token.into(),
            index,
            field,
            value,
        };
        if *b.sample_token != *token {
            return Err(EvalError::TokenMismatch {
                sample_token: token.into(),
                index,
                box_token: b.sample_token.to_string(),
            });
        }
        if cfg.class_index(&b.detection_name).is_none() {
            return Err(EvalError::UnknownClass {
                sample_token: token.into(),
                index,
                name: b.detection_name.to_string(),
            });
        }
        if !b.attribute_name.is_empty()
            && !cfg.attribute_names.iter().any(|a| **a == *b.attribute_name)
        {
            return Err(EvalError::UnknownAttribute {
                sample_token: token.into(),
                index,
                name: b.attribute_name.to_string(),
            });
        }
        if !b.detection_score.is_finite() {
            return Err(at("detection_score", b.detection_score));
        }
        let fields: [(&'static str, &[f64]); 3] = [
            ("translation", &b.translation),
            ("size", &b.size),
            ("rotation", &b.rotation),
        ];
        for (field, v) in fields {
            if let Some(&x) = v.iter().find(|x| !x.is_finite()) {
                return Err(at(field, x));
            }
        }
        if let Some(&x) = b.velocity.iter().find(|x| x.is_infinite()) {
            return Err(at("velocity", x));
        }
        if b.size.iter().any(|&s| s <= 0.0) {
            return Err(EvalError::NonPositiveSize {
                sample_token: token.into(),
                index,
                size: b.size,
            });
        }
    }

    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const ONE: &str = r#"{"meta": {"use_camera": false, "use_lidar": false, "use_radar": true,
        "use_map": false, "use_external": false, "note": "x"},
      "results": {"b": [], "a": [{"sample_token": "a", "translation": [1, 2, 3],
        "size": [2, 4, 1.5], "rotation": [1, 0, 0, 0], "velocity": [NaN, 0.5],
        "detection_name": "car", "detection_score": 0.5, "attribute_name": "vehicle.moving",
        "ego_translation": [0, 0, 0], "extra": "ignored"}]}}"#;

    /// Validation in pieces agrees with `std::str::from_utf8` on valid text of mixed widths
    /// (cuts fall inside characters), on every kind of damage at every offset near a cut, and
    /// on text without ASCII bytes.
    #[test]
    fn utf8_in_pieces_agrees_with_from_utf8() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let chars = ['a', '"', 'é', 'ß', '€', '中', '😀', '\n'];
        for round in 0..300 {
            let n = rng.random_range(0..200);
            let text: String = (0..n)
                .map(|_| chars[rng.random_range(0..chars.len())])
                .collect();
            let mut bytes = text.clone().into_bytes();
            if round % 3 != 0 && !bytes.is_empty() {
                let k = rng.random_range(0..bytes.len());
                bytes[k] = [0x80, 0xC0, 0xE2, 0xF0, 0xFF, b'x'][rng.random_range(0..6)];
            }
            if round % 7 == 0 {
                bytes.truncate(rng.random_range(0..=bytes.len()));
            }
            let piece = rng.random_range(1..9);
            assert_eq!(
                utf8_in_pieces(&bytes, piece),
                std::str::from_utf8(&bytes).ok(),
                "round {round}, piece {piece}"
            );
        }
        let no_ascii = "中".repeat(100);
        assert_eq!(
            utf8_in_pieces(no_ascii.as_bytes(), 4),
            Some(no_ascii.as_str())
        );
    }

    #[test]
    fn reads_python_json_in_order_with_nan() {
        let s = Submission::from_json_str(ONE, "one").unwrap();
        assert!(s.meta.use_radar && !s.meta.use_lidar);
        assert_eq!(s.meta.extra["note"], "x");
        assert_eq!(
            s.results.sample_tokens().collect::<Vec<_>>(),
            vec!["b", "a"]
        );
        let b = &s.results.get("a")[0];
        assert!(b.velocity[0].is_nan() && b.velocity[1] == 0.5);
        assert_eq!(b.num_pts, -1);
        s.validate(&DetectionConfig::truckscenes_cvpr_2024())
            .unwrap();
        // Round trip through our writer.
        let back = Submission::from_json_str(&s.to_json_string(), "back").unwrap();
        assert_eq!(
            back.results.sample_tokens().collect::<Vec<_>>(),
            vec!["b", "a"]
        );
        let c = &back.results.get("a")[0];
        assert!(c.velocity[0].is_nan());
        assert_eq!(
            (c.translation, c.detection_score),
            (b.translation, b.detection_score)
        );
    }

    #[test]
    fn structural_errors_are_typed() {
        let e = Submission::from_json_str(r#"{"results": {}}"#, "f.json").unwrap_err();
        assert!(
            matches!(e, EvalError::Json { .. }) && e.to_string().contains("meta"),
            "{e}"
        );
        let dup = r#"{"meta": {}, "results": {"a": [], "a": []}}"#;
        assert!(Submission::from_json_str(dup, "d").is_err());
        let short = ONE.replace("[1, 2, 3]", "[1, 2]");
        let e = Submission::from_json_str(&short, "s").unwrap_err();
        assert!(
            matches!(
                e,
                EvalError::BadLength {
                    field: "translation",
                    ..
                }
            ),
            "{e}"
        );
        let moved = ONE.replace(r#""sample_token": "a""#, r#""sample_token": "b""#);
        let e = Submission::from_json_str(&moved, "m").unwrap_err();
        assert!(matches!(e, EvalError::TokenMismatch { .. }), "{e}");
        let inf = ONE.replace("0.5, \"attr", "Infinity, \"attr");
        let e = Submission::from_json_str(&inf, "i").unwrap_err();
        assert!(matches!(e, EvalError::Json { .. }), "{e}");
    }

    #[test]
    fn value_errors_name_sample_and_field() {
        let cfg = DetectionConfig::truckscenes_cvpr_2024();
        let nan_score = ONE.replace("\"detection_score\": 0.5", "\"detection_score\": NaN");
        let e = Submission::from_json_str(&nan_score, "n")
            .unwrap()
            .validate(&cfg)
            .unwrap_err();
        assert!(
            matches!(
                e,
                EvalError::NonFinite {
                    field: "detection_score",
                    ..
                }
            ) && e.to_string().contains("\"a\""),
            "{e}"
        );
        let unknown = ONE.replace("\"car\"", "\"tram\"");
        let e = Submission::from_json_str(&unknown, "u")
            .unwrap()
            .validate(&cfg)
            .unwrap_err();
        assert!(matches!(e, EvalError::UnknownClass { .. }) && e.to_string().contains("tram"));
        let attr = ONE.replace("vehicle.moving", "vehicle.flying");
        let e = Submission::from_json_str(&attr, "a")
            .unwrap()
            .validate(&cfg)
            .unwrap_err();
        assert!(matches!(e, EvalError::UnknownAttribute { .. }));
        // Any known attribute is accepted for any class, as the devkit does.
        let other = ONE.replace("vehicle.moving", "pedestrian.moving");
        Submission::from_json_str(&other, "o")
            .unwrap()
            .validate(&cfg)
            .unwrap();
        let zero = ONE.replace("[2, 4, 1.5]", "[2, 0, 1.5]");
        let e = Submission::from_json_str(&zero, "z")
            .unwrap()
            .validate(&cfg)
            .unwrap_err();
        assert!(matches!(e, EvalError::NonPositiveSize { .. }));
        let no_score = ONE.replace("\"detection_score\": 0.5,", "");
        let s = Submission::from_json_str(&no_score, "ns").unwrap();
        assert_eq!(s.results.get("a")[0].detection_score, -1.0);
    }

    #[test]
    fn too_many_boxes() {
        let cfg = DetectionConfig::truckscenes_cvpr_2024();
        let mut s = Submission::new(Meta::radar_only());
        let b = EvalBox::new("a", [0.0; 3], [1.0; 3], [1.0, 0.0, 0.0, 0.0], "car");
        s.results.add_boxes("a", vec![b.clone(); 500]);
        s.validate(&cfg).unwrap();
        s.results.add_boxes("a", [b]);
        let e = s.validate(&cfg).unwrap_err();
        assert!(
            matches!(
                e,
                EvalError::TooManyBoxes {
                    count: 501,
                    max: 500,
                    ..
                }
            ),
            "{e}"
        );
    }

    /// A submission of `n` samples x 60 boxes (over 1 MiB as JSON), names varied.
    fn big(n: usize) -> Submission {
        let mut s = Submission::new(Meta::radar_only());
        for k in 0..n {
            let t = format!("{k:032x}");
            let boxes: Vec<EvalBox> = (0..60)
                .map(|j| {
                    // Binary fractions: short decimals that every parser reads back exactly.
                    let x = (k * 64 + j) as f64 / 16.0;
                    let mut b = EvalBox::new(
                        &t,
                        [x, -x, 0.5],
                        [1.0, 2.0, 1.5],
                        [1.0, 0.0, 0.0, 0.0],
                        "car",
                    );
                    b.detection_score = (j % 32) as f64 / 32.0;
                    b.velocity = if j % 7 == 0 {
                        [f64::NAN, 0.25]
                    } else {
                        [x, 0.0]
                    };
                    b.attribute_name = if j % 3 == 0 {
                        "".into()
                    } else {
                        "vehicle.moving".into()
                    };
                    b
                })
                .collect();
            s.results
                .add_boxes(&t, if k % 9 == 4 { Vec::new() } else { boxes });
        }
        s
    }

    fn same(a: &Submission, b: &Submission) {
        assert_eq!(a.meta, b.meta);
        assert_eq!(
            a.results.sample_tokens().collect::<Vec<_>>(),
            b.results.sample_tokens().collect::<Vec<_>>()
        );
        for ((_, x), (_, y)) in a.results.iter().zip(b.results.iter()) {
            assert_eq!(x.len(), y.len());
            for (p, q) in x.iter().zip(y) {
                // NaN-aware equality of every field.
                assert_eq!(format!("{p:?}"), format!("{q:?}"));
            }
        }
    }

    fn whole(text: &str) -> Submission {
        let parsed = parse_whole(text, "t").unwrap();
        let mut results = EvalBoxes::new();
        for sample in parsed.results {
            let (token, boxes) = sample.unwrap();
            results.add_boxes(&token, boxes);
        }
        Submission {
            meta: parsed.meta,
            results,
        }
    }

    #[test]
    fn parallel_parse_equals_the_whole_parse() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            let sub = big(150);
            // Our writer (NaN literals, a line per sample) and Python's compact separators.
            let ours = sub.to_json_string();
            assert!(ours.len() > PARALLEL_MIN_BYTES);
            let compact = ours.replace(",\n\"", ",\"").replace(", ", ",").replace(": ", ":");
            for text in [&ours, &compact] {
                let nan_free = text.replace("NaN", "0.5");
                assert!(parse_in_parallel(&nan_free).is_some(), "fast path taken");
                let fast = Submission::from_json_str(&nan_free, "t").unwrap();
                same(&fast, &whole(&nan_free));
                // With NaN: the literal mapping, then the fast path on the mapped text.
                let fast = Submission::from_json_str(text, "t").unwrap();
                same(&fast, &sub);
            }
            // Cut candidates inside strings (`"x}],"`) and inside boxes (an extra field holding
            // objects), and `results` not last: the cut runs fail to parse and the whole parse
            // takes over, with the same result.
            let tricky = ours.replace(
                "\"vehicle.moving\"}",
                "\"vehicle.moving\", \"note\": \"x}],\", \"q\": \"}], \\\"y\\\": [\", \"extra\": [{\"a\": 1}], \"more\": [1]}",
            );
            let fast = Submission::from_json_str(&tricky, "t").unwrap();
            same(&fast, &whole(&tricky));
            same(&fast, &sub);
            let results_first = format!(
                "{{\"results\": {}, \"meta\": {{\"use_radar\": true}}}}",
                &compact[compact.find("\"results\":").unwrap() + 10..compact.len() - 2]
            );
            assert!(parse_in_parallel(&results_first).is_none());
            same(&Submission::from_json_str(&results_first, "t").unwrap(), &sub);
            // A sample repeated in two runs: the error of the whole parse.
            let a = big(150).to_json_string();
            let dup = a.replacen(&format!("{:032x}", 149), &format!("{:032x}", 0), 62);
            let e = Submission::from_json_str(&dup, "d").unwrap_err();
            assert!(matches!(e, EvalError::Json { .. }) && e.to_string().contains("duplicate key"), "{e}");
            // Separators that are not JSON whitespace (a form feed) are rejected as the whole
            // parse rejects them; a trailing comma too.
            let ff = ours.replace(",\n\"", ",\u{c}\n\"");
            assert!(matches!(Submission::from_json_str(&ff, "f"), Err(EvalError::Json { .. })));
            let trailing = format!("{}, }}}}", ours.trim_end().strip_suffix("}}").unwrap());
            assert!(matches!(Submission::from_json_str(&trailing, "t"), Err(EvalError::Json { .. })));
            // Box errors found in several runs: the first in file order is reported.
            let bad_len = |t: &str, k: usize| {
                let key = format!("\"{k:032x}\": [{{\"sample_token\": \"{k:032x}\", \"translation\": [");
                let at = t.find(&key).unwrap() + key.len();
                format!("{}0.0, {}", &t[..at], &t[at..])
            };
            let two = bad_len(&bad_len(&ours, 140), 20);
            match Submission::from_json_str(&two, "l") {
                Err(EvalError::BadLength { sample_token, .. }) => {
                    assert_eq!(sample_token, format!("{:032x}", 20))
                }
                other => panic!("{other:?}"),
            }
            // A malformed box deep in the file: the whole parse's line and column.
            let needle = "\"size\": [1.0, 2.0, 1.5]";
            let (at, _) = ours.match_indices(needle).nth(5000).unwrap();
            let bad = format!("{}\"size\": [1.0, 2.0,, 1.5]{}", &ours[..at], &ours[at + needle.len()..]);
            let e = Submission::from_json_str(&bad, "b").unwrap_err();
            assert!(matches!(e, EvalError::Json { line, .. } if line > 80), "{e}");
        });
    }

    /// The hand-written run reader gives the serde reader's result wherever it answers, and
    /// declines (so that serde answers) on everything it does not handle.
    #[test]
    fn fast_reader_equals_serde_reader() {
        let bx = |extra: &str| {
            format!(
                "{{\"sample_token\": \"a\", \"translation\": [1, -2.5e3, 3.25], \"size\": [2, 4, 1.5], \
                 \"rotation\": [1, 0, 0, -0.0], \"velocity\": [0.1, 0.5], \"detection_name\": \"car\", \
                 \"detection_score\": 0.5, \"attribute_name\": \"vehicle.moving\"{extra}}}"
            )
        };
        let debug = |r: Option<Vec<(String, Converted)>>| format!("{r:?}");
        let runs = [
            format!("\"a\": [{}]", bx("")),
            format!(
                "\"a\": [{}, {}], \"b\": []",
                bx(""),
                bx(", \"num_pts\": 7.9")
            ),
            format!("\"a\":[{}],\"b\":[ ]", bx(", \"visibility\": 1")),
            format!(
                "\"a\": [{}]",
                bx(", \"visibility\": 1.0, \"num_pts\": null")
            ),
            format!("\"a\": [{}]", bx(", \"visibility\": true")),
            format!("\"a\": [{}]", bx(", \"visibility\": 2")),
            format!("\"a\": [{}]", bx(", \"visibility\": null")),
            format!("\"a\": [{}]", bx(", \"visibility\": \"1\"")),
            format!(
                "\"a\": [{}]",
                bx(", \"extra\": {\"x\": [1, {\"y\": null}, true, \"s\"], \"z\": -1e-7}")
            ),
            format!("\"a\": [{}]", bx(", \"extra\": 1e999")),
            format!("\"a\": [{}]", bx(", \"translation\": [1, 2, 3]")),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"detection_score\": 0.5, ", "")
            ),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"attribute_name\": \"vehicle.moving\"", "\"num_pts\": -3")
            ),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"detection_name\": \"car\", ", "")
            ),
            format!("\"a\": [{}]", bx("").replace("0.5, \"attr", "null, \"attr")),
            format!(
                "\"a\": [{}]",
                bx("").replace("[0.1, 0.5]", "[null, 0.5, 7]")
            ),
            format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[]")),
            format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[0.1,]")),
            format!(
                "\"a\": [{}]",
                bx("").replace("[0.1, 0.5]", "[0.1, \"0.5\"]")
            ),
            format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[01, 0.5]")),
            format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[1e400, 0.5]")),
            format!("\"a\": [{}]", bx("").replace("\"car\"", "\"c\\u0061r\"")),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"sample_token\": \"a\"", "\"sample_t\\u006fken\": \"a\"")
            ),
            format!("\"\\u0061\": [{}]", bx("")),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"sample_token\": \"a\"", "\"sample_token\": \"b\"")
            ),
            format!(
                "\"a\": [{}, {}]",
                bx("").replace("[2, 4, 1.5]", "[2, 4]"),
                bx("").replace("[1, 0, 0, -0.0]", "[1]")
            ),
            format!(
                "\"a\": [{}, {}]",
                bx("").replace("[2, 4, 1.5]", "[2, 4]"),
                bx("").replace("[1, 0, 0, -0.0]", "[1,,]")
            ),
            format!("\"a\": [{}]", bx("").replace("\"car\"", "\"ca\u{1}r\"")),
            format!(
                "\"a\": [{}]",
                bx("").replace("\"car\"", "\"c\u{e4}r \u{1F69A}\"")
            ),
            format!("\"a\": [{}],", bx("")),
            format!("\"a\": [{}] x", bx("")),
            format!("\"a\": [{},]", bx("")),
            format!("\"a\": [{}]", bx("").replace("}", ",}")),
            format!(
                "\"a\" : [ {} ] , \"b\" :\n\t[]\r\n",
                bx("").replace(", ", " ,\n ")
            ),
            String::new(),
            "  ".into(),
        ];
        let mut answered = 0;
        for run in &runs {
            let serde = parse_members_serde(run);
            if let Some(fast) = super::super::submission_fast::parse_members(run) {
                answered += 1;
                assert_eq!(debug(Some(fast)), debug(serde), "{run}");
            }
        }
        assert!(answered >= 15, "{answered}");
        // Python's NaN where a value goes: as the serde path reads it after the literal
        // mapping; `Infinity` is left to that path, which rejects it.
        for (nan, null) in [
            ("[NaN, 0.5]", "[null, 0.5]"),
            ("\"detection_score\": 0.5", "\"detection_score\": NaN"),
        ] {
            let run = format!(
                "\"a\": [{}]",
                bx(", \"num_pts\": NaN, \"visibility\": NaN").replace(nan, null)
            );
            let text = format!("{{\"meta\": {{}}, \"results\": {{{run}}}}}");
            let mapped = python_literals_to_json(&text).into_owned();
            let fast = super::super::submission_fast::parse_members(&run).expect("answered");
            let serde =
                parse_members_serde(&mapped[mapped.find("\"a\"").unwrap()..mapped.len() - 2]);
            assert_eq!(debug(Some(fast)), debug(serde));
            same(
                &Submission::from_json_str(&text, "t").unwrap(),
                &whole(&text),
            );
        }
        let inf = format!(
            "\"a\": [{}]",
            bx("").replace("[0.1, 0.5]", "[Infinity, 0.5]")
        );
        assert!(super::super::submission_fast::parse_members(&inf).is_none());
        // Whole files: the same submission or the same error as the serde reader alone.
        for run in &runs {
            let text = format!("{{\"meta\": {{\"use_radar\": true}}, \"results\": {{{run}}}}}");
            let ours = Submission::from_json_str(&text, "t");
            let serde = parse_whole(&text, "t").and_then(|parsed| {
                let mut results = EvalBoxes::new();
                for c in parsed.results {
                    let (token, boxes) = c?;
                    results.add_boxes_vec(token, boxes);
                }
                Ok(Submission {
                    meta: parsed.meta,
                    results,
                })
            });
            match (ours, serde) {
                (Ok(a), Ok(b)) => same(&a, &b),
                (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "{run}"),
                (a, b) => panic!("{run}: {a:?} vs {b:?}"),
            }
        }
    }
}
