//! The devkit's detection classes, category mapping and attribute names (truckscenes-devkit
//! 1.2.0, `eval/detection/utils.py` and `constants.py`).

/// The 12 TruckScenes detection classes, in the devkit's order (all always evaluated).
pub const DETECTION_CLASSES: [&str; 12] = [
    "car",
    "truck",
    "bus",
    "trailer",
    "other_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
    "animal",
    "traffic_sign",
];

/// The 11 detection attributes.
pub const ATTRIBUTE_NAMES: [&str; 11] = [
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
    "traffic_sign.pole_mounted",
    "traffic_sign.overhanging",
    "traffic_sign.temporary",
];

/// The devkit's `category_to_detection_name`: general category -> detection class, or `None`
/// for categories that are not evaluated (e.g. `static_object.bicycle_rack`).
pub fn category_to_detection_name(category: &str) -> Option<&'static str> {
    Some(match category {
        "animal" => "animal",
        "movable_object.barrier" => "barrier",
        "vehicle.bicycle" => "bicycle",
        "vehicle.bus.bendy" | "vehicle.bus.rigid" => "bus",
        "vehicle.car" => "car",
        "vehicle.motorcycle" => "motorcycle",
        "vehicle.construction" | "vehicle.other" => "other_vehicle",
        "human.pedestrian.adult"
        | "human.pedestrian.child"
        | "human.pedestrian.construction_worker"
        | "human.pedestrian.police_officer" => "pedestrian",
        "movable_object.trafficcone" => "traffic_cone",
        "static_object.traffic_sign" => "traffic_sign",
        "vehicle.ego_trailer" | "vehicle.trailer" => "trailer",
        "vehicle.truck" => "truck",
        _ => return None,
    })
}

/// The attributes that are meaningful for a detection class (`detection_name_to_rel_attributes`).
pub fn relevant_attributes(class: &str) -> Option<&'static [&'static str]> {
    Some(match class {
        "pedestrian" => &ATTRIBUTE_NAMES[0..3],
        "bicycle" | "motorcycle" => &ATTRIBUTE_NAMES[3..5],
        "car" | "bus" | "other_vehicle" | "trailer" | "truck" => &ATTRIBUTE_NAMES[5..8],
        "traffic_sign" => &ATTRIBUTE_NAMES[8..11],
        "barrier" | "traffic_cone" | "animal" => &[],
        _ => return None,
    })
}

/// Index of a detection class in [`DETECTION_CLASSES`].
pub fn class_index(name: &str) -> Option<usize> {
    DETECTION_CLASSES.iter().position(|c| *c == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mapping_matches_devkit_table() {
        assert_eq!(
            category_to_detection_name("vehicle.ego_trailer"),
            Some("trailer")
        );
        assert_eq!(category_to_detection_name("vehicle.bus.bendy"), Some("bus"));
        assert_eq!(
            category_to_detection_name("human.pedestrian.personal_mobility"),
            None
        );
        assert_eq!(
            category_to_detection_name("static_object.bicycle_rack"),
            None
        );
        for c in DETECTION_CLASSES {
            assert!(relevant_attributes(c).is_some(), "{c}");
        }
        assert_eq!(
            relevant_attributes("truck").unwrap(),
            &["vehicle.moving", "vehicle.parked", "vehicle.stopped"]
        );
    }
}
