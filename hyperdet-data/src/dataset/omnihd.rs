//! [`Dataset`] on an OmniHD-Scenes root: format detection, opening through the TruckScenes
//! view ([`crate::omnihd::view`]), and what frame building does differently per format
//! (point files, the reference channel, class mapping, ego-frame boxes as annotated).

use super::{Dataset, FrameOptions, splits};
use crate::error::DatasetError;
use crate::geometry::Box3;
use crate::omnihd::points::{read_lidar_bin, read_radar_bin};
use crate::omnihd::{self, OmniHdDb};
use crate::pcd::{LidarCloud, NonFinite, RadarCloud};
use crate::truckscenes::{
    OpenOptions, REFERENCE_CHANNEL, TruckScenesDb, categories::category_to_detection_name,
};
use std::path::Path;
use std::sync::Arc;

/// Which on-disk format a dataset was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetFormat {
    TruckScenes,
    OmniHd,
}

/// What an OmniHD dataset keeps besides its TruckScenes view.
#[derive(Debug)]
pub(super) struct OmniHdSide {
    pub(super) db: OmniHdDb,
    /// Per view `sample_annotation` row: the box as annotated, in the keyframe ego frame.
    pub(super) box_ego: Vec<Box3>,
}

/// Points of one reading and what was dropped from it: (cloud, non-finite, invalid).
pub(crate) type Read<T> = (T, usize, usize);

impl Dataset {
    /// Opens an OmniHD-Scenes root (`version`, or the auto-detected one when `None`).
    /// Splits: the dataset's `scene_split.json`, then its own `splits.json` when present.
    pub fn open_omnihd(
        root: &Path,
        version: Option<&str>,
        opts: OpenOptions,
    ) -> Result<Self, DatasetError> {
        let version = match version {
            Some(v) => v.to_string(),
            None => crate::truckscenes::detect_version(root)?,
        };
        let db = OmniHdDb::open_version_with(root, &version, opts)?;
        let view = db.truckscenes_view()?;
        let ts = TruckScenesDb::from_tables(root, &version, view.tables)?;
        let mut ds = Self::from_db(ts)?;
        let mut splits = db.tables.scene_split.clone();
        let own = root.join(&version).join(splits::SPLITS_FILE);
        if own.exists() {
            splits.extend(splits::read_splits(&own)?);
        }
        ds.splits = splits;
        ds.omnihd = Some(Arc::new(OmniHdSide {
            db,
            box_ego: view.box_ego,
        }));
        Ok(ds)
    }

    /// Whether `root/version` holds OmniHD tables.
    pub(super) fn is_omnihd(root: &Path, version: &str) -> bool {
        omnihd::is_omnihd_dir(&root.join(version))
    }

    /// The format the dataset was read from.
    pub fn format(&self) -> DatasetFormat {
        if self.omnihd.is_some() {
            DatasetFormat::OmniHd
        } else {
            DatasetFormat::TruckScenes
        }
    }

    /// The OmniHD tables, for an OmniHD dataset.
    pub fn omnihd(&self) -> Option<&OmniHdDb> {
        self.omnihd.as_ref().map(|s| &s.db)
    }

    /// The box of annotation row `row` as annotated in the keyframe ego frame (OmniHD only;
    /// velocity NaN).
    pub fn omnihd_box_ego(&self, row: usize) -> Option<&Box3> {
        self.omnihd.as_ref().and_then(|s| s.box_ego.get(row))
    }

    /// The detection classes of the dataset's own protocol (TruckScenes 12, OmniHD 4).
    pub fn detection_classes(&self) -> &'static [&'static str] {
        match self.format() {
            DatasetFormat::TruckScenes => &crate::truckscenes::categories::DETECTION_CLASSES,
            DatasetFormat::OmniHd => &omnihd::DETECTION_CLASSES,
        }
    }

    /// A category's detection class under the dataset's own mapping.
    pub fn category_class(&self, category: &str) -> Option<&'static str> {
        match self.format() {
            DatasetFormat::TruckScenes => category_to_detection_name(category),
            DatasetFormat::OmniHd => omnihd::category_to_class(category),
        }
    }

    /// The reference channel a frame uses: the option's, except that the TruckScenes default
    /// (`LIDAR_LEFT`) means the OmniHD LiDAR on an OmniHD dataset (configs need not change).
    pub(super) fn reference_channel<'a>(&self, opts: &'a FrameOptions) -> &'a str {
        if self.omnihd.is_some() && opts.reference_channel == REFERENCE_CHANNEL {
            omnihd::LIDAR_CHANNEL
        } else {
            &opts.reference_channel
        }
    }

    /// The reference LiDAR channel of the dataset's own protocol: `LIDAR_LEFT` (TruckScenes),
    /// `lidar_top_compensation` (OmniHD-Scenes).
    pub fn reference_lidar_channel(&self) -> &'static str {
        if self.omnihd.is_some() {
            omnihd::LIDAR_CHANNEL
        } else {
            REFERENCE_CHANNEL
        }
    }

    /// Reads the radar file of `sample_data` row `row` (PCD or OmniHD `.bin`).
    pub(crate) fn read_radar(
        &self,
        row: usize,
        path: &Path,
        policy: NonFinite,
    ) -> Result<Read<RadarCloud>, DatasetError> {
        if self.db().tables.sample_data[row].fileformat == "bin" {
            let (c, d) = read_radar_bin(path, policy).map_err(|e| self.not_found(row, path, e))?;
            Ok((c, d.non_finite, d.invalid))
        } else {
            let (c, d) =
                RadarCloud::read(path, policy).map_err(|e| self.missing_or(row, path, e))?;
            Ok((c, d, 0))
        }
    }

    /// Reads the LiDAR file of `sample_data` row `row` (PCD or OmniHD `.bin`).
    pub(crate) fn read_lidar(
        &self,
        row: usize,
        path: &Path,
        policy: NonFinite,
    ) -> Result<(LidarCloud, usize), DatasetError> {
        let rec = &self.db().tables.sample_data[row];
        if rec.fileformat == "bin" {
            let t = u64::try_from(rec.timestamp).unwrap_or(0);
            read_lidar_bin(path, t, policy).map_err(|e| self.not_found(row, path, e))
        } else {
            LidarCloud::read(path, policy).map_err(|e| self.missing_or(row, path, e))
        }
    }

    fn not_found(&self, row: usize, path: &Path, e: DatasetError) -> DatasetError {
        match e {
            DatasetError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                DatasetError::MissingFile {
                    token: self.db().tables.sample_data[row].token.clone(),
                    path: path.to_path_buf(),
                }
            }
            other => other,
        }
    }
}
