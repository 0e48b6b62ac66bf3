//! Fuzzes the PCD parser and the typed radar/LiDAR views: any byte string must give a value
//! or an error, never a panic, an abort or an unbounded allocation.
#![no_main]

use hyperdet_data::pcd::{LidarCloud, NonFinite, RadarCloud, parse_pcd};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(t) = parse_pcd(data) {
        let _ = RadarCloud::from_table(&t, NonFinite::Reject);
        let _ = LidarCloud::from_table(&t, NonFinite::Drop);
        let _ = t.column_u64("timestamp");
    }
});
