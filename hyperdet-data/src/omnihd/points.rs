//! OmniHD-Scenes point files: headerless little-endian float32 records.
//!
//! - Radar (`radars/<channel>/<timestamp_us>.bin`): 8 floats per point, `x, y, z, v_r, power,
//!   motion_state, SNR, valid_flag`, sensor frame (the devkit's `LoadRadarPointsMultiSweeps`,
//!   `load_dim=8`).
//! - LiDAR (`lidar/lidar_top_compensation/*.bin`): 6 floats per point, `x, y, z, intensity`
//!   and two fields the devkit never uses, ego frame (its configs read `load_dim=6,
//!   use_dim=4`; its own `LidarPointCloud.from_file` reshapes by 5, a nuScenes leftover).
//!
//! Into the project's clouds:
//! - `v_r` is the scalar Doppler as is: the devkit compensates it as
//!   `v_r + u . v_sensor` (zero for a static return), so `v_r = u . (v_target - v_sensor)`, the
//!   convention of DESIGN.md. It is stored as the radial vector `vrel = v_r p / |p|`, so
//!   [`RadarPoint::doppler`] returns it (0 for a point at the sensor origin).
//! - `power` takes the `rcs` slot (the format has no RCS; the devkit feeds power and SNR as
//!   features). `motion_state` and SNR are not kept.
//! - Points with `valid_flag == 0` are dropped and counted (the devkit keeps them; our rule, so
//!   that refinement never sees returns the sensor marked invalid).
//! - Non-finite values in the fields that are used follow [`NonFinite`] (error naming the file,
//!   field and point, or drop and count).
//! - A length that is not a whole number of records is an error naming the file (a file cut
//!   exactly at a record boundary cannot be told from a shorter one: there is no header).

use crate::error::DatasetError;
use crate::pcd::{LidarCloud, NonFinite, PcdError, RadarCloud, RadarPoint};
use std::path::{Path, PathBuf};

/// Floats per radar point.
pub const RADAR_RECORD: usize = 8;
/// Floats per LiDAR point.
pub const LIDAR_RECORD: usize = 6;
/// Names of the radar record's fields, in file order.
pub const RADAR_FIELDS: [&str; RADAR_RECORD] = [
    "x",
    "y",
    "z",
    "v_r",
    "power",
    "motion_state",
    "snr",
    "valid_flag",
];
/// Names of the LiDAR record's fields (the last two are not documented by the devkit).
pub const LIDAR_FIELDS: [&str; LIDAR_RECORD] = ["x", "y", "z", "intensity", "f4", "f5"];

/// What a radar file held besides the points kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RadarDropped {
    pub non_finite: usize,
    pub invalid: usize,
}

/// Reads the floats of a file whose length must be a multiple of `record` floats.
fn read_records(path: &Path, record: usize) -> Result<Vec<f32>, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_records(path, &bytes, record)
}

/// Decodes little-endian float32 records; errors name `path`.
pub fn decode_records(path: &Path, bytes: &[u8], record: usize) -> Result<Vec<f32>, DatasetError> {
    let size = 4 * record;
    if !bytes.len().is_multiple_of(size) {
        return Err(DatasetError::PointFile {
            path: path.to_path_buf(),
            reason: format!(
                "{} bytes is not a whole number of {record}-float records ({size} bytes each): \
                 truncated or not this format",
                bytes.len()
            ),
        });
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// Checks the fields `used` of point `i`; `Ok(false)` = drop it (counted by the caller).
fn finite(
    path: &Path,
    rec: &[f32],
    i: usize,
    used: &[usize],
    names: &[&str],
    policy: NonFinite,
) -> Result<bool, DatasetError> {
    for &k in used {
        if !rec[k].is_finite() {
            return match policy {
                NonFinite::Reject => Err(DatasetError::Pcd(PcdError::NonFinite {
                    path: PathBuf::from(path),
                    field: names[k].into(),
                    index: i,
                    value: rec[k],
                })),
                NonFinite::Drop => Ok(false),
            };
        }
    }
    Ok(true)
}

/// Reads a radar `.bin` into a cloud in the sensor frame (rules in the module doc).
pub fn read_radar_bin(
    path: &Path,
    policy: NonFinite,
) -> Result<(RadarCloud, RadarDropped), DatasetError> {
    let data = read_records(path, RADAR_RECORD)?;
    radar_from_records(path, &data, policy)
}

/// [`read_radar_bin`] on decoded floats.
pub fn radar_from_records(
    path: &Path,
    data: &[f32],
    policy: NonFinite,
) -> Result<(RadarCloud, RadarDropped), DatasetError> {
    let mut cloud = RadarCloud {
        points: Vec::with_capacity(data.len() / RADAR_RECORD),
    };
    let mut dropped = RadarDropped::default();
    for (i, rec) in data.chunks_exact(RADAR_RECORD).enumerate() {
        if !finite(path, rec, i, &[0, 1, 2, 3, 4, 7], &RADAR_FIELDS, policy)? {
            dropped.non_finite += 1;
            continue;
        }
        if rec[7] == 0.0 {
            dropped.invalid += 1;
            continue;
        }
        let xyz = [rec[0], rec[1], rec[2]];
        let r = (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt();
        let vrel = if r > f32::EPSILON {
            xyz.map(|c| rec[3] * c / r)
        } else {
            [0.0; 3]
        };
        cloud.points.push(RadarPoint {
            xyz,
            vrel,
            rcs: rec[4],
        });
    }
    Ok((cloud, dropped))
}

/// Reads a LiDAR `.bin` (ego frame); every point gets the sweep's `timestamp` (the format has
/// no per-point time that the devkit documents). Returns the number of dropped points.
pub fn read_lidar_bin(
    path: &Path,
    timestamp: u64,
    policy: NonFinite,
) -> Result<(LidarCloud, usize), DatasetError> {
    let data = read_records(path, LIDAR_RECORD)?;
    let n = data.len() / LIDAR_RECORD;
    let mut cloud = LidarCloud {
        xyz: Vec::with_capacity(n),
        intensity: Vec::with_capacity(n),
        timestamp: Vec::with_capacity(n),
    };
    let mut dropped = 0;
    for (i, rec) in data.chunks_exact(LIDAR_RECORD).enumerate() {
        if !finite(path, rec, i, &[0, 1, 2, 3], &LIDAR_FIELDS, policy)? {
            dropped += 1;
            continue;
        }
        cloud.xyz.push([rec[0], rec[1], rec[2]]);
        cloud.intensity.push(rec[3]);
        cloud.timestamp.push(timestamp);
    }
    Ok((cloud, dropped))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|f| f.to_le_bytes()).collect()
    }

    #[test]
    fn radar_record_rules() {
        let p = Path::new("r.bin");
        // A valid point at (3, 4, 0) receding at 2 m/s, an invalid one, one at the origin.
        let data = [
            3.0, 4.0, 0.0, 2.0, 17.0, 1.0, 9.0, 1.0, //
            1.0, 1.0, 1.0, 5.0, 3.0, 0.0, 2.0, 0.0, //
            0.0, 0.0, 0.0, -1.0, 5.0, 0.0, 1.0, 1.0,
        ];
        let (c, d) = radar_from_records(p, &data, NonFinite::Reject).unwrap();
        assert_eq!(
            d,
            RadarDropped {
                non_finite: 0,
                invalid: 1
            }
        );
        assert_eq!(c.points.len(), 2);
        assert_eq!(c.points[0].vrel, [1.2, 1.6, 0.0]);
        assert!((c.points[0].doppler() - 2.0).abs() < 1e-6);
        assert_eq!(c.points[0].rcs, 17.0);
        assert_eq!(c.points[1].doppler(), 0.0);
    }

    #[test]
    fn partial_record_is_an_error_naming_the_file() {
        let b = bytes(&[1.0; 9]);
        let e = decode_records(Path::new("/x/radar_front/1.bin"), &b, RADAR_RECORD)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/x/radar_front/1.bin") && e.contains("36 bytes"),
            "{e}"
        );
        assert!(decode_records(Path::new("a"), &b[..32], RADAR_RECORD).is_ok());
    }

    #[test]
    fn nan_rejected_or_dropped() {
        let p = Path::new("r.bin");
        let data = [1.0, f32::NAN, 0.0, 2.0, 17.0, 1.0, 9.0, 1.0];
        let e = radar_from_records(p, &data, NonFinite::Reject)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("r.bin") && e.contains("\"y\"") && e.contains("point 0"),
            "{e}"
        );
        let (c, d) = radar_from_records(p, &data, NonFinite::Drop).unwrap();
        assert!(c.points.is_empty());
        assert_eq!(d.non_finite, 1);
        // A NaN in a field that is not used (SNR) is not an error.
        let data = [1.0, 0.0, 0.0, 2.0, 17.0, 1.0, f32::NAN, 1.0];
        assert_eq!(
            radar_from_records(p, &data, NonFinite::Reject)
                .unwrap()
                .0
                .points
                .len(),
            1
        );
    }
}
