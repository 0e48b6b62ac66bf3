//! Fuzzes the PCD parser and the typed radar/LiDAR views: any byte string must give a value
//! or an error, never a panic, an abort or an unbounded allocation.

use hyperdet_data::pcd::{LidarCloud, NonFinite, RadarCloud, parse_pcd};

/// One input of the `pcd_parse` target (`fuzz/fuzz_targets/pcd_parse.rs`).
pub fn run(data: &[u8]) {
    if let Ok(t) = parse_pcd(data) {
        let _ = RadarCloud::from_table(&t, NonFinite::Reject);
        let _ = LidarCloud::from_table(&t, NonFinite::Drop);
        let _ = t.column_u64("timestamp");
    }
}
