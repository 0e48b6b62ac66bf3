//! Decoding the three PCD encodings into a [`PointTable`].

use super::header::{DataEncoding, FieldSpec, PcdHeader, ScalarKind, parse_header};
use super::{Column, ColumnData, PcdError, PointTable};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Reads and decodes the PCD file at `path`.
pub fn read_pcd(path: &Path) -> Result<PointTable, PcdError> {
    let bytes = std::fs::read(path).map_err(|source| PcdError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_pcd(&bytes).map_err(|e| e.with_path(path))
}

/// Decodes a PCD file held in memory (errors carry an empty path; [`read_pcd`] fills it).
pub fn parse_pcd(bytes: &[u8]) -> Result<PointTable, PcdError> {
    let (header, offset) = parse_header(bytes)?;
    let body = &bytes[offset..];
    let columns = match header.data {
        DataEncoding::Ascii => decode_ascii(&header, body)?,
        DataEncoding::Binary => decode_binary(&header, body)?,
        DataEncoding::BinaryCompressed => decode_compressed(&header, body)?,
    };
    Ok(PointTable {
        width: header.width,
        height: header.height,
        viewpoint: header.viewpoint,
        columns,
    })
}

fn truncated(reason: String) -> PcdError {
    PcdError::Truncated {
        path: PathBuf::new(),
        reason,
    }
}

fn decode_binary(h: &PcdHeader, body: &[u8]) -> Result<Vec<Column>, PcdError> {
    let ps = h.point_size();
    let need = ps * h.points;
    if body.len() < need {
        return Err(truncated(format!(
            "binary data holds {} bytes, header needs {} points x {ps} bytes = {need}",
            body.len(),
            h.points
        )));
    }
    let body = &body[..need];
    let mut offsets = Vec::with_capacity(h.fields.len());
    let mut off = 0;
    for f in &h.fields {
        offsets.push(off);
        off += f.kind.size() * f.count;
    }
    Ok(h.fields
        .par_iter()
        .zip(offsets.par_iter())
        .map(|(f, &field_off)| {
            let width = f.kind.size() * f.count;
            // Gather this field's bytes point by point into one contiguous buffer, then decode.
            let mut raw = Vec::with_capacity(width * h.points);
            if ps > 0 {
                for rec in body.chunks_exact(ps) {
                    raw.extend_from_slice(&rec[field_off..field_off + width]);
                }
            }
            column_from_le(f, &raw)
        })
        .collect())
}

fn decode_compressed(h: &PcdHeader, body: &[u8]) -> Result<Vec<Column>, PcdError> {
    if body.len() < 8 {
        return Err(truncated(format!(
            "binary_compressed data holds {} bytes, the size words need 8",
            body.len()
        )));
    }
    let compressed = u32::from_le_bytes(body[0..4].try_into().expect("4 bytes")) as usize;
    let uncompressed = u32::from_le_bytes(body[4..8].try_into().expect("4 bytes")) as usize;
    let need = h.point_size() * h.points;
    if uncompressed != need {
        return Err(PcdError::Corrupt {
            path: PathBuf::new(),
            reason: format!(
                "uncompressed size {uncompressed} differs from {} points x {} bytes = {need}",
                h.points,
                h.point_size()
            ),
        });
    }
    let payload = &body[8..];
    if payload.len() < compressed {
        return Err(truncated(format!(
            "compressed payload holds {} bytes, header word says {compressed}",
            payload.len()
        )));
    }
    let raw = if need == 0 {
        Vec::new()
    } else {
        let out = super::lzf_stream::decompress(&payload[..compressed], need).map_err(|e| {
            PcdError::Corrupt {
                path: PathBuf::new(),
                reason: format!("LZF decompression failed: {e}"),
            }
        })?;
        if out.len() != need {
            return Err(PcdError::Corrupt {
                path: PathBuf::new(),
                reason: format!("LZF stream decodes to {} bytes, expected {need}", out.len()),
            });
        }
        out
    };
    // Column-major: each field's values for all points, fields in header order.
    let mut starts = Vec::with_capacity(h.fields.len());
    let mut off = 0;
    for f in &h.fields {
        starts.push(off);
        off += f.kind.size() * f.count * h.points;
    }
    Ok(h.fields
        .par_iter()
        .zip(starts.par_iter())
        .map(|(f, &s)| column_from_le(f, &raw[s..s + f.kind.size() * f.count * h.points]))
        .collect())
}

macro_rules! le_vec {
    ($raw:expr, $t:ty) => {
        $raw.chunks_exact(std::mem::size_of::<$t>())
            .map(|c| <$t>::from_le_bytes(c.try_into().expect("exact chunk")))
            .collect::<Vec<$t>>()
    };
}

fn column_from_le(f: &FieldSpec, raw: &[u8]) -> Column {
    let data = match f.kind {
        ScalarKind::I8 => ColumnData::I8(raw.iter().map(|&b| b as i8).collect()),
        ScalarKind::U8 => ColumnData::U8(raw.to_vec()),
        ScalarKind::I16 => ColumnData::I16(le_vec!(raw, i16)),
        ScalarKind::U16 => ColumnData::U16(le_vec!(raw, u16)),
        ScalarKind::I32 => ColumnData::I32(le_vec!(raw, i32)),
        ScalarKind::U32 => ColumnData::U32(le_vec!(raw, u32)),
        ScalarKind::I64 => ColumnData::I64(le_vec!(raw, i64)),
        ScalarKind::U64 => ColumnData::U64(le_vec!(raw, u64)),
        ScalarKind::F32 => ColumnData::F32(le_vec!(raw, f32)),
        ScalarKind::F64 => ColumnData::F64(le_vec!(raw, f64)),
    };
    Column {
        name: f.name.clone(),
        count: f.count,
        data,
    }
}

fn empty_column(f: &FieldSpec, cap: usize) -> ColumnData {
    match f.kind {
        ScalarKind::I8 => ColumnData::I8(Vec::with_capacity(cap)),
        ScalarKind::I16 => ColumnData::I16(Vec::with_capacity(cap)),
        ScalarKind::I32 => ColumnData::I32(Vec::with_capacity(cap)),
        ScalarKind::I64 => ColumnData::I64(Vec::with_capacity(cap)),
        ScalarKind::U8 => ColumnData::U8(Vec::with_capacity(cap)),
        ScalarKind::U16 => ColumnData::U16(Vec::with_capacity(cap)),
        ScalarKind::U32 => ColumnData::U32(Vec::with_capacity(cap)),
        ScalarKind::U64 => ColumnData::U64(Vec::with_capacity(cap)),
        ScalarKind::F32 => ColumnData::F32(Vec::with_capacity(cap)),
        ScalarKind::F64 => ColumnData::F64(Vec::with_capacity(cap)),
    }
}

fn push_token(col: &mut ColumnData, tok: &str) -> Result<(), String> {
    fn int<T: std::str::FromStr>(tok: &str) -> Result<T, String> {
        tok.parse::<T>().or_else(|_| {
            // Some writers print integers as "3.0" or in exponent form.
            match tok.parse::<f64>() {
                Ok(v) if v.fract() == 0.0 => format!("{v:.0}")
                    .parse::<T>()
                    .map_err(|_| format!("{tok:?} out of range")),
                _ => Err(format!("{tok:?} is not an integer")),
            }
        })
    }
    fn float(tok: &str) -> Result<f64, String> {
        tok.parse::<f64>()
            .map_err(|_| format!("{tok:?} is not a number"))
    }
    match col {
        ColumnData::I8(v) => v.push(int(tok)?),
        ColumnData::I16(v) => v.push(int(tok)?),
        ColumnData::I32(v) => v.push(int(tok)?),
        ColumnData::I64(v) => v.push(int(tok)?),
        ColumnData::U8(v) => v.push(int(tok)?),
        ColumnData::U16(v) => v.push(int(tok)?),
        ColumnData::U32(v) => v.push(int(tok)?),
        ColumnData::U64(v) => v.push(int(tok)?),
        ColumnData::F32(v) => v.push(float(tok)? as f32),
        ColumnData::F64(v) => v.push(float(tok)?),
    }
    Ok(())
}

fn decode_ascii(h: &PcdHeader, body: &[u8]) -> Result<Vec<Column>, PcdError> {
    let text = std::str::from_utf8(body).map_err(|e| PcdError::Corrupt {
        path: PathBuf::new(),
        reason: format!("ascii data is not valid UTF-8 at byte {}", e.valid_up_to()),
    })?;
    // Cap the pre-allocation by what the text can hold (two bytes per value at least).
    let cap_points = h.points.min(text.len() / 2 + 1);
    let mut cols: Vec<ColumnData> = h
        .fields
        .iter()
        .map(|f| empty_column(f, cap_points * f.count))
        .collect();
    let per_point: usize = h.fields.iter().map(|f| f.count).sum();
    let mut seen = 0usize;
    for (line_idx, line) in text.lines().enumerate() {
        if seen == h.points {
            break;
        }
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let ascii_err = |reason: String| PcdError::Ascii {
            path: PathBuf::new(),
            line: line_idx + 1,
            reason,
        };
        let mut toks = line.split_whitespace();
        for (f, col) in h.fields.iter().zip(cols.iter_mut()) {
            for _ in 0..f.count {
                let tok = toks.next().ok_or_else(|| {
                    ascii_err(format!(
                        "point {seen} has fewer than {per_point} values (field {:?} missing)",
                        f.name
                    ))
                })?;
                push_token(col, tok).map_err(|r| ascii_err(format!("field {:?}: {r}", f.name)))?;
            }
        }
        if toks.next().is_some() {
            return Err(ascii_err(format!(
                "point {seen} has more than {per_point} values"
            )));
        }
        seen += 1;
    }
    if seen < h.points {
        return Err(truncated(format!(
            "ascii data holds {seen} points, header says {}",
            h.points
        )));
    }
    // Every writer ends a point line with a newline; a file that stops right after the last
    // value may have been cut inside it (a shortened number still parses).
    if h.points > 0 && last_point_ends_file(text) {
        return Err(truncated(
            "ascii data ends inside the last point line (no final newline)".into(),
        ));
    }
    Ok(h.fields
        .iter()
        .zip(cols)
        .map(|(f, data)| Column {
            name: f.name.clone(),
            count: f.count,
            data,
        })
        .collect())
}

/// Whether the last non-blank line of `text` is not followed by a newline.
fn last_point_ends_file(text: &str) -> bool {
    let t = text.trim_end_matches([' ', '\t', '\r']);
    !t.is_empty() && !t.ends_with('\n')
}
