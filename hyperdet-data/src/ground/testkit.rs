//! Ray-cast LiDAR frames for ground-removal tests, benchmarks and reference fixtures.
//!
//! A 64-beam spinning LiDAR on a vehicle driving along a street: sloped, undulating and rough
//! ground with raised sidewalks behind kerbs, a grass embankment on one side and a raised
//! plaza on the other, building facades with gaps,
//! parked and moving cars and trucks (oriented boxes), poles, trees (trunk + porous crown),
//! bushes, the vehicle's own bonnet inside `min_range`, random dropouts, range noise, and
//! reflection noise below the road on steep beams (the case Patchwork++'s RNR removes).
//! Points are in the sensor frame (z up, ground near `z = -sensor_height`), column by column
//! as a spinning sensor fires.
//!
//! Deterministic in the spec: every ray draws from its own hash-seeded generator, so the
//! frames do not depend on the number of threads. Coordinates are quantised to 2^-10 m and
//! intensities to 2^-8, so a frame regenerated on another machine is bit-identical even if
//! its libm rounds a sine differently in the last place (and sums of coordinates are exact).
//! This is not the synthetic world (`synth`): it is a fixed test scene for one sensor.

use crate::pcd::{Column, ColumnData, PcdError, PointTable};
use rayon::prelude::*;
use std::f64::consts::PI;

/// What to generate.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarSceneSpec {
    pub seed: u64,
    /// Consecutive frames (10 Hz).
    pub frames: usize,
    pub beams: usize,
    /// Azimuth steps per revolution.
    pub columns: usize,
    /// Elevation of the top and bottom beams, degrees.
    pub elevation_top_deg: f64,
    pub elevation_bottom_deg: f64,
    /// Mounting height above the ground below the sensor, metres.
    pub sensor_height: f64,
    /// Distance driven per frame along +x, metres.
    pub step: f64,
    pub max_range: f64,
    /// Standard deviation of the range noise, metres.
    pub range_noise: f64,
    /// Fraction of rays without a return.
    pub dropout: f64,
    /// Fraction of rays below -15 deg that come back as a reflection below the road.
    pub reflection_rate: f64,
    /// Quantise coordinates to 2^-10 m and intensities to 2^-8 (see the module doc); off, the
    /// values are the ray-cast `f64`s rounded to `f32`.
    pub quantize: bool,
}

impl Default for LidarSceneSpec {
    fn default() -> Self {
        Self {
            seed: 7,
            frames: 5,
            beams: 64,
            columns: 1800,
            elevation_top_deg: 2.0,
            elevation_bottom_deg: -24.8,
            sensor_height: 1.9,
            step: 1.0,
            max_range: 120.0,
            range_noise: 0.015,
            dropout: 0.02,
            reflection_rate: 0.01,
            quantize: true,
        }
    }
}

/// One frame: sensor-frame points and intensities in [0, 1].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LidarFrame {
    pub xyz: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
}

impl LidarFrame {
    /// The frame as a PCD table: `x y z intensity`, float32.
    pub fn to_table(&self) -> PointTable {
        let col = |name: &str, v: Vec<f32>| Column {
            name: name.into(),
            count: 1,
            data: ColumnData::F32(v),
        };
        let axis = |k: usize| self.xyz.iter().map(|p| p[k]).collect::<Vec<f32>>();
        PointTable::unorganized(
            self.xyz.len(),
            vec![
                col("x", axis(0)),
                col("y", axis(1)),
                col("z", axis(2)),
                col("intensity", self.intensity.clone()),
            ],
        )
    }

    /// `x y z intensity` of a PCD table (any other fields ignored), values as stored.
    pub fn from_table(table: &PointTable) -> Result<Self, PcdError> {
        let [x, y, z, i] = ["x", "y", "z", "intensity"].map(|f| table.column_f32(f));
        let (x, y, z, intensity) = (x?, y?, z?, i?);
        Ok(Self {
            xyz: (0..x.len()).map(|k| [x[k], y[k], z[k]]).collect(),
            intensity,
        })
    }

    /// FNV-1a over the bits of `x y z intensity` of every point: identifies the exact input
    /// a reference fixture was computed on.
    pub fn hash(&self) -> u64 {
        cloud_hash(&self.xyz, &self.intensity)
    }
}

/// FNV-1a (64-bit) over the little-endian bits of `x y z intensity` per point.
pub fn cloud_hash(xyz: &[[f32; 3]], intensity: &[f32]) -> u64 {
    let mut h = crate::hash::Fnv1a::new();
    for (p, i) in xyz.iter().zip(intensity) {
        for v in [p[0], p[1], p[2], *i] {
            h.write(&v.to_bits().to_le_bytes());
        }
    }
    h.finish()
}

/// All frames of the spec.
pub fn lidar_sequence(spec: &LidarSceneSpec) -> Vec<LidarFrame> {
    let scene = Scene::new(spec);
    (0..spec.frames).map(|f| scene.frame(spec, f)).collect()
}

/// Frame `index` of the spec's sequence (any index, also beyond `spec.frames`).
pub fn lidar_frame(spec: &LidarSceneSpec, index: usize) -> LidarFrame {
    Scene::new(spec).frame(spec, index)
}

/// SplitMix64: a tiny deterministic generator.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }
    /// Standard normal (Box-Muller).
    fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }
}

fn mix(a: u64, b: u64) -> u64 {
    Rng::new(a ^ b.wrapping_mul(0x9e37_79b9_7f4a_7c15)).next_u64()
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Material {
    Asphalt,
    Concrete,
    Verge,
    Facade,
    Vehicle,
    Metal,
    Foliage,
    Bonnet,
}

impl Material {
    fn intensity(self, rng: &mut Rng) -> f64 {
        let (a, b) = match self {
            Material::Asphalt => (0.05, 0.25),
            Material::Concrete => (0.25, 0.45),
            Material::Verge => (0.12, 0.35),
            Material::Facade => (0.3, 0.7),
            Material::Vehicle => (0.2, 0.6),
            Material::Metal => (0.4, 0.85),
            Material::Foliage => (0.08, 0.4),
            Material::Bonnet => (0.5, 0.9),
        };
        rng.range(a, b)
    }
}

/// A box with a yaw about z; `z0` its bottom.
#[derive(Debug, Clone, Copy)]
struct OBox {
    c: [f64; 2],
    z0: f64,
    half: [f64; 3],
    yaw: f64,
    mat: Material,
}

#[derive(Debug, Clone, Copy)]
struct Cylinder {
    c: [f64; 2],
    z0: f64,
    z1: f64,
    r: f64,
    mat: Material,
}

/// A porous sphere: a crossing ray returns with probability `density`, at a random depth.
#[derive(Debug, Clone, Copy)]
struct Crown {
    c: [f64; 3],
    r: f64,
    density: f64,
}

#[derive(Debug, Clone)]
struct Scene {
    seed: u64,
    /// Ground model coefficients.
    slope: [f64; 2],
    phase: [f64; 4],
    road_half: f64,
    kerb: f64,
    verge_y: f64,
    boxes: Vec<OBox>,
    cylinders: Vec<Cylinder>,
    crowns: Vec<Crown>,
    /// Moving cars: index into `boxes` and speed along x per frame.
    movers: Vec<(usize, f64)>,
}

impl Scene {
    fn new(spec: &LidarSceneSpec) -> Self {
        let mut rng = Rng::new(mix(spec.seed, 0x5eed));
        let mut s = Scene {
            seed: spec.seed,
            slope: [rng.range(0.005, 0.02), rng.range(-0.01, 0.01)],
            phase: std::array::from_fn(|_| rng.range(0.0, 2.0 * PI)),
            road_half: 6.5,
            kerb: 0.15,
            verge_y: 10.0,
            boxes: Vec::new(),
            cylinders: Vec::new(),
            crowns: Vec::new(),
            movers: Vec::new(),
        };
        let (x_lo, x_hi) = (-140.0, 160.0);
        // Facades on both sides, with gaps.
        for side in [-1.0, 1.0] {
            let mut x = x_lo;
            while x < x_hi {
                let len = rng.range(8.0, 30.0);
                if rng.unit() < 0.8 {
                    let depth = rng.range(8.0, 20.0);
                    let y_front = side * rng.range(13.0, 18.0);
                    let cx = x + len / 2.0;
                    let cy = y_front + side * depth / 2.0;
                    let z0 = s.ground(cx, y_front) - 0.5;
                    s.boxes.push(OBox {
                        c: [cx, cy],
                        z0,
                        half: [len / 2.0, depth / 2.0, rng.range(2.0, 8.0)],
                        yaw: rng.range(-0.03, 0.03),
                        mat: Material::Facade,
                    });
                }
                x += len + rng.range(2.0, 12.0);
            }
        }
        // Parked cars along both kerbs, a few trucks, moving cars in the lanes.
        for side in [-1.0, 1.0] {
            let mut x = x_lo + rng.range(0.0, 10.0);
            while x < x_hi {
                let truck = rng.unit() < 0.12;
                let (l, w, h) = if truck {
                    (rng.range(7.0, 12.0), 2.5, rng.range(3.0, 3.8))
                } else {
                    (
                        rng.range(4.0, 5.0),
                        rng.range(1.7, 1.95),
                        rng.range(1.4, 1.7),
                    )
                };
                if rng.unit() < 0.65 {
                    let cy = side * (s.road_half - 1.3);
                    s.push_vehicle(x + l / 2.0, cy, [l, w, h], rng.range(-0.05, 0.05));
                }
                x += l + rng.range(1.0, 9.0);
            }
        }
        for k in 0..10 {
            let lane = if k % 2 == 0 { 3.2 } else { -3.2 };
            let x = rng.range(-60.0, 90.0);
            let l = rng.range(4.0, 5.0);
            let idx = s.boxes.len();
            s.push_vehicle(x, lane, [l, 1.85, 1.55], rng.range(-0.02, 0.02));
            s.movers.push((
                idx,
                rng.range(0.5, 1.8) * if lane > 0.0 { -1.0 } else { 1.0 },
            ));
        }
        // Poles on the sidewalks, trees and bushes on the verges.
        for side in [-1.0, 1.0] {
            let mut x = x_lo;
            while x < x_hi {
                let y = side * (s.road_half + 0.6);
                let g = s.ground(x, y);
                s.cylinders.push(Cylinder {
                    c: [x, y],
                    z0: g - 0.2,
                    z1: g + rng.range(4.5, 8.0),
                    r: rng.range(0.08, 0.16),
                    mat: Material::Metal,
                });
                x += rng.range(18.0, 32.0);
            }
            let mut x = x_lo;
            while x < x_hi {
                let y = side * rng.range(s.verge_y + 0.5, 12.5);
                let g = s.ground(x, y);
                if rng.unit() < 0.5 {
                    let h = rng.range(2.0, 3.5);
                    s.cylinders.push(Cylinder {
                        c: [x, y],
                        z0: g - 0.2,
                        z1: g + h + 0.5,
                        r: rng.range(0.12, 0.25),
                        mat: Material::Foliage,
                    });
                    let r = rng.range(1.5, 3.0);
                    s.crowns.push(Crown {
                        c: [x, y, g + h + r * 0.7],
                        r,
                        density: rng.range(0.5, 0.9),
                    });
                } else {
                    let r = rng.range(0.5, 1.1);
                    s.crowns.push(Crown {
                        c: [x, y, g + r * 0.5],
                        r,
                        density: rng.range(0.6, 0.95),
                    });
                }
                x += rng.range(3.0, 9.0);
            }
        }
        s
    }

    fn push_vehicle(&mut self, cx: f64, cy: f64, lwh: [f64; 3], yaw: f64) {
        let z0 = self.ground(cx, cy) + 0.25; // body on wheels
        self.boxes.push(OBox {
            c: [cx, cy],
            z0,
            half: [lwh[0] / 2.0, lwh[1] / 2.0, (lwh[2] - 0.25) / 2.0],
            yaw,
            mat: Material::Vehicle,
        });
        // Wheels / under-body skirt down to the road.
        self.boxes.push(OBox {
            c: [cx, cy],
            z0: z0 - 0.25,
            half: [lwh[0] / 2.0 - 0.4, lwh[1] / 2.0 - 0.05, 0.125],
            yaw,
            mat: Material::Metal,
        });
    }

    /// Ground height in the world frame and its material.
    fn ground_mat(&self, x: f64, y: f64) -> (f64, Material) {
        let p = &self.phase;
        let base = self.slope[0] * x
            + self.slope[1] * y
            + 0.35 * (x / 37.0 + p[0]).sin()
            + 0.2 * (y / 23.0 + p[1]).sin() * (x / 51.0).cos()
            + 0.012 * (1.7 * x + p[2]).sin() * (1.3 * y + p[3]).sin()
            + 0.006 * (4.1 * x + 3.3 * y).sin();
        let ay = y.abs();
        // Crowned road, kerb step to the sidewalk.
        let crown = -0.015 * (ay / self.road_half).min(1.0).powi(2) * self.road_half;
        let kerb = self.kerb * smoothstep(self.road_half - 0.03, self.road_half + 0.03, ay);
        // Beyond the verge line: on +y a grass embankment rising at 18 % (up to 2 m), on -y a
        // paved plaza 0.45 m up a step: elevated ground near the sensor, the case of
        // Patchwork++'s temporal ground revert.
        let rough = 0.04 * (2.3 * x + p[1]).sin() * (1.9 * y).cos();
        let beyond = if y > 0.0 {
            -0.05 + rough + (0.18 * (ay - self.verge_y)).clamp(0.0, 2.0)
        } else {
            0.2 * rough + 0.45 * smoothstep(self.verge_y + 1.0, self.verge_y + 1.1, ay)
        };
        let verge = smoothstep(self.verge_y - 0.2, self.verge_y + 0.2, ay) * beyond;
        let z = base + crown + kerb + verge;
        let mat = if ay < self.road_half {
            Material::Asphalt
        } else if ay < self.verge_y {
            Material::Concrete
        } else {
            Material::Verge
        };
        (z, mat)
    }

    fn ground(&self, x: f64, y: f64) -> f64 {
        self.ground_mat(x, y).0
    }

    fn frame(&self, spec: &LidarSceneSpec, index: usize) -> LidarFrame {
        let ox = index as f64 * spec.step;
        let oz = self.ground(ox, 0.0) + spec.sensor_height;
        let origin = [ox, 0.0, oz];
        // Moving vehicles advance; everything else is static.
        let mut boxes = self.boxes.clone();
        for &(i, v) in &self.movers {
            let dx = v * index as f64;
            for b in boxes.iter_mut().skip(i).take(2) {
                b.c[0] += dx;
            }
        }
        // Re-seat the movers on the ground at their new place.
        for &(i, _) in &self.movers {
            let g = self.ground(boxes[i].c[0], boxes[i].c[1]) + 0.25;
            boxes[i].z0 = g;
            boxes[i + 1].z0 = g - 0.25;
        }
        // The vehicle's own bonnet, fixed to the sensor.
        let bonnet = OBox {
            c: [ox + 1.1, 0.0],
            z0: oz - spec.sensor_height + 0.5,
            half: [0.8, 1.2, (spec.sensor_height - 1.0) / 2.0],
            yaw: 0.0,
            mat: Material::Bonnet,
        };
        boxes.push(bonnet);
        let spin = (index as f64 * 0.0371).rem_euclid(2.0 * PI / spec.columns as f64);
        let beams = spec.beams;
        let elev: Vec<f64> = (0..beams)
            .map(|b| {
                let t = if beams > 1 {
                    b as f64 / (beams - 1) as f64
                } else {
                    0.0
                };
                let mut jr = Rng::new(mix(self.seed, 0xbea0 + b as u64));
                (spec.elevation_top_deg
                    + t * (spec.elevation_bottom_deg - spec.elevation_top_deg)
                    + jr.range(-0.03, 0.03))
                .to_radians()
            })
            .collect();
        let per_column: Vec<Vec<([f32; 3], f32)>> = (0..spec.columns)
            .into_par_iter()
            .map(|c| {
                let az = 2.0 * PI * c as f64 / spec.columns as f64 + spin;
                let mut out = Vec::with_capacity(beams);
                for (b, &el) in elev.iter().enumerate() {
                    let ray_seed = mix(mix(self.seed, index as u64), (c as u64) << 16 | b as u64);
                    let mut rng = Rng::new(ray_seed);
                    let dir = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                    if let Some(p) = self.cast(spec, origin, dir, el, &boxes, &mut rng) {
                        out.push(p);
                    }
                }
                out
            })
            .collect();
        let mut frame = LidarFrame::default();
        for col in per_column {
            for (p, i) in col {
                frame.xyz.push(p);
                frame.intensity.push(i);
            }
        }
        frame
    }

    /// One ray: the nearest return, in the sensor frame, quantised.
    fn cast(
        &self,
        spec: &LidarSceneSpec,
        o: [f64; 3],
        d: [f64; 3],
        el: f64,
        boxes: &[OBox],
        rng: &mut Rng,
    ) -> Option<([f32; 3], f32)> {
        if rng.unit() < spec.dropout {
            return None;
        }
        let mut best = spec.max_range;
        let mut mat = None;
        for b in boxes {
            if let Some(t) = ray_obox(o, d, b)
                && t < best
            {
                best = t;
                mat = Some(b.mat);
            }
        }
        for c in &self.cylinders {
            if let Some(t) = ray_cylinder(o, d, c)
                && t < best
            {
                best = t;
                mat = Some(c.mat);
            }
        }
        for c in &self.crowns {
            if let Some((t0, t1)) = ray_sphere(o, d, c.c, c.r)
                && t0 < best
            {
                // Each crossed crown: a return with probability `density` somewhere inside.
                let u = rng.unit();
                let depth = rng.unit();
                if u < c.density {
                    let t = t0 + depth * (t1 - t0) * 0.6;
                    if t < best {
                        best = t;
                        mat = Some(Material::Foliage);
                    }
                }
            }
        }
        if let Some((t, m)) = self.ray_ground(o, d, best) {
            best = t;
            mat = Some(m);
        }
        let m = mat?;
        let mut t = best + spec.range_noise * rng.normal();
        let mut intensity = m.intensity(rng);
        // Reflections off the road on steep beams: the return appears farther along the ray,
        // below the road, and weak.
        if el.to_degrees() < -15.0
            && matches!(m, Material::Asphalt | Material::Concrete)
            && rng.unit() < spec.reflection_rate
        {
            t += rng.range(1.5, 6.0);
            intensity = rng.range(0.01, 0.3);
        }
        let intensity = intensity.clamp(0.0, 1.0);
        if !spec.quantize {
            return Some((
                [(t * d[0]) as f32, (t * d[1]) as f32, (t * d[2]) as f32],
                intensity as f32,
            ));
        }
        let q = |v: f64| ((v * 1024.0).round() / 1024.0) as f32;
        let p = [q(t * d[0]), q(t * d[1]), q(t * d[2])];
        let qi = ((intensity * 256.0).round() / 256.0) as f32;
        Some((p, qi))
    }

    /// First crossing of the ground before `t_max`: marching with a step growing with range,
    /// then bisection.
    fn ray_ground(&self, o: [f64; 3], d: [f64; 3], t_max: f64) -> Option<(f64, Material)> {
        let f = |t: f64| o[2] + t * d[2] - self.ground(o[0] + t * d[0], o[1] + t * d[1]);
        let mut t0 = 0.0;
        let mut f0 = f(0.0);
        if f0 <= 0.0 {
            return None;
        }
        while t0 < t_max {
            let t1 = (t0 + (0.02 * t0).clamp(0.05, 1.0)).min(t_max);
            let f1 = f(t1);
            if f1 <= 0.0 {
                let (mut a, mut b) = (t0, t1);
                for _ in 0..40 {
                    let m = 0.5 * (a + b);
                    if f(m) > 0.0 { a = m } else { b = m }
                }
                let t = 0.5 * (a + b);
                let mat = self.ground_mat(o[0] + t * d[0], o[1] + t * d[1]).1;
                return Some((t, mat));
            }
            t0 = t1;
            f0 = f1;
        }
        let _ = f0;
        None
    }
}

fn smoothstep(a: f64, b: f64, x: f64) -> f64 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn ray_obox(o: [f64; 3], d: [f64; 3], b: &OBox) -> Option<f64> {
    let (s, c) = b.yaw.sin_cos();
    let (px, py) = (o[0] - b.c[0], o[1] - b.c[1]);
    // Into the box frame (rotate by -yaw); z relative to the box centre.
    let lo = [c * px + s * py, -s * px + c * py, o[2] - (b.z0 + b.half[2])];
    let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
    let (mut tmin, mut tmax) = (1e-6f64, f64::INFINITY);
    for k in 0..3 {
        if ld[k].abs() < 1e-12 {
            if lo[k].abs() > b.half[k] {
                return None;
            }
        } else {
            let t1 = (-b.half[k] - lo[k]) / ld[k];
            let t2 = (b.half[k] - lo[k]) / ld[k];
            tmin = tmin.max(t1.min(t2));
            tmax = tmax.min(t1.max(t2));
            if tmin > tmax {
                return None;
            }
        }
    }
    Some(tmin)
}

fn ray_cylinder(o: [f64; 3], d: [f64; 3], c: &Cylinder) -> Option<f64> {
    let (px, py) = (o[0] - c.c[0], o[1] - c.c[1]);
    let a = d[0] * d[0] + d[1] * d[1];
    if a < 1e-12 {
        return None;
    }
    let b = 2.0 * (px * d[0] + py * d[1]);
    let cc = px * px + py * py - c.r * c.r;
    let disc = b * b - 4.0 * a * cc;
    if disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / (2.0 * a);
    if t <= 1e-6 {
        return None;
    }
    let z = o[2] + t * d[2];
    (z >= c.z0 && z <= c.z1).then_some(t)
}

fn ray_sphere(o: [f64; 3], d: [f64; 3], c: [f64; 3], r: f64) -> Option<(f64, f64)> {
    let p = [o[0] - c[0], o[1] - c[1], o[2] - c[2]];
    let b = p[0] * d[0] + p[1] * d[1] + p[2] * d[2];
    let cc = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let (t0, t1) = (-b - s, -b + s);
    (t0 > 1e-6).then_some((t0, t1))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// FNV-1a over the little-endian f32 bits, as a Python `struct.pack('<f')` loop gives it.
    #[test]
    fn cloud_hash_value_is_pinned() {
        assert_eq!(
            cloud_hash(&[[1.5, -2.0, 0.25]], &[7.0]),
            0x0b88_4c4c_e26b_2e82
        );
    }

    #[test]
    fn frames_are_deterministic_and_realistic_in_size() {
        let spec = LidarSceneSpec {
            columns: 360,
            frames: 2,
            ..Default::default()
        };
        let a = lidar_sequence(&spec);
        let b = lidar_sequence(&spec);
        assert_eq!(a, b);
        assert_ne!(a[0].hash(), a[1].hash());
        // 64 x 360 rays, most return.
        let n = a[0].xyz.len();
        assert!(n > 18_000 && n < 23_040, "{n}");
        // Quantised.
        for p in &a[0].xyz {
            for v in p {
                assert_eq!((v * 1024.0).fract(), 0.0);
            }
        }
        // The ground is about sensor_height below the sensor near the vehicle.
        let near: Vec<f32> = a[0]
            .xyz
            .iter()
            .filter(|p| (p[0] * p[0] + p[1] * p[1]).sqrt() < 8.0 && p[2] < -1.0)
            .map(|p| p[2])
            .collect();
        let mean = near.iter().sum::<f32>() / near.len() as f32;
        assert!((mean + 1.9).abs() < 0.3, "{mean}");
    }
}
