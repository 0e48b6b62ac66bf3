//! Rule books: for each output site of a layer, the input row each kernel offset reads.
//!
//! A rule book is built on the host from the sites alone (no tensor, outside the autodiff
//! graph), in O(n K) hash lookups, once per layer geometry and input site set, and shared by
//! every layer that names the same indice key (spconv's `indice_key`): a VoxelNeXt stage's four
//! submanifold convolutions share one. The device index tensors each formulation needs
//! (ALGORITHMS.md section 7: (a) pairs per offset, (b) a neighbour table) are made on first use
//! and kept with it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use burn::tensor::{DType, Device, Int, Tensor, TensorData};
use rayon::prelude::*;

use super::error::SparseError;
use super::geometry::{ConvGeometry, ConvKind};
use super::hash::Packing;
use super::sites::Sites;

/// The rules of one layer over one input site set.
pub struct RuleBook<const S: usize> {
    geometry: ConvGeometry<S>,
    in_len: usize,
    out_sites: Arc<Sites<S>>,
    /// `neighbours[o * K + k]`: the input row offset `k` of output `o` reads, `in_len` where
    /// that cell is inactive (the sentinel: formulation (b) reads a zero row there).
    neighbours: Vec<u32>,
    table: OnceLock<Tensor<1, Int>>,
    pairs: OnceLock<OffsetPairs>,
    padded: OnceLock<Option<PaddedPairs>>,
    host_pairs: OnceLock<Vec<HostRule>>,
}

/// Formulation (a), one product per offset: the (input, output) rows of each offset that has
/// any, the identity offset of a submanifold layer left out (it is one plain product).
pub struct OffsetPairs {
    pub offsets: Vec<OffsetRule>,
}

/// The pairs of one kernel offset.
pub struct OffsetRule {
    pub offset: usize,
    pub input: Tensor<1, Int>,
    pub output: Tensor<1, Int>,
    pub len: usize,
}

/// One offset's pairs on the host (the inference path of formulation (a)).
#[derive(Debug, Clone)]
pub struct HostRule {
    pub offset: usize,
    pub input: Vec<u32>,
    pub output: Vec<u32>,
}

/// Formulation (a) batched: the pairs of each offset (identity left out) padded to the largest
/// offset, `[offsets.len() * width]` row-major, padding reading the zero row `in_len` and
/// writing the discarded row `out_len`.
pub struct PaddedPairs {
    /// The kernel offsets in the batch, as an index into the weight's first axis.
    pub offsets: Tensor<1, Int>,
    pub num_offsets: usize,
    pub width: usize,
    pub input: Tensor<1, Int>,
    pub output: Tensor<1, Int>,
}

fn int_tensor(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), (device, DType::I64))
}

impl<const S: usize> RuleBook<S> {
    /// Builds the rules of `geometry` over `input`.
    pub fn build(input: &Arc<Sites<S>>, geometry: ConvGeometry<S>) -> Result<Self, SparseError> {
        let out_shape = geometry.output_shape(input.spatial_shape())?;
        let disp = geometry.displacements();
        let (out_sites, neighbours) = match geometry.kind {
            // A submanifold layer's output shares the input's sites (and so its cache entries).
            ConvKind::Submanifold => (Arc::clone(input), submanifold_table(input, &disp)),
            ConvKind::Regular => {
                let (sites, table) = regular_rules(input, &geometry, out_shape)?;
                (Arc::new(sites), table)
            }
        };
        let in_len = input.len();
        Ok(Self {
            geometry,
            in_len,
            out_sites,
            neighbours,
            table: OnceLock::new(),
            pairs: OnceLock::new(),
            padded: OnceLock::new(),
            host_pairs: OnceLock::new(),
        })
    }

    /// The geometry the rules were built for.
    pub fn geometry(&self) -> &ConvGeometry<S> {
        &self.geometry
    }

    /// The output sites (for a submanifold layer, the input's coordinates).
    pub fn out_sites(&self) -> &Arc<Sites<S>> {
        &self.out_sites
    }

    /// Rows of the input the rules were built over.
    pub fn in_len(&self) -> usize {
        self.in_len
    }

    /// Rows of the output.
    pub fn out_len(&self) -> usize {
        self.out_sites.len()
    }

    /// The host neighbour table, `[out_len * K]`, `in_len` for an inactive cell.
    pub fn neighbours(&self) -> &[u32] {
        &self.neighbours
    }

    /// Number of (input, output) pairs, over all offsets.
    pub fn num_pairs(&self) -> usize {
        let s = self.in_len as u32;
        self.neighbours.iter().filter(|&&v| v != s).count()
    }

    /// Formulation (b): the neighbour table as one index tensor.
    pub fn table(&self, device: &Device) -> &Tensor<1, Int> {
        self.table.get_or_init(|| {
            int_tensor(
                self.neighbours.iter().map(|&v| i64::from(v)).collect(),
                device,
            )
        })
    }

    /// The non-identity offsets' (input, output) pairs, offsets without pairs left out.
    fn pair_lists(&self) -> Vec<(usize, Vec<i64>, Vec<i64>)> {
        self.host_offset_pairs()
            .iter()
            .map(|r| {
                (
                    r.offset,
                    r.input.iter().map(|&v| i64::from(v)).collect(),
                    r.output.iter().map(|&v| i64::from(v)).collect(),
                )
            })
            .collect()
    }

    /// The non-identity offsets' pairs as host index lists (made once), each sorted by output
    /// row. For a submanifold layer the pairs of `-d` are those of `d` with input and output
    /// swapped, so only the offsets after the centre are scanned (then sorted by output row).
    pub fn host_offset_pairs(&self) -> &[HostRule] {
        self.host_pairs.get_or_init(|| {
            let k = self.geometry.kernel_volume();
            let identity = self.geometry.identity_offset();
            let sentinel = self.in_len as u32;
            let nb = &self.neighbours;
            let out_len = self.out_len();
            // One pass over the table's rows for a set of offsets (a pass per offset would
            // read every cache line of the table once per offset).
            let scan = |offsets: &[usize]| {
                let mut rules: Vec<HostRule> = offsets
                    .iter()
                    .map(|&offset| HostRule {
                        offset,
                        input: Vec::new(),
                        output: Vec::new(),
                    })
                    .collect();
                for (o, row) in nb.chunks_exact(k).take(out_len).enumerate() {
                    for r in rules.iter_mut() {
                        let v = row[r.offset];
                        if v != sentinel {
                            r.input.push(v);
                            r.output.push(o as u32);
                        }
                    }
                }
                rules
            };
            let mirrored = identity == Some(k / 2) && self.out_sites.len() == self.in_len && {
                let d = self.geometry.displacements();
                (0..k).all(|o| d[o].iter().zip(&d[k - 1 - o]).all(|(a, b)| *a == -*b))
            };
            let scanned: Vec<usize> = if mirrored {
                (k / 2 + 1..k).collect()
            } else {
                (0..k).filter(|&o| Some(o) != identity).collect()
            };
            let mut rules: Vec<HostRule> = if nb.len() >= 1 << 14 && !scanned.is_empty() {
                let per_thread = scanned.len().div_ceil(rayon::current_num_threads());
                scanned.par_chunks(per_thread).flat_map_iter(scan).collect()
            } else {
                scan(&scanned)
            };
            if mirrored {
                let mirror = |r: &HostRule| {
                    // The mirror reads the output rows of `r` and writes its input rows:
                    // (output, input) of the mirror, sorted by output row. With sorted sites
                    // the inputs of one offset already rise with its outputs.
                    if r.input.is_sorted() {
                        return HostRule {
                            offset: k - 1 - r.offset,
                            input: r.output.clone(),
                            output: r.input.clone(),
                        };
                    }
                    let mut pairs: Vec<(u32, u32)> = r
                        .input
                        .iter()
                        .copied()
                        .zip(r.output.iter().copied())
                        .collect();
                    pairs.sort_unstable();
                    HostRule {
                        offset: k - 1 - r.offset,
                        input: pairs.iter().map(|p| p.1).collect(),
                        output: pairs.iter().map(|p| p.0).collect(),
                    }
                };
                let mut back: Vec<HostRule> = if nb.len() >= 1 << 14 {
                    rules.par_iter().map(mirror).collect()
                } else {
                    rules.iter().map(mirror).collect()
                };
                back.reverse();
                back.append(&mut rules);
                rules = back;
            }
            rules.retain(|r| !r.input.is_empty());
            rules
        })
    }

    /// Formulation (a): the pairs per offset.
    pub fn offset_pairs(&self, device: &Device) -> &OffsetPairs {
        self.pairs.get_or_init(|| OffsetPairs {
            offsets: self
                .pair_lists()
                .into_iter()
                .map(|(offset, input, output)| OffsetRule {
                    offset,
                    len: input.len(),
                    input: int_tensor(input, device),
                    output: int_tensor(output, device),
                })
                .collect(),
        })
    }

    /// Formulation (a) batched: the pairs padded to one width; `None` when no offset but the
    /// identity has pairs.
    pub fn padded_pairs(&self, device: &Device) -> Option<&PaddedPairs> {
        self.padded
            .get_or_init(|| {
                let lists = self.pair_lists();
                let width = lists.iter().map(|(_, i, _)| i.len()).max()?;
                let n = lists.len();
                let mut input = vec![self.in_len as i64; n * width];
                let mut output = vec![self.out_len() as i64; n * width];
                for (j, (_, i, o)) in lists.iter().enumerate() {
                    input[j * width..j * width + i.len()].copy_from_slice(i);
                    output[j * width..j * width + o.len()].copy_from_slice(o);
                }
                Some(PaddedPairs {
                    offsets: int_tensor(lists.iter().map(|(k, _, _)| *k as i64).collect(), device),
                    num_offsets: n,
                    width,
                    input: int_tensor(input, device),
                    output: int_tensor(output, device),
                })
            })
            .as_ref()
    }
}

/// The neighbour table of a submanifold layer: for each site and offset, the site at
/// `site + displacement`. Kernels are odd and centred, so offsets come in pairs `d`, `-d`
/// (`o` and `K - 1 - o` in window order): `j = i + d` exactly when `i = j - d`. Only the
/// offsets after the centre are looked up (in parallel over sites: one merge of sorted keys per
/// offset when the sites are sorted, else one hash lookup each); the mirrored half is filled
/// from them, and the centre is every site itself.
fn submanifold_table<const S: usize>(input: &Sites<S>, disp: &[[i64; S]]) -> Vec<u32> {
    let k = disp.len();
    let n = input.len();
    let sentinel = n as u32;
    let centre = k / 2;
    let symmetric = k % 2 == 1
        && disp[centre].iter().all(|&v| v == 0)
        && (0..k).all(|o| (0..S).all(|a| disp[o][a] == -disp[k - 1 - o][a]));
    let first = if symmetric { centre + 1 } else { 0 };
    let mut table = vec![sentinel; n * k];
    let packing = input.packing();
    let keys: Vec<u64> = input
        .batch()
        .iter()
        .zip(input.coords())
        .map(|(&b, c)| packing.pack(b, *c))
        .collect();
    let shape = input.spatial_shape();
    let in_range = |c: &[i32; S], d: &[i64; S]| {
        (0..S).all(|a| {
            let v = i64::from(c[a]) + d[a];
            v >= 0 && v < shape[a] as i64
        })
    };
    let deltas: Vec<u64> = disp.iter().map(|d| packing.delta(*d)).collect();
    // A constant added to sorted keys keeps them sorted unless some sum wraps around.
    let no_wrap = |delta: u64| match (keys.first(), keys.last()) {
        (Some(&lo), Some(&hi)) => {
            let d = delta as i64;
            if d >= 0 {
                hi.checked_add(d as u64).is_some()
            } else {
                lo >= d.unsigned_abs()
            }
        }
        _ => true,
    };
    if keys.windows(2).all(|w| w[0] < w[1]) && deltas[first..].iter().all(|&d| no_wrap(d)) {
        // Sorted sites (voxelization and regular layers make them so): for a fixed
        // displacement the neighbours' keys are in order too, so each offset is one
        // branch-free merge of two sorted lists instead of a hash lookup per site. A key
        // displaced off the grid can alias another site's key (a carry into the next axis's
        // bits); the sites within the kernel's reach of a face are checked afterwards.
        let coords = input.coords();
        let reach: [i64; S] =
            std::array::from_fn(|a| disp.iter().map(|d| d[a].abs()).max().unwrap_or(0));
        let chunk = 2048;
        let fill = |(ci, rows): (usize, &mut [u32])| {
            let lo = ci * chunk;
            let m = rows.len() / k;
            let hi = lo + m;
            for o in first..k {
                let delta = deltas[o];
                let mut j = keys.partition_point(|&x| x < keys[lo].wrapping_add(delta));
                let mut i = lo;
                while i < hi && j < n {
                    let t = keys[i].wrapping_add(delta);
                    let b = keys[j];
                    // `slot = j` when the keys meet, as a mask (a branch here mispredicts).
                    let slot = &mut rows[(i - lo) * k + o];
                    let hit = 0u32.wrapping_sub(u32::from(t == b));
                    *slot ^= (*slot ^ j as u32) & hit;
                    i += usize::from(t <= b);
                    j += usize::from(b <= t);
                }
            }
            for r in 0..m {
                let c = &coords[lo + r];
                let near_face = (0..S).any(|a| {
                    let v = i64::from(c[a]);
                    v < reach[a] || v + reach[a] >= shape[a] as i64
                });
                if near_face {
                    for o in first..k {
                        if !in_range(c, &disp[o]) {
                            rows[r * k + o] = sentinel;
                        }
                    }
                }
            }
        };
        if table.len() >= 1 << 14 {
            table.par_chunks_mut(chunk * k).enumerate().for_each(fill);
        } else {
            table.chunks_mut(chunk * k).enumerate().for_each(fill);
        }
    } else {
        let fill = |(i, slots): (usize, &mut [u32])| {
            let c = input.coords()[i];
            let b = input.batch()[i];
            for (slot, d) in slots[first..].iter_mut().zip(&disp[first..]) {
                if !in_range(&c, d) {
                    continue;
                }
                let mut at = [0i64; S];
                for axis in 0..S {
                    at[axis] = i64::from(c[axis]) + d[axis];
                }
                if let Some(r) = input.find(b, at) {
                    *slot = r as u32;
                }
            }
        };
        if table.len() >= 1 << 14 {
            table.par_chunks_mut(k).enumerate().for_each(fill);
        } else {
            table.chunks_mut(k).enumerate().for_each(fill);
        }
    }
    if symmetric {
        for i in 0..n {
            table[i * k + centre] = i as u32;
            for o in centre + 1..k {
                let j = table[i * k + o];
                if j != sentinel {
                    table[j as usize * k + (k - 1 - o)] = i as u32;
                }
            }
        }
    }
    table
}

/// The output sites of a regular layer (every output cell some active input reaches, sorted
/// by `(batch, axis 0, axis 1, ...)`) and its neighbour table, filled from the input side:
/// each `(input, offset)` that lands on an output cell is that cell's only reader for the
/// offset, so no lookup into the input is needed.
fn regular_rules<const S: usize>(
    input: &Sites<S>,
    geometry: &ConvGeometry<S>,
    out_shape: [usize; S],
) -> Result<(Sites<S>, Vec<u32>), SparseError> {
    let packing = Packing::new(out_shape, input.batch_size())?;
    if geometry.kernel.iter().any(|&k| k > MAX_TAPS) {
        return Err(SparseError::BadParameter {
            what: "kernel_size of a regular sparse conv (at most 16 per axis)",
            value: format!("{:?}", geometry.kernel),
        });
    }
    let k = geometry.kernel_volume();
    // Per axis, the kernel taps that reach an output cell from input coordinate `c`
    // (`o * stride + k * dilation - padding = c`), then every combination of them: S x kernel
    // divisions per input site instead of S x kernel volume. Offsets are row-major over the
    // kernel ([`ConvGeometry::kernel_indices`]).
    let taps = |c: i32, axis: usize, found: &mut [(usize, i32); MAX_TAPS]| -> usize {
        let mut n = 0;
        for ka in 0..geometry.kernel[axis] {
            let t = i64::from(c) - disp_axis(geometry, axis, ka);
            let s = geometry.stride[axis] as i64;
            if t >= 0 && t % s == 0 && t / s < out_shape[axis] as i64 {
                found[n] = (ka, (t / s) as i32);
                n += 1;
            }
        }
        n
    };
    let candidates = |(i, (b, c)): (usize, (&u32, &[i32; S]))| {
        let mut found = Vec::new();
        let mut per_axis = [[(0usize, 0i32); MAX_TAPS]; S];
        let mut count = [0usize; S];
        for axis in 0..S {
            count[axis] = taps(c[axis], axis, &mut per_axis[axis]);
            if count[axis] == 0 {
                return found;
            }
        }
        let mut at = [0usize; S];
        loop {
            let (mut o, mut off) = ([0i32; S], 0usize);
            for axis in 0..S {
                let (ka, oa) = per_axis[axis][at[axis]];
                o[axis] = oa;
                off = off * geometry.kernel[axis] + ka;
            }
            found.push((packing.pack(*b, o), i as u32, off as u32));
            // The next combination (the last axis fastest).
            let mut axis = S;
            loop {
                if axis == 0 {
                    return found;
                }
                axis -= 1;
                at[axis] += 1;
                if at[axis] < count[axis] {
                    break;
                }
                at[axis] = 0;
            }
        }
    };
    let mut hits: Vec<(u64, u32, u32)> = if input.len() >= 1 << 10 {
        input
            .batch()
            .par_iter()
            .zip(input.coords().par_iter())
            .enumerate()
            .flat_map_iter(candidates)
            .collect()
    } else {
        input
            .batch()
            .iter()
            .zip(input.coords())
            .enumerate()
            .flat_map(candidates)
            .collect()
    };
    hits.par_sort_unstable_by_key(|h| h.0);
    let mut keys: Vec<u64> = Vec::new();
    let mut table: Vec<u32> = Vec::new();
    let sentinel = input.len() as u32;
    for &(key, i, off) in &hits {
        if keys.last() != Some(&key) {
            keys.push(key);
            table.resize(table.len() + k, sentinel);
        }
        let o = keys.len() - 1;
        table[o * k + off as usize] = i;
    }
    let sites = Sites::from_keys(&keys, packing, out_shape, input.batch_size());
    Ok((sites, table))
}

/// Taps per axis the regular-rule search keeps on the stack (larger kernels are refused by
/// [`regular_rules`]).
const MAX_TAPS: usize = 16;

/// The input displacement of kernel tap `ka` along `axis` of a regular layer.
fn disp_axis<const S: usize>(g: &ConvGeometry<S>, axis: usize, ka: usize) -> i64 {
    ka as i64 * g.dilation[axis] as i64 - g.padding[axis] as i64
}

/// The rule books of one forward pass, keyed by `(indice key, input sites)`; shared by every
/// tensor derived from one input (see [`super::SparseTensor`]).
#[derive(Default)]
pub struct RuleCache<const S: usize> {
    books: Mutex<HashMap<(String, u64), Arc<RuleBook<S>>>>,
    builds: AtomicUsize,
}

impl<const S: usize> std::fmt::Debug for RuleCache<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RuleCache")
            .field("books", &self.len())
            .field("builds", &self.builds())
            .finish()
    }
}

impl<const S: usize> RuleCache<S> {
    /// The rules of `geometry` over `sites`: from the cache when `key` names rules built over
    /// the same sites (an error when those were built for another geometry), built otherwise.
    pub fn rules(
        &self,
        key: Option<&str>,
        sites: &Arc<Sites<S>>,
        geometry: ConvGeometry<S>,
    ) -> Result<Arc<RuleBook<S>>, SparseError> {
        let Some(key) = key else {
            self.builds.fetch_add(1, Ordering::Relaxed);
            return Ok(Arc::new(RuleBook::build(sites, geometry)?));
        };
        let slot = (key.to_string(), sites.id());
        if let Some(book) = self.lock().get(&slot) {
            if book.geometry != geometry {
                return Err(SparseError::IndiceKeyConflict {
                    key: key.to_string(),
                    built: format!("{:?}", book.geometry),
                    requested: format!("{geometry:?}"),
                });
            }
            return Ok(Arc::clone(book));
        }
        // Built outside the lock: a layer's rules take milliseconds and nothing else waits on
        // this key in one forward pass.
        self.builds.fetch_add(1, Ordering::Relaxed);
        let book = Arc::new(RuleBook::build(sites, geometry)?);
        self.lock().insert(slot, Arc::clone(&book));
        Ok(book)
    }

    /// Number of cached rule books.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many rule books were built through this cache (cached or not).
    pub fn builds(&self) -> usize {
        self.builds.load(Ordering::Relaxed)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<(String, u64), Arc<RuleBook<S>>>> {
        // A poisoned lock only means another thread panicked mid-insert; the map is still valid.
        self.books.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry<const S: usize>(kind: ConvKind, k: usize, s: usize, p: usize) -> ConvGeometry<S> {
        ConvGeometry::resolve(kind, &[k], &[s], &[p], &[1]).unwrap()
    }

    #[test]
    fn submanifold_table_matches_a_brute_force_scan() {
        let rows: Vec<[i32; 3]> = vec![[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 3, 3], [1, 0, 1]];
        let sites = Arc::new(Sites::<2>::from_byx(&rows, [4, 4], 2).unwrap());
        let g = geometry::<2>(ConvKind::Submanifold, 3, 1, 1);
        let book = RuleBook::build(&sites, g).unwrap();
        assert_eq!(book.out_len(), rows.len());
        for (o, ro) in rows.iter().enumerate() {
            for (k, d) in g.displacements().iter().enumerate() {
                let want = rows
                    .iter()
                    .position(|ri| {
                        ri[0] == ro[0]
                            && i64::from(ri[1]) == i64::from(ro[1]) + d[0]
                            && i64::from(ri[2]) == i64::from(ro[2]) + d[1]
                    })
                    .unwrap_or(rows.len());
                assert_eq!(book.neighbours()[o * 9 + k] as usize, want, "o {o} k {k}");
            }
        }
    }

    /// `n` distinct `[batch, z, y, x]` rows over three batches of a `shape` grid, in the
    /// order drawn (unsorted).
    fn random_rows(seed: u64, shape: [usize; 3], n: usize) -> Vec<[i32; 4]> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut rows: Vec<[i32; 4]> = Vec::new();
        while rows.len() < n {
            let r = [
                rng.random_range(0..3),
                rng.random_range(0..shape[0] as i32),
                rng.random_range(0..shape[1] as i32),
                rng.random_range(0..shape[2] as i32),
            ];
            if !rows.contains(&r) {
                rows.push(r);
            }
        }
        rows
    }

    /// The table against a scan over all rows, on random 3D sites in unsorted row order (the
    /// hash lookups) and sorted (the merges), three batches, sites on every face of a small
    /// grid, kernels 3, 5 (dilated) and 1.
    #[test]
    fn submanifold_table_matches_a_scan_on_random_sites() {
        let shape = [5usize, 9, 7];
        let mut sorted = random_rows(3, shape, 400);
        sorted.sort();
        for rows in [random_rows(3, shape, 400), sorted] {
            submanifold_case(shape, &rows);
        }
    }

    /// Sorted sites over many merge chunks (and the parallel path) against a map of the rows.
    #[test]
    fn submanifold_merges_match_a_map_on_many_sorted_sites() {
        let shape = [9usize, 61, 67];
        let mut rows = random_rows(11, shape, 12000);
        rows.sort();
        let sites = Arc::new(Sites::<3>::from_bzyx(&rows, shape, 3).unwrap());
        let index: std::collections::BTreeMap<[i64; 4], usize> = rows
            .iter()
            .enumerate()
            .map(|(i, r)| (r.map(i64::from), i))
            .collect();
        for (k, dilation) in [(3usize, 1usize), (5, 2)] {
            let (_, book, disp) = submanifold_book(&sites, k, dilation);
            let mut found = 0;
            for (o, ro) in rows.iter().enumerate() {
                for (j, d) in disp.iter().enumerate() {
                    let at = [
                        i64::from(ro[0]),
                        i64::from(ro[1]) + d[0],
                        i64::from(ro[2]) + d[1],
                        i64::from(ro[3]) + d[2],
                    ];
                    let want = index.get(&at).copied().unwrap_or(rows.len());
                    found += usize::from(want != rows.len());
                    assert_eq!(
                        book.neighbours()[o * disp.len() + j] as usize,
                        want,
                        "k {k} site {o} offset {j}"
                    );
                }
            }
            // Dense enough that most sites have neighbours beyond themselves.
            assert!(found > 2 * rows.len(), "k {k}: {found}");
        }
    }

    /// A submanifold kernel of `k` per axis (dilated), its rule book over `sites` and its
    /// displacements.
    fn submanifold_book(
        sites: &Arc<Sites<3>>,
        k: usize,
        dilation: usize,
    ) -> (ConvGeometry<3>, RuleBook<3>, Vec<[i64; 3]>) {
        let g = ConvGeometry::<3>::resolve(
            ConvKind::Submanifold,
            &[k],
            &[1],
            &[k / 2 * dilation],
            &[dilation],
        )
        .unwrap();
        let book = RuleBook::build(sites, g).unwrap();
        let disp = g.displacements();
        (g, book, disp)
    }

    fn submanifold_case(shape: [usize; 3], rows: &[[i32; 4]]) {
        let sites = Arc::new(Sites::<3>::from_bzyx(rows, shape, 3).unwrap());
        for (k, dilation) in [(3usize, 1usize), (5, 2), (1, 1)] {
            let (g, book, disp) = submanifold_book(&sites, k, dilation);
            // The host pairs (mirrored for half the offsets) are the table's, offset by
            // offset, by output row.
            let kv = disp.len();
            let want: Vec<(usize, Vec<u32>, Vec<u32>)> = (0..kv)
                .filter(|&o| Some(o) != g.identity_offset())
                .map(|o| {
                    let (mut i, mut out) = (Vec::new(), Vec::new());
                    for r in 0..rows.len() {
                        let v = book.neighbours()[r * kv + o];
                        if v as usize != rows.len() {
                            i.push(v);
                            out.push(r as u32);
                        }
                    }
                    (o, i, out)
                })
                .filter(|(_, i, _)| !i.is_empty())
                .collect();
            let got: Vec<(usize, Vec<u32>, Vec<u32>)> = book
                .host_offset_pairs()
                .iter()
                .map(|r| (r.offset, r.input.clone(), r.output.clone()))
                .collect();
            assert_eq!(got, want, "k {k}: host pairs");
            for (o, ro) in rows.iter().enumerate() {
                for (j, d) in disp.iter().enumerate() {
                    let want = rows
                        .iter()
                        .position(|ri| {
                            ri[0] == ro[0]
                                && (0..3)
                                    .all(|a| i64::from(ri[a + 1]) == i64::from(ro[a + 1]) + d[a])
                        })
                        .unwrap_or(rows.len());
                    assert_eq!(
                        book.neighbours()[o * disp.len() + j] as usize,
                        want,
                        "k {k} site {o} offset {j}"
                    );
                }
            }
        }
    }

    #[test]
    fn regular_output_sites_are_sorted_and_reached() {
        let rows: Vec<[i32; 3]> = vec![[0, 4, 4], [0, 0, 0], [1, 2, 3]];
        let sites = Arc::new(Sites::<2>::from_byx(&rows, [5, 5], 2).unwrap());
        let book = RuleBook::build(&sites, geometry::<2>(ConvKind::Regular, 3, 2, 1)).unwrap();
        let out = book.out_sites();
        assert_eq!(out.spatial_shape(), [3, 3]);
        // (4, 4): o = (4 + 1 - k) / 2 for k in {1} -> 2 only ({0, 2} odd). (0, 0): o = 0
        // (k = 1). (2, 3): y o = 1 (k = 1), x o in {1 (k = 2), 2 (k = 0)}.
        let got: Vec<(u32, [i32; 2])> = out
            .batch()
            .iter()
            .copied()
            .zip(out.coords().iter().copied())
            .collect();
        assert_eq!(
            got,
            vec![(0, [0, 0]), (0, [2, 2]), (1, [1, 1]), (1, [1, 2])]
        );
    }

    /// Regular layers against a scan over every output cell and tap (`input = o * stride +
    /// k * dilation - padding`): random 3D sites over three batches, odd and even kernels,
    /// strides 1-3, padding and dilation, anisotropic; and a kernel beyond the stack taps is
    /// an error.
    #[test]
    fn regular_rules_match_a_scan_on_random_sites() {
        let shape = [6usize, 11, 9];
        let rows = random_rows(5, shape, 300);
        let sites = Arc::new(Sites::<3>::from_bzyx(&rows, shape, 3).unwrap());
        for (k, st, p, dil) in [
            (vec![3usize], vec![2usize], vec![1usize], vec![1usize]),
            (vec![2], vec![2], vec![0], vec![1]),
            (vec![3, 2, 3], vec![1, 2, 3], vec![0, 1, 2], vec![1, 1, 2]),
            (vec![1], vec![1], vec![0], vec![1]),
        ] {
            let g = ConvGeometry::<3>::resolve(ConvKind::Regular, &k, &st, &p, &dil).unwrap();
            let book = RuleBook::build(&sites, g).unwrap();
            let out_shape = g.output_shape(shape).unwrap();
            let taps = g.kernel_indices();
            let n_in = rows.len() as u32;
            let at = |b: i32, c: [i64; 3]| {
                rows.iter()
                    .position(|r| r[0] == b && (0..3).all(|a| i64::from(r[a + 1]) == c[a]))
                    .map_or(n_in, |v| v as u32)
            };
            // Every output cell some input reaches, in (batch, z, y, x) order, with its taps.
            let mut want_sites = Vec::new();
            let mut want_table = Vec::new();
            for b in 0..3 {
                for oz in 0..out_shape[0] as i64 {
                    for oy in 0..out_shape[1] as i64 {
                        for ox in 0..out_shape[2] as i64 {
                            let o = [oz, oy, ox];
                            let row: Vec<u32> = taps
                                .iter()
                                .map(|t| {
                                    let mut c = [0i64; 3];
                                    for a in 0..3 {
                                        c[a] = o[a] * g.stride[a] as i64
                                            + t[a] * g.dilation[a] as i64
                                            - g.padding[a] as i64;
                                    }
                                    at(b, c)
                                })
                                .collect();
                            if row.iter().any(|&v| v != n_in) {
                                want_sites.push((b as u32, [oz as i32, oy as i32, ox as i32]));
                                want_table.extend(row);
                            }
                        }
                    }
                }
            }
            let out = book.out_sites();
            let got_sites: Vec<(u32, [i32; 3])> = out
                .batch()
                .iter()
                .copied()
                .zip(out.coords().iter().copied())
                .collect();
            assert_eq!(got_sites, want_sites, "k {k:?} s {st:?}: output sites");
            assert_eq!(
                book.neighbours(),
                &want_table[..],
                "k {k:?} s {st:?}: table"
            );
        }
        let big = ConvGeometry::<3>::resolve(ConvKind::Regular, &[17], &[1], &[0], &[1]).unwrap();
        let wide = Arc::new(Sites::<3>::from_bzyx(&[[0, 20, 20, 20]], [40, 40, 40], 1).unwrap());
        assert!(matches!(
            RuleBook::build(&wide, big),
            Err(SparseError::BadParameter { .. })
        ));
    }

    #[test]
    fn a_key_reuses_its_rules_and_refuses_another_geometry() {
        let sites = Arc::new(Sites::<2>::from_byx(&[[0, 1, 1], [0, 1, 2]], [4, 4], 1).unwrap());
        let cache = RuleCache::<2>::default();
        let g3 = geometry::<2>(ConvKind::Submanifold, 3, 1, 1);
        let a = cache.rules(Some("subm1"), &sites, g3).unwrap();
        let b = cache.rules(Some("subm1"), &sites, g3).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(cache.builds(), 1);
        let g5 = geometry::<2>(ConvKind::Submanifold, 5, 1, 2);
        assert!(matches!(
            cache.rules(Some("subm1"), &sites, g5),
            Err(SparseError::IndiceKeyConflict { .. })
        ));
        cache.rules(None, &sites, g5).unwrap();
        assert_eq!(cache.builds(), 2);
        assert_eq!(cache.len(), 1);
    }
}
