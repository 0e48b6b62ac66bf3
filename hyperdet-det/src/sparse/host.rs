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
        for (dst, &i) in gathered.chunks_exact_mut(cin).zip(&r.input) {
            let i = i as usize;
            dst.copy_from_slice(&x[i * cin..(i + 1) * cin]);
        }
        matmul_into(
            &mut product,
            &gathered,
            weight(r.offset),
            [np, cin, cout],
            false,
        );
        for (src, &o) in product.chunks_exact(cout).zip(&r.output) {
            let o = o as usize;
            for (d, s) in out[o * cout..(o + 1) * cout].iter_mut().zip(src) {
                *d += s;
            }
        }
    }
    out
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
