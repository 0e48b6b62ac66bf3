//! The errors of the sparse engine: bad sites, mismatched shapes, bad layer geometry.

use thiserror::Error;

/// What went wrong building a sparse tensor or running a sparse layer.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SparseError {
    /// The feature matrix and the site list disagree.
    #[error("sparse tensor: {rows} feature rows for {sites} sites")]
    RowCount { sites: usize, rows: usize },
    /// The batch and coordinate lists disagree.
    #[error("sparse tensor: {batches} batch indices for {coords} coordinates")]
    BatchCount { batches: usize, coords: usize },
    /// A site outside `[0, batch_size) x [0, spatial_shape)`.
    #[error(
        "sparse tensor: site {index} (batch {batch}, coordinates {coords:?}) lies outside \
         batch size {batch_size} x spatial shape {spatial_shape:?}"
    )]
    SiteOutOfRange {
        index: usize,
        batch: i64,
        coords: Vec<i64>,
        spatial_shape: Vec<usize>,
        batch_size: usize,
    },
    /// Two rows for one site.
    #[error(
        "sparse tensor: site {index} (batch {batch}, coordinates {coords:?}) repeats site {first}"
    )]
    DuplicateSite {
        index: usize,
        first: usize,
        batch: u32,
        coords: Vec<i32>,
    },
    /// A grid whose packed site keys need more than 64 bits.
    #[error(
        "sparse tensor: batch size {batch_size} x spatial shape {spatial_shape:?} does not fit \
         64-bit site keys"
    )]
    ShapeTooLarge {
        spatial_shape: Vec<usize>,
        batch_size: usize,
    },
    /// A zero-sized axis or batch.
    #[error("sparse tensor: empty grid (batch size {batch_size}, spatial shape {spatial_shape:?})")]
    EmptyGrid {
        spatial_shape: Vec<usize>,
        batch_size: usize,
    },
    /// A per-axis parameter with the wrong number of axes.
    #[error(
        "sparse conv: {what} has {got} values, expected 1 or {expected} (one per spatial axis)"
    )]
    AxisCount {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    /// A kernel size, stride or dilation of zero.
    #[error("sparse conv: {what} must be positive, got {values:?}")]
    NotPositive {
        what: &'static str,
        values: Vec<usize>,
    },
    /// A parameter outside its domain.
    #[error("{what}: {value} is out of range")]
    BadParameter { what: &'static str, value: String },
    /// A submanifold layer must keep the sites, so it needs odd kernels and stride 1.
    #[error(
        "submanifold conv needs odd kernel sizes and stride 1, got kernel {kernel:?}, \
         stride {stride:?}"
    )]
    SubmanifoldGeometry {
        kernel: Vec<usize>,
        stride: Vec<usize>,
    },
    /// The layer leaves no output cell along an axis.
    #[error(
        "sparse conv: no output along axis {axis} (input {input}, kernel {kernel}, \
         stride {stride}, padding {padding}, dilation {dilation})"
    )]
    EmptyOutput {
        axis: usize,
        input: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        dilation: usize,
    },
    /// The layer's channels do not match its input.
    #[error("{layer}: input has {got} channels, the layer takes {expected}")]
    Channels {
        layer: &'static str,
        expected: usize,
        got: usize,
    },
    /// A weight or bias tensor of the wrong shape.
    #[error("{what}: shape {got:?}, expected {expected:?}")]
    Shape {
        what: &'static str,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    /// Layers that share an indice key must share the geometry.
    #[error("indice key {key:?}: built for {built}, now asked for {requested}")]
    IndiceKeyConflict {
        key: String,
        built: String,
        requested: String,
    },
    /// An operation on two tensors that need the same sites.
    #[error("{what}: the tensors have different sites ({left} and {right} sites)")]
    SiteMismatch {
        what: &'static str,
        left: usize,
        right: usize,
    },
    /// Sites merged into a grid they do not fit.
    #[error(
        "{what}: part {part} site (batch {batch}, coordinates {coords:?}) x scale {scale} falls \
         outside the target shape {spatial_shape:?}"
    )]
    MergeOutOfRange {
        what: &'static str,
        part: usize,
        batch: u32,
        coords: Vec<i64>,
        scale: usize,
        spatial_shape: Vec<usize>,
    },
    /// Merged parts must have the same batch size and channels.
    #[error("{what}: part {part} has {got} {field}, part 0 has {expected}")]
    PartMismatch {
        what: &'static str,
        part: usize,
        field: &'static str,
        expected: usize,
        got: usize,
    },
    /// A merge of nothing.
    #[error("{what}: no parts to merge")]
    NoParts { what: &'static str },
}
