//! A compact, versioned binary file for [`HyperCloud`]s (the refinement cache and the stage
//! caches after it), written atomically and checked on read.
//!
//! A [`crate::container`] of magic `b"HDCL"`, version 1: the header (JSON) holds the timestamp,
//! channels, sweeps, point count and a free-form `meta` object; the payload is the points as
//! columns — `x y z rcs v_d dt` as f32 each, `sweep` as u32, `origin` as u8. A truncated,
//! corrupt or foreign file is an error naming the file, never a panic.

use crate::cloud::{HyperCloud, HyperPoint, Origin, SweepInfo};
use crate::container::{self, Kind, Reader};
use crate::geometry::pose_from;
use std::path::Path;

/// Bumped whenever the layout changes; older files are rejected, not misread.
pub const FORMAT_VERSION: u32 = 1;

/// The container kind of cloud files.
pub const KIND: Kind = Kind {
    magic: *b"HDCL",
    version: FORMAT_VERSION,
    name: "cloud file",
};

/// Why a cloud file could not be read or written (the container's errors).
pub type CloudFileError = container::ContainerError;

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

/// Bytes per point in the payload: six f32 columns, a u32 and a u8.
const POINT_BYTES: usize = 29;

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
    let mut payload = Vec::with_capacity(cloud.points.len() * POINT_BYTES);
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
            payload.extend_from_slice(&c(p).to_le_bytes());
        }
    }
    for p in &cloud.points {
        payload.extend_from_slice(&p.sweep.to_le_bytes());
    }
    payload.extend(cloud.points.iter().map(|p| p.origin as u8));
    container::encode(KIND, &header, &payload).expect("header serialises")
}

/// Parses bytes written by [`encode`]; `path` names the source in errors.
pub fn decode(
    bytes: &[u8],
    path: &Path,
) -> Result<(HyperCloud, serde_json::Value), CloudFileError> {
    let (header, payload): (Header, _) = container::decode(KIND, bytes, path)?;
    let invalid = |reason: String| CloudFileError::Invalid {
        path: path.to_path_buf(),
        reason,
    };
    let n = header.points;
    if n.checked_mul(POINT_BYTES) != Some(payload.len()) {
        return Err(invalid(format!(
            "header says {n} points, the payload holds {} bytes ({POINT_BYTES} per point)",
            payload.len()
        )));
    }
    let mut r = Reader::new(payload, path);
    let mut cols = Vec::with_capacity(6);
    for name in ["x", "y", "z", "rcs", "v_d", "dt"] {
        cols.push(r.f32s(n, name)?);
    }
    let sweep_ids = r.u32s(n, "sweep")?;
    let origins = r.bytes(n, "origin")?;
    r.finish()?;
    let mut points = Vec::with_capacity(n);
    for i in 0..n {
        let sweep = sweep_ids[i];
        if sweep as usize >= header.sweeps.len() {
            return Err(invalid(format!(
                "point {i} names sweep {sweep} of {}",
                header.sweeps.len()
            )));
        }
        let origin = Origin::from_u8(origins[i])
            .ok_or_else(|| invalid(format!("point {i}: unknown origin {}", origins[i])))?;
        points.push(HyperPoint {
            xyz: [cols[0][i], cols[1][i], cols[2][i]],
            rcs: cols[3][i],
            v_d: cols[4][i],
            dt: cols[5][i],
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
    decode(&container::read_bytes(path)?, path)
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
        for i in 0..bytes.len() {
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
