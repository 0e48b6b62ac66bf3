//! The road and the ground of one scene, in the scene-local metric frame (x east, y north, z up;
//! the global UTM frame is this frame shifted by the scene's origin).
//!
//! The road is a centreline parameterised by arc length `s` with piecewise-constant curvature
//! (straights and arcs), sampled every [`Road::DS`] metres; a point of the road plane is
//! addressed by road coordinates `(s, d)`, `d` the signed lateral offset (positive to the left of
//! increasing `s`). Traffic is right-handed: the ego's carriageway (travelling towards +s) lies at
//! `d < 0`, the oncoming one at `d > 0`.
//!
//! The ground is a plane with a small grade plus a roughness height field (a sum of a few
//! sinusoids): a ground that a ground-removal step has to fit, not a flat `z = 0`.

use rand::Rng;

/// Lane layout of a road (the same along its whole length).
#[derive(Debug, Clone, PartialEq)]
pub struct Lanes {
    pub lane_width: f64,
    /// Lanes towards +s (the ego's direction).
    pub forward: usize,
    /// Lanes towards -s.
    pub backward: usize,
    /// Width of the central reservation (0 = a painted centre line).
    pub median: f64,
    /// Paved shoulder beyond the outermost lane.
    pub shoulder: f64,
}

impl Lanes {
    /// Lateral offset of the centre of forward lane `i` (0 = next to the median).
    pub fn forward_lane(&self, i: usize) -> f64 {
        -(self.median / 2.0 + (i as f64 + 0.5) * self.lane_width)
    }

    /// Lateral offset of the centre of backward lane `i` (0 = next to the median).
    pub fn backward_lane(&self, i: usize) -> f64 {
        self.median / 2.0 + (i as f64 + 0.5) * self.lane_width
    }

    /// Right road edge (outer edge of the forward shoulder), d < 0.
    pub fn right_edge(&self) -> f64 {
        -(self.median / 2.0 + self.forward as f64 * self.lane_width + self.shoulder)
    }

    /// Left road edge, d > 0.
    pub fn left_edge(&self) -> f64 {
        self.median / 2.0 + self.backward as f64 * self.lane_width + self.shoulder
    }
}

/// The centreline of one scene's road.
#[derive(Debug, Clone)]
pub struct Road {
    /// Arc length of the first sample.
    pub s_min: f64,
    xy: Vec<[f64; 2]>,
    heading: Vec<f64>,
    curvature: Vec<f64>,
    pub lanes: Lanes,
}

/// The centreline at one arc length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadPoint {
    pub xy: [f64; 2],
    pub heading: f64,
    pub curvature: f64,
}

impl RoadPoint {
    /// Unit tangent.
    pub fn tangent(&self) -> [f64; 2] {
        [self.heading.cos(), self.heading.sin()]
    }
    /// Unit normal (to the left).
    pub fn normal(&self) -> [f64; 2] {
        [-self.heading.sin(), self.heading.cos()]
    }
}

impl Road {
    /// Sample spacing of the centreline, metres.
    pub const DS: f64 = 0.5;

    /// A road over `[s_min, s_max]` through the origin at `s = 0` with initial heading
    /// `heading0`, made of straights and arcs of curvature up to `max_curvature`, each piece
    /// `piece_len` metres long on average.
    pub fn random<R: Rng>(
        rng: &mut R,
        lanes: Lanes,
        s_min: f64,
        s_max: f64,
        heading0: f64,
        max_curvature: f64,
        piece_len: f64,
    ) -> Self {
        // Curvature profile by pieces, defined on [s_min, s_max].
        let n = ((s_max - s_min) / Self::DS).ceil() as usize + 1;
        let mut kappa = vec![0.0; n];
        let mut i = 0;
        while i < n {
            let len = (piece_len * (0.5 + rng.random::<f64>())).max(20.0);
            let k = if max_curvature > 0.0 && rng.random::<f64>() < 0.6 {
                let mag = max_curvature * (0.2 + 0.8 * rng.random::<f64>());
                if rng.random::<bool>() { mag } else { -mag }
            } else {
                0.0
            };
            let m = ((len / Self::DS) as usize).max(1);
            for v in kappa.iter_mut().skip(i).take(m) {
                *v = k;
            }
            i += m;
        }
        Self::from_curvature(lanes, s_min, heading0, kappa)
    }

    /// An arc of constant curvature `kappa` (1/m) through the origin with heading `heading0`.
    pub fn arc(lanes: Lanes, s_min: f64, s_max: f64, heading0: f64, kappa: f64) -> Self {
        let n = ((s_max - s_min) / Self::DS).ceil() as usize + 1;
        Self::from_curvature(lanes, s_min, heading0, vec![kappa; n])
    }

    /// A straight road along heading `heading0`.
    pub fn straight(lanes: Lanes, s_min: f64, s_max: f64, heading0: f64) -> Self {
        let n = ((s_max - s_min) / Self::DS).ceil() as usize + 1;
        Self::from_curvature(lanes, s_min, heading0, vec![0.0; n])
    }

    /// Integrates a curvature profile (one value per sample) so that `s = 0` lies at the
    /// origin with heading `heading0`.
    fn from_curvature(lanes: Lanes, s_min: f64, heading0: f64, kappa: Vec<f64>) -> Self {
        let n = kappa.len();
        let i0 = ((-s_min) / Self::DS).round().clamp(0.0, (n - 1) as f64) as usize;
        let mut heading = vec![0.0; n];
        let mut xy = vec![[0.0; 2]; n];
        heading[i0] = heading0;
        for i in i0 + 1..n {
            heading[i] = heading[i - 1] + kappa[i - 1] * Self::DS;
            let h = 0.5 * (heading[i] + heading[i - 1]);
            xy[i] = [
                xy[i - 1][0] + Self::DS * h.cos(),
                xy[i - 1][1] + Self::DS * h.sin(),
            ];
        }
        for i in (0..i0).rev() {
            heading[i] = heading[i + 1] - kappa[i] * Self::DS;
            let h = 0.5 * (heading[i] + heading[i + 1]);
            xy[i] = [
                xy[i + 1][0] - Self::DS * h.cos(),
                xy[i + 1][1] - Self::DS * h.sin(),
            ];
        }
        Self {
            s_min: -(i0 as f64) * Self::DS,
            xy,
            heading,
            curvature: kappa,
            lanes,
        }
    }

    /// Largest arc length covered.
    pub fn s_max(&self) -> f64 {
        self.s_min + (self.xy.len() - 1) as f64 * Self::DS
    }

    /// The centreline at `s` (linear interpolation; clamped beyond the ends and extended
    /// straight there).
    pub fn at(&self, s: f64) -> RoadPoint {
        let u = (s - self.s_min) / Self::DS;
        let last = self.xy.len() - 1;
        if u <= 0.0 || u >= last as f64 {
            let i = if u <= 0.0 { 0 } else { last };
            let h = self.heading[i];
            let ds = s - (self.s_min + i as f64 * Self::DS);
            return RoadPoint {
                xy: [self.xy[i][0] + ds * h.cos(), self.xy[i][1] + ds * h.sin()],
                heading: h,
                curvature: 0.0,
            };
        }
        let i = u.floor() as usize;
        let f = u - i as f64;
        let lerp = |a: f64, b: f64| a + f * (b - a);
        RoadPoint {
            xy: [
                lerp(self.xy[i][0], self.xy[i + 1][0]),
                lerp(self.xy[i][1], self.xy[i + 1][1]),
            ],
            heading: lerp(self.heading[i], self.heading[i + 1]),
            curvature: self.curvature[i],
        }
    }

    /// The scene-local (x, y) of road coordinates `(s, d)`.
    pub fn world(&self, s: f64, d: f64) -> [f64; 2] {
        let p = self.at(s);
        let n = p.normal();
        [p.xy[0] + d * n[0], p.xy[1] + d * n[1]]
    }

    /// Road coordinates of a scene-local point, by Newton steps from `s_hint` (valid within a
    /// curvature radius of the centreline, which is where the world places anything).
    pub fn to_road(&self, xy: [f64; 2], s_hint: f64) -> (f64, f64) {
        let mut s = s_hint;
        for _ in 0..6 {
            let p = self.at(s);
            let t = p.tangent();
            let dx = xy[0] - p.xy[0];
            let dy = xy[1] - p.xy[1];
            let along = dx * t[0] + dy * t[1];
            s += along;
            if along.abs() < 1e-6 {
                break;
            }
        }
        let p = self.at(s);
        let n = p.normal();
        (s, (xy[0] - p.xy[0]) * n[0] + (xy[1] - p.xy[1]) * n[1])
    }
}

/// The ground: `z = z0 + gx x + gy y + roughness(x, y)` in the scene-local frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Ground {
    pub z0: f64,
    pub gx: f64,
    pub gy: f64,
    /// (kx, ky, phase, amplitude) of each roughness component.
    waves: Vec<[f64; 4]>,
}

impl Ground {
    /// A flat, smooth ground at z = 0.
    pub fn flat() -> Self {
        Self {
            z0: 0.0,
            gx: 0.0,
            gy: 0.0,
            waves: Vec::new(),
        }
    }

    /// A random plane with grade up to `max_grade` and roughness of amplitude `roughness`
    /// (wavelengths 0.4 m to 12 m: texture, ruts and undulation).
    pub fn random<R: Rng>(rng: &mut R, max_grade: f64, roughness: f64) -> Self {
        let grade = max_grade * rng.random::<f64>();
        let dir = rng.random::<f64>() * std::f64::consts::TAU;
        let n = if roughness > 0.0 { 6 } else { 0 };
        let waves = (0..n)
            .map(|k| {
                let wavelength = 0.4 * 30f64.powf(k as f64 / 5.0);
                let a = rng.random::<f64>() * std::f64::consts::TAU;
                let kk = std::f64::consts::TAU / wavelength;
                [
                    kk * a.cos(),
                    kk * a.sin(),
                    rng.random::<f64>() * std::f64::consts::TAU,
                    roughness * (0.3 + 0.7 * rng.random::<f64>()) / (n as f64).sqrt(),
                ]
            })
            .collect();
        Self {
            z0: 0.0,
            gx: grade * dir.cos(),
            gy: grade * dir.sin(),
            waves,
        }
    }

    /// Height of the plane (without roughness).
    pub fn plane(&self, x: f64, y: f64) -> f64 {
        self.z0 + self.gx * x + self.gy * y
    }

    /// Height of the ground surface (plane + roughness).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        self.plane(x, y) + self.roughness(x, y)
    }

    /// Roughness offset above the plane.
    pub fn roughness(&self, x: f64, y: f64) -> f64 {
        self.waves
            .iter()
            .map(|w| w[3] * (w[0] * x + w[1] * y + w[2]).sin())
            .sum()
    }

    /// Unit normal of the plane.
    pub fn normal(&self) -> [f64; 3] {
        let n = (self.gx * self.gx + self.gy * self.gy + 1.0).sqrt();
        [-self.gx / n, -self.gy / n, 1.0 / n]
    }

    /// Ray parameter where `o + t d` meets the plane, if ahead.
    pub fn intersect(&self, o: [f64; 3], d: [f64; 3]) -> Option<f64> {
        // z - gx x - gy y = z0 along the ray.
        let denom = d[2] - self.gx * d[0] - self.gy * d[1];
        if denom >= -1e-12 {
            return None;
        }
        let t = (self.z0 - (o[2] - self.gx * o[0] - self.gy * o[1])) / denom;
        (t > 0.0).then_some(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn lanes() -> Lanes {
        Lanes {
            lane_width: 3.75,
            forward: 2,
            backward: 2,
            median: 3.0,
            shoulder: 2.5,
        }
    }

    #[test]
    fn road_coordinates_round_trip_on_curves() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let road = Road::random(&mut rng, lanes(), -300.0, 900.0, 0.7, 1.0 / 300.0, 150.0);
        for k in 0..50 {
            let s = -250.0 + 20.0 * k as f64;
            let d = -12.0 + (k % 7) as f64 * 4.0;
            let p = road.world(s, d);
            let (s2, d2) = road.to_road(p, s + 15.0);
            assert!(
                (s2 - s).abs() < 0.05 && (d2 - d).abs() < 0.05,
                "{s} {d} -> {s2} {d2}"
            );
        }
        let o = road.at(0.0);
        assert!(o.xy[0].abs() < 1e-9 && o.xy[1].abs() < 1e-9);
        assert!((o.heading - 0.7).abs() < 1e-9);
    }

    #[test]
    fn ground_intersection_lies_on_plane() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let g = Ground::random(&mut rng, 0.05, 0.03);
        let o = [3.0, -2.0, 2.5];
        let d = [0.8, 0.1, -0.2];
        let t = g.intersect(o, d).unwrap();
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        assert!((p[2] - g.plane(p[0], p[1])).abs() < 1e-9);
        assert!(g.intersect(o, [1.0, 0.0, 0.3]).is_none());
        assert!(g.roughness(1.0, 2.0).abs() <= 0.03 * 2.5);
    }
}
