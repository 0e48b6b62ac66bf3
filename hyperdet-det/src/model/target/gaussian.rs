//! Gaussian heatmap targets (CenterNet, Zhou et al. 2019; OpenPCDet `centernet_utils`).
//!
//! The radius is CenterNet's `gaussian_radius`: the smallest of the three radii at which a
//! corner-shifted box still has IoU `min_overlap` with the true one (the three quadratic cases
//! of CornerNet), kept exactly as the reference computes them (its `r1`, `r2` divide by 2
//! where the quadratic formula would divide by `2a`; OpenPCDet and CenterPoint keep that).
//! The kernel is `exp(-(x^2 + y^2) / (2 sigma^2))` with `sigma = (2r + 1) / 6` on the
//! `(2r + 1)^2` window, values below `f64::EPSILON * max` set to 0, drawn into the heatmap by
//! element-wise max.

use thiserror::Error;

/// ALGORITHMS.md section 7: radius with min_overlap 0.1 (OpenPCDet's `GAUSSIAN_OVERLAP`).
pub const DEFAULT_MIN_OVERLAP: f64 = 0.1;

/// A heatmap buffer that does not match its stated shape.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("heatmap: {len} values for shape {height} x {width}")]
pub struct HeatmapError {
    pub len: usize,
    pub height: usize,
    pub width: usize,
}

/// CenterNet's Gaussian radius (in cells) for a box of `height` x `width` cells.
pub fn gaussian_radius(height: f64, width: f64, min_overlap: f64) -> f64 {
    let a1 = 1.0;
    let b1 = height + width;
    let c1 = width * height * (1.0 - min_overlap) / (1.0 + min_overlap);
    let r1 = (b1 + (b1 * b1 - 4.0 * a1 * c1).sqrt()) / 2.0;

    let a2 = 4.0;
    let b2 = 2.0 * (height + width);
    let c2 = (1.0 - min_overlap) * width * height;
    let r2 = (b2 + (b2 * b2 - 4.0 * a2 * c2).sqrt()) / 2.0;

    let a3 = 4.0 * min_overlap;
    let b3 = -2.0 * min_overlap * (height + width);
    let c3 = (min_overlap - 1.0) * width * height;
    let r3 = (b3 + (b3 * b3 - 4.0 * a3 * c3).sqrt()) / 2.0;

    r1.min(r2).min(r3)
}

/// The integer radius a target uses: `max(min_radius, floor(gaussian_radius))` (OpenPCDet:
/// `max(MIN_RADIUS, int(radius))`, MIN_RADIUS 2); 0-sized or non-finite boxes get
/// `min_radius`.
pub fn heatmap_radius(height: f64, width: f64, min_overlap: f64, min_radius: usize) -> usize {
    let r = gaussian_radius(height, width, min_overlap);
    if r.is_finite() && r > 0.0 {
        (r.floor() as usize).max(min_radius)
    } else {
        min_radius
    }
}

/// The Gaussian's value at squared distance `dist2` (cells) from the centre for `radius`
/// (VoxelNeXt's sparse targets: `draw_gaussian_to_heatmap_voxels`).
pub fn gaussian_value(dist2: f64, radius: usize) -> f64 {
    let sigma = (2 * radius + 1) as f64 / 6.0;
    (-dist2 / (2.0 * sigma * sigma)).exp()
}

/// The `(2r + 1)^2` kernel, row-major, centre 1.
pub fn gaussian_kernel(radius: usize) -> Vec<f64> {
    let d = 2 * radius + 1;
    let r = radius as f64;
    let mut k: Vec<f64> = (0..d * d)
        .map(|i| {
            let y = (i / d) as f64 - r;
            let x = (i % d) as f64 - r;
            gaussian_value(x * x + y * y, radius)
        })
        .collect();
    let max = k.iter().copied().fold(0.0, f64::max);
    for v in &mut k {
        if *v < f64::EPSILON * max {
            *v = 0.0;
        }
    }
    k
}

/// Visits the cells of the `(2r + 1)^2` kernel window of `radius` centred at cell
/// `center = [x, y]` that lie on a `height x width` map: `visit(x, y, value)` with the kernel's
/// value there (a centre outside the map visits the part that overlaps). The one walk of the
/// window, shared by [`draw_gaussian`] and the dense target assignment.
pub fn for_each_kernel_cell(
    height: usize,
    width: usize,
    center: [i64; 2],
    radius: usize,
    mut visit: impl FnMut(usize, usize, f32),
) {
    let kernel = gaussian_kernel(radius);
    let d = 2 * radius as i64 + 1;
    let r = radius as i64;
    let [cx, cy] = center;
    for ky in 0..d {
        let y = cy + ky - r;
        if y < 0 || y >= height as i64 {
            continue;
        }
        for kx in 0..d {
            let x = cx + kx - r;
            if x < 0 || x >= width as i64 {
                continue;
            }
            visit(
                x as usize,
                y as usize,
                kernel[(ky * d + kx) as usize] as f32,
            );
        }
    }
}

/// Draws the kernel of `radius` centred at cell `center = [x, y]` into `heatmap` (row-major
/// `height x width`) by element-wise max, clipped to the map (a centre outside draws the part
/// that overlaps).
pub fn draw_gaussian(
    heatmap: &mut [f32],
    height: usize,
    width: usize,
    center: [i64; 2],
    radius: usize,
) -> Result<(), HeatmapError> {
    if heatmap.len() != height * width {
        return Err(HeatmapError {
            len: heatmap.len(),
            height,
            width,
        });
    }
    for_each_kernel_cell(height, width, center, radius, |x, y, v| {
        let cell = &mut heatmap[y * width + x];
        *cell = cell.max(v);
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radius_by_hand() {
        // h = w = 10, o = 0.1:
        // r1 = (20 + sqrt(400 - 4 * 100 * 0.9 / 1.1)) / 2 = 14.26
        // r2 = (40 + sqrt(1600 - 16 * 90)) / 2 = (40 + sqrt(160)) / 2 = 26.32
        // r3: a3 = 0.4, b3 = -4, c3 = -90: (-4 + sqrt(16 + 144)) / 2 = 4.3246
        let r1 = (20.0 + (400.0f64 - 400.0 * 0.9 / 1.1).sqrt()) / 2.0;
        let r2 = (40.0 + 160.0f64.sqrt()) / 2.0;
        let r3 = (-4.0 + 160.0f64.sqrt()) / 2.0;
        let want = r1.min(r2).min(r3);
        assert!((want - r3).abs() < 1e-12);
        assert!((r3 - 4.324_555).abs() < 1e-6);
        assert!((gaussian_radius(10.0, 10.0, 0.1) - want).abs() < 1e-12);
        assert_eq!(heatmap_radius(10.0, 10.0, 0.1, 2), 4);
        assert_eq!(heatmap_radius(10.0, 10.0, 0.1, 5), 5);
        assert_eq!(heatmap_radius(1.0, 1.0, 0.1, 2), 2);
        assert_eq!(heatmap_radius(0.0, 0.0, 0.1, 2), 2);
    }
}

#[cfg(test)]
mod drawing_tests {
    use super::*;

    #[test]
    fn kernel_values_by_hand() {
        // r = 2: sigma = 5 / 6, value at distance 1 = exp(-1 / (2 * 25 / 36)) = exp(-0.72).
        let k = gaussian_kernel(2);
        assert_eq!(k.len(), 25);
        assert_eq!(k[12], 1.0);
        assert!((k[13] - (-0.72f64).exp()).abs() < 1e-12);
        assert!((k[0] - (-8.0 * 0.72f64).exp()).abs() < 1e-12);
        assert_eq!(k[11], k[13]);
        assert_eq!(k[7], k[17]);
        assert!((gaussian_value(1.0, 2) - (-0.72f64).exp()).abs() < 1e-12);
    }

    #[test]
    fn drawing_clips_and_keeps_the_maximum() {
        // r = 1 (sigma 0.5) at the corner (0, 0) of a 3 x 4 map.
        let mut h = vec![0.0f32; 12];
        draw_gaussian(&mut h, 3, 4, [0, 0], 1).unwrap();
        let e2 = (-2.0f64).exp() as f32;
        let e4 = (-4.0f64).exp() as f32;
        assert_eq!(
            h,
            vec![1.0, e2, 0.0, 0.0, e2, e4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
        // A second peak next to it: element-wise max, the first peak stays 1.
        draw_gaussian(&mut h, 3, 4, [1, 0], 1).unwrap();
        assert_eq!(h[0], 1.0);
        assert_eq!(h[1], 1.0);
        assert_eq!(h[2], e2);
        assert_eq!(h[4], e2);
        // A centre outside the map draws only the overlap.
        let mut g = vec![0.0f32; 12];
        draw_gaussian(&mut g, 3, 4, [-1, 1], 1).unwrap();
        assert_eq!(g[4], e2);
        assert_eq!(g[0], e4);
        assert_eq!(g.iter().filter(|&&v| v > 0.0).count(), 3);
        draw_gaussian(&mut g, 3, 4, [100, 100], 2).unwrap();
        assert!(draw_gaussian(&mut g, 4, 4, [0, 0], 1).is_err());
    }
}
