//! The serde reader of a submission: the raw schema as the devkits read it (required and
//! defaulted fields, Python's `NaN`), the conversion of each sample to [`EvalBox`]es with its
//! token and array lengths checked, and the reader of a run of `results` members that the
//! parallel path ([`super::parallel`]) falls back to where the hand-written one
//! ([`super::fast`]) declines.

use super::super::boxes::EvalBox;
use super::super::error::EvalError;
use super::meta::Meta;
use rayon::prelude::*;
use serde::Deserialize;
use std::borrow::Cow;

#[derive(Deserialize)]
pub(super) struct RawSubmission {
    pub(super) meta: Meta,
    #[serde(with = "super::super::ordered_map")]
    pub(super) results: Vec<(String, Vec<RawBox>)>,
}

/// A number or `null` (our reading of Python's `NaN`).
type Num = Option<f64>;

#[derive(Deserialize)]
pub(super) struct RawBox {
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
pub(super) fn python_literals_to_json(text: &str) -> Cow<'_, str> {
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
pub(super) struct ParsedSubmission {
    pub(super) meta: Meta,
    pub(super) results: Vec<Converted>,
}

impl ParsedSubmission {
    /// Converts the samples of a raw parse, in parallel.
    pub(super) fn from_raw(raw: RawSubmission) -> Self {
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

/// JSON's insignificant whitespace (RFC 8259; serde_json's set).
pub(super) fn is_json_ws(c: u8) -> bool {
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
pub(super) fn parse_members_serde(run: &str) -> Option<Vec<(String, Converted)>> {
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
