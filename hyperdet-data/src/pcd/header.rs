//! The PCD v0.7 header: `VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS DATA`.

use super::PcdError;
use std::path::PathBuf;

/// A scalar type: `TYPE` letter (F, I, U) and `SIZE` in bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarKind {
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
    F32,
    F64,
}

impl ScalarKind {
    /// From a header `TYPE` letter and `SIZE`.
    pub fn from_type_size(ty: &str, size: usize) -> Option<Self> {
        Some(match (ty, size) {
            ("I", 1) => Self::I8,
            ("I", 2) => Self::I16,
            ("I", 4) => Self::I32,
            ("I", 8) => Self::I64,
            ("U", 1) => Self::U8,
            ("U", 2) => Self::U16,
            ("U", 4) => Self::U32,
            ("U", 8) => Self::U64,
            ("F", 4) => Self::F32,
            ("F", 8) => Self::F64,
            _ => return None,
        })
    }

    /// Bytes per value.
    pub fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }

    /// The header `TYPE` letter.
    pub fn type_letter(self) -> char {
        match self {
            Self::I8 | Self::I16 | Self::I32 | Self::I64 => 'I',
            Self::U8 | Self::U16 | Self::U32 | Self::U64 => 'U',
            Self::F32 | Self::F64 => 'F',
        }
    }
}

/// One declared field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: String,
    pub kind: ScalarKind,
    pub count: usize,
}

/// The `DATA` encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataEncoding {
    Ascii,
    Binary,
    BinaryCompressed,
}

impl DataEncoding {
    /// The header keyword.
    pub fn keyword(self) -> &'static str {
        match self {
            Self::Ascii => "ascii",
            Self::Binary => "binary",
            Self::BinaryCompressed => "binary_compressed",
        }
    }
}

/// A parsed header.
#[derive(Debug, Clone, PartialEq)]
pub struct PcdHeader {
    pub version: String,
    pub fields: Vec<FieldSpec>,
    pub width: usize,
    pub height: usize,
    pub viewpoint: [f64; 7],
    pub points: usize,
    pub data: DataEncoding,
}

impl PcdHeader {
    /// Bytes per point in the binary layouts.
    pub fn point_size(&self) -> usize {
        self.fields.iter().map(|f| f.kind.size() * f.count).sum()
    }
}

/// Longest header we accept; real headers are a few hundred bytes.
const MAX_HEADER_BYTES: usize = 64 * 1024;
/// Most fields we accept in one file.
const MAX_FIELDS: usize = 1024;

/// Parses the header at the start of `bytes`; returns it with the offset of the first data byte.
pub(crate) fn parse_header(bytes: &[u8]) -> Result<(PcdHeader, usize), PcdError> {
    let err = |line: usize, reason: String| PcdError::Header {
        path: PathBuf::new(),
        line,
        reason,
    };
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut version = None;
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let mut width = None;
    let mut height = None;
    let mut viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
    let mut points = None;
    loop {
        if pos >= bytes.len() {
            return Err(PcdError::Truncated {
                path: PathBuf::new(),
                reason: format!("file ends inside the header after {line_no} lines (no DATA line)"),
            });
        }
        if pos > MAX_HEADER_BYTES {
            return Err(err(
                line_no,
                format!("no DATA line in the first {MAX_HEADER_BYTES} bytes"),
            ));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e);
        let line_end = end.unwrap_or(bytes.len());
        let raw = &bytes[pos..line_end];
        pos = end.map(|e| e + 1).unwrap_or(bytes.len());
        line_no += 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| err(line_no, "header line is not valid UTF-8".into()))?
            .trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let key = words.next().unwrap_or_default();
        let rest: Vec<&str> = words.collect();
        let parse_usizes = |rest: &[&str], what: &str| -> Result<Vec<usize>, PcdError> {
            rest.iter()
                .map(|w| {
                    w.parse::<usize>().map_err(|_| {
                        err(
                            line_no,
                            format!("{what}: {w:?} is not a non-negative integer"),
                        )
                    })
                })
                .collect()
        };
        let one_usize = |rest: &[&str], what: &str| -> Result<usize, PcdError> {
            match rest {
                [w] => w.parse::<usize>().map_err(|_| {
                    err(
                        line_no,
                        format!("{what}: {w:?} is not a non-negative integer"),
                    )
                }),
                _ => Err(err(
                    line_no,
                    format!("{what} takes one value, found {}", rest.len()),
                )),
            }
        };
        match key.to_ascii_uppercase().as_str() {
            "VERSION" => version = Some(rest.join(" ")),
            "FIELDS" | "COLUMNS" => {
                if rest.is_empty() || rest.len() > MAX_FIELDS {
                    return Err(err(line_no, format!("FIELDS lists {} names", rest.len())));
                }
                names = Some(rest.iter().map(|s| s.to_string()).collect());
            }
            "SIZE" => sizes = Some(parse_usizes(&rest, "SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect()),
            "COUNT" => counts = Some(parse_usizes(&rest, "COUNT")?),
            "WIDTH" => width = Some(one_usize(&rest, "WIDTH")?),
            "HEIGHT" => height = Some(one_usize(&rest, "HEIGHT")?),
            "POINTS" => points = Some(one_usize(&rest, "POINTS")?),
            "VIEWPOINT" => {
                if rest.len() != 7 {
                    return Err(err(
                        line_no,
                        format!("VIEWPOINT takes 7 values, found {}", rest.len()),
                    ));
                }
                for (slot, w) in viewpoint.iter_mut().zip(&rest) {
                    *slot = w
                        .parse::<f64>()
                        .map_err(|_| err(line_no, format!("VIEWPOINT: {w:?} is not a number")))?;
                }
            }
            "DATA" => {
                let enc = rest.first().copied().unwrap_or_default();
                let data = match enc.to_ascii_lowercase().as_str() {
                    "ascii" => DataEncoding::Ascii,
                    "binary" => DataEncoding::Binary,
                    "binary_compressed" => DataEncoding::BinaryCompressed,
                    _ => {
                        return Err(PcdError::UnsupportedData {
                            path: PathBuf::new(),
                            encoding: enc.to_string(),
                        });
                    }
                };
                let header = assemble(
                    line_no, version, names, sizes, types, counts, width, height, viewpoint,
                    points, data,
                )?;
                return Ok((header, pos));
            }
            other => return Err(err(line_no, format!("unknown header keyword {other:?}"))),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn assemble(
    line_no: usize,
    version: Option<String>,
    names: Option<Vec<String>>,
    sizes: Option<Vec<usize>>,
    types: Option<Vec<String>>,
    counts: Option<Vec<usize>>,
    width: Option<usize>,
    height: Option<usize>,
    viewpoint: [f64; 7],
    points: Option<usize>,
    data: DataEncoding,
) -> Result<PcdHeader, PcdError> {
    let err = |reason: String| PcdError::Header {
        path: PathBuf::new(),
        line: line_no,
        reason,
    };
    let names = names.ok_or_else(|| err("missing FIELDS line".into()))?;
    let sizes = sizes.ok_or_else(|| err("missing SIZE line".into()))?;
    let types = types.ok_or_else(|| err("missing TYPE line".into()))?;
    let n = names.len();
    let counts = counts.unwrap_or_else(|| vec![1; n]);
    if sizes.len() != n || types.len() != n || counts.len() != n {
        return Err(err(format!(
            "FIELDS has {n} names but SIZE has {}, TYPE {}, COUNT {}",
            sizes.len(),
            types.len(),
            counts.len()
        )));
    }
    let mut fields = Vec::with_capacity(n);
    for i in 0..n {
        let kind = ScalarKind::from_type_size(&types[i], sizes[i]).ok_or_else(|| {
            err(format!(
                "field {:?}: unsupported TYPE {} with SIZE {}",
                names[i], types[i], sizes[i]
            ))
        })?;
        if counts[i] == 0 || counts[i] > 1 << 20 {
            return Err(err(format!(
                "field {:?}: COUNT {} out of range",
                names[i], counts[i]
            )));
        }
        fields.push(FieldSpec {
            name: names[i].clone(),
            kind,
            count: counts[i],
        });
    }
    let width = width.ok_or_else(|| err("missing WIDTH line".into()))?;
    let height = height.unwrap_or(1);
    let total = width
        .checked_mul(height)
        .ok_or_else(|| err("WIDTH x HEIGHT overflows".into()))?;
    let points = points.unwrap_or(total);
    if points != total {
        return Err(err(format!(
            "POINTS {points} differs from WIDTH {width} x HEIGHT {height}"
        )));
    }
    let header = PcdHeader {
        version: version.unwrap_or_else(|| "0.7".into()),
        fields,
        width,
        height,
        viewpoint,
        points,
        data,
    };
    if header.point_size().checked_mul(points).is_none() {
        return Err(err("POINTS x point size overflows".into()));
    }
    Ok(header)
}
