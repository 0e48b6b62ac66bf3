//! The PCA plane fit of Patchwork++ (`PatchWorkpp::estimate_plane`), operation for operation.
//!
//! The reference accumulates the first and second moments of the points in `f64`, forms the
//! covariance in `f32` and takes its eigen-decomposition with Eigen 3.4's closed-form 3x3
//! solver (`SelfAdjointEigenSolver<Matrix3f>::computeDirect`). The normal is the eigenvector
//! of the smallest eigenvalue, flipped so that `n_z >= 0`; the "singular values" are the
//! eigenvalues (clamped at 0) in descending order. Labels near a threshold depend on the last
//! bits of these numbers, so [`eigen_direct_3x3`] reproduces Eigen's code, including its
//! evaluation order (Eigen sums a fixed-size 3-vector as `a0 + (a1 + a2)`), instead of
//! calling a general solver.

/// One point of a patch: coordinates as the reference stores them (`f32`) and the index of
/// the point in the caller's input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Pt {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub idx: u32,
}

/// The plane state of the reference (`normal_`, `pc_mean_`, `singular_values_`, `d_`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Plane {
    /// Unit normal, `n_z >= 0`.
    pub normal: [f32; 3],
    /// Mean of the fitted points.
    pub mean: [f32; 3],
    /// Eigenvalues of the covariance (clamped at 0), descending.
    pub sv: [f32; 3],
    /// Offset in `n . p + d = 0`.
    pub d: f64,
}

impl Plane {
    /// The reference's `calc_point_to_plane_d`: `n . p` in `f32`, then `+ d` in `f64`.
    #[inline(always)]
    pub fn signed_distance(&self, p: &Pt) -> f64 {
        let [a, b, c] = self.normal;
        (a * p.x + b * p.y + c * p.z) as f64 + self.d
    }
}

impl Default for Plane {
    fn default() -> Self {
        // The reference's members before any fit: zero-sized Eigen vectors. Never read: every
        // patch fits at least once before its plane is used (num_min_pts >= 1, see params).
        Self {
            normal: [0.0, 0.0, 1.0],
            mean: [0.0; 3],
            sv: [0.0; 3],
            d: 0.0,
        }
    }
}

/// Running moments in the reference's order and precision.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Moments {
    n: usize,
    sx: f64,
    sy: f64,
    sz: f64,
    sxx: f64,
    syy: f64,
    szz: f64,
    sxy: f64,
    sxz: f64,
    syz: f64,
}

impl Moments {
    #[inline(always)]
    pub fn add(&mut self, p: &Pt) {
        let (x, y, z) = (p.x as f64, p.y as f64, p.z as f64);
        self.n += 1;
        self.sx += x;
        self.sy += y;
        self.sz += z;
        self.sxx += x * x;
        self.syy += y * y;
        self.szz += z * z;
        self.sxy += x * y;
        self.sxz += x * z;
        self.syz += y * z;
    }

    /// `estimate_plane`: a no-op on an empty set (the reference keeps its previous plane).
    pub fn fit(&self, plane: &mut Plane) {
        let n = self.n;
        if n == 0 {
            return;
        }
        let nf = n as f64;
        let inv_n = 1.0 / nf;
        let (mx, my, mz) = (self.sx * inv_n, self.sy * inv_n, self.sz * inv_n);
        let denom = if n > 1 { (n - 1) as f64 } else { 1.0 };
        let inv_d = 1.0 / denom;
        let c00 = ((self.sxx - nf * mx * mx) * inv_d) as f32;
        let c11 = ((self.syy - nf * my * my) * inv_d) as f32;
        let c22 = ((self.szz - nf * mz * mz) * inv_d) as f32;
        let c01 = ((self.sxy - nf * mx * my) * inv_d) as f32;
        let c02 = ((self.sxz - nf * mx * mz) * inv_d) as f32;
        let c12 = ((self.syz - nf * my * mz) * inv_d) as f32;
        let cov = [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]];
        let mean = [mx as f32, my as f32, mz as f32];

        let (evals, evecs) = eigen_direct_3x3(&cov);
        let evals = evals.map(|e| if e < 0.0 { 0.0 } else { e });
        let mut normal = evecs[0];
        if normal[2] < 0.0 {
            normal = normal.map(|v| -v);
        }
        plane.normal = normal;
        plane.mean = mean;
        plane.sv = [evals[2], evals[1], evals[0]];
        plane.d = -dot3(&normal, &mean) as f64;
    }
}

/// Fits a plane to `pts` (the reference's `estimate_plane`); `plane` is left as it was when
/// `pts` is empty.
#[cfg(test)]
pub(crate) fn fit_plane<'a>(pts: impl IntoIterator<Item = &'a Pt>, plane: &mut Plane) {
    let mut m = Moments::default();
    for p in pts {
        m.add(p);
    }
    m.fit(plane);
}

/// Eigen's sum of a fixed-size 3-vector: `a0 + (a1 + a2)`.
#[inline(always)]
fn sum3(a: f32, b: f32, c: f32) -> f32 {
    a + (b + c)
}

#[inline(always)]
fn dot3(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    sum3(a[0] * b[0], a[1] * b[1], a[2] * b[2])
}

#[inline(always)]
fn squared_norm(a: &[f32; 3]) -> f32 {
    dot3(a, a)
}

#[inline(always)]
fn cross(l: &[f32; 3], r: &[f32; 3]) -> [f32; 3] {
    [
        l[1] * r[2] - l[2] * r[1],
        l[2] * r[0] - l[0] * r[2],
        l[0] * r[1] - l[1] * r[0],
    ]
}

/// `MatrixBase::normalized`: divides by the norm when it is positive.
#[inline(always)]
fn normalized(v: [f32; 3]) -> [f32; 3] {
    let z = squared_norm(&v);
    if z > 0.0 {
        let s = z.sqrt();
        v.map(|c| c / s)
    } else {
        v
    }
}

/// `numext::maxi(a, b)` = `std::max(a, b)` = `(a < b) ? b : a`.
#[inline(always)]
fn maxi(a: f32, b: f32) -> f32 {
    if a < b { b } else { a }
}

/// `direct_selfadjoint_eigenvalues<.., 3, false>::computeRoots` (Eigen 3.4): the roots of the
/// characteristic polynomial of a shifted, scaled symmetric matrix, ascending.
fn compute_roots(m: &[[f32; 3]; 3]) -> [f32; 3] {
    let s_inv3: f32 = 1.0 / 3.0;
    let s_sqrt3: f32 = 3.0f32.sqrt();
    let (m00, m10, m20, m11, m21, m22) = (m[0][0], m[1][0], m[2][0], m[1][1], m[2][1], m[2][2]);
    let c0 = m00 * m11 * m22 + 2.0 * m10 * m20 * m21
        - m00 * m21 * m21
        - m11 * m20 * m20
        - m22 * m10 * m10;
    let c1 = m00 * m11 - m10 * m10 + m00 * m22 - m20 * m20 + m11 * m22 - m21 * m21;
    let c2 = m00 + m11 + m22;
    let c2_over_3 = c2 * s_inv3;
    let a_over_3 = maxi((c2 * c2_over_3 - c1) * s_inv3, 0.0);
    let half_b = 0.5 * (c0 + c2_over_3 * (2.0 * c2_over_3 * c2_over_3 - c1));
    let q = maxi(a_over_3 * a_over_3 * a_over_3 - half_b * half_b, 0.0);
    let rho = a_over_3.sqrt();
    let theta = q.sqrt().atan2(half_b) * s_inv3;
    let cos_theta = theta.cos();
    let sin_theta = theta.sin();
    [
        c2_over_3 - rho * (cos_theta + s_sqrt3 * sin_theta),
        c2_over_3 - rho * (cos_theta - s_sqrt3 * sin_theta),
        c2_over_3 + 2.0 * rho * cos_theta,
    ]
}

/// Column `j` of a row-major 3x3 matrix.
#[inline(always)]
fn col(m: &[[f32; 3]; 3], j: usize) -> [f32; 3] {
    [m[0][j], m[1][j], m[2][j]]
}

/// `extract_kernel`: returns (kernel vector, representative column).
fn extract_kernel(mat: &[[f32; 3]; 3]) -> ([f32; 3], [f32; 3]) {
    // maxCoeff(&i0) keeps the first maximum.
    let diag = [mat[0][0].abs(), mat[1][1].abs(), mat[2][2].abs()];
    let mut i0 = 0;
    for (i, &d) in diag.iter().enumerate().skip(1) {
        if d > diag[i0] {
            i0 = i;
        }
    }
    let representative = col(mat, i0);
    let c0 = cross(&representative, &col(mat, (i0 + 1) % 3));
    let c1 = cross(&representative, &col(mat, (i0 + 2) % 3));
    let n0 = squared_norm(&c0);
    let n1 = squared_norm(&c1);
    let res = if n0 > n1 {
        let s = n0.sqrt();
        c0.map(|v| v / s)
    } else {
        let s = n1.sqrt();
        c1.map(|v| v / s)
    };
    (res, representative)
}

/// Eigen 3.4's `SelfAdjointEigenSolver<Matrix3f>::computeDirect` on a symmetric matrix
/// (row-major; only the lower triangle is read, as Eigen does). Returns the eigenvalues in
/// ascending order and the matching eigenvectors.
pub(crate) fn eigen_direct_3x3(mat: &[[f32; 3]; 3]) -> ([f32; 3], [[f32; 3]; 3]) {
    // selfadjointView<Lower>: mirror the lower triangle.
    let mut scaled = [
        [mat[0][0], mat[1][0], mat[2][0]],
        [mat[1][0], mat[1][1], mat[2][1]],
        [mat[2][0], mat[2][1], mat[2][2]],
    ];
    let shift = sum3(mat[0][0], mat[1][1], mat[2][2]) / 3.0;
    for (i, row) in scaled.iter_mut().enumerate() {
        row[i] -= shift;
    }
    let mut scale = 0.0f32;
    for row in &scaled {
        for &v in row {
            let a = v.abs();
            if a > scale {
                scale = a;
            }
        }
    }
    if scale > 0.0 {
        for row in scaled.iter_mut() {
            for v in row.iter_mut() {
                *v /= scale;
            }
        }
    }
    let mut eivals = compute_roots(&scaled);

    // Eigenvector columns.
    let mut ev = [[0.0f32; 3]; 3];
    if eivals[2] - eivals[0] <= f32::EPSILON {
        ev = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    } else {
        let mut d0 = eivals[2] - eivals[1];
        let d1 = eivals[1] - eivals[0];
        let (mut k, mut l) = (0usize, 2usize);
        if d0 > d1 {
            std::mem::swap(&mut k, &mut l);
            d0 = d1;
        }
        let mut tmp = scaled;
        for (i, row) in tmp.iter_mut().enumerate() {
            row[i] -= eivals[k];
        }
        let (vk, rep) = extract_kernel(&tmp);
        ev[k] = vk;
        ev[l] = rep;
        if d0 <= 2.0 * f32::EPSILON * d1 {
            // Eigen 3.4 as written: subtracts along col(l) itself, then normalises.
            let s = dot3(&ev[k], &ev[l]);
            let cl = ev[l];
            ev[l] = [cl[0] - s * cl[0], cl[1] - s * cl[1], cl[2] - s * cl[2]];
            let z = squared_norm(&ev[l]);
            if z > 0.0 {
                let r = z.sqrt();
                ev[l] = ev[l].map(|v| v / r);
            }
        } else {
            let mut tmp = scaled;
            for (i, row) in tmp.iter_mut().enumerate() {
                row[i] -= eivals[l];
            }
            ev[l] = extract_kernel(&tmp).0;
        }
        ev[1] = normalized(cross(&ev[2], &ev[0]));
    }
    for e in eivals.iter_mut() {
        *e *= scale;
        *e += shift;
    }
    (eivals, ev)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_decomposition(m: [[f32; 3]; 3]) {
        let (vals, vecs) = eigen_direct_3x3(&m);
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2], "{vals:?}");
        let scale = m
            .iter()
            .flatten()
            .fold(0.0f32, |a, v| a.max(v.abs()))
            .max(1e-30);
        for (lambda, v) in vals.iter().zip(vecs.iter()) {
            assert!((squared_norm(v) - 1.0).abs() < 1e-4, "{v:?}");
            for (row, mi) in m.iter().enumerate() {
                let mv = mi[0] * v[0] + mi[1] * v[1] + mi[2] * v[2];
                assert!(
                    (mv - lambda * v[row]).abs() < 2e-4 * scale,
                    "M v != lambda v for {m:?}: {vals:?} {vecs:?}"
                );
            }
        }
    }

    #[test]
    fn eigen_port_decomposes_symmetric_matrices() {
        check_decomposition([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]]);
        check_decomposition([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 0.01]]);
        check_decomposition([[1e-4, 2e-5, 0.0], [2e-5, 3e-4, 1e-6], [0.0, 1e-6, 1e-7]]);
        // Two equal eigenvalues (the near-degenerate branch).
        check_decomposition([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.25]]);
        // All equal: identity eigenvectors.
        let (vals, vecs) = eigen_direct_3x3(&[[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]]);
        assert_eq!(vals, [2.0, 2.0, 2.0]);
        assert_eq!(vecs[0], [1.0, 0.0, 0.0]);
        // Zero matrix (a single-point patch).
        let (vals, _) = eigen_direct_3x3(&[[0.0; 3]; 3]);
        assert_eq!(vals, [0.0; 3]);
    }

    #[test]
    fn plane_fit_of_a_tilted_plane() {
        // z = 0.1 x - 1.7 on a grid: normal ~ (-0.1, 0, 1)/|.|, flatness ~ 0.
        let pts: Vec<Pt> = (0..10)
            .flat_map(|i| (0..10).map(move |j| (i, j)))
            .map(|(i, j)| {
                let (x, y) = (i as f32 * 0.5, j as f32 * 0.5);
                Pt {
                    x,
                    y,
                    z: 0.1 * x - 1.7,
                    idx: 0,
                }
            })
            .collect();
        let mut plane = Plane::default();
        fit_plane(&pts, &mut plane);
        let n = plane.normal;
        let norm = (1.0f32 + 0.01).sqrt();
        assert!(
            (n[0] + 0.1 / norm).abs() < 1e-4 && n[1].abs() < 1e-4,
            "{n:?}"
        );
        assert!((n[2] - 1.0 / norm).abs() < 1e-4);
        assert!(plane.sv[2] < 1e-6 && plane.sv[0] >= plane.sv[1]);
        for p in &pts {
            assert!(plane.signed_distance(p).abs() < 1e-4);
        }
    }

    #[test]
    fn empty_fit_keeps_the_previous_plane() {
        let mut plane = Plane {
            normal: [0.0, 1.0, 0.0],
            mean: [1.0, 2.0, 3.0],
            sv: [3.0, 2.0, 1.0],
            d: 5.0,
        };
        let before = plane;
        fit_plane(&[], &mut plane);
        assert_eq!(plane, before);
    }
}
