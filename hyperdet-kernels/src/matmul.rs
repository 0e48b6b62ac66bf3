//! Dense matrix products on host buffers: [`gemm_into`], the one wrapper around the `gemm`
//! crate (the kernels burn's CPU backend itself runs on) that every host kernel multiplies
//! with: the dense convolution ([`crate::conv2d`]), hyperdet-det's sparse convolution and
//! VoxelNeXt's inference heads. On the calling thread; callers parallelise over samples or
//! row blocks themselves, so that the thread count changes no bit.

/// `dst[m x n] = op(a) op(b)` (or `dst += ...`), `op(a)` `[m x k]` and `op(b)` `[k x n]`, where
/// a transposed operand is stored row-major as its transpose (`a` as `[k x m]`, `b` as
/// `[n x k]`); `dst` row-major and contiguous; on the calling thread, with the `gemm` crate
/// (the kernels burn's CPU backend uses).
///
/// # Panics
/// If a slice is shorter than its matrix.
pub fn gemm_into(
    dst: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    [m, k, n]: [usize; 3],
    accumulate: bool,
) {
    assert!(
        dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n,
        "gemm_into: buffers smaller than [{m} x {k}] x [{k} x {n}]"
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
    if !a_t && b_t && (2..=FEW_ROWS).contains(&m) && n > 1 {
        few_rows_nt(dst, a, b, [m, k, n], accumulate);
        return;
    }
    let (a_cs, a_rs) = if a_t { (m, 1) } else { (1, k) };
    let (b_cs, b_rs) = if b_t { (k, 1) } else { (1, n) };
    raw_gemm(
        dst,
        [1, n as isize],
        a,
        [a_cs as isize, a_rs as isize],
        b,
        [b_cs as isize, b_rs as isize],
        [m, k, n],
        accumulate,
    );
}

/// Rows of `a` up to which a product `a b^T` with both operands stored along `k` (the weight
/// gradient of a convolution: `dy [cout, pixels]` times the unfolded input `[cin kh kw,
/// pixels]`) takes [`few_rows_nt`] instead of the `gemm` crate's packing, which copies the
/// operand read along `k` element by element and repeats that for few rows: measured on a Zen 5
/// core (AVX-512 kernels), `[64 x 1024] [576 x 1024]^T` 1.19 ms that way and 0.33 ms with the
/// transposes, `[2 x 1024] [288 x 1024]^T` 0.43 ms and 0.04 ms as dot products; on AVX2
/// kernels 0.75 -> 0.62 and 0.10 -> 0.04 ms. At 128 rows the transposes won with 1024-long rows
/// and lost with 256-long ones; from 256 rows the crate's path was faster in both.
const FEW_ROWS: usize = 64;

/// `dst = a b^T` (or `+=`) for `a [m x k]` and `b [n x k]`, both row-major, `m <= FEW_ROWS`:
/// up to four rows as dot products (each row of `b` read once for all of them), more through
/// `a^T` and a column-major result, the layout the `gemm` crate packs cheaply, transposed back.
fn few_rows_nt(dst: &mut [f32], a: &[f32], b: &[f32], [m, k, n]: [usize; 3], accumulate: bool) {
    if m <= 4 {
        for (j, bj) in b.chunks_exact(k).take(n).enumerate() {
            for (i, ai) in a.chunks_exact(k).take(m).enumerate() {
                let v = dot(ai, bj);
                let d = &mut dst[i * n + j];
                *d = if accumulate { *d + v } else { v };
            }
        }
        return;
    }
    let mut at = vec![0.0f32; k * m];
    transpose_into(&a[..m * k], m, k, &mut at);
    let mut dt = vec![0.0f32; m * n];
    // `dt` column-major `[m x n]` (`m` contiguous) = `a^T` read as `[m x k]` (`m` contiguous)
    // times `b^T` read as `[k x n]` (`k` contiguous).
    raw_gemm(
        &mut dt,
        [m as isize, 1],
        &at,
        [m as isize, 1],
        b,
        [k as isize, 1],
        [m, k, n],
        false,
    );
    for (i, row) in dst[..m * n].chunks_exact_mut(n).enumerate() {
        for (j, d) in row.iter_mut().enumerate() {
            let v = dt[j * m + i];
            *d = if accumulate { *d + v } else { v };
        }
    }
}

/// `sum_l a[l] b[l]` in sixteen interleaved partial sums (vectorised), then the tail.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (ac, ar) = a.as_chunks::<16>();
    let (bc, br) = b.as_chunks::<16>();
    let mut acc = [0f32; 16];
    for (x, y) in ac.iter().zip(bc) {
        for l in 0..16 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut t: f32 = acc.iter().sum();
    for (x, y) in ar.iter().zip(br) {
        t += x * y;
    }
    t
}

/// `dst [cols x rows] = src [rows x cols]^T`, both row-major, in 16 x 16 blocks.
fn transpose_into(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    const B: usize = 16;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    dst[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}

/// The `gemm` crate's `dst [m x n] (+)= a [m x k] b [k x n]` with element strides `[column,
/// row]` for each matrix (non-negative), on the calling thread.
///
/// # Panics
/// If a matrix reaches past its slice.
#[allow(clippy::too_many_arguments)]
fn raw_gemm(
    dst: &mut [f32],
    [d_cs, d_rs]: [isize; 2],
    a: &[f32],
    [a_cs, a_rs]: [isize; 2],
    b: &[f32],
    [b_cs, b_rs]: [isize; 2],
    [m, k, n]: [usize; 3],
    accumulate: bool,
) {
    let extent = |rows: usize, cols: usize, [cs, rs]: [isize; 2]| {
        assert!(cs >= 0 && rs >= 0, "raw_gemm: negative stride");
        (rows - 1) * rs as usize + (cols - 1) * cs as usize + 1
    };
    assert!(
        extent(m, n, [d_cs, d_rs]) <= dst.len()
            && extent(m, k, [a_cs, a_rs]) <= a.len()
            && extent(k, n, [b_cs, b_rs]) <= b.len(),
        "raw_gemm: a matrix of [{m} x {k}] x [{k} x {n}] reaches past its buffer"
    );
    // SAFETY: the three pointers address matrices whose every element lies inside its live
    // slice (asserted above, `m, k, n >= 1`); `dst` is borrowed mutably, so it overlaps
    // neither input; `gemm` reads `dst` only when accumulating.
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            d_cs,
            d_rs,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, random};

    /// Every layout of [`gemm_into`] (and so the few-rows paths: dot products up to four rows
    /// of `a b^T`, transposes up to `FEW_ROWS`, the `gemm` crate beyond) against a triple loop
    /// in `f64`, overwriting and accumulating.
    #[test]
    fn gemm_into_matches_a_triple_loop_in_every_layout() {
        let mut seed = 0;
        for m in [1, 2, 3, 4, 5, 17, 64, 65, 130] {
            for k in [1, 7, 33] {
                for n in [1, 2, 19] {
                    for (a_t, b_t) in [(false, false), (true, false), (false, true), (true, true)] {
                        for accumulate in [false, true] {
                            seed += 1;
                            let a = random(m * k, seed);
                            let b = random(k * n, seed + 1000);
                            let init = random(m * n, seed + 2000);
                            let av =
                                |i: usize, l: usize| if a_t { a[l * m + i] } else { a[i * k + l] };
                            let bv =
                                |l: usize, j: usize| if b_t { b[j * k + l] } else { b[l * n + j] };
                            let want: Vec<f32> = (0..m * n)
                                .map(|ij| {
                                    let (i, j) = (ij / n, ij % n);
                                    let s: f64 = (0..k)
                                        .map(|l| f64::from(av(i, l)) * f64::from(bv(l, j)))
                                        .sum();
                                    (s + if accumulate { f64::from(init[ij]) } else { 0.0 }) as f32
                                })
                                .collect();
                            let mut got = init.clone();
                            gemm_into(&mut got, &a, a_t, &b, b_t, [m, k, n], accumulate);
                            assert_close(
                                &format!("[{m} x {k} x {n}] a_t {a_t} b_t {b_t} acc {accumulate}"),
                                &got,
                                &want,
                            );
                        }
                    }
                }
            }
        }
    }
}
