//! The evaluation protocols by name: one typed value for the `hyperdet eval` flag, the
//! experiment configs' `eval.protocol` and the training loop's final evaluation.

use super::config::DetectionConfig;

/// An evaluation protocol (FORMATS.md sections 2-3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Protocol {
    /// TruckScenes with every class range 50 m (the paper's "within 50 m").
    #[serde(rename = "truckscenes-50m")]
    TruckScenes50m,
    /// TruckScenes, official `detection_cvpr_2024` ranges; boxes in the global frame.
    #[serde(rename = "truckscenes")]
    TruckScenes,
    /// OmniHD-Scenes mAP / ODS, ego-frame boxes.
    #[serde(rename = "omnihd")]
    OmniHd,
}

impl Protocol {
    /// Every protocol, in the order they are listed to users.
    pub const ALL: [Protocol; 3] = [
        Protocol::TruckScenes50m,
        Protocol::TruckScenes,
        Protocol::OmniHd,
    ];

    /// Every name, in [`Protocol::ALL`] order.
    pub const NAMES: [&'static str; 3] = ["truckscenes-50m", "truckscenes", "omnihd"];

    /// The protocol's evaluation settings.
    pub fn config(self) -> DetectionConfig {
        match self {
            Protocol::TruckScenes50m => DetectionConfig::truckscenes_within_50m(),
            Protocol::TruckScenes => DetectionConfig::truckscenes_cvpr_2024(),
            Protocol::OmniHd => DetectionConfig::omnihd(),
        }
    }

    /// The name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Protocol::TruckScenes50m => Self::NAMES[0],
            Protocol::TruckScenes => Self::NAMES[1],
            Protocol::OmniHd => Self::NAMES[2],
        }
    }

    /// Whether boxes are scored in the global frame by the TruckScenes loaders (as opposed to
    /// the keyframe ego frame of OmniHD).
    pub fn is_truckscenes(self) -> bool {
        matches!(self, Protocol::TruckScenes50m | Protocol::TruckScenes)
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown protocol name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown protocol {0:?} (known: truckscenes-50m, truckscenes, omnihd)")]
pub struct UnknownProtocol(pub String);

impl std::str::FromStr for Protocol {
    type Err = UnknownProtocol;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownProtocol(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_serialise_alike() {
        for p in Protocol::ALL {
            assert_eq!(p.name().parse::<Protocol>().unwrap(), p);
            assert_eq!(
                serde_json::to_value(p).unwrap(),
                serde_json::json!(p.name())
            );
            let back: Protocol = serde_json::from_value(serde_json::json!(p.name())).unwrap();
            assert_eq!(back, p);
        }
        assert!("kitti".parse::<Protocol>().is_err());
        assert_eq!(
            Protocol::TruckScenes50m.config(),
            DetectionConfig::truckscenes_within_50m()
        );
    }
}
