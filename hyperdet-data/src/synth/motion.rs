//! Closed-form motion along the road and the kinematic state it gives (shared by the agents
//! and the ego truck): lane following with a sinusoidal speed change and an optional smooth
//! lane change ([`RoadMotion`]), and a rigid body's state at one instant ([`ActorState`]).
//!
//! Positions are pure functions of time, so every sensor reading and every keyframe annotation
//! see the same motion, and the devkit's centred-difference velocities agree with the
//! simulated ones.

/// A planned lane change: start time, lateral displacement, duration (seconds, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneChange {
    pub t: f64,
    pub dd: f64,
    pub duration: f64,
}

/// Lane following: arc length and lateral offset as closed-form functions of time.
///
/// `v(t) = v0 + dv sin(omega t + phase)` along the direction `dir` (+1 or -1), so
/// `s(t) = s0 + dir (v0 t + dv/omega (cos phase - cos(omega t + phase))) - dir lag`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadMotion {
    pub s0: f64,
    pub dir: f64,
    pub v0: f64,
    pub dv: f64,
    pub omega: f64,
    pub phase: f64,
    pub d0: f64,
    pub lane_change: Option<LaneChange>,
    /// Arc length behind the leader whose path this follows (towed trailers), metres.
    pub lag: f64,
}

impl RoadMotion {
    /// A vehicle at `(s0, d0)` moving at constant speed `v0` along `dir`.
    pub fn constant(s0: f64, d0: f64, dir: f64, v0: f64) -> Self {
        Self {
            s0,
            dir,
            v0,
            dv: 0.0,
            omega: 1.0,
            phase: 0.0,
            d0,
            lane_change: None,
            lag: 0.0,
        }
    }

    fn delay(&self) -> f64 {
        if self.lag > 0.0 {
            self.lag / self.v0.max(1.0)
        } else {
            0.0
        }
    }

    /// Signed speed along +s.
    pub fn s_dot(&self, t: f64) -> f64 {
        self.dir * (self.v0 + self.dv * (self.omega * t + self.phase).sin())
    }

    pub fn s(&self, t: f64) -> f64 {
        let travelled = self.v0 * t
            + self.dv / self.omega * (self.phase.cos() - (self.omega * t + self.phase).cos());
        self.s0 + self.dir * (travelled - self.lag)
    }

    pub fn d(&self, t: f64) -> f64 {
        let t = t - self.delay();
        match self.lane_change {
            Some(lc) => {
                let u = ((t - lc.t) / lc.duration).clamp(0.0, 1.0);
                self.d0 + lc.dd * u * u * (3.0 - 2.0 * u)
            }
            None => self.d0,
        }
    }

    pub fn d_dot(&self, t: f64) -> f64 {
        let t = t - self.delay();
        match self.lane_change {
            Some(lc) => {
                let u = (t - lc.t) / lc.duration;
                if (0.0..=1.0).contains(&u) {
                    lc.dd * 6.0 * u * (1.0 - u) / lc.duration
                } else {
                    0.0
                }
            }
            None => 0.0,
        }
    }
}

/// An agent's kinematic state at one instant, scene-local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActorState {
    pub center: [f64; 3],
    pub yaw: f64,
    pub velocity: [f64; 3],
    pub yaw_rate: f64,
}

impl ActorState {
    /// Planar speed.
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }

    /// Velocity of the material point `p` of the rigid body (rotation about z only).
    pub fn point_velocity(&self, p: [f64; 3]) -> [f64; 3] {
        let rx = p[0] - self.center[0];
        let ry = p[1] - self.center[1];
        [
            self.velocity[0] - self.yaw_rate * ry,
            self.velocity[1] + self.yaw_rate * rx,
            self.velocity[2],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_motion_position_integrates_speed() {
        let m = RoadMotion {
            s0: 10.0,
            dir: 1.0,
            v0: 20.0,
            dv: 2.0,
            omega: 0.3,
            phase: 0.4,
            d0: -1.8,
            lane_change: Some(LaneChange {
                t: 2.0,
                dd: 3.5,
                duration: 4.0,
            }),
            lag: 0.0,
        };
        let h = 1e-4;
        for k in 0..20 {
            let t = k as f64 * 0.7;
            let fd = (m.s(t + h) - m.s(t - h)) / (2.0 * h);
            assert!((fd - m.s_dot(t)).abs() < 1e-6);
            let fdd = (m.d(t + h) - m.d(t - h)) / (2.0 * h);
            assert!(
                (fdd - m.d_dot(t)).abs() < 1e-5,
                "{t}: {fdd} vs {}",
                m.d_dot(t)
            );
        }
        assert!((m.d(20.0) - 1.7).abs() < 1e-12);
    }
}
