//! Site coordinates packed into one `u64` and a hash map from packed site to row.
//!
//! Every site lookup of the engine (building a rule book, merging sites, checking duplicates)
//! goes through [`SiteMap`], so building the rules of a layer is O(n K) for n sites and a kernel
//! of K offsets, never a scan over pairs of sites.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use super::error::SparseError;

/// A folded 128-bit multiply: every input bit reaches the low bits the table indexes with
/// (a plain multiply leaves the low bits depending on the low input bits only, and the packed
/// x coordinate sits there). std's SipHash costs more than the rest of a lookup.
#[derive(Default, Clone, Copy)]
pub struct SiteHasher(u64);

impl Hasher for SiteHasher {
    fn finish(&self) -> u64 {
        self.0
    }

    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut buf = [0u8; 8];
            buf[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(buf));
        }
    }

    fn write_u64(&mut self, v: u64) {
        const K: u128 = 0x9e37_79b9_7f4a_7c15_f39c_c060_5ced_c835;
        let m = u128::from(v ^ self.0) * K;
        self.0 = (m as u64) ^ ((m >> 64) as u64);
    }
}

/// Packed site -> row index.
pub type SiteMap = HashMap<u64, u32, BuildHasherDefault<SiteHasher>>;

/// A new map sized for `n` sites.
pub fn site_map_with_capacity(n: usize) -> SiteMap {
    SiteMap::with_capacity_and_hasher(n, Default::default())
}

/// How a batch index and `S` spatial coordinates share the 64 bits of a key: the batch in the
/// high bits, then the axes in order, x (the last axis) in the low bits. Keys of one packing
/// sort as `(batch, axis 0, axis 1, ...)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packing<const S: usize> {
    /// Bit offset of each spatial axis.
    shift: [u32; S],
    /// Bit offset of the batch index.
    batch_shift: u32,
}

fn bits_for(n: usize) -> u32 {
    // Bits to store values 0..n (at least one bit).
    (usize::BITS - n.saturating_sub(1).leading_zeros()).max(1)
}

impl<const S: usize> Packing<S> {
    /// The packing for a grid of `spatial_shape` cells and `batch_size` samples; an error when
    /// they do not fit 64 bits.
    pub fn new(spatial_shape: [usize; S], batch_size: usize) -> Result<Self, SparseError> {
        let mut shift = [0u32; S];
        let mut at = 0u32;
        for axis in (0..S).rev() {
            shift[axis] = at;
            at += bits_for(spatial_shape[axis]);
        }
        let total = at + bits_for(batch_size);
        if total > 64 {
            return Err(SparseError::ShapeTooLarge {
                spatial_shape: spatial_shape.to_vec(),
                batch_size,
            });
        }
        Ok(Self {
            shift,
            batch_shift: at,
        })
    }

    /// What adding the displacement `d` to a site adds to its key (wrapping): for a site and
    /// a displaced site both in range, `pack(b, c + d) == pack(b, c).wrapping_add(delta(d))`,
    /// so a fixed displacement keeps keys in order.
    pub fn delta(&self, d: [i64; S]) -> u64 {
        d.iter().zip(self.shift).fold(0u64, |acc, (&v, s)| {
            acc.wrapping_add((v as u64).wrapping_shl(s))
        })
    }

    /// The key of a site whose coordinates are known to be in range.
    #[inline]
    pub fn pack(&self, batch: u32, coords: [i32; S]) -> u64 {
        let mut key = u64::from(batch) << self.batch_shift;
        for (c, s) in coords.iter().zip(self.shift) {
            key |= (*c as u32 as u64) << s;
        }
        key
    }

    /// The site of a key made by [`Packing::pack`].
    #[inline]
    pub fn unpack(&self, key: u64) -> (u32, [i32; S]) {
        let batch = (key >> self.batch_shift) as u32;
        let mut coords = [0i32; S];
        for (axis, c) in coords.iter_mut().enumerate() {
            let width = if axis == 0 {
                self.batch_shift - self.shift[0]
            } else {
                self.shift[axis - 1] - self.shift[axis]
            };
            let mask = (1u64 << width) - 1;
            *c = ((key >> self.shift[axis]) & mask) as i32;
        }
        (batch, coords)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_round_trips_and_sorts_lexicographically() {
        let p = Packing::<3>::new([41, 500, 500], 4).unwrap();
        let sites = [
            (0, [0, 0, 0]),
            (0, [0, 0, 499]),
            (0, [0, 1, 0]),
            (1, [40, 499, 499]),
        ];
        let keys: Vec<u64> = sites.iter().map(|(b, c)| p.pack(*b, *c)).collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
        for ((b, c), k) in sites.iter().zip(&keys) {
            assert_eq!(p.unpack(*k), (*b, *c));
        }
    }

    #[test]
    fn too_large_a_grid_is_an_error() {
        // 3 x 21 bits + 1 batch bit fit; 3 x 22 do not.
        assert!(Packing::<3>::new([1 << 21, 1 << 21, 1 << 21], 2).is_ok());
        assert!(Packing::<3>::new([1 << 22, 1 << 22, 1 << 22], 1).is_err());
        assert!(Packing::<2>::new([1, 1], 1).is_ok());
    }
}
