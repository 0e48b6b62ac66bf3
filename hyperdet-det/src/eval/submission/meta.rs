//! The submission's `meta` block (FORMATS.md section 2): which inputs the method used, other
//! entries kept verbatim.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The submission's `meta` block: which inputs the method used.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    #[serde(default)]
    pub use_camera: bool,
    #[serde(default)]
    pub use_lidar: bool,
    #[serde(default)]
    pub use_radar: bool,
    #[serde(default)]
    pub use_map: bool,
    #[serde(default)]
    pub use_external: bool,
    /// Any other entries, kept verbatim.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Meta {
    /// The meta of a radar-only method.
    pub fn radar_only() -> Self {
        Self {
            use_radar: true,
            ..Self::default()
        }
    }
}
