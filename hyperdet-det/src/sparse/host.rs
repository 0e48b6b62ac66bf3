//! Formulation (a) on host memory: the gather -> matmul -> scatter-add per kernel offset of
//! [`super::conv`]'s burn ops, run on plain `f32` buffers with the matrix kernels burn's CPU
//! backend itself uses (the `gemm` crate), one gather buffer and one product buffer reused for
//! every offset. The forward serves inference (a tensor without autodiff) and, with the two
//! backward products below, the training path ([`super::grad`]: one autodiff operation per
//! layer). For `out = x W_c + sum_k scatter_k(gather_k(x) W_k)` (`W_c` the centre offset of a
//! submanifold layer, every site to itself):
//! - `dX = dOut W_c^T + sum_k scatter_k'(gather_k'(dOut) W_k^T)`, the pairs read backwards
//!   (gather the output rows, scatter into the input rows);
//! - `dW_c = X^T dOut`, `dW_k = gather_k(X)^T gather_k'(dOut)`.
//!
//! Against the tensor path this saves the per-op allocations, zeroing, index conversions and
//! row-by-row copies, which cost about as much as the multiplications at radar sparsity.
//! Where the CPU has AVX-512F and the output width has a kernel, the forward and the input
//! gradient run each offset as one fused gather-multiply-add ([`super::fused`]) instead of
//! gather, `gemm` and scatter-add, and the weight gradient of each offset as one fused
//! kernel over its pairs (no gathered copies).

use hyperdet_kernels::matmul::gemm_into;

use super::fused;
use super::rules::HostRule;

/// Which way a rule book is run: the layer (gather input rows, scatter into output rows,
/// `W_k`) or its input gradient (gather output rows, scatter into input rows, `W_k^T`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Direction {
    Forward,
    InputGrad,
}

/// The layer's output `[n_out, cout]` (without bias) from the input `x [n_in, cin]`, the
/// weight `w [K, cin, cout]`, the centre offset of a submanifold layer (`identity`: every site
/// to itself) and the other offsets' pairs.
pub(crate) fn per_offset(
    x: &[f32],
    w: &[f32],
    dims: [usize; 3],
    n_out: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    run_rules(Direction::Forward, x, w, dims, n_out, identity, rules)
}

/// The input gradient `dX [n_in, cin]` of [`per_offset`] from the output gradient
/// `dout [n_out, cout]` (same weight, dimensions and rules).
pub(crate) fn per_offset_input_grad(
    dout: &[f32],
    w: &[f32],
    [n_in, cin, cout]: [usize; 3],
    n_out: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    run_rules(
        Direction::InputGrad,
        dout,
        w,
        [n_out, cin, cout],
        n_in,
        identity,
        rules,
    )
}

/// Both gradients of [`per_offset`], `(dX [n_in, cin], dW [K, cin, cout])`, each only where
/// asked for; with two threads and enough work they run side by side.
#[allow(clippy::too_many_arguments)]
pub(crate) fn per_offset_grads(
    x: &[f32],
    w: &[f32],
    dout: &[f32],
    dims: [usize; 3],
    n_out: usize,
    identity: Option<usize>,
    rules: &[HostRule],
    [want_x, want_w]: [bool; 2],
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let [n_in, cin, cout] = dims;
    let kernel = w.len() / (cin * cout).max(1);
    match (want_x, want_w) {
        (true, true) if macs(dims, identity, rules) >= PARALLEL_MACS && parallel() => {
            // The two gradients side by side, each on one thread.
            let (dx, dw) = rayon::join(
                || {
                    run_rules_serial(
                        Direction::InputGrad,
                        dout,
                        w,
                        [n_out, cin, cout],
                        n_in,
                        identity,
                        rules,
                    )
                },
                || weight_grad_serial(x, dout, dims, kernel, identity, rules),
            );
            (Some(dx), Some(dw))
        }
        _ => (
            want_x.then(|| per_offset_input_grad(dout, w, dims, n_out, identity, rules)),
            want_w.then(|| per_offset_weight_grad(x, dout, dims, kernel, identity, rules)),
        ),
    }
}

/// Multiply-adds of one pass over the rules (forward, or either gradient).
fn macs([n_in, cin, cout]: [usize; 3], identity: Option<usize>, rules: &[HostRule]) -> usize {
    let pairs: usize = rules.iter().map(|r| r.input.len()).sum();
    (pairs + if identity.is_some() { n_in } else { 0 }) * cin * cout
}

fn parallel() -> bool {
    rayon::current_num_threads() > 1
}

/// The weight gradient `dW [K, cin, cout]` of [`per_offset`]: `x^T dout` at the centre offset,
/// `gather(x)^T gather(dout)` at every other offset with pairs, zero elsewhere. With two
/// threads and enough work, the offsets are split in two halves (each writes its own blocks).
pub(crate) fn per_offset_weight_grad(
    x: &[f32],
    dout: &[f32],
    dims: [usize; 3],
    kernel: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let block = dims[1] * dims[2];
    if macs(dims, identity, rules) >= PARALLEL_MACS && rules.len() >= 2 && parallel() {
        // Offsets are distinct, so each half writes disjoint blocks: two copies of dW, each
        // complete for its half, added (the other half's blocks are zero there).
        let split = split_by_pairs(rules);
        let (a, b) = rules.split_at(split);
        let (mut first, second) = rayon::join(
            || weight_grad_serial(x, dout, dims, kernel, identity, a),
            || weight_grad_serial(x, dout, dims, kernel, None, b),
        );
        for r in b {
            let o = r.offset * block;
            first[o..o + block].copy_from_slice(&second[o..o + block]);
        }
        return first;
    }
    weight_grad_serial(x, dout, dims, kernel, identity, rules)
}

fn weight_grad_serial(
    x: &[f32],
    dout: &[f32],
    [n_in, cin, cout]: [usize; 3],
    kernel: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let block = cin * cout;
    let mut dw = vec![0.0f32; kernel * block];
    if fused::supported(cout) {
        if let Some(c) = identity {
            let rows: Vec<u32> = (0..n_in as u32).collect();
            let d = &mut dw[c * block..(c + 1) * block];
            fused::weight_grad_pairs(d, x, dout, &rows, &rows, [cin, cout]);
        }
        for r in rules {
            let d = &mut dw[r.offset * block..(r.offset + 1) * block];
            fused::weight_grad_pairs(d, x, dout, &r.input, &r.output, [cin, cout]);
        }
        return dw;
    }
    if let Some(c) = identity {
        gemm_into(
            &mut dw[c * block..(c + 1) * block],
            x,
            true,
            dout,
            false,
            [cin, n_in, cout],
            false,
        );
    }
    let widest = rules.iter().map(|r| r.input.len()).max().unwrap_or(0);
    let mut gx = vec![0.0f32; widest * cin];
    let mut gd = vec![0.0f32; widest * cout];
    for r in rules {
        let np = r.input.len();
        gather(&mut gx, x, &r.input, cin);
        gather(&mut gd, dout, &r.output, cout);
        gemm_into(
            &mut dw[r.offset * block..(r.offset + 1) * block],
            &gx,
            true,
            &gd,
            false,
            [cin, np, cout],
            false,
        );
    }
    dw
}

/// The first offset of the second half when the rules are split in two by pairs.
fn split_by_pairs(rules: &[HostRule]) -> usize {
    let pairs: usize = rules.iter().map(|r| r.input.len()).sum();
    let mut acc = 0;
    rules
        .iter()
        .position(|r| {
            acc += r.input.len();
            2 * acc >= pairs
        })
        .map_or(rules.len() - 1, |p| p + 1)
        .clamp(1, rules.len() - 1)
}

/// One pass over the rules in `direction`: `src [n_src, c_src]` to `[n_dst, c_dst]`, where
/// `dims = [n_src, cin, cout]` and `(c_src, c_dst)` is `(cin, cout)` forward and
/// `(cout, cin)` for the input gradient. With two threads and enough work, two halves of the
/// offsets (by pairs) into two outputs, then their sum.
fn run_rules(
    direction: Direction,
    src: &[f32],
    w: &[f32],
    dims: [usize; 3],
    n_dst: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let big = macs(dims, identity, rules) >= PARALLEL_MACS && parallel();
    if big && let Some(out) = run_rules_by_rows(direction, src, w, dims, n_dst, identity, rules) {
        return out;
    }
    if big && rules.len() >= 2 {
        let (a, b) = rules.split_at(split_by_pairs(rules));
        let (mut out, other) = rayon::join(
            || run_rules_serial(direction, src, w, dims, n_dst, identity, a),
            || run_rules_serial(direction, src, w, dims, n_dst, None, b),
        );
        for (o, v) in out.iter_mut().zip(&other) {
            *o += v;
        }
        return out;
    }
    run_rules_serial(direction, src, w, dims, n_dst, identity, rules)
}

impl HostRule {
    /// `(rows read, rows written)` of this offset's pairs run in `direction`: input to output
    /// for the layer, output to input for its input gradient.
    fn ends(&self, direction: Direction) -> (&[u32], &[u32]) {
        match direction {
            Direction::Forward => (&self.input, &self.output),
            Direction::InputGrad => (&self.output, &self.input),
        }
    }
}

/// Each offset's weight block `[c_src, c_dst]` for the fused kernels: `W_k` as stored for the
/// layer, transposed once for the input gradient.
struct Blocks<'a> {
    w: &'a [f32],
    transposed: Option<Vec<f32>>,
    block: usize,
}

impl<'a> Blocks<'a> {
    fn new(w: &'a [f32], backward: bool, [cin, cout]: [usize; 2]) -> Self {
        let block = cin * cout;
        let kvol = w.len() / block.max(1);
        let transposed = backward.then(|| fused::transposed_blocks(w, [kvol, cin, cout]));
        Self {
            w,
            transposed,
            block,
        }
    }

    fn get(&self, k: usize) -> &[f32] {
        let all = self.transposed.as_deref().unwrap_or(self.w);
        &all[k * self.block..(k + 1) * self.block]
    }
}

/// [`run_rules`] on two threads that fill the two halves of one output, each running every
/// offset's pairs into its rows: where the fused kernels take the output width and every
/// offset's destination rows are sorted (submanifold layers of sorted sites, both
/// directions), so each half's pairs are one range found by binary search. `None` otherwise.
/// Against splitting the offsets, there is no second zeroed output to sum on one thread.
fn run_rules_by_rows(
    direction: Direction,
    src: &[f32],
    w: &[f32],
    [n_src, cin, cout]: [usize; 3],
    n_dst: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Option<Vec<f32>> {
    let backward = direction == Direction::InputGrad;
    let (c_src, c_dst) = if backward { (cout, cin) } else { (cin, cout) };
    if n_dst < 2
        || !fused::supported(c_dst)
        || !rules.iter().all(|r| r.ends(direction).1.is_sorted())
    {
        return None;
    }
    if identity.is_some() && n_src != n_dst {
        return None;
    }
    let blocks = Blocks::new(w, backward, [cin, cout]);
    let mut out = vec![0.0f32; n_dst * c_dst];
    // The row that halves the pairs (sites are not spread evenly over the rows: the halves of
    // a batch of two, dense and sparse heights).
    let below = |m: usize| -> usize {
        let id = if identity.is_some() { m } else { 0 };
        id + rules
            .iter()
            .map(|r| r.ends(direction).1.partition_point(|&t| (t as usize) < m))
            .sum::<usize>()
    };
    let total = below(n_dst);
    let (mut mid, mut hi_row) = (1usize, n_dst - 1);
    while mid < hi_row {
        let m = (mid + hi_row) / 2;
        if 2 * below(m) < total {
            mid = m + 1;
        } else {
            hi_row = m;
        }
    }
    let (lo, hi) = out.split_at_mut(mid * c_dst);
    let half = |part: &mut [f32], first: usize, end: usize| {
        if let Some(c) = identity {
            let rows: Vec<u32> = (first as u32..end as u32).collect();
            fused::add_pairs_at(
                part,
                first,
                src,
                blocks.get(c),
                &rows,
                &rows,
                [c_src, c_dst],
            );
        }
        for r in rules {
            let (from, to) = r.ends(direction);
            let a = to.partition_point(|&t| (t as usize) < first);
            let b = to.partition_point(|&t| (t as usize) < end);
            let (f, t) = (&from[a..b], &to[a..b]);
            fused::add_pairs_at(part, first, src, blocks.get(r.offset), f, t, [c_src, c_dst]);
        }
    };
    rayon::join(|| half(lo, 0, mid), || half(hi, mid, n_dst));
    Some(out)
}

/// Multiply-adds above which a pass splits its offsets over two threads.
const PARALLEL_MACS: usize = 2_000_000;

fn run_rules_serial(
    direction: Direction,
    src: &[f32],
    w: &[f32],
    [n_src, cin, cout]: [usize; 3],
    n_dst: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let backward = direction == Direction::InputGrad;
    let (c_src, c_dst) = if backward { (cout, cin) } else { (cin, cout) };
    let mut out = vec![0.0f32; n_dst * c_dst];
    if fused::supported(c_dst) {
        // One fused gather-multiply-add per offset, each weight block `[c_src, c_dst]`.
        let blocks = Blocks::new(w, backward, [cin, cout]);
        if let Some(c) = identity {
            debug_assert_eq!(n_src, n_dst);
            let rows: Vec<u32> = (0..n_dst as u32).collect();
            fused::add_pairs(&mut out, src, blocks.get(c), &rows, &rows, [c_src, c_dst]);
        }
        for r in rules {
            let (from, to) = r.ends(direction);
            fused::add_pairs(
                &mut out,
                src,
                blocks.get(r.offset),
                from,
                to,
                [c_src, c_dst],
            );
        }
        return out;
    }
    // `W_k` is stored `[cin, cout]`: as stored forward, transposed for the input gradient.
    let weight = |k: usize| &w[k * cin * cout..(k + 1) * cin * cout];
    if let Some(c) = identity {
        // A submanifold layer's output sites are its input sites, row for row.
        debug_assert_eq!(n_src, n_dst);
        gemm_into(
            &mut out,
            src,
            false,
            weight(c),
            backward,
            [n_dst, c_src, c_dst],
            false,
        );
    }
    let widest = rules.iter().map(|r| r.input.len()).max().unwrap_or(0);
    let mut gathered = vec![0.0f32; widest * c_src];
    let mut product = vec![0.0f32; widest * c_dst];
    for r in rules {
        let (from, to) = r.ends(direction);
        let np = from.len();
        gather(&mut gathered, src, from, c_src);
        gemm_into(
            &mut product,
            &gathered,
            false,
            weight(r.offset),
            backward,
            [np, c_src, c_dst],
            false,
        );
        scatter_add(&mut out, &product, to, c_dst);
    }
    out
}

/// Rows `idx` of `x` (`c` columns) into the first rows of `dst`. Rows of the usual widths are
/// copied as fixed-size arrays (inline vector moves; a `memcpy` call per row of 64-256 bytes
/// costs more than the copy).
fn gather(dst: &mut [f32], x: &[f32], idx: &[u32], c: usize) {
    fn fixed<const C: usize>(dst: &mut [f32], x: &[f32], idx: &[u32]) {
        for (d, &i) in dst.chunks_exact_mut(C).zip(idx) {
            let i = i as usize * C;
            let s: &[f32; C] = x[i..i + C].try_into().expect("C columns");
            let d: &mut [f32; C] = d.try_into().expect("C columns");
            *d = *s;
        }
    }
    match c {
        16 => fixed::<16>(dst, x, idx),
        32 => fixed::<32>(dst, x, idx),
        64 => fixed::<64>(dst, x, idx),
        128 => fixed::<128>(dst, x, idx),
        _ => {
            for (d, &i) in dst.chunks_exact_mut(c).zip(idx) {
                let i = i as usize * c;
                d.copy_from_slice(&x[i..i + c]);
            }
        }
    }
}

/// `out[idx[r]] += src[r]` for the first rows of `src` (`c` columns).
fn scatter_add(out: &mut [f32], src: &[f32], idx: &[u32], c: usize) {
    fn fixed<const C: usize>(out: &mut [f32], src: &[f32], idx: &[u32]) {
        for (s, &o) in src.chunks_exact(C).zip(idx) {
            let o = o as usize * C;
            let d: &mut [f32; C] = (&mut out[o..o + C]).try_into().expect("C columns");
            let s: &[f32; C] = s.try_into().expect("C columns");
            for k in 0..C {
                d[k] += s[k];
            }
        }
    }
    match c {
        16 => fixed::<16>(out, src, idx),
        32 => fixed::<32>(out, src, idx),
        64 => fixed::<64>(out, src, idx),
        128 => fixed::<128>(out, src, idx),
        _ => {
            for (s, &o) in src.chunks_exact(c).zip(idx) {
                let o = o as usize * c;
                for (d, v) in out[o..o + c].iter_mut().zip(s) {
                    *d += v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gemm_into_by_hand() {
        // [2 x 3] x [3 x 2]
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.5, -1.0, 2.0, 0.0, 1.0];
        let mut d = [10.0; 4];
        gemm_into(&mut d, &a, false, &b, false, [2, 3, 2], false);
        assert_eq!(d, [-1.0, 7.5, -1.0, 18.0]);
        gemm_into(&mut d, &a, false, &b, false, [2, 3, 2], true);
        assert_eq!(d, [-2.0, 15.0, -2.0, 36.0]);
        let mut e = [3.0; 4];
        gemm_into(&mut e, &[], false, &[], false, [2, 0, 2], false);
        assert_eq!(e, [0.0; 4]);
    }

    #[test]
    fn gather_and_scatter_add_at_every_width() {
        for c in [1usize, 3, 16, 32, 64, 128] {
            let x: Vec<f32> = (0..4 * c).map(|v| v as f32).collect();
            let idx = [2u32, 0, 2];
            let mut g = vec![0.0; 3 * c];
            gather(&mut g, &x, &idx, c);
            for (r, &i) in idx.iter().enumerate() {
                assert_eq!(
                    &g[r * c..(r + 1) * c],
                    &x[i as usize * c..(i as usize + 1) * c]
                );
            }
            let mut out = vec![1.0; 4 * c];
            scatter_add(&mut out, &g, &idx, c);
            for j in 0..c {
                assert_eq!(out[j], 1.0 + x[j], "c {c}");
                assert_eq!(out[c + j], 1.0, "c {c}");
                assert_eq!(out[2 * c + j], 1.0 + 2.0 * x[2 * c + j], "c {c}");
            }
        }
    }

    /// The two-thread split sums the same products as one pass (to rounding).
    #[test]
    fn split_over_threads_equals_one_pass() {
        let (n, cin, cout, k) = (3000usize, 32usize, 32usize, 27usize);
        let val = |i: usize| ((i * 2654435761) % 1000) as f32 / 1000.0 - 0.5;
        let x: Vec<f32> = (0..n * cin).map(val).collect();
        let w: Vec<f32> = (0..k * cin * cout).map(|i| val(i + 7)).collect();
        let rules: Vec<HostRule> = (0..k)
            .filter(|&o| o != 13)
            .map(|o| HostRule {
                offset: o,
                input: (0..n as u32)
                    .filter(|i| (i + o as u32).is_multiple_of(3))
                    .collect(),
                output: (0..n as u32)
                    .filter(|i| (i + o as u32).is_multiple_of(3))
                    .map(|i| (i * 7) % n as u32)
                    .collect(),
            })
            .collect();
        let macs = (rules.iter().map(|r| r.input.len()).sum::<usize>() + n) * cin * cout;
        assert!(macs >= PARALLEL_MACS);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let split = pool.install(|| per_offset(&x, &w, [n, cin, cout], n, Some(13), &rules));
        let serial = run_rules_serial(
            Direction::Forward,
            &x,
            &w,
            [n, cin, cout],
            n,
            Some(13),
            &rules,
        );
        for (a, b) in split.iter().zip(&serial) {
            assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }

    /// Sorted destination rows (a submanifold layer of sorted sites): the two threads fill the
    /// two halves of the output, forward and for the input gradient; against one pass over
    /// every offset.
    #[test]
    fn row_halves_equal_one_pass_both_directions() {
        let (n, cin, cout, k) = (3000usize, 16usize, 32usize, 27usize);
        let val = |i: usize| ((i * 2654435761) % 1000) as f32 / 1000.0 - 0.5;
        let x: Vec<f32> = (0..n * cout.max(cin)).map(val).collect();
        let w: Vec<f32> = (0..k * cin * cout).map(|i| val(i + 7)).collect();
        // Offset o pairs site i with i + o - 13: both lists rise together.
        let rules: Vec<HostRule> = (0..k)
            .filter(|&o| o != 13)
            .map(|o| {
                let pairs: Vec<(u32, u32)> = (0..n as i64)
                    .filter(|i| (i + o as i64) % 2 == 0)
                    .map(|i| (i, i + o as i64 - 13))
                    .filter(|&(_, j)| (0..n as i64).contains(&j))
                    .map(|(i, j)| (j as u32, i as u32))
                    .collect();
                HostRule {
                    offset: o,
                    input: pairs.iter().map(|p| p.0).collect(),
                    output: pairs.iter().map(|p| p.1).collect(),
                }
            })
            .collect();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for direction in [Direction::Forward, Direction::InputGrad] {
            let c_src = if direction == Direction::Forward {
                cin
            } else {
                cout
            };
            let src = &x[..n * c_src];
            let dims = [n, cin, cout];
            let macs = (rules.iter().map(|r| r.input.len()).sum::<usize>() + n) * cin * cout;
            assert!(macs >= PARALLEL_MACS);
            let halves =
                pool.install(|| run_rules_by_rows(direction, src, &w, dims, n, Some(13), &rules));
            if !fused::supported(if direction == Direction::Forward {
                cout
            } else {
                cin
            }) {
                assert!(halves.is_none());
                continue;
            }
            let halves = halves.expect("sorted rows split");
            let serial = run_rules_serial(direction, src, &w, dims, n, Some(13), &rules);
            // Each row sums its offsets in the same order either way.
            assert_eq!(halves, serial, "{direction:?}");
        }
        // Unsorted destinations are not split by rows.
        let mut shuffled = rules.clone();
        shuffled[0].output.reverse();
        assert!(
            run_rules_by_rows(
                Direction::Forward,
                &x[..n * cin],
                &w,
                [n, cin, cout],
                n,
                Some(13),
                &shuffled
            )
            .is_none()
        );
    }

    #[test]
    fn per_offset_by_hand() {
        // Two input rows, one output row: out = x0 W1 + x1 W2 (offset 0 has no pairs).
        let x = [1.0, 2.0, 3.0, 4.0];
        let w = [
            0.0, 0.0, 0.0, 0.0, // W0
            1.0, 0.0, 0.0, 1.0, // W1 = I
            2.0, 0.0, 0.0, 2.0, // W2 = 2 I
        ];
        let rules = vec![
            HostRule {
                offset: 1,
                input: vec![0],
                output: vec![0],
            },
            HostRule {
                offset: 2,
                input: vec![1],
                output: vec![0],
            },
        ];
        let out = per_offset(&x, &w, [2, 2, 2], 1, None, &rules);
        assert_eq!(out, vec![1.0 + 6.0, 2.0 + 8.0]);
        // With a centre offset (a submanifold layer): x W1 for every row plus the pairs.
        let out = per_offset(&x, &w, [2, 2, 2], 2, Some(1), &rules[1..]);
        assert_eq!(out, vec![1.0 + 6.0, 2.0 + 8.0, 3.0, 4.0]);
    }

    /// Random pairs for `k` offsets over `n_in` inputs and `n_out` outputs (each offset's
    /// outputs distinct, as in a real rule book), the centre offset `k / 2` left out.
    fn random_rules(k: usize, n_in: usize, n_out: usize, seed: u64) -> Vec<HostRule> {
        use rand::seq::SliceRandom;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..k)
            .filter(|&o| o != k / 2)
            .filter_map(|offset| {
                let mut outs: Vec<u32> = (0..n_out as u32).collect();
                outs.shuffle(&mut rng);
                outs.truncate(rng.random_range(0..=n_out));
                outs.sort_unstable();
                let input = outs
                    .iter()
                    .map(|_| rng.random_range(0..n_in as u32))
                    .collect();
                (!outs.is_empty()).then_some(HostRule {
                    offset,
                    input,
                    output: outs,
                })
            })
            .collect()
    }

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + seed) * 2654435761) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// `L = sum(out * R)` is linear in `x` and in `w` separately, so central differences of the
    /// forward (step 0.5, in f64 sums) are exact but for rounding: the analytic gradients of a
    /// submanifold-like (centre offset) and a regular-like (no centre) layer must match them.
    #[test]
    fn gradients_match_central_differences() {
        for (identity, n_in, n_out) in [(Some(4usize), 23usize, 23usize), (None, 31, 17)] {
            let (cin, cout, k) = (3usize, 5usize, 9usize);
            let rules = random_rules(k, n_in, n_out, 11 + n_in as u64);
            let x = values(n_in * cin, 1);
            let w = values(k * cin * cout, 2);
            let r = values(n_out * cout, 3);
            let dims = [n_in, cin, cout];
            let loss = |x: &[f32], w: &[f32]| -> f64 {
                per_offset(x, w, dims, n_out, identity, &rules)
                    .iter()
                    .zip(&r)
                    .map(|(a, b)| f64::from(*a) * f64::from(*b))
                    .sum()
            };
            let (gx, gw) =
                per_offset_grads(&x, &w, &r, dims, n_out, identity, &rules, [true, true]);
            let (gx, gw) = (gx.unwrap(), gw.unwrap());
            let h = 0.5f32;
            let check = |g: &[f32], v: &[f32], which: &str, bump: &dyn Fn(&[f32]) -> f64| {
                for i in 0..v.len() {
                    let mut p = v.to_vec();
                    p[i] += h;
                    let mut m = v.to_vec();
                    m[i] -= h;
                    let fd = (bump(&p) - bump(&m)) / (2.0 * f64::from(h));
                    let got = f64::from(g[i]);
                    assert!(
                        (fd - got).abs() <= 1e-4 * (1.0 + fd.abs()),
                        "{which}[{i}] ({identity:?}): analytic {got}, differences {fd}"
                    );
                }
            };
            check(&gx, &x, "dx", &|p| loss(p, &w));
            check(&gw, &w, "dw", &|p| loss(&x, p));
            // Offsets with no pairs (and no centre) have a zero gradient.
            for o in 0..k {
                if Some(o) != identity && !rules.iter().any(|r| r.offset == o) {
                    assert!(
                        gw[o * cin * cout..(o + 1) * cin * cout]
                            .iter()
                            .all(|&v| v == 0.0)
                    );
                }
            }
        }
    }

    /// The two-thread gradients (side by side, or each split by offsets) equal one pass.
    #[test]
    fn gradients_over_threads_equal_one_pass() {
        let (n, cin, cout, k) = (3000usize, 32usize, 32usize, 27usize);
        let rules = random_rules(k, n, n, 5);
        let x = values(n * cin, 4);
        let w = values(k * cin * cout, 5);
        let d = values(n * cout, 6);
        let dims = [n, cin, cout];
        assert!(macs(dims, Some(13), &rules) >= PARALLEL_MACS);
        let serial_x = run_rules_serial(Direction::InputGrad, &d, &w, dims, n, Some(13), &rules);
        let serial_w = weight_grad_serial(&x, &d, dims, k, Some(13), &rules);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let both =
            pool.install(|| per_offset_grads(&x, &w, &d, dims, n, Some(13), &rules, [true, true]));
        let only_x =
            pool.install(|| per_offset_grads(&x, &w, &d, dims, n, Some(13), &rules, [true, false]));
        let only_w =
            pool.install(|| per_offset_grads(&x, &w, &d, dims, n, Some(13), &rules, [false, true]));
        assert!(only_x.1.is_none() && only_w.0.is_none());
        for (got, want) in [
            (both.0.unwrap(), &serial_x),
            (both.1.unwrap(), &serial_w),
            (only_x.0.unwrap(), &serial_x),
            (only_w.1.unwrap(), &serial_w),
        ] {
            assert_eq!(got.len(), want.len());
            for (a, b) in got.iter().zip(want) {
                assert!((a - b).abs() <= 1e-3 * (1.0 + b.abs()), "{a} vs {b}");
            }
        }
    }

    #[test]
    fn transposed_operands_by_hand() {
        // a = [[1, 2], [3, 4]] stored transposed as [[1, 3], [2, 4]]; b = I.
        let at = [1.0, 3.0, 2.0, 4.0];
        let id = [1.0, 0.0, 0.0, 1.0];
        let mut d = [0.0; 4];
        gemm_into(&mut d, &at, true, &id, false, [2, 2, 2], false);
        assert_eq!(d, [1.0, 2.0, 3.0, 4.0]);
        // b = [[0, 1], [1, 1]] stored transposed: [[0, 1], [1, 1]] (symmetric) -> use a
        // non-symmetric one: b = [[1, 2], [0, 1]], stored as [[1, 0], [2, 1]].
        let a = [1.0, 2.0, 3.0, 4.0];
        let bt = [1.0, 0.0, 2.0, 1.0];
        gemm_into(&mut d, &a, false, &bt, true, [2, 2, 2], false);
        assert_eq!(d, [1.0, 4.0, 3.0, 10.0]);
    }
}
