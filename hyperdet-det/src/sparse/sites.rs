//! [`Sites`]: the active cells of a sparse tensor, `(batch, coordinates)` per row, with the
//! spatial shape of the grid they live in and a hash map from site to row
//! (built on the first lookup; sorted sites may never need one).
//!
//! Sites are immutable and shared (`Arc`) between every tensor that has them: a submanifold
//! layer's output, its batch norm and its ReLU all point at the input's sites. Each set has an
//! `id` that identifies it for the rule-book cache (see [`super::rules`]).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

use super::error::SparseError;
use super::hash::{Packing, SiteMap, site_map_with_capacity};

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn next_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// The active sites of a sparse tensor over `S` spatial axes (`[z, y, x]` or `[y, x]`).
#[derive(Debug)]
pub struct Sites<const S: usize> {
    id: u64,
    batch: Vec<u32>,
    coords: Vec<[i32; S]>,
    spatial_shape: [usize; S],
    batch_size: usize,
    packing: Packing<S>,
    /// Built on the first [`Sites::find`] (sorted sites may never need it: their
    /// submanifold rules merge sorted keys).
    map: OnceLock<SiteMap>,
}

impl<const S: usize> Sites<S> {
    /// Sites from a batch index and coordinates per row. Every site must lie in
    /// `[0, batch_size) x [0, spatial_shape)` and appear once.
    pub fn new(
        batch: Vec<u32>,
        coords: Vec<[i32; S]>,
        spatial_shape: [usize; S],
        batch_size: usize,
    ) -> Result<Self, SparseError> {
        if batch.len() != coords.len() {
            return Err(SparseError::BatchCount {
                batches: batch.len(),
                coords: coords.len(),
            });
        }
        if batch_size == 0 || spatial_shape.contains(&0) {
            return Err(SparseError::EmptyGrid {
                spatial_shape: spatial_shape.to_vec(),
                batch_size,
            });
        }
        let packing = Packing::new(spatial_shape, batch_size)?;
        for (index, (&b, c)) in batch.iter().zip(&coords).enumerate() {
            let in_range = (b as usize) < batch_size
                && c.iter()
                    .zip(spatial_shape)
                    .all(|(&v, n)| v >= 0 && (v as usize) < n);
            if !in_range {
                return Err(SparseError::SiteOutOfRange {
                    index,
                    batch: i64::from(b),
                    coords: c.iter().map(|&v| i64::from(v)).collect(),
                    spatial_shape: spatial_shape.to_vec(),
                    batch_size,
                });
            }
        }
        // Strictly increasing keys are distinct; otherwise the map finds the duplicate.
        let key = |i: usize| packing.pack(batch[i], coords[i]);
        let sorted = (1..coords.len()).all(|i| key(i - 1) < key(i));
        let map = OnceLock::new();
        if !sorted {
            let mut m = site_map_with_capacity(coords.len());
            for (index, (&b, c)) in batch.iter().zip(&coords).enumerate() {
                if let Some(first) = m.insert(packing.pack(b, *c), index as u32) {
                    return Err(SparseError::DuplicateSite {
                        index,
                        first: first as usize,
                        batch: b,
                        coords: c.to_vec(),
                    });
                }
            }
            let _ = map.set(m);
        }
        Ok(Self {
            id: next_id(),
            batch,
            coords,
            spatial_shape,
            batch_size,
            packing,
            map,
        })
    }

    /// Sites from distinct keys of `packing` (in range by construction), in the given order.
    pub(crate) fn from_keys(
        keys: &[u64],
        packing: Packing<S>,
        spatial_shape: [usize; S],
        batch_size: usize,
    ) -> Self {
        let mut batch = Vec::with_capacity(keys.len());
        let mut coords = Vec::with_capacity(keys.len());
        for &k in keys {
            let (b, c) = packing.unpack(k);
            batch.push(b);
            coords.push(c);
        }
        Self {
            id: next_id(),
            batch,
            coords,
            spatial_shape,
            batch_size,
            packing,
            map: OnceLock::new(),
        }
    }

    /// The site -> row map, built on first use.
    fn map(&self) -> &SiteMap {
        self.map.get_or_init(|| {
            let mut m = site_map_with_capacity(self.coords.len());
            for (i, (&b, c)) in self.batch.iter().zip(&self.coords).enumerate() {
                m.insert(self.packing.pack(b, *c), i as u32);
            }
            m
        })
    }

    /// The identity of this set for caches: distinct for every set ever built in the process.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Number of sites.
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether there are no sites.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// Batch index per row.
    pub fn batch(&self) -> &[u32] {
        &self.batch
    }

    /// Spatial coordinates per row, in the axis order of `spatial_shape`.
    pub fn coords(&self) -> &[[i32; S]] {
        &self.coords
    }

    /// The grid's extent along each spatial axis.
    pub fn spatial_shape(&self) -> [usize; S] {
        self.spatial_shape
    }

    /// Number of samples in the batch.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// The row of a site, `None` where it is inactive or outside the grid.
    pub fn find(&self, batch: u32, coords: [i64; S]) -> Option<usize> {
        let mut c = [0i32; S];
        for axis in 0..S {
            if coords[axis] < 0 || coords[axis] >= self.spatial_shape[axis] as i64 {
                return None;
            }
            c[axis] = coords[axis] as i32;
        }
        if batch as usize >= self.batch_size {
            return None;
        }
        self.map()
            .get(&self.packing.pack(batch, c))
            .map(|&r| r as usize)
    }

    /// The packing of this set's keys.
    pub(crate) fn packing(&self) -> &Packing<S> {
        &self.packing
    }

    /// Whether `other` holds the same sites in the same row order.
    pub fn same_as(&self, other: &Self) -> bool {
        self.id == other.id
            || (self.spatial_shape == other.spatial_shape
                && self.batch_size == other.batch_size
                && self.batch == other.batch
                && self.coords == other.coords)
    }
}

impl Sites<3> {
    /// Sites from `[batch, z, y, x]` rows (spconv's index layout).
    pub fn from_bzyx(
        rows: &[[i32; 4]],
        spatial_shape: [usize; 3],
        batch_size: usize,
    ) -> Result<Self, SparseError> {
        let (batch, coords) = split_rows(rows, spatial_shape.to_vec(), batch_size)?;
        Self::new(batch, coords, spatial_shape, batch_size)
    }
}

impl Sites<2> {
    /// Sites from `[batch, y, x]` rows.
    pub fn from_byx(
        rows: &[[i32; 3]],
        spatial_shape: [usize; 2],
        batch_size: usize,
    ) -> Result<Self, SparseError> {
        let (batch, coords) = split_rows(rows, spatial_shape.to_vec(), batch_size)?;
        Self::new(batch, coords, spatial_shape, batch_size)
    }
}

/// Splits `[batch, c0, c1, ...]` rows (N = S + 1) into batch and coordinates.
fn split_rows<const N: usize, const S: usize>(
    rows: &[[i32; N]],
    spatial_shape: Vec<usize>,
    batch_size: usize,
) -> Result<(Vec<u32>, Vec<[i32; S]>), SparseError> {
    let mut batch = Vec::with_capacity(rows.len());
    let mut coords = Vec::with_capacity(rows.len());
    for (index, r) in rows.iter().enumerate() {
        if r[0] < 0 {
            return Err(SparseError::SiteOutOfRange {
                index,
                batch: i64::from(r[0]),
                coords: r[1..].iter().map(|&v| i64::from(v)).collect(),
                spatial_shape,
                batch_size,
            });
        }
        batch.push(r[0] as u32);
        let mut c = [0i32; S];
        c.copy_from_slice(&r[1..]);
        coords.push(c);
    }
    Ok((batch, coords))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn duplicates_and_out_of_range_sites_are_errors() {
        let dup = Sites::<2>::from_byx(&[[0, 1, 1], [0, 2, 2], [0, 1, 1]], [4, 4], 1);
        assert!(matches!(
            dup,
            Err(SparseError::DuplicateSite {
                index: 2,
                first: 0,
                ..
            })
        ));
        for bad in [[0, 4, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0]] {
            assert!(matches!(
                Sites::<2>::from_byx(&[bad], [4, 4], 1),
                Err(SparseError::SiteOutOfRange { .. })
            ));
        }
        assert!(matches!(
            Sites::<2>::new(vec![0], vec![], [4, 4], 1),
            Err(SparseError::BatchCount { .. })
        ));
        assert!(matches!(
            Sites::<2>::new(vec![], vec![], [0, 4], 1),
            Err(SparseError::EmptyGrid { .. })
        ));
    }

    #[test]
    fn find_returns_rows_and_rejects_outside() {
        let s = Sites::<3>::from_bzyx(&[[0, 1, 2, 3], [1, 0, 0, 0]], [2, 3, 4], 2).unwrap();
        assert_eq!(s.find(0, [1, 2, 3]), Some(0));
        assert_eq!(s.find(1, [0, 0, 0]), Some(1));
        assert_eq!(s.find(0, [0, 0, 0]), None);
        assert_eq!(s.find(0, [1, 2, 4]), None);
        assert_eq!(s.find(0, [-1, 2, 3]), None);
        assert_eq!(s.find(2, [0, 0, 0]), None);
    }
}
