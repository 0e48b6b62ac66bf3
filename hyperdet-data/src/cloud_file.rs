//! A compact, versioned binary file for [`HyperCloud`]s (the refinement cache and the stage
//! caches after it), written atomically and checked on read.
//!
//! Layout, little-endian:
//! `b"HDCL"`, format version `u32`, header length `u32`, header (JSON: timestamp, channels,
//! sweeps, point count, and a free-form `meta` object), then the points as columns —
//! `x y z rcs v_d dt` as f32 each, `sweep` as u32, `origin` as u8 — and finally an FNV-1a 64
//! checksum of everything before it. A truncated, corrupt or foreign file is an error naming
//! the file, never a panic.

use crate::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use crate::geometry::pose_from;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 4] = b"HDCL";
/// Bumped whenever the layout changes; older files are rejected, not misread.
pub const FORMAT_VERSION: u32 = 1;

/// Why a cloud file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CloudFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a HyperDet cloud file (bad magic)")]
    BadMagic { path: PathBuf },
    #[error("{path}: cloud file format version {found}, this build reads {FORMAT_VERSION}")]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: truncated ({len} bytes, expected {expected})")]
    Truncated {
        path: PathBuf,
        len: usize,
        expected: usize,
    },
    #[error("{path}: checksum mismatch (corrupt file)")]
    Checksum { path: PathBuf },
    #[error("{path}: invalid content: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    timestamp: i64,
    channels: Vec<String>,
    sweeps: Vec<SweepRecord>,
    points: usize,
    meta: serde_json::Value,
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepRecord {
    channel: u8,
    timestamp: i64,
    dt: f32,
    translation: [f64; 3],
    rotation: [f64; 4],
    velocity: [f64; 3],
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Serialises a cloud with `meta` (any JSON, e.g. the sample token and config key).
pub fn encode(cloud: &HyperCloud, meta: &serde_json::Value) -> Vec<u8> {
    let header = Header {
        timestamp: cloud.timestamp,
        channels: cloud.channels.clone(),
        sweeps: cloud
            .sweeps
            .iter()
            .map(|s| SweepRecord {
                channel: s.channel,
                timestamp: s.timestamp,
                dt: s.dt,
                translation: s.key_from_sensor.translation.vector.into(),
                rotation: crate::geometry::quat_to_wxyz(&s.key_from_sensor.rotation),
                velocity: s.velocity,
            })
            .collect(),
        points: cloud.points.len(),
        meta: meta.clone(),
    };
    let h = serde_json::to_vec(&header).expect("header serialises");
    let n = cloud.points.len();
    let mut out = Vec::with_capacity(16 + h.len() + n * 29 + 8);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    let cols: [fn(&HyperPoint) -> f32; 6] = [
        |p| p.xyz[0],
        |p| p.xyz[1],
        |p| p.xyz[2],
        |p| p.rcs,
        |p| p.v_d,
        |p| p.dt,
    ];
    for c in cols {
        for p in &cloud.points {
            out.extend_from_slice(&c(p).to_le_bytes());
        }
    }
    for p in &cloud.points {
        out.extend_from_slice(&p.sweep.to_le_bytes());
    }
    out.extend(cloud.points.iter().map(|p| p.origin as u8));
    let sum = fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// Parses bytes written by [`encode`]; `path` names the source in errors.
pub fn decode(
    bytes: &[u8],
    path: &Path,
) -> Result<(HyperCloud, serde_json::Value), CloudFileError> {
    let p = || path.to_path_buf();
    let trunc = |expected: usize| CloudFileError::Truncated {
        path: p(),
        len: bytes.len(),
        expected,
    };
    if bytes.len() < 12 {
        return Err(trunc(12));
    }
    if &bytes[0..4] != MAGIC {
        return Err(CloudFileError::BadMagic { path: p() });
    }
    let version = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
        return Err(CloudFileError::Version {
            path: p(),
            found: version,
        });
    }
    let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
    let body = 12usize.checked_add(hlen).ok_or_else(|| trunc(usize::MAX))?;
    if bytes.len() < body + 8 {
        return Err(trunc(body + 8));
    }
    let header: Header =
        serde_json::from_slice(&bytes[12..body]).map_err(|e| CloudFileError::Invalid {
            path: p(),
            reason: format!("header: {e}"),
        })?;
    let n = header.points;
    let need = n
        .checked_mul(29)
        .and_then(|x| x.checked_add(body + 8))
        .ok_or_else(|| trunc(usize::MAX))?;
    if bytes.len() != need {
        return Err(trunc(need));
    }
    let sum = u64::from_le_bytes(bytes[need - 8..].try_into().expect("8 bytes"));
    if fnv1a(&bytes[..need - 8]) != sum {
        return Err(CloudFileError::Checksum { path: p() });
    }
    let f32_col = |k: usize, i: usize| {
        let o = body + (k * n + i) * 4;
        f32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"))
    };
    let sweep_base = body + 24 * n;
    let origin_base = sweep_base + 4 * n;
    let invalid = |reason: String| CloudFileError::Invalid { path: p(), reason };
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let o = sweep_base + 4 * i;
        let sweep = u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
        if sweep as usize >= header.sweeps.len() {
            return Err(invalid(format!(
                "point {i} names sweep {sweep} of {}",
                header.sweeps.len()
            )));
        }
        let origin = Origin::from_u8(bytes[origin_base + i]).ok_or_else(|| {
            invalid(format!(
                "point {i}: unknown origin {}",
                bytes[origin_base + i]
            ))
        })?;
        points.push(HyperPoint {
            xyz: [f32_col(0, i), f32_col(1, i), f32_col(2, i)],
            rcs: f32_col(3, i),
            v_d: f32_col(4, i),
            dt: f32_col(5, i),
            sweep,
            origin,
        });
    }
    let sweeps = header
        .sweeps
        .iter()
        .map(|s| {
            if s.channel as usize >= header.channels.len() {
                return Err(invalid(format!(
                    "sweep names channel {} of {}",
                    s.channel,
                    header.channels.len()
                )));
            }
            Ok(SweepInfo {
                channel: s.channel,
                timestamp: s.timestamp,
                dt: s.dt,
                key_from_sensor: pose_from(s.translation, s.rotation),
                velocity: s.velocity,
            })
        })
        .collect::<Result<_, _>>()?;
    Ok((
        HyperCloud {
            timestamp: header.timestamp,
            channels: header.channels,
            sweeps,
            points,
        },
        header.meta,
    ))
}

/// Writes a cloud file atomically.
pub fn write(
    path: &Path,
    cloud: &HyperCloud,
    meta: &serde_json::Value,
) -> Result<(), CloudFileError> {
    crate::atomic::write_atomic(path, &encode(cloud, meta)).map_err(|source| CloudFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a cloud file.
pub fn read(path: &Path) -> Result<(HyperCloud, serde_json::Value), CloudFileError> {
    let bytes = std::fs::read(path).map_err(|source| CloudFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode(&bytes, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> HyperCloud {
        HyperCloud {
            timestamp: 1_700_000_000_000_000,
            channels: vec!["RADAR_LEFT_FRONT".into(), "RADAR_RIGHT_FRONT".into()],
            sweeps: vec![
                SweepInfo {
                    channel: 1,
                    timestamp: 1_699_999_999_950_000,
                    dt: 0.05,
                    key_from_sensor: pose_from([6.0, -1.2, 0.8], [0.96, 0.0, 0.0, -0.28]),
                    velocity: [12.0, 0.1, 0.0],
                },
                SweepInfo {
                    channel: 0,
                    timestamp: 1_700_000_000_000_000,
                    dt: 0.0,
                    key_from_sensor: pose_from([6.0, 1.2, 0.8], [1.0, 0.0, 0.0, 0.0]),
                    velocity: [12.0, 0.0, 0.0],
                },
            ],
            points: (0..50)
                .map(|i| HyperPoint {
                    xyz: [i as f32, -(i as f32) * 0.5, 0.25],
                    rcs: i as f32 - 10.0,
                    v_d: 0.1 * i as f32,
                    dt: if i % 2 == 0 { 0.05 } else { 0.0 },
                    sweep: (i % 2) as u32,
                    origin: if i % 7 == 0 {
                        Origin::Pseudo
                    } else {
                        Origin::Measured
                    },
                })
                .collect(),
        }
    }

    #[test]
    fn round_trips_exactly() {
        let c = sample();
        let meta = serde_json::json!({"sample": "abc", "key": 7});
        let bytes = encode(&c, &meta);
        let (d, m) = decode(&bytes, Path::new("x")).unwrap();
        assert_eq!(m, meta);
        assert_eq!(d.points, c.points);
        assert_eq!(d.channels, c.channels);
        for (a, b) in d.sweeps.iter().zip(&c.sweeps) {
            assert_eq!(a.channel, b.channel);
            assert_eq!(a.velocity, b.velocity);
            assert!(
                (a.key_from_sensor.translation.vector - b.key_from_sensor.translation.vector)
                    .norm()
                    < 1e-12
            );
            assert!(
                a.key_from_sensor
                    .rotation
                    .angle_to(&b.key_from_sensor.rotation)
                    < 1e-12
            );
        }
    }

    #[test]
    fn every_truncation_and_flipped_byte_is_an_error() {
        let bytes = encode(&sample(), &serde_json::json!({}));
        for len in 0..bytes.len() {
            assert!(decode(&bytes[..len], Path::new("t")).is_err(), "len {len}");
        }
        for i in (0..bytes.len()).step_by(7) {
            let mut b = bytes.clone();
            b[i] ^= 0x5a;
            assert!(decode(&b, Path::new("t")).is_err(), "byte {i}");
        }
        let mut b = bytes.clone();
        b[4] = 9;
        assert!(matches!(
            decode(&b, Path::new("t")),
            Err(CloudFileError::Version { found: 9, .. })
        ));
        let e = decode(b"nope-not-a-cloud", Path::new("/x/y.hdcl")).unwrap_err();
        assert!(e.to_string().contains("/x/y.hdcl"), "{e}");
    }
}
