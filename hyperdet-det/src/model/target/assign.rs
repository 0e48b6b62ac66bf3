//! Target assignment on the heads' BEV cells (OpenPCDet `CenterHead.assign_target_of_single_head`
//! and `VoxelNeXtHead.assign_target_of_single_head`).
//!
//! Cell coordinates are integer `(x, y)` indices of the stride-8 map; a box centre is
//! `f = (c - range_min) / cell` in the same units. Radius: CenterNet's with the box's length and
//! width in cells, at least `min_radius`.
//! - Dense (CenterPoint): the Gaussian kernel drawn by max on the `(2r + 1)^2` window around the
//!   centre cell `floor(f)`, which is the positive.
//! - Sparse (VoxelNeXt): the Gaussian of the squared distance from `f` to every active cell of
//!   the sample; the positive is the active cell nearest to `f`, set to 1.
//!
//! Regression target at the positive: `[f - cell, z, ln l, ln w, ln h, cos yaw, sin yaw, vx, vy]`
//! (NaN velocity left NaN: the L1 loss skips it). Boxes whose centre cell lies outside the map
//! are skipped, as OpenPCDet does.

use super::gaussian::{for_each_kernel_cell, gaussian_value, heatmap_radius};
use crate::model::BevCells;
use crate::model::config::DetectorConfig;
use crate::sample::GtBox;

/// One class group's targets.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HeadTargets {
    /// `[N, classes]`, row-major.
    pub heatmap: Vec<f32>,
    /// Positive cells (row indices into the cells), one per assigned box.
    pub index: Vec<i64>,
    /// `[M, 10]` regression targets, row-major.
    pub reg: Vec<f32>,
}

/// The box's regression codes given its centre offset from the positive cell.
pub fn regression_codes(b: &GtBox, offset: [f64; 2]) -> [f32; 10] {
    let bb = &b.bbox;
    let [w, l, h] = [bb.wlh.x, bb.wlh.y, bb.wlh.z];
    [
        offset[0] as f32,
        offset[1] as f32,
        bb.center.z as f32,
        l.max(1e-3).ln() as f32,
        w.max(1e-3).ln() as f32,
        h.max(1e-3).ln() as f32,
        bb.yaw.cos() as f32,
        bb.yaw.sin() as f32,
        bb.velocity.x as f32,
        bb.velocity.y as f32,
    ]
}

/// Targets of every head for `boxes[b]` of each batch entry `b` (`GtBox::class` indexes the
/// flattened class groups; other classes are ignored).
pub fn assign_targets(
    cfg: &DetectorConfig,
    cells: &BevCells,
    boxes: &[Vec<GtBox>],
) -> Vec<HeadTargets> {
    let slots: Vec<(usize, usize)> = cfg
        .class_groups
        .iter()
        .enumerate()
        .flat_map(|(g, cs)| (0..cs.len()).map(move |k| (g, k)))
        .collect();
    let n = cells.rows.len();
    let mut out: Vec<HeadTargets> = cfg
        .class_groups
        .iter()
        .map(|g| HeadTargets {
            heatmap: vec![0.0; n * g.len()],
            ..Default::default()
        })
        .collect();
    let [h, w] = cells.shape;
    let cell = cfg.bev_cell();
    let (x0, y0) = (cfg.grid.range[0], cfg.grid.range[1]);
    // rows of each batch entry (sparse)
    let mut by_batch: Vec<Vec<usize>> = vec![Vec::new(); cells.batch_size];
    if !cells.dense {
        for (i, r) in cells.rows.iter().enumerate() {
            if let Some(v) = by_batch.get_mut(r[0] as usize) {
                v.push(i);
            }
        }
    }
    for (b, bx) in boxes.iter().enumerate().take(cells.batch_size) {
        for gt in bx {
            let Some(&(g, k)) = slots.get(gt.class) else {
                continue;
            };
            let classes = cfg.class_groups[g].len();
            let fx = (gt.bbox.center.x - x0) / cell[0];
            let fy = (gt.bbox.center.y - y0) / cell[1];
            if !(fx >= 0.0 && fy >= 0.0 && fx < w as f64 && fy < h as f64) {
                continue;
            }
            let radius = heatmap_radius(
                gt.bbox.wlh.y / cell[0],
                gt.bbox.wlh.x / cell[1],
                cfg.target.min_overlap,
                cfg.target.min_radius,
            );
            let t = &mut out[g];
            let (pos, cx, cy) = if cells.dense {
                let (cx, cy) = (fx.floor() as i64, fy.floor() as i64);
                let base = b * h * w;
                for_each_kernel_cell(h, w, [cx, cy], radius, |x, y, value| {
                    let v = &mut t.heatmap[(base + y * w + x) * classes + k];
                    *v = v.max(value);
                });
                (base + cy as usize * w + cx as usize, cx, cy)
            } else {
                let rows = &by_batch[b];
                let mut best: Option<(f64, usize)> = None;
                for &i in rows {
                    let [_, y, x] = cells.rows[i];
                    let d2 = (f64::from(x) - fx).powi(2) + (f64::from(y) - fy).powi(2);
                    let v = &mut t.heatmap[i * classes + k];
                    *v = v.max(gaussian_value(d2, radius) as f32);
                    if best.is_none_or(|(bd, _)| d2 < bd) {
                        best = Some((d2, i));
                    }
                }
                let Some((_, i)) = best else {
                    continue;
                };
                let [_, y, x] = cells.rows[i];
                (i, i64::from(x), i64::from(y))
            };
            t.heatmap[pos * classes + k] = 1.0;
            t.index.push(pos as i64);
            t.reg
                .extend(regression_codes(gt, [fx - cx as f64, fy - cy as f64]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::Arch;
    use hyperdet_data::geometry::Box3;

    fn cfg() -> DetectorConfig {
        let mut c = DetectorConfig::new(Arch::CenterPoint);
        c.grid.range = [0.0, 0.0, -3.0, 25.6, 25.6, 5.0];
        c.grid.voxel_size = [0.2, 0.2, 0.25];
        c.class_groups = vec![vec!["car".into()], vec!["truck".into(), "bus".into()]];
        c
    }

    fn gt(x: f64, y: f64, class: usize) -> GtBox {
        let mut b = Box3::new([x, y, 0.5], [2.0, 4.0, 1.5], 0.3);
        b.velocity = nalgebra::Vector2::new(1.0, -2.0);
        GtBox { bbox: b, class }
    }

    #[test]
    fn dense_targets_by_hand() {
        let c = cfg();
        let [h, w] = c.bev_shape().unwrap();
        assert_eq!([h, w], [16, 16]);
        let cells = BevCells {
            rows: (0..h * w)
                .map(|i| [0, (i / w) as i32, (i % w) as i32])
                .collect(),
            shape: [h, w],
            batch_size: 1,
            dense: true,
        };
        // cell 1.6 m: centre (5.0, 8.4) -> f = (3.125, 5.25), cell (3, 5)
        let t = assign_targets(&c, &cells, &[vec![gt(5.0, 8.4, 2)]]);
        assert!(t[0].index.is_empty() && t[0].heatmap.iter().all(|&v| v == 0.0));
        let t1 = &t[1];
        assert_eq!(t1.index, vec![5 * 16 + 3]);
        assert_eq!(t1.heatmap[(5 * 16 + 3) * 2 + 1], 1.0);
        assert_eq!(t1.heatmap[(5 * 16 + 3) * 2], 0.0);
        // radius: l = 2.5 cells, w = 1.25 cells -> small -> min_radius 2; neighbour (4, 5)
        let sigma = 5.0 / 6.0;
        let want = (-1.0f64 / (2.0 * sigma * sigma)).exp() as f32;
        assert!((t1.heatmap[(5 * 16 + 4) * 2 + 1] - want).abs() < 1e-6);
        // outside the window (r = 2): (6, 5) is 3 cells away
        assert_eq!(t1.heatmap[(5 * 16 + 6) * 2 + 1], 0.0);
        let r = &t1.reg;
        assert!((r[0] - 0.125).abs() < 1e-5 && (r[1] - 0.25).abs() < 1e-5);
        assert!((r[2] - 0.5).abs() < 1e-6);
        assert!((r[3] - 4f32.ln()).abs() < 1e-6 && (r[4] - 2f32.ln()).abs() < 1e-6);
        assert!((r[6] - 0.3f32.cos()).abs() < 1e-6 && (r[7] - 0.3f32.sin()).abs() < 1e-6);
        assert_eq!((r[8], r[9]), (1.0, -2.0));
    }

    #[test]
    fn sparse_positive_is_the_nearest_active_cell() {
        let mut c = cfg();
        c.arch = Arch::VoxelNeXt;
        let cells = BevCells {
            rows: vec![[0, 5, 1], [0, 7, 3], [1, 5, 3], [0, 9, 9]],
            shape: [16, 16],
            batch_size: 2,
            dense: false,
        };
        // f = (3.125, 5.25): batch 0's nearest is (3, 7) (d2 = 3.08) not (1, 5) (d2 = 4.58);
        // the batch-1 cell (3, 5) is closer but belongs to another sample.
        let t = assign_targets(&c, &cells, &[vec![gt(5.0, 8.4, 0)], vec![]]);
        assert_eq!(t[0].index, vec![1]);
        assert_eq!(t[0].heatmap[1], 1.0);
        assert_eq!(t[0].heatmap[2], 0.0);
        let d2 = (1.0f64 - 3.125).powi(2) + (5.0f64 - 5.25).powi(2);
        let want = gaussian_value(d2, 2) as f32;
        assert!((t[0].heatmap[0] - want).abs() < 1e-6);
        assert!((t[0].reg[0] - 0.125).abs() < 1e-5 && (t[0].reg[1] + 1.75).abs() < 1e-5);
        // a box outside the map is skipped
        let t = assign_targets(&c, &cells, &[vec![gt(-1.0, 8.4, 0)], vec![]]);
        assert!(t[0].index.is_empty());
    }
}
