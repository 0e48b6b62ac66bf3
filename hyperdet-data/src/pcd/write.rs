//! Encoding a [`PointTable`] in any of the three PCD encodings.

use super::header::DataEncoding;
use super::{ColumnData, PcdError, PointTable, for_each_column};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Writes `table` to `path` atomically (temporary file, then rename).
pub fn write_pcd(path: &Path, table: &PointTable, encoding: DataEncoding) -> Result<(), PcdError> {
    let bytes = encode_pcd(table, encoding).map_err(|e| e.with_path(path))?;
    crate::atomic::write_atomic(path, &bytes).map_err(|source| PcdError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Encodes `table` as a complete PCD v0.7 file.
pub fn encode_pcd(table: &PointTable, encoding: DataEncoding) -> Result<Vec<u8>, PcdError> {
    table.check_consistent()?;
    for c in &table.columns {
        if c.name.is_empty() || c.name.chars().any(char::is_whitespace) {
            return Err(PcdError::Field {
                path: PathBuf::new(),
                field: c.name.clone(),
                reason: "field names must be non-empty and free of whitespace".into(),
            });
        }
    }
    let mut head = String::new();
    let join = |f: &dyn Fn(&super::Column) -> String| {
        table.columns.iter().map(f).collect::<Vec<_>>().join(" ")
    };
    let _ = writeln!(head, "# .PCD v0.7 - Point Cloud Data file format");
    let _ = writeln!(head, "VERSION 0.7");
    let _ = writeln!(head, "FIELDS {}", join(&|c| c.name.clone()));
    let _ = writeln!(head, "SIZE {}", join(&|c| c.data.kind().size().to_string()));
    let _ = writeln!(
        head,
        "TYPE {}",
        join(&|c| c.data.kind().type_letter().to_string())
    );
    let _ = writeln!(head, "COUNT {}", join(&|c| c.count.to_string()));
    let _ = writeln!(head, "WIDTH {}", table.width);
    let _ = writeln!(head, "HEIGHT {}", table.height);
    let vp = table
        .viewpoint
        .iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(" ");
    let _ = writeln!(head, "VIEWPOINT {vp}");
    let _ = writeln!(head, "POINTS {}", table.len());
    let _ = writeln!(head, "DATA {}", encoding.keyword());
    let mut out = head.into_bytes();
    let n = table.len();
    match encoding {
        DataEncoding::Ascii => {
            let mut s = String::with_capacity(n * table.columns.len() * 8);
            for i in 0..n {
                let mut first = true;
                for c in &table.columns {
                    for k in 0..c.count {
                        if !first {
                            s.push(' ');
                        }
                        first = false;
                        let j = i * c.count + k;
                        for_each_column!(&c.data, v => { let _ = write!(s, "{}", v[j]); });
                    }
                }
                s.push('\n');
            }
            out.extend_from_slice(s.as_bytes());
        }
        DataEncoding::Binary => {
            let widths: Vec<usize> = table
                .columns
                .iter()
                .map(|c| c.data.kind().size() * c.count)
                .collect();
            let cols: Vec<Vec<u8>> = table
                .columns
                .iter()
                .map(|c| column_le_bytes(&c.data))
                .collect();
            out.reserve(n * widths.iter().sum::<usize>());
            for i in 0..n {
                for (w, col) in widths.iter().zip(&cols) {
                    out.extend_from_slice(&col[i * w..(i + 1) * w]);
                }
            }
        }
        DataEncoding::BinaryCompressed => {
            let mut raw = Vec::new();
            for c in &table.columns {
                raw.extend_from_slice(&column_le_bytes(&c.data));
            }
            let packed = lzf_compress(&raw);
            let too_big = |what: &str| PcdError::Field {
                path: PathBuf::new(),
                field: String::new(),
                reason: format!("{what} exceeds the 4 GiB limit of binary_compressed"),
            };
            let clen = u32::try_from(packed.len()).map_err(|_| too_big("compressed size"))?;
            let ulen = u32::try_from(raw.len()).map_err(|_| too_big("uncompressed size"))?;
            out.extend_from_slice(&clen.to_le_bytes());
            out.extend_from_slice(&ulen.to_le_bytes());
            out.extend_from_slice(&packed);
        }
    }
    Ok(out)
}

fn column_le_bytes(d: &ColumnData) -> Vec<u8> {
    for_each_column!(d, v => v.iter().flat_map(|x| x.to_le_bytes()).collect())
}

/// LZF-compresses `raw` (`super::lzf_stream`; incompressible input is stored as literal
/// runs, still a valid stream).
fn lzf_compress(raw: &[u8]) -> Vec<u8> {
    super::lzf_stream::compress(raw)
}
