//! OmniHD-Scenes' detection classes and category mapping (devkit
//! `newscenes_devkit/eval/detection/utils.py`, `category_to_detection_name`).

/// The four evaluated classes, in the devkit configs' order (`class_names`).
pub const DETECTION_CLASSES: [&str; 4] = ["car", "pedestrian", "rider", "large_vehicle"];

/// OmniHD category -> evaluated class; `None` for categories that are not evaluated.
pub fn category_to_class(category: &str) -> Option<&'static str> {
    Some(match category {
        "car" | "suv" | "van" | "tricyclist" | "handcart" => "car",
        "truck" | "light_truck" | "bus" | "engineering_vehicle" | "trailer" => "large_vehicle",
        "rider" => "rider",
        "pedestrian" => "pedestrian",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mapping_matches_devkit_table() {
        for (c, k) in [
            ("suv", "car"),
            ("van", "car"),
            ("tricyclist", "car"),
            ("handcart", "car"),
            ("light_truck", "large_vehicle"),
            ("engineering_vehicle", "large_vehicle"),
            ("trailer", "large_vehicle"),
            ("bus", "large_vehicle"),
            ("rider", "rider"),
            ("pedestrian", "pedestrian"),
        ] {
            assert_eq!(category_to_class(c), Some(k), "{c}");
        }
        assert_eq!(category_to_class("cyclist"), None);
        assert_eq!(category_to_class("vehicle.car"), None);
    }
}
