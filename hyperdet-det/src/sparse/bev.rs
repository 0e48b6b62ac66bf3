//! From sparse 3D to bird's-eye view: dense scatter (`spconv`'s `.dense()`), OpenPCDet's
//! `HeightCompression` (CenterPoint: `[B, C, D, H, W]` viewed as `[B, C * D, H, W]`), and
//! VoxelNeXt's sparse BEV (`bev_out`: drop z and sum the features of sites that coincide,
//! after bringing the stride-16 and stride-32 stages to stride 8 by scaling their indices).
//!
//! All are one scatter-add of the feature rows (burn `select_assign`), so gradients flow back
//! to every contributing site.

use std::sync::Arc;

use burn::tensor::{DType, Device, IndexingUpdateOp, Int, Tensor, TensorData};

use super::error::SparseError;
use super::hash::{Packing, site_map_with_capacity};
use super::sites::Sites;
use super::tensor::SparseTensor;

fn index_tensor(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), (device, DType::I64))
}

/// The features scattered into `[B * prod(spatial_shape), C]`, rows in `(batch, axes...)`
/// row-major order.
fn dense_rows<const S: usize>(t: &SparseTensor<S>) -> Tensor<2> {
    let shape = t.spatial_shape();
    let cells: usize = shape.iter().product();
    let rows = t.batch_size() * cells;
    let device = t.device();
    let zeros = Tensor::zeros([rows, t.channels()], &device);
    if t.is_empty() {
        return zeros;
    }
    let sites = t.sites();
    let index: Vec<i64> = sites
        .batch()
        .iter()
        .zip(sites.coords())
        .map(|(&b, c)| {
            let mut flat = b as usize;
            for axis in 0..S {
                flat = flat * shape[axis] + c[axis] as usize;
            }
            flat as i64
        })
        .collect();
    zeros.select_assign(
        0,
        index_tensor(index, &device),
        t.features().clone(),
        IndexingUpdateOp::Add,
    )
}

impl SparseTensor<2> {
    /// The dense map `[B, C, H, W]`, zero at inactive cells.
    pub fn to_dense(&self) -> Tensor<4> {
        let [h, w] = self.spatial_shape();
        dense_rows(self)
            .reshape([self.batch_size(), h, w, self.channels()])
            .permute([0, 3, 1, 2])
    }
}

impl SparseTensor<3> {
    /// The dense volume `[B, C, D, H, W]`, zero at inactive cells.
    pub fn to_dense(&self) -> Tensor<5> {
        let [d, h, w] = self.spatial_shape();
        dense_rows(self)
            .reshape([self.batch_size(), d, h, w, self.channels()])
            .permute([0, 4, 1, 2, 3])
    }

    /// OpenPCDet's `HeightCompression`: the dense volume viewed as a BEV map
    /// `[B, C * D, H, W]`, channel `c * D + z`.
    pub fn height_compression(&self) -> Tensor<4> {
        let [d, h, w] = self.spatial_shape();
        self.to_dense()
            .reshape([self.batch_size(), self.channels() * d, h, w])
    }

    /// Sparse BEV: z dropped, the features of sites sharing `(batch, y, x)` summed.
    pub fn collapse_z(&self) -> Result<SparseTensor<2>, SparseError> {
        let [_, h, w] = self.spatial_shape();
        merge_to_bev(&[(self, 1)], [h, w])
    }
}

/// VoxelNeXt's sparse BEV merge: each part's `(y, x)` multiplied by its scale (2 for the
/// stride-16 stage, 4 for stride 32, 1 for stride 8), z dropped, and the features of every
/// site that lands on one `(batch, y, x)` of a `spatial_shape` grid summed. Sites keep the
/// order of first appearance (parts in order, rows in order).
pub fn merge_to_bev(
    parts: &[(&SparseTensor<3>, usize)],
    spatial_shape: [usize; 2],
) -> Result<SparseTensor<2>, SparseError> {
    const WHAT: &str = "sparse BEV merge";
    let Some((first, _)) = parts.first() else {
        return Err(SparseError::NoParts { what: WHAT });
    };
    let batch_size = first.batch_size();
    let channels = first.channels();
    for (part, (t, scale)) in parts.iter().enumerate() {
        for (field, expected, got) in [
            ("batch size", batch_size, t.batch_size()),
            ("channels", channels, t.channels()),
        ] {
            if got != expected {
                return Err(SparseError::PartMismatch {
                    what: WHAT,
                    part,
                    field,
                    expected,
                    got,
                });
            }
        }
        if *scale == 0 {
            return Err(SparseError::NotPositive {
                what: "sparse BEV merge scale",
                values: vec![0],
            });
        }
    }
    let packing = Packing::<2>::new(spatial_shape, batch_size)?;
    let total: usize = parts.iter().map(|(t, _)| t.len()).sum();
    let mut map = site_map_with_capacity(total);
    let mut keys = Vec::new();
    let mut inverse = Vec::with_capacity(total);
    for (part, (t, scale)) in parts.iter().enumerate() {
        let sites = t.sites();
        for (&b, c) in sites.batch().iter().zip(sites.coords()) {
            let y = i64::from(c[1]) * *scale as i64;
            let x = i64::from(c[2]) * *scale as i64;
            if y >= spatial_shape[0] as i64 || x >= spatial_shape[1] as i64 {
                return Err(SparseError::MergeOutOfRange {
                    what: WHAT,
                    part,
                    batch: b,
                    coords: vec![i64::from(c[0]), i64::from(c[1]), i64::from(c[2])],
                    scale: *scale,
                    spatial_shape: spatial_shape.to_vec(),
                });
            }
            let key = packing.pack(b, [y as i32, x as i32]);
            let next = keys.len() as u32;
            let row = *map.entry(key).or_insert_with(|| {
                keys.push(key);
                next
            });
            inverse.push(i64::from(row));
        }
    }
    let sites = Arc::new(Sites::from_keys(&keys, packing, spatial_shape, batch_size));
    let device = first.device();
    let features = if total == 0 {
        Tensor::zeros([0, channels], &device)
    } else {
        let stacked = Tensor::cat(parts.iter().map(|(t, _)| t.features().clone()).collect(), 0);
        Tensor::zeros([keys.len(), channels], &device).select_assign(
            0,
            index_tensor(inverse, &device),
            stacked,
            IndexingUpdateOp::Add,
        )
    };
    SparseTensor::new(features, sites)
}
