//! The MAN TruckScenes on-disk format (FORMATS.md section 1): tables, loading, writing,
//! the devkit's category mapping and the official split names.

pub mod categories;
pub mod db;
pub mod tables;
pub mod testkit;
pub mod writer;

pub use db::{OpenOptions, TruckScenesDb, detect_version};
pub use tables::*;
pub use writer::{make_token, write_tables};

/// The six radar channels, in the devkit's order.
pub const RADAR_CHANNELS: [&str; 6] = [
    "RADAR_LEFT_FRONT",
    "RADAR_LEFT_SIDE",
    "RADAR_LEFT_BACK",
    "RADAR_RIGHT_FRONT",
    "RADAR_RIGHT_SIDE",
    "RADAR_RIGHT_BACK",
];

/// The six LiDAR channels.
pub const LIDAR_CHANNELS: [&str; 6] = [
    "LIDAR_LEFT",
    "LIDAR_RIGHT",
    "LIDAR_TOP_FRONT",
    "LIDAR_TOP_LEFT",
    "LIDAR_TOP_RIGHT",
    "LIDAR_REAR",
];

/// The reference channel: evaluation distances and the keyframe ego frame come from its keyframe.
pub const REFERENCE_CHANNEL: &str = "LIDAR_LEFT";
