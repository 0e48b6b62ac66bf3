//! The OmniHD-Scenes on-disk format (FORMATS.md section 3; the paper's second dataset, Sec. 4):
//! per-clip radar and LiDAR `.bin` files and the `v1.0-*` JSON tables, read as the public
//! devkit (`TJRadarLab/OmniHD-Scenes`, `newscenes_devkit/`) reads them.
//!
//! Reading goes through a TruckScenes-shaped view ([`view`]), so that [`crate::Dataset`]
//! builds the same [`crate::Frame`] from either format and nothing downstream (refinement,
//! targets, detectors, evaluation) needs to know which one it reads. Where the layout had to
//! be read from the devkit's code, `docs/omnihd.md` says where.

pub mod categories;
pub mod db;
pub mod points;
pub mod tables;
pub mod view;

pub use categories::{DETECTION_CLASSES, category_to_class};
pub use db::{OmniHdDb, is_omnihd_dir};
pub use tables::OmniHdTables;
pub use view::OmniHdView;

/// The six radar channels, in the devkit's order (`radar_ID` 0..5 of its loader).
pub const RADAR_CHANNELS: [&str; 6] = [
    "radar_front",
    "radar_left_front",
    "radar_right_front",
    "radar_back",
    "radar_left_back",
    "radar_right_back",
];

/// The LiDAR channel; its keyframe pose defines the ego frame of the annotations.
pub const LIDAR_CHANNEL: &str = "lidar_top_compensation";
