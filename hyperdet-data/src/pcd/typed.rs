//! TruckScenes views of a PCD table: radar (`x y z vrel_x vrel_y vrel_z rcs`) and LiDAR
//! (`x y z intensity timestamp`). Other fields in the file are ignored; field order is free.

use super::{Column, ColumnData, PcdError, PointTable, read_pcd};
use std::path::{Path, PathBuf};

/// What to do with a point whose coordinates or attributes are NaN or infinite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NonFinite {
    /// Fail with an error naming the file, field and point (the default: nothing is silently lost).
    #[default]
    Reject,
    /// Drop such points; the loaders report how many were dropped.
    Drop,
}

/// One radar detection in its sensor frame, as stored by TruckScenes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RadarPoint {
    pub xyz: [f32; 3],
    /// Relative velocity (not ego-motion compensated), sensor frame, m/s.
    pub vrel: [f32; 3],
    /// Radar cross-section, dBsm.
    pub rcs: f32,
}

impl RadarPoint {
    /// Scalar Doppler `v_d = vrel . p / |p|` (FORMATS.md section 1; 0 at the origin).
    pub fn doppler(&self) -> f32 {
        let [x, y, z] = self.xyz;
        let r = (x * x + y * y + z * z).sqrt();
        if r <= f32::EPSILON {
            return 0.0;
        }
        (self.vrel[0] * x + self.vrel[1] * y + self.vrel[2] * z) / r
    }
}

/// A radar sweep in its sensor frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RadarCloud {
    pub points: Vec<RadarPoint>,
}

const RADAR_FIELDS: [&str; 7] = ["x", "y", "z", "vrel_x", "vrel_y", "vrel_z", "rcs"];

impl RadarCloud {
    /// Reads a radar PCD file; returns the cloud and the number of dropped non-finite points.
    pub fn read(path: &Path, policy: NonFinite) -> Result<(Self, usize), PcdError> {
        let table = read_pcd(path)?;
        Self::from_table(&table, policy).map_err(|e| e.with_path(path))
    }

    /// Extracts the radar fields from a decoded table.
    pub fn from_table(table: &PointTable, policy: NonFinite) -> Result<(Self, usize), PcdError> {
        let cols: Vec<Vec<f32>> = RADAR_FIELDS
            .iter()
            .map(|f| table.column_f32(f))
            .collect::<Result<_, _>>()?;
        let n = table.len();
        let mut points = Vec::with_capacity(n);
        let mut dropped = 0;
        'pts: for i in 0..n {
            for (c, name) in cols.iter().zip(RADAR_FIELDS) {
                if !c[i].is_finite() {
                    match policy {
                        NonFinite::Reject => {
                            return Err(PcdError::NonFinite {
                                path: PathBuf::new(),
                                field: name.into(),
                                index: i,
                                value: c[i],
                            });
                        }
                        NonFinite::Drop => {
                            dropped += 1;
                            continue 'pts;
                        }
                    }
                }
            }
            points.push(RadarPoint {
                xyz: [cols[0][i], cols[1][i], cols[2][i]],
                vrel: [cols[3][i], cols[4][i], cols[5][i]],
                rcs: cols[6][i],
            });
        }
        Ok((Self { points }, dropped))
    }

    /// The table in TruckScenes' radar layout (all float32).
    pub fn to_table(&self) -> PointTable {
        let get = |f: fn(&RadarPoint) -> f32| self.points.iter().map(f).collect::<Vec<f32>>();
        let cols = vec![
            get(|p| p.xyz[0]),
            get(|p| p.xyz[1]),
            get(|p| p.xyz[2]),
            get(|p| p.vrel[0]),
            get(|p| p.vrel[1]),
            get(|p| p.vrel[2]),
            get(|p| p.rcs),
        ];
        PointTable::unorganized(
            self.points.len(),
            RADAR_FIELDS
                .iter()
                .zip(cols)
                .map(|(n, v)| Column {
                    name: n.to_string(),
                    count: 1,
                    data: ColumnData::F32(v),
                })
                .collect(),
        )
    }
}

/// A LiDAR sweep in its sensor frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LidarCloud {
    pub xyz: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
    /// Per-point acquisition time, Unix microseconds.
    pub timestamp: Vec<u64>,
}

impl LidarCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// Whether the cloud has no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Reads a LiDAR PCD file; returns the cloud and the number of dropped non-finite points.
    pub fn read(path: &Path, policy: NonFinite) -> Result<(Self, usize), PcdError> {
        let table = read_pcd(path)?;
        Self::from_table(&table, policy).map_err(|e| e.with_path(path))
    }

    /// Extracts the LiDAR fields from a decoded table.
    pub fn from_table(table: &PointTable, policy: NonFinite) -> Result<(Self, usize), PcdError> {
        const F: [&str; 4] = ["x", "y", "z", "intensity"];
        let cols: Vec<Vec<f32>> = F
            .iter()
            .map(|f| table.column_f32(f))
            .collect::<Result<_, _>>()?;
        let ts = table.column_u64("timestamp")?;
        let n = table.len();
        let mut out = Self {
            xyz: Vec::with_capacity(n),
            intensity: Vec::with_capacity(n),
            timestamp: Vec::with_capacity(n),
        };
        let mut dropped = 0;
        'pts: for i in 0..n {
            for (c, name) in cols.iter().zip(F) {
                if !c[i].is_finite() {
                    match policy {
                        NonFinite::Reject => {
                            return Err(PcdError::NonFinite {
                                path: PathBuf::new(),
                                field: name.into(),
                                index: i,
                                value: c[i],
                            });
                        }
                        NonFinite::Drop => {
                            dropped += 1;
                            continue 'pts;
                        }
                    }
                }
            }
            out.xyz.push([cols[0][i], cols[1][i], cols[2][i]]);
            out.intensity.push(cols[3][i]);
            out.timestamp.push(ts[i]);
        }
        Ok((out, dropped))
    }

    /// The table in TruckScenes' LiDAR layout (`x y z intensity` float32, `timestamp` uint64).
    pub fn to_table(&self) -> PointTable {
        let f = |k: usize| ColumnData::F32(self.xyz.iter().map(|p| p[k]).collect());
        let col = |name: &str, data| Column {
            name: name.into(),
            count: 1,
            data,
        };
        PointTable::unorganized(
            self.len(),
            vec![
                col("x", f(0)),
                col("y", f(1)),
                col("z", f(2)),
                col("intensity", ColumnData::F32(self.intensity.clone())),
                col("timestamp", ColumnData::U64(self.timestamp.clone())),
            ],
        )
    }
}
