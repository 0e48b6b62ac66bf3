//! Ego motion (the `ego_motion_chassis` table, ~100 Hz) interpolated at any timestamp.

use crate::truckscenes::EgoMotion;

/// Vehicle-frame kinematics at one instant (SI units; angles in radians).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoMotionState {
    pub timestamp: i64,
    pub velocity: [f64; 3],
    pub acceleration: [f64; 3],
    /// yaw, pitch, roll.
    pub attitude: [f64; 3],
    /// yaw rate, pitch rate, roll rate.
    pub rates: [f64; 3],
}

impl From<&EgoMotion> for EgoMotionState {
    fn from(m: &EgoMotion) -> Self {
        Self {
            timestamp: m.timestamp,
            velocity: [m.vx, m.vy, m.vz],
            acceleration: [m.ax, m.ay, m.az],
            attitude: [m.yaw, m.pitch, m.roll],
            rates: [m.yaw_rate, m.pitch_rate, m.roll_rate],
        }
    }
}

/// Ego-motion records sorted by time, with linear interpolation between neighbours.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EgoMotionSeries {
    samples: Vec<EgoMotionState>,
}

impl EgoMotionSeries {
    /// Sorts the records by timestamp (non-finite records are skipped).
    pub fn new(records: &[EgoMotion]) -> Self {
        let mut samples: Vec<EgoMotionState> = records
            .iter()
            .map(EgoMotionState::from)
            .filter(|s| {
                s.velocity
                    .iter()
                    .chain(&s.acceleration)
                    .chain(&s.attitude)
                    .chain(&s.rates)
                    .all(|v| v.is_finite())
            })
            .collect();
        samples.sort_by_key(|s| s.timestamp);
        Self { samples }
    }

    /// The records in time order.
    pub fn samples(&self) -> &[EgoMotionState] {
        &self.samples
    }

    /// Whether there is no record.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The records within `[t0 - margin, t1 + margin]`, plus one on each side when present, so
    /// that interpolation anywhere in `[t0, t1]` gives the same result as on the full series.
    pub fn window(&self, t0: i64, t1: i64) -> Self {
        let lo = self
            .samples
            .partition_point(|s| s.timestamp < t0)
            .saturating_sub(1);
        let hi = (self.samples.partition_point(|s| s.timestamp <= t1) + 1).min(self.samples.len());
        Self {
            samples: self.samples[lo..hi.max(lo)].to_vec(),
        }
    }

    /// Linear interpolation at `t` (held constant outside the recorded span; the angles are
    /// interpolated along the shorter arc). `None` when the series is empty.
    pub fn at(&self, t: i64) -> Option<EgoMotionState> {
        let s = &self.samples;
        let first = s.first()?;
        let last = s.last()?;
        if t <= first.timestamp {
            return Some(EgoMotionState {
                timestamp: t,
                ..*first
            });
        }
        if t >= last.timestamp {
            return Some(EgoMotionState {
                timestamp: t,
                ..*last
            });
        }
        let i = s.partition_point(|x| x.timestamp <= t);
        let (a, b) = (&s[i - 1], &s[i]);
        let span = (b.timestamp - a.timestamp) as f64;
        let w = if span > 0.0 {
            (t - a.timestamp) as f64 / span
        } else {
            0.0
        };
        let lerp3 = |x: [f64; 3], y: [f64; 3]| [0, 1, 2].map(|k| x[k] + w * (y[k] - x[k]));
        let ang3 = |x: [f64; 3], y: [f64; 3]| {
            [0, 1, 2].map(|k| {
                crate::geometry::wrap_angle(x[k] + w * crate::geometry::wrap_angle(y[k] - x[k]))
            })
        };
        Some(EgoMotionState {
            timestamp: t,
            velocity: lerp3(a.velocity, b.velocity),
            acceleration: lerp3(a.acceleration, b.acceleration),
            attitude: ang3(a.attitude, b.attitude),
            rates: lerp3(a.rates, b.rates),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(t: i64, vx: f64, yaw: f64) -> EgoMotion {
        EgoMotion {
            token: t.to_string(),
            timestamp: t,
            vx,
            vy: 0.0,
            vz: 0.0,
            ax: 0.0,
            ay: 0.0,
            az: 0.0,
            yaw,
            pitch: 0.0,
            roll: 0.0,
            yaw_rate: 0.1,
            pitch_rate: 0.0,
            roll_rate: 0.0,
        }
    }

    #[test]
    fn interpolates_linearly_and_clamps() {
        let s = EgoMotionSeries::new(&[rec(20, 3.0, 0.0), rec(0, 1.0, 0.0)]);
        assert_eq!(s.at(10).unwrap().velocity[0], 2.0);
        assert_eq!(s.at(-5).unwrap().velocity[0], 1.0);
        assert_eq!(s.at(99).unwrap().velocity[0], 3.0);
        assert!(EgoMotionSeries::default().at(0).is_none());
    }

    #[test]
    fn yaw_interpolates_across_the_wrap() {
        let pi = std::f64::consts::PI;
        let s = EgoMotionSeries::new(&[rec(0, 0.0, pi - 0.1), rec(10, 0.0, -pi + 0.1)]);
        let y = s.at(5).unwrap().attitude[0];
        assert!((y.abs() - pi).abs() < 1e-9, "{y}");
    }

    #[test]
    fn window_keeps_interpolation_exact() {
        let recs: Vec<_> = (0..100).map(|i| rec(i * 10, i as f64, 0.0)).collect();
        let s = EgoMotionSeries::new(&recs);
        let w = s.window(333, 555);
        for t in [333, 400, 555] {
            assert_eq!(w.at(t), s.at(t));
        }
    }
}
