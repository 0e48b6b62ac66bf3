//! Doppler-guided motion compensation (paper Sec. 3.3, ALGORITHMS.md section 1).
//!
//! 1. Static residual `r_j = v_d,j + u_j . v_s,j` with `v_s,j` the source radar's velocity
//!    over ground at acquisition (keyframe axes) and `u_j` the unit line of sight from that
//!    radar to the point. A static point has `r_j = 0` up to noise.
//! 2. Points with `|r_j| > residual_min` are dynamic candidates, clustered by DBSCAN in xy.
//! 3. Per cluster the horizontal velocity `v_c` solves the 2x2 least squares
//!    `min_v sum_j (u_j,xy . v - r_j)^2` (the object moves horizontally, so
//!    `v_d,j = u_j . (v - v_s,j)` becomes `u_j,xy . v = r_j`), guarded against ill conditioning
//!    (all lines of sight nearly parallel).
//! 4. Each clustered point moves `x_xy += dt_j v_c` to where its object is at the keyframe.
//!    Static points, RCS and Doppler are unchanged.

use super::grid::XyGrid;
use crate::cloud::HyperCloud;

/// What to do with a cluster whose lines of sight are nearly parallel, so that only the
/// velocity component along them is observable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IllConditioned {
    /// Leave the cluster unshifted (ALGORITHMS.md: reject).
    Skip,
    /// Use the minimum-norm solution: the observable (radial) component only (the default:
    /// measured on the synthetic world, it keeps oncoming and receding traffic compensated).
    #[default]
    Radial,
}

/// Parameters of motion compensation. `residual_min`, `eps` and `min_pts` are our choices (the
/// paper does not give them).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CompensateConfig {
    /// Static-residual threshold for a dynamic candidate, m/s.
    pub residual_min: f32,
    /// DBSCAN neighbourhood radius in xy, metres.
    pub eps: f32,
    /// DBSCAN core-point neighbour count (the point itself included).
    pub min_pts: usize,
    /// Smallest accepted ratio of the 2x2 normal matrix's eigenvalues (1e-3: lines of sight
    /// spread by ~2 deg rms).
    pub min_eigen_ratio: f64,
    /// Largest accepted standard error of the velocity across the lines of sight, m/s:
    /// `max(rms residual, doppler_sigma) / sqrt(lambda_min)`. A cluster seen under a narrow
    /// angle has an unobservable cross component; beyond this it is ill conditioned.
    pub max_velocity_std: f64,
    /// Doppler noise floor for the standard error, m/s.
    pub doppler_sigma: f64,
    /// Returns whose Doppler disagrees with the cluster fit by more than
    /// `max(outlier_sigmas * 1.4826 * median |error|, outlier_min)` are refitted without and left unshifted
    /// (clutter and ghosts that DBSCAN merged into an object).
    pub outlier_sigmas: f64,
    pub outlier_min: f64,
    pub ill_conditioned: IllConditioned,
    /// Largest accepted cluster speed, m/s (faster solutions are outliers).
    pub max_speed: f64,
}

impl Default for CompensateConfig {
    fn default() -> Self {
        Self {
            residual_min: 0.5,
            eps: 1.5,
            min_pts: 3,
            min_eigen_ratio: 1e-3,
            max_velocity_std: 1.0,
            doppler_sigma: 0.1,
            outlier_sigmas: 3.0,
            outlier_min: 1.0,
            ill_conditioned: IllConditioned::Radial,
            max_speed: 60.0,
        }
    }
}

impl CompensateConfig {
    /// Checks the values; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        for (v, k) in [
            (f64::from(self.residual_min), "residual_min"),
            (f64::from(self.eps), "eps"),
            (self.max_speed, "max_speed"),
            (self.max_velocity_std, "max_velocity_std"),
            (self.doppler_sigma, "doppler_sigma"),
            (self.outlier_sigmas, "outlier_sigmas"),
            (self.outlier_min, "outlier_min"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("compensate.{k} must be a positive number, got {v}"));
            }
        }
        if !(self.min_eigen_ratio.is_finite() && (0.0..=1.0).contains(&self.min_eigen_ratio)) {
            return Err(format!(
                "compensate.min_eigen_ratio must be in [0, 1], got {}",
                self.min_eigen_ratio
            ));
        }
        if self.min_pts == 0 {
            return Err("compensate.min_pts must be at least 1".into());
        }
        Ok(())
    }
}

/// What compensation did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct CompensateStats {
    pub dynamic_candidates: usize,
    pub clusters: usize,
    /// Clusters with both velocity components.
    pub solved: usize,
    /// Clusters shifted by their radial component only.
    pub radial_only: usize,
    /// Clusters left unshifted.
    pub ill_conditioned: usize,
    /// Clustered returns whose Doppler disagreed with their cluster (left unshifted).
    pub outliers: usize,
    pub shifted_points: usize,
}

/// One solved cluster.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterVelocity {
    /// Indices of its points in the cloud.
    pub points: Vec<u32>,
    /// Horizontal velocity over ground, keyframe axes; `None` when left unshifted.
    pub velocity: Option<[f64; 2]>,
}

/// Static residual and line of sight of every point.
pub fn static_residuals(cloud: &HyperCloud) -> Vec<(f32, [f32; 3])> {
    let sensors: Vec<([f32; 3], [f32; 3])> = cloud
        .sweeps
        .iter()
        .map(|s| (s.position(), s.velocity.map(|v| v as f32)))
        .collect();
    cloud
        .points
        .iter()
        .map(|p| {
            let (s, vs) = sensors[p.sweep as usize];
            let d = [p.xyz[0] - s[0], p.xyz[1] - s[1], p.xyz[2] - s[2]];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if n <= f32::EPSILON {
                return (0.0, [0.0; 3]);
            }
            let u = [d[0] / n, d[1] / n, d[2] / n];
            (p.v_d + u[0] * vs[0] + u[1] * vs[1] + u[2] * vs[2], u)
        })
        .collect()
}

/// DBSCAN over `points` (xy only): the cluster id of each point, `None` for noise.
pub fn dbscan_xy(points: &[[f32; 3]], eps: f32, min_pts: usize) -> Vec<Option<u32>> {
    let flat: Vec<[f32; 3]> = points.iter().map(|p| [p[0], p[1], 0.0]).collect();
    let grid = XyGrid::new(&flat, eps);
    let n = flat.len();
    let mut label: Vec<Option<u32>> = vec![None; n];
    let mut visited = vec![false; n];
    let mut next = 0u32;
    let mut nb = Vec::new();
    let mut queue = Vec::new();
    for i in 0..n {
        if visited[i] {
            continue;
        }
        visited[i] = true;
        nb.clear();
        grid.within(flat[i], eps, &mut nb);
        if nb.len() < min_pts {
            continue;
        }
        let id = next;
        next += 1;
        label[i] = Some(id);
        queue.clear();
        queue.extend(nb.iter().copied());
        while let Some(j) = queue.pop() {
            let j = j as usize;
            if label[j].is_none() {
                label[j] = Some(id);
            }
            if visited[j] {
                continue;
            }
            visited[j] = true;
            nb.clear();
            grid.within(flat[j], eps, &mut nb);
            if nb.len() >= min_pts {
                queue.extend(
                    nb.iter()
                        .copied()
                        .filter(|&k| !visited[k as usize] || label[k as usize].is_none()),
                );
            }
        }
    }
    label
}

/// The normal equations of `u_xy . v = r` over a set of rows.
#[derive(Debug, Clone, Copy, Default)]
struct Normal {
    a: f64,
    b: f64,
    c: f64,
    bx: f64,
    by: f64,
    n: usize,
}

impl Normal {
    fn add(&mut self, u: [f64; 2], r: f64) {
        self.a += u[0] * u[0];
        self.b += u[0] * u[1];
        self.c += u[1] * u[1];
        self.bx += u[0] * r;
        self.by += u[1] * r;
        self.n += 1;
    }

    /// Eigenvalues (max, min) of `[[a, b], [b, c]]`.
    fn eigen(&self) -> (f64, f64) {
        let tr = self.a + self.c;
        let disc = (((self.a - self.c) * 0.5).powi(2) + self.b * self.b).sqrt();
        (tr * 0.5 + disc, tr * 0.5 - disc)
    }

    fn full(&self) -> [f64; 2] {
        let det = self.a * self.c - self.b * self.b;
        [
            (self.c * self.bx - self.b * self.by) / det,
            (self.a * self.by - self.b * self.bx) / det,
        ]
    }

    /// The minimum-norm solution along the principal direction (the radial component).
    fn radial(&self, l_max: f64) -> [f64; 2] {
        let e = if self.b.abs() > 1e-12 {
            let (x, y) = (l_max - self.c, self.b);
            let nrm = (x * x + y * y).sqrt();
            [x / nrm, y / nrm]
        } else if self.a >= self.c {
            [1.0, 0.0]
        } else {
            [0.0, 1.0]
        };
        let s = (e[0] * self.bx + e[1] * self.by) / l_max;
        [e[0] * s, e[1] * s]
    }
}

/// How a cluster's velocity was obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Solution {
    /// Both components observable.
    Full([f64; 2]),
    /// Only the component along the lines of sight ([`IllConditioned::Radial`]).
    Radial([f64; 2]),
}

impl Solution {
    pub fn velocity(&self) -> [f64; 2] {
        match *self {
            Solution::Full(v) | Solution::Radial(v) => v,
        }
    }
}

/// The least-squares horizontal velocity of `u_xy . v = r` over `(u, r)` rows, with the
/// conditioning guard of `cfg`; `None` when nothing is observable or the guard says skip.
pub fn solve_velocity(rows: &[([f64; 2], f64)], cfg: &CompensateConfig) -> Option<Solution> {
    let mut nm = Normal::default();
    for &(u, r) in rows {
        nm.add(u, r);
    }
    let (l_max, l_min) = nm.eigen();
    if nm.n == 0 || l_max.is_nan() || l_max <= 1e-12 {
        return None;
    }
    if nm.n >= 2 && l_min > 0.0 && l_min / l_max >= cfg.min_eigen_ratio {
        let v = nm.full();
        let dof = (nm.n as f64 - 2.0).max(1.0);
        let sse: f64 = rows
            .iter()
            .map(|(u, r)| (u[0] * v[0] + u[1] * v[1] - r).powi(2))
            .sum();
        let sigma = (sse / dof).sqrt().max(cfg.doppler_sigma);
        if sigma / l_min.sqrt() <= cfg.max_velocity_std {
            return Some(Solution::Full(v));
        }
    }
    match cfg.ill_conditioned {
        IllConditioned::Skip => None,
        IllConditioned::Radial => Some(Solution::Radial(nm.radial(l_max))),
    }
}

/// [`solve_velocity`] with outlier rejection by consensus: candidate velocities from pairs of
/// rows (a deterministic set of at most `256` pairs with non-parallel lines of sight), the one
/// that agrees with the most rows within `outlier_min` wins, rows farther than
/// `max(outlier_sigmas * 1.4826 * median |error|, outlier_min)` from it are outliers, and the
/// guarded least squares runs on the rest. Returns the solution and the inlier mask.
pub fn solve_robust(
    rows: &[([f64; 2], f64)],
    cfg: &CompensateConfig,
) -> (Option<Solution>, Vec<bool>) {
    let n = rows.len();
    let err_of = |v: [f64; 2]| -> Vec<f64> {
        rows.iter()
            .map(|(u, r)| (u[0] * v[0] + u[1] * v[1] - r).abs())
            .collect()
    };
    let mut best: Option<(usize, f64, [f64; 2])> = None;
    if n >= 3 {
        let pairs = (n * (n - 1) / 2).min(256);
        let mut tried = 0;
        let mut step = 1;
        'outer: while tried < pairs && step < n {
            for i in 0..n {
                let j = (i + step) % n;
                if i == j {
                    continue;
                }
                let ((ui, ri), (uj, rj)) = (rows[i], rows[j]);
                let det = ui[0] * uj[1] - ui[1] * uj[0];
                tried += 1;
                if det.abs() >= 0.05 {
                    let v = [
                        (ri * uj[1] - rj * ui[1]) / det,
                        (ui[0] * rj - uj[0] * ri) / det,
                    ];
                    let e = err_of(v);
                    let count = e.iter().filter(|x| **x <= cfg.outlier_min).count();
                    let sum: f64 = e.iter().map(|x| x.min(cfg.outlier_min)).sum();
                    if best.is_none_or(|(c, s, _)| count > c || (count == c && sum < s)) {
                        best = Some((count, sum, v));
                    }
                }
                if tried >= pairs {
                    break 'outer;
                }
            }
            step += 1;
        }
    }
    let inlier = match best {
        Some((_, _, v)) => {
            let e = err_of(v);
            let mut sorted = e.clone();
            sorted.sort_by(f64::total_cmp);
            let thr = (cfg.outlier_sigmas * 1.4826 * sorted[n / 2]).max(cfg.outlier_min);
            let mask: Vec<bool> = e.iter().map(|x| *x <= thr).collect();
            if mask.iter().filter(|k| **k).count() >= 2 {
                mask
            } else {
                vec![true; n]
            }
        }
        None => vec![true; n],
    };
    let kept: Vec<([f64; 2], f64)> = rows
        .iter()
        .zip(&inlier)
        .filter(|(_, k)| **k)
        .map(|(r, _)| *r)
        .collect();
    (solve_velocity(&kept, cfg), inlier)
}

/// Compensates `cloud` in place and returns what it did and the clusters.
pub fn compensate(
    cloud: &mut HyperCloud,
    cfg: &CompensateConfig,
) -> (CompensateStats, Vec<ClusterVelocity>) {
    let res = static_residuals(cloud);
    let cand: Vec<u32> = (0..cloud.points.len() as u32)
        .filter(|&i| res[i as usize].0.abs() > cfg.residual_min)
        .collect();
    let cand_xyz: Vec<[f32; 3]> = cand.iter().map(|&i| cloud.points[i as usize].xyz).collect();
    let labels = dbscan_xy(&cand_xyz, cfg.eps, cfg.min_pts);
    let n_clusters = labels.iter().flatten().max().map_or(0, |m| *m as usize + 1);
    let mut clusters: Vec<ClusterVelocity> = (0..n_clusters)
        .map(|_| ClusterVelocity {
            points: Vec::new(),
            velocity: None,
        })
        .collect();
    for (k, l) in labels.iter().enumerate() {
        if let Some(l) = l {
            clusters[*l as usize].points.push(cand[k]);
        }
    }
    let mut stats = CompensateStats {
        dynamic_candidates: cand.len(),
        clusters: n_clusters,
        ..Default::default()
    };
    for cl in &mut clusters {
        let rows: Vec<([f64; 2], f64)> = cl
            .points
            .iter()
            .map(|&i| {
                let (r, u) = res[i as usize];
                ([f64::from(u[0]), f64::from(u[1])], f64::from(r))
            })
            .collect();
        let (sol, inlier) = solve_robust(&rows, cfg);
        let v = sol
            .map(|s| s.velocity())
            .filter(|v| v[0].hypot(v[1]) <= cfg.max_speed && v.iter().all(|x| x.is_finite()));
        match (v, sol) {
            (Some(v), Some(s)) => {
                match s {
                    Solution::Full(_) => stats.solved += 1,
                    Solution::Radial(_) => stats.radial_only += 1,
                }
                for (&i, _) in cl.points.iter().zip(&inlier).filter(|(_, k)| **k) {
                    let p = &mut cloud.points[i as usize];
                    p.xyz[0] += (f64::from(p.dt) * v[0]) as f32;
                    p.xyz[1] += (f64::from(p.dt) * v[1]) as f32;
                    stats.shifted_points += 1;
                }
                stats.outliers += inlier.iter().filter(|k| !**k).count();
            }
            _ => stats.ill_conditioned += 1,
        }
        cl.velocity = v;
    }
    (stats, clusters)
}
