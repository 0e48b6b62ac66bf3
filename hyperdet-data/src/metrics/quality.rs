//! Input-quality metrics of radar against LiDAR (Table 2): unsupported ratio and the
//! radar-LiDAR F-score at a distance `delta` (a config value; report it with the numbers).

use super::sets::check_finite;
use super::{FScore, MetricsError, SetComparison};

/// Radar against LiDAR at one `delta`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputQuality {
    /// Metres (inclusive).
    pub delta: f32,
    /// Fraction of radar returns with no LiDAR point within `delta` (= 1 - precision).
    /// 0 without radar returns (nothing is unsupported); 1 with returns but no LiDAR.
    pub unsupported_ratio: f64,
    /// Precision = radar returns within `delta` of LiDAR, recall = LiDAR points within
    /// `delta` of a radar return. Conventions for empty sets as in [`SetComparison::f_score`].
    pub f_score: FScore,
    pub radar_points: usize,
    pub lidar_points: usize,
}

/// Radar returns against LiDAR points (same frame), at `delta`. The radar set plays the
/// predicted set and the LiDAR the target: precision on radar, recall on LiDAR.
pub fn input_quality(
    radar: &[[f32; 3]],
    lidar: &[[f32; 3]],
    delta: f32,
) -> Result<InputQuality, MetricsError> {
    check_finite("radar", radar)?;
    check_finite("lidar", lidar)?;
    let c = SetComparison::new(lidar, radar)?;
    let f_score = c.f_score(delta);
    let unsupported_ratio = if radar.is_empty() {
        0.0
    } else {
        1.0 - c.predicted_within(delta) as f64 / radar.len() as f64
    };
    Ok(InputQuality {
        delta,
        unsupported_ratio,
        f_score,
        radar_points: radar.len(),
        lidar_points: lidar.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_input_quality() {
        // LiDAR: a 1 m grid on a 10 x 10 patch (100 points). Radar: 3 returns on it, 1 far away.
        let lidar: Vec<[f32; 3]> = (0..10)
            .flat_map(|i| (0..10).map(move |j| [i as f32, j as f32, 0.0]))
            .collect();
        let radar = [
            [0.1, 0.0, 0.0],
            [5.0, 5.2, 0.0],
            [9.0, 9.0, 0.3],
            [30.0, 0.0, 0.0],
        ];
        let q = input_quality(&radar, &lidar, 0.5).unwrap();
        assert_eq!(q.unsupported_ratio, 0.25);
        assert_eq!(q.f_score.precision, 0.75);
        // LiDAR points within 0.5 of a radar return: (0,0), (5,5), (9,9).
        assert_eq!(q.f_score.recall, 0.03);
        assert_eq!((q.radar_points, q.lidar_points), (4, 100));
        // Empty cases.
        let none = input_quality(&[], &lidar, 0.5).unwrap();
        assert_eq!(none.unsupported_ratio, 0.0);
        assert_eq!(none.f_score.f_score, 0.0);
        let blind = input_quality(&radar, &[], 0.5).unwrap();
        assert_eq!(blind.unsupported_ratio, 1.0);
        let e = input_quality(&[[f32::NAN, 0.0, 0.0]], &lidar, 0.5).unwrap_err();
        assert!(e.to_string().starts_with("radar"), "{e}");
    }
}
