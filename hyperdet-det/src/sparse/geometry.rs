//! The geometry of a sparse convolution: which input cell each kernel offset of an output cell
//! reads, and the output grid.
//!
//! Conventions are PyTorch's / spconv's (cross-correlation): a regular layer's output cell `o`
//! reads input `o * stride - padding + k * dilation` for kernel index `k` along each axis, and
//! its output extent is `(n + 2 padding - dilation (kernel - 1) - 1) / stride + 1`. A
//! submanifold layer keeps the input sites and grid; its output site `o` reads
//! `o + (k - (kernel - 1) / 2) * dilation` (odd kernels, stride 1; padding is implied).
//! Kernel offsets are numbered row-major over the axes (the first axis slowest), the order of
//! a dense weight's `[k0, k1, ...]` window.

use burn::config::Config;

use super::error::SparseError;

/// Whether a layer keeps its input's sites (submanifold) or makes new ones (regular).
#[derive(Config, Debug, Copy, PartialEq, Eq, Hash)]
pub enum ConvKind {
    /// Output sites are the input sites (spconv `SubMConv`): sparsity does not dilate.
    Submanifold,
    /// Output sites are every cell that any active input reaches (spconv `SparseConv`).
    Regular,
}

/// A layer's geometry with one value per spatial axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvGeometry<const S: usize> {
    pub kind: ConvKind,
    pub kernel: [usize; S],
    pub stride: [usize; S],
    pub padding: [usize; S],
    pub dilation: [usize; S],
}

/// One value per axis from either one value for all axes or exactly `S`.
fn per_axis<const S: usize>(what: &'static str, v: &[usize]) -> Result<[usize; S], SparseError> {
    match v.len() {
        1 => Ok([v[0]; S]),
        n if n == S => {
            let mut out = [0; S];
            out.copy_from_slice(v);
            Ok(out)
        }
        got => Err(SparseError::AxisCount {
            what,
            got,
            expected: S,
        }),
    }
}

impl<const S: usize> ConvGeometry<S> {
    /// Checks and broadcasts per-axis parameters (one value or one per axis).
    pub fn resolve(
        kind: ConvKind,
        kernel: &[usize],
        stride: &[usize],
        padding: &[usize],
        dilation: &[usize],
    ) -> Result<Self, SparseError> {
        let g = Self {
            kind,
            kernel: per_axis("kernel_size", kernel)?,
            stride: per_axis("stride", stride)?,
            padding: per_axis("padding", padding)?,
            dilation: per_axis("dilation", dilation)?,
        };
        for (what, v) in [
            ("kernel_size", g.kernel),
            ("stride", g.stride),
            ("dilation", g.dilation),
        ] {
            if v.contains(&0) {
                return Err(SparseError::NotPositive {
                    what,
                    values: v.to_vec(),
                });
            }
        }
        if kind == ConvKind::Submanifold
            && (g.kernel.iter().any(|k| k % 2 == 0) || g.stride.iter().any(|&s| s != 1))
        {
            return Err(SparseError::SubmanifoldGeometry {
                kernel: g.kernel.to_vec(),
                stride: g.stride.to_vec(),
            });
        }
        Ok(g)
    }

    /// Number of kernel offsets K.
    pub fn kernel_volume(&self) -> usize {
        self.kernel.iter().product()
    }

    /// The output grid for an input grid of `input` cells.
    pub fn output_shape(&self, input: [usize; S]) -> Result<[usize; S], SparseError> {
        if self.kind == ConvKind::Submanifold {
            return Ok(input);
        }
        let mut out = [0; S];
        for axis in 0..S {
            let span = self.dilation[axis] * (self.kernel[axis] - 1) + 1;
            let padded = input[axis] + 2 * self.padding[axis];
            if padded < span {
                return Err(SparseError::EmptyOutput {
                    axis,
                    input: input[axis],
                    kernel: self.kernel[axis],
                    stride: self.stride[axis],
                    padding: self.padding[axis],
                    dilation: self.dilation[axis],
                });
            }
            out[axis] = (padded - span) / self.stride[axis] + 1;
        }
        Ok(out)
    }

    /// The kernel index per axis of each offset, row-major.
    pub fn kernel_indices(&self) -> Vec<[i64; S]> {
        let k = self.kernel_volume();
        (0..k)
            .map(|mut flat| {
                let mut idx = [0i64; S];
                for axis in (0..S).rev() {
                    idx[axis] = (flat % self.kernel[axis]) as i64;
                    flat /= self.kernel[axis];
                }
                idx
            })
            .collect()
    }

    /// The input-cell displacement of each offset for a submanifold layer
    /// (`(k - (kernel - 1) / 2) * dilation`), or, for a regular layer, `k * dilation - padding`
    /// (add `o * stride` to get the input cell of output `o`).
    pub fn displacements(&self) -> Vec<[i64; S]> {
        self.kernel_indices()
            .into_iter()
            .map(|k| {
                let mut d = [0i64; S];
                for axis in 0..S {
                    let dil = self.dilation[axis] as i64;
                    d[axis] = match self.kind {
                        ConvKind::Submanifold => {
                            (k[axis] - (self.kernel[axis] as i64 - 1) / 2) * dil
                        }
                        ConvKind::Regular => k[axis] * dil - self.padding[axis] as i64,
                    };
                }
                d
            })
            .collect()
    }

    /// The offset that maps every site to itself (the kernel centre of a submanifold layer).
    pub fn identity_offset(&self) -> Option<usize> {
        match self.kind {
            ConvKind::Submanifold => Some(self.kernel_volume() / 2),
            ConvKind::Regular => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_shape_follows_the_dense_formula() {
        let g = ConvGeometry::<3>::resolve(ConvKind::Regular, &[3], &[2], &[1], &[1]).unwrap();
        // VoxelNeXt / SECOND: 41 x 1600 x 1408 -> 21 x 800 x 704.
        assert_eq!(g.output_shape([41, 1600, 1408]).unwrap(), [21, 800, 704]);
        let g =
            ConvGeometry::<2>::resolve(ConvKind::Regular, &[3, 1], &[2, 1], &[0], &[1]).unwrap();
        assert_eq!(g.output_shape([5, 4]).unwrap(), [2, 4]);
        assert!(g.output_shape([2, 4]).is_err());
    }

    #[test]
    fn submanifold_centre_is_the_identity() {
        let g = ConvGeometry::<3>::resolve(ConvKind::Submanifold, &[3], &[1], &[1], &[1]).unwrap();
        let d = g.displacements();
        assert_eq!(d.len(), 27);
        assert_eq!(d[g.identity_offset().unwrap()], [0, 0, 0]);
        assert_eq!(d[0], [-1, -1, -1]);
        assert_eq!(d[26], [1, 1, 1]);
        assert_eq!(d[1], [-1, -1, 0]);
    }

    #[test]
    fn bad_geometry_is_an_error() {
        let sub = ConvKind::Submanifold;
        assert!(ConvGeometry::<3>::resolve(sub, &[2], &[1], &[0], &[1]).is_err());
        assert!(ConvGeometry::<3>::resolve(sub, &[3], &[2], &[0], &[1]).is_err());
        assert!(ConvGeometry::<3>::resolve(ConvKind::Regular, &[3, 3], &[1], &[0], &[1]).is_err());
        assert!(ConvGeometry::<3>::resolve(ConvKind::Regular, &[0], &[1], &[0], &[1]).is_err());
        assert!(ConvGeometry::<2>::resolve(ConvKind::Regular, &[3], &[0], &[0], &[1]).is_err());
    }
}
