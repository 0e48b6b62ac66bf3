//! The inference path of formulation (a) on host memory: the same gather -> matmul ->
//! scatter-add per kernel offset as [`super::conv`]'s burn ops, run on plain `f32` buffers
//! with the matrix kernels burn's CPU backend itself uses (the `gemm` crate), reusing one
//! gather buffer and one product buffer for every offset. It runs only where no gradient can
//! be asked for (a tensor without autodiff): there it saves the per-op allocations, zeroing,
//! index conversions and row-by-row copies of the tensor path, which cost about as much as the
//! multiplications themselves at radar sparsity (`hyperdet bench det`).

use super::rules::HostRule;

/// `dst[m x n] = a[m x k] * b[k x n]` (or `dst += ...` with `accumulate`), all row-major and
/// contiguous.
///
/// # Panics
/// If a slice is shorter than its matrix (callers size them from the same dimensions).
pub(crate) fn matmul_into(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    [m, k, n]: [usize; 3],
    accumulate: bool,
) {
    assert!(
        dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n,
        "matmul_into: buffers smaller than [{m} x {k}] x [{k} x {n}]"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the three pointers address row-major matrices of the asserted sizes (row stride
    // = columns, column stride 1) inside live slices; `dst` is borrowed mutably, so it overlaps
    // neither input. `gemm` computes dst = alpha * dst + beta * a b, reading dst only when
    // `read_dst` is set.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The layer's output `[n_out, cout]` (without bias) from the input `x [n_in, cin]`, the
/// weight `w [K, cin, cout]`, the centre offset of a submanifold layer (`identity`: every site
/// to itself) and the other offsets' pairs.
pub(crate) fn per_offset(
    x: &[f32],
    w: &[f32],
    [n_in, cin, cout]: [usize; 3],
    n_out: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let pairs: usize = rules.iter().map(|r| r.input.len()).sum();
    let macs = (pairs + if identity.is_some() { n_in } else { 0 }) * cin * cout;
    if macs >= PARALLEL_MACS && rules.len() >= 2 && rayon::current_num_threads() > 1 {
        // Two halves of the offsets (by pairs) into two outputs, then their sum.
        let mut acc = 0;
        let split = rules
            .iter()
            .position(|r| {
                acc += r.input.len();
                2 * acc >= pairs
            })
            .map_or(rules.len() - 1, |p| p + 1)
            .clamp(1, rules.len() - 1);
        let (a, b) = rules.split_at(split);
        let (mut out, other) = rayon::join(
            || per_offset_serial(x, w, [n_in, cin, cout], n_out, identity, a),
            || per_offset_serial(x, w, [n_in, cin, cout], n_out, None, b),
        );
        for (o, v) in out.iter_mut().zip(&other) {
            *o += v;
        }
        return out;
    }
    per_offset_serial(x, w, [n_in, cin, cout], n_out, identity, rules)
}

/// Multiply-adds above which [`per_offset`] splits its offsets over two threads.
const PARALLEL_MACS: usize = 2_000_000;

fn per_offset_serial(
    x: &[f32],
    w: &[f32],
    [n_in, cin, cout]: [usize; 3],
    n_out: usize,
    identity: Option<usize>,
    rules: &[HostRule],
) -> Vec<f32> {
    let mut out = vec![0.0f32; n_out * cout];
    let weight = |k: usize| &w[k * cin * cout..(k + 1) * cin * cout];
    if let Some(c) = identity {
        // A submanifold layer's output sites are its input sites, row for row.
        debug_assert_eq!(n_in, n_out);
        matmul_into(&mut out, x, weight(c), [n_out, cin, cout], false);
    }
    let widest = rules.iter().map(|r| r.input.len()).max().unwrap_or(0);
    let mut gathered = vec![0.0f32; widest * cin];
    let mut product = vec![0.0f32; widest * cout];
    for r in rules {
        let np = r.input.len();
        gather(&mut gathered, x, &r.input, cin);
        matmul_into(
            &mut product,
            &gathered,
            weight(r.offset),
            [np, cin, cout],
            false,
        );
        scatter_add(&mut out, &product, &r.output, cout);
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
    fn matmul_into_by_hand() {
        // [2 x 3] x [3 x 2]
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [1.0, 0.5, -1.0, 2.0, 0.0, 1.0];
        let mut d = [10.0; 4];
        matmul_into(&mut d, &a, &b, [2, 3, 2], false);
        assert_eq!(d, [-1.0, 7.5, -1.0, 18.0]);
        matmul_into(&mut d, &a, &b, [2, 3, 2], true);
        assert_eq!(d, [-2.0, 15.0, -2.0, 36.0]);
        let mut e = [3.0; 4];
        matmul_into(&mut e, &[], &[], [2, 0, 2], false);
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
        let serial = per_offset_serial(&x, &w, [n, cin, cout], n, Some(13), &rules);
        for (a, b) in split.iter().zip(&serial) {
            assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} vs {b}");
        }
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
}
