//! [`SparseTensor`]: features of the active sites (a burn `[N, C]` matrix, autodiff-tracked
//! like any tensor) over shared [`Sites`], with the rule-book cache of the forward pass.

use std::sync::Arc;

use burn::tensor::{Device, Tensor, activation};

use super::error::SparseError;
use super::rules::RuleCache;
use super::sites::Sites;

/// A sparse tensor over `S` spatial axes: row `i` of `features` is the feature vector of site
/// `i` of `sites`.
///
/// Tensors made by layers from one input share its rule-book cache, so the rules an indice key
/// names are built once per forward pass (spconv's `indice_dict`); [`SparseTensor::new`] starts
/// a fresh cache.
#[derive(Clone, Debug)]
pub struct SparseTensor<const S: usize> {
    features: Tensor<2>,
    sites: Arc<Sites<S>>,
    cache: Arc<RuleCache<S>>,
}

/// A sparse tensor over `[z, y, x]`.
pub type SparseTensor3 = SparseTensor<3>;
/// A sparse tensor over `[y, x]` (a sparse BEV map).
pub type SparseTensor2 = SparseTensor<2>;

impl<const S: usize> SparseTensor<S> {
    /// Features `[N, C]` for the `N` sites.
    pub fn new(features: Tensor<2>, sites: Arc<Sites<S>>) -> Result<Self, SparseError> {
        Self::with_cache(features, sites, Arc::default())
    }

    pub(crate) fn with_cache(
        features: Tensor<2>,
        sites: Arc<Sites<S>>,
        cache: Arc<RuleCache<S>>,
    ) -> Result<Self, SparseError> {
        let [rows, _] = features.dims();
        if rows != sites.len() {
            return Err(SparseError::RowCount {
                sites: sites.len(),
                rows,
            });
        }
        Ok(Self {
            features,
            sites,
            cache,
        })
    }

    /// The feature matrix `[N, C]`.
    pub fn features(&self) -> &Tensor<2> {
        &self.features
    }

    /// The feature matrix, consuming the tensor.
    pub fn into_features(self) -> Tensor<2> {
        self.features
    }

    /// The active sites.
    pub fn sites(&self) -> &Arc<Sites<S>> {
        &self.sites
    }

    /// The rule books built so far in this forward pass.
    pub fn cache(&self) -> &Arc<RuleCache<S>> {
        &self.cache
    }

    /// Number of active sites.
    pub fn len(&self) -> usize {
        self.sites.len()
    }

    /// Whether no site is active.
    pub fn is_empty(&self) -> bool {
        self.sites.is_empty()
    }

    /// Feature channels.
    pub fn channels(&self) -> usize {
        self.features.dims()[1]
    }

    /// The grid's extent per spatial axis.
    pub fn spatial_shape(&self) -> [usize; S] {
        self.sites.spatial_shape()
    }

    /// Samples in the batch.
    pub fn batch_size(&self) -> usize {
        self.sites.batch_size()
    }

    /// The device of the features.
    pub fn device(&self) -> Device {
        self.features.device()
    }

    /// The same sites (and cache) with other features, e.g. after a per-site layer.
    pub fn with_features(&self, features: Tensor<2>) -> Result<Self, SparseError> {
        Self::with_cache(features, Arc::clone(&self.sites), Arc::clone(&self.cache))
    }

    /// The same sites with `f` applied to the features; an error if `f` changes the row count.
    pub fn map_features(self, f: impl FnOnce(Tensor<2>) -> Tensor<2>) -> Result<Self, SparseError> {
        let features = f(self.features);
        Self::with_cache(features, self.sites, self.cache)
    }

    /// Other sites, this tensor's cache (a layer's output).
    pub(crate) fn derive(
        &self,
        features: Tensor<2>,
        sites: Arc<Sites<S>>,
    ) -> Result<Self, SparseError> {
        Self::with_cache(features, sites, Arc::clone(&self.cache))
    }

    /// ReLU of the features.
    pub fn relu(self) -> Self {
        Self {
            features: activation::relu(self.features),
            ..self
        }
    }

    /// The residual sum `self + other`; both must have the same sites in the same order.
    pub fn add_residual(self, other: &Self) -> Result<Self, SparseError> {
        if !self.sites.same_as(&other.sites) {
            return Err(SparseError::SiteMismatch {
                what: "sparse add",
                left: self.len(),
                right: other.len(),
            });
        }
        if self.channels() != other.channels() {
            return Err(SparseError::Channels {
                layer: "sparse add",
                expected: self.channels(),
                got: other.channels(),
            });
        }
        Ok(Self {
            features: self.features + other.features.clone(),
            ..self
        })
    }
}
