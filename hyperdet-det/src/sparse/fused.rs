//! The per-offset products of [`super::host`] fused: `out[to[p]] += src[from[p]] W` for every
//! pair `p` of one kernel offset, as one register-tiled kernel that reads the `src` rows where
//! they lie (no gathered copy), keeps a tile of pairs x output columns in registers over the
//! whole reduction (the weight, `c_src x c_dst`, stays in L1 and each of its rows is loaded
//! once per tile), and adds the tile into its output rows (no product buffer, no separate
//! scatter pass). The weight gradient of an offset, `dW += src[from]^T grad[to]`, is fused the
//! same way ([`weight_grad_pairs`]).
//!
//! Two instruction sets have kernels, picked at run time by the one dispatch of the host
//! kernels ([`hyperdet_kernels::isa`]): AVX-512F (tiles of `R`
//! pairs x `16 V` columns in up to 24 of the 32 registers; the `gemm` crate's own AVX-512
//! kernels need nightly Rust, so on stable it multiplies with AVX2) and AVX2 + FMA (tiles of 6
//! pairs x 16 columns in 12 of the 16 registers, the output taken in panels of 16 columns),
//! for CPUs without AVX-512 such as AMD Zen 2/3 and older Intel parts.
//!
//! Output widths of 16, 32, 64 and 128 columns have kernels; other widths, CPUs without either
//! instruction set and `HYPERDET_NO_FUSED` set (an A/B switch for measurements) report
//! [`supported`] false, and the caller gathers, multiplies with `gemm` and scatters.
//! `HYPERDET_FUSED=avx2` picks the AVX2 kernels on a CPU that has AVX-512 (measurements).

use hyperdet_kernels::isa::{Isa, has, isa};

/// Whether [`add_pairs`] runs for an output of `c_dst` columns on this CPU.
pub(crate) fn supported(c_dst: usize) -> bool {
    width_ok(c_dst) && isa().is_some()
}

/// Whether the kernels cover `c_dst` columns.
fn width_ok(c_dst: usize) -> bool {
    matches!(c_dst, 16 | 32 | 64 | 128)
}

/// Whether every index is below `n` (a maximum, which vectorises, rather than a
/// short-circuiting scan, which does not).
fn below(idx: &[u32], n: usize) -> bool {
    idx.iter().copied().max().is_none_or(|m| (m as usize) < n)
}

/// The checks both kernels make before reading memory unchecked: a kernel for `c_dst`, pair
/// lists of one length, indices inside their buffers' `rows`, a weight block of `block`
/// values; `false` where there is nothing to do.
///
/// # Panics
/// Where a check fails.
fn check(
    what: &str,
    from: &[u32],
    to: &[u32],
    [rows_from, rows_to]: [usize; 2],
    block: usize,
    [c_src, c_dst]: [usize; 2],
) -> bool {
    assert!(width_ok(c_dst), "{what}: no kernel for {c_dst} columns");
    assert_eq!(from.len(), to.len(), "{what}: pair lists differ");
    assert!(block >= c_src * c_dst, "{what}: weight block too short");
    assert!(
        below(from, rows_from) && below(to, rows_to),
        "{what}: a row index out of range"
    );
    !from.is_empty() && c_src > 0
}

/// `out[to[p]] += src[from[p]] w` for every pair, `src` rows of `c_src` columns, `w`
/// `[c_src, c_dst]` row-major, `out` rows of `c_dst` columns. `to` must not repeat a row
/// (one offset's outputs are distinct); `from` may.
///
/// # Panics
/// Where [`supported`] is false for `c_dst`, the pair lists differ in length, an index is out
/// of its buffer's rows or `w` is shorter than `c_src x c_dst`.
pub(crate) fn add_pairs(
    out: &mut [f32],
    src: &[f32],
    w: &[f32],
    from: &[u32],
    to: &[u32],
    c: [usize; 2],
) {
    add_pairs_at(out, 0, src, w, from, to, c);
}

/// [`add_pairs`] into the rows `base..` of an output of which `out` holds only those: `to`
/// names rows of the whole output, each at least `base` (so that two threads can fill two
/// halves of one output).
///
/// # Panics
/// As [`add_pairs`], and where a `to` row is below `base`.
pub(crate) fn add_pairs_at(
    out: &mut [f32],
    base: usize,
    src: &[f32],
    w: &[f32],
    from: &[u32],
    to: &[u32],
    c: [usize; 2],
) {
    let isa = isa().expect("add_pairs: no fused kernels on this CPU");
    add_pairs_on(isa, out, base, src, w, from, to, c);
}

/// [`add_pairs_at`] with the kernels of `isa`, which the CPU must have.
#[allow(clippy::too_many_arguments)]
fn add_pairs_on(
    isa: Isa,
    out: &mut [f32],
    base: usize,
    src: &[f32],
    w: &[f32],
    from: &[u32],
    to: &[u32],
    [c_src, c_dst]: [usize; 2],
) {
    assert!(
        to.iter().copied().min().is_none_or(|m| m as usize >= base),
        "add_pairs: an output row below the base row {base}"
    );
    let rows = [src.len() / c_src.max(1), base + out.len() / c_dst.max(1)];
    if !check("add_pairs", from, to, rows, w.len(), [c_src, c_dst]) {
        return;
    }
    assert!(has(isa), "add_pairs: no {isa:?} here");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the instruction set was detected; every index was checked against its
    // buffer's rows and `w` holds `c_src x c_dst` values (asserted above).
    unsafe {
        match (isa, c_dst) {
            (Isa::Avx512, 16) => tiles::<1, 16>(out, base, src, w, from, to, c_src),
            (Isa::Avx512, 32) => tiles::<2, 12>(out, base, src, w, from, to, c_src),
            (Isa::Avx512, 64) => tiles::<4, 6>(out, base, src, w, from, to, c_src),
            (Isa::Avx512, 128) => tiles::<8, 3>(out, base, src, w, from, to, c_src),
            (Isa::Avx2, _) => avx2::add_pairs(out, base, src, w, from, to, [c_src, c_dst]),
            _ => unreachable!("width checked by `check`"),
        }
    }
}

/// Whole tiles of `R` pairs, then the remaining pairs one by one.
///
/// # Safety
/// As [`tile`], for every pair.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tiles<const V: usize, const R: usize>(
    out: &mut [f32],
    base: usize,
    src: &[f32],
    w: &[f32],
    from: &[u32],
    to: &[u32],
    c_src: usize,
) {
    let whole = from.len() - from.len() % R;
    // SAFETY: forwarded from the caller.
    unsafe {
        for p in (0..whole).step_by(R) {
            tile::<V, R>(out, base, src, w, &from[p..p + R], &to[p..p + R], c_src);
        }
        for p in whole..from.len() {
            tile::<V, 1>(out, base, src, w, &from[p..p + 1], &to[p..p + 1], c_src);
        }
    }
}

/// One tile: `R x V` accumulators (at most 24 of the 32 vector registers, the rest for the
/// weight row and the broadcast), the reduction over `c_src`, then `out[to[r]] += acc[r]`.
///
/// # Safety
/// AVX-512F must be available; `from` and `to` hold `R` indices of rows of `src` (`c_src`
/// columns) and of `out` (`16 V` columns); `w` holds `c_src x 16 V` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile<const V: usize, const R: usize>(
    out: &mut [f32],
    base: usize,
    src: &[f32],
    w: &[f32],
    from: &[u32],
    to: &[u32],
    c_src: usize,
) {
    use std::arch::x86_64::{
        __m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_setzero_ps,
        _mm512_storeu_ps,
    };
    let c_dst = 16 * V;
    let mut rows = [std::ptr::null::<f32>(); R];
    for (r, row) in rows.iter_mut().enumerate() {
        // SAFETY: `from[r]` is a row of `src`.
        *row = unsafe { src.as_ptr().add(from[r] as usize * c_src) };
    }
    let mut acc: [[__m512; V]; R] = [[_mm512_setzero_ps(); V]; R];
    let wp = w.as_ptr();
    for c in 0..c_src {
        let mut wv: [__m512; V] = [_mm512_setzero_ps(); V];
        for (v, x) in wv.iter_mut().enumerate() {
            // SAFETY: row `c` of `w` has `16 V` values.
            *x = unsafe { _mm512_loadu_ps(wp.add(c * c_dst + 16 * v)) };
        }
        for (r, accr) in acc.iter_mut().enumerate() {
            // SAFETY: column `c < c_src` of a row of `src`.
            let a = _mm512_set1_ps(unsafe { *rows[r].add(c) });
            for (av, x) in accr.iter_mut().zip(&wv) {
                *av = _mm512_fmadd_ps(a, *x, *av);
            }
        }
    }
    let op = out.as_mut_ptr();
    for (r, accr) in acc.iter().enumerate() {
        // SAFETY: `to[r] - base` is a row of `out`, whose `16 V` columns are read and written.
        unsafe {
            let dst = op.add((to[r] as usize - base) * c_dst);
            for (v, av) in accr.iter().enumerate() {
                let d = dst.add(16 * v);
                _mm512_storeu_ps(d, _mm512_add_ps(_mm512_loadu_ps(d), *av));
            }
        }
    }
}

/// `dw += src[from]^T grad[to]` (`dw` `[c_src, c_dst]` row-major): the weight gradient of
/// one offset from its pairs, `src` rows of `c_src` columns (the layer input) and `grad` rows
/// of `c_dst` columns (the output gradient), without gathered copies. The pairs are taken in
/// chunks small enough for their rows to stay in cache while every tile of `dw` (`R` input
/// channels x `16 V` columns, in registers) runs over them.
///
/// # Panics
/// As [`add_pairs`] (`to` may repeat here).
pub(crate) fn weight_grad_pairs(
    dw: &mut [f32],
    src: &[f32],
    grad: &[f32],
    from: &[u32],
    to: &[u32],
    c: [usize; 2],
) {
    let isa = isa().expect("weight_grad_pairs: no fused kernels on this CPU");
    weight_grad_pairs_on(isa, dw, src, grad, from, to, c);
}

/// [`weight_grad_pairs`] with the kernels of `isa`, which the CPU must have.
fn weight_grad_pairs_on(
    isa: Isa,
    dw: &mut [f32],
    src: &[f32],
    grad: &[f32],
    from: &[u32],
    to: &[u32],
    [c_src, c_dst]: [usize; 2],
) {
    let rows = [src.len() / c_src.max(1), grad.len() / c_dst.max(1)];
    if !check(
        "weight_grad_pairs",
        from,
        to,
        rows,
        dw.len(),
        [c_src, c_dst],
    ) {
        return;
    }
    assert!(has(isa), "weight_grad_pairs: no {isa:?} here");
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the instruction set was detected; every index was checked against its
    // buffer's rows and `dw` holds `c_src x c_dst` values (asserted above).
    unsafe {
        match (isa, c_dst) {
            (Isa::Avx512, 16) => wgrad::<1, 16>(dw, src, grad, from, to, c_src),
            (Isa::Avx512, 32) => wgrad::<2, 8>(dw, src, grad, from, to, c_src),
            (Isa::Avx512, 64) => wgrad::<4, 4>(dw, src, grad, from, to, c_src),
            (Isa::Avx512, 128) => wgrad::<8, 2>(dw, src, grad, from, to, c_src),
            (Isa::Avx2, _) => avx2::weight_grad(dw, src, grad, from, to, [c_src, c_dst]),
            _ => unreachable!("width checked by `check`"),
        }
    }
}

/// Pairs per chunk of [`weight_grad_pairs`].
const WGRAD_CHUNK: usize = 128;

/// # Safety
/// As [`wgrad_tile`], for every tile and chunk.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn wgrad<const V: usize, const R: usize>(
    dw: &mut [f32],
    src: &[f32],
    grad: &[f32],
    from: &[u32],
    to: &[u32],
    c_src: usize,
) {
    let whole = c_src - c_src % R;
    for (f, t) in from.chunks(WGRAD_CHUNK).zip(to.chunks(WGRAD_CHUNK)) {
        // SAFETY: forwarded from the caller.
        unsafe {
            for c0 in (0..whole).step_by(R) {
                wgrad_tile::<V, R>(dw, src, grad, f, t, c_src, c0);
            }
            for c0 in whole..c_src {
                wgrad_tile::<V, 1>(dw, src, grad, f, t, c_src, c0);
            }
        }
    }
}

/// Rows `c0..c0 + R` of `dw` in `R x V` registers, plus the chunk's pairs.
///
/// # Safety
/// AVX-512F must be available; `from` indexes rows of `src` (`c_src` columns, `c0 + R <=
/// c_src`), `to` rows of `grad` (`16 V` columns); `dw` holds `c_src x 16 V` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn wgrad_tile<const V: usize, const R: usize>(
    dw: &mut [f32],
    src: &[f32],
    grad: &[f32],
    from: &[u32],
    to: &[u32],
    c_src: usize,
    c0: usize,
) {
    use std::arch::x86_64::{
        __m512, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_storeu_ps,
    };
    let c_dst = 16 * V;
    let dp = dw.as_mut_ptr();
    let mut acc: [[__m512; V]; R] = [[std::arch::x86_64::_mm512_setzero_ps(); V]; R];
    for (r, accr) in acc.iter_mut().enumerate() {
        for (v, av) in accr.iter_mut().enumerate() {
            // SAFETY: row `c0 + r < c_src` of `dw`.
            *av = unsafe { _mm512_loadu_ps(dp.add((c0 + r) * c_dst + 16 * v)) };
        }
    }
    for (&i, &o) in from.iter().zip(to) {
        // SAFETY: row `o` of `grad` and columns `c0..c0 + R` of row `i` of `src`.
        unsafe {
            let g = grad.as_ptr().add(o as usize * c_dst);
            let x = src.as_ptr().add(i as usize * c_src + c0);
            let mut gv: [__m512; V] = [std::arch::x86_64::_mm512_setzero_ps(); V];
            for (v, y) in gv.iter_mut().enumerate() {
                *y = _mm512_loadu_ps(g.add(16 * v));
            }
            for (r, accr) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_ps(*x.add(r));
                for (av, y) in accr.iter_mut().zip(&gv) {
                    *av = _mm512_fmadd_ps(a, *y, *av);
                }
            }
        }
    }
    for (r, accr) in acc.iter().enumerate() {
        for (v, av) in accr.iter().enumerate() {
            // SAFETY: as the loads above.
            unsafe { _mm512_storeu_ps(dp.add((c0 + r) * c_dst + 16 * v), *av) };
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn wgrad<const V: usize, const R: usize>(
    _: &mut [f32],
    _: &[f32],
    _: &[f32],
    _: &[u32],
    _: &[u32],
    _: usize,
) {
    unreachable!("no AVX-512 off x86-64")
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn tiles<const V: usize, const R: usize>(
    _: &mut [f32],
    _: &[f32],
    _: &[f32],
    _: &[u32],
    _: &[u32],
    _: usize,
) {
    unreachable!("no AVX-512 off x86-64")
}

/// The AVX2 + FMA kernels: 8-lane registers, 16 of them, so a tile is 6 pairs (or, for the
/// weight gradient, 6 input channels) x one panel of 16 output columns: 12 accumulators, the
/// panel's two weight (or gradient) registers and the broadcast. Wider outputs run panel after
/// panel over the same tile, whose source rows stay in L1.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::{
        __m256, _mm256_add_ps, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_setzero_ps,
        _mm256_storeu_ps,
    };

    /// Pairs (or input channels) per tile.
    const R: usize = 6;

    /// Calls `$f::<n>($args)` for the remainder `n` in `1..R` (nothing for 0).
    macro_rules! rest {
        ($n:expr, $f:ident($($a:expr),*)) => {
            match $n {
                0 => {}
                1 => $f::<1>($($a),*),
                2 => $f::<2>($($a),*),
                3 => $f::<3>($($a),*),
                4 => $f::<4>($($a),*),
                5 => $f::<5>($($a),*),
                _ => unreachable!("a remainder below R"),
            }
        };
    }

    /// [`super::add_pairs`] for `c_dst` a multiple of 16.
    ///
    /// # Safety
    /// AVX2 and FMA must be available; every index must be a row of its buffer (`src` rows of
    /// `c_src` columns, `out` rows of `c_dst`); `w` must hold `c_src x c_dst` values.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn add_pairs(
        out: &mut [f32],
        base: usize,
        src: &[f32],
        w: &[f32],
        from: &[u32],
        to: &[u32],
        [c_src, c_dst]: [usize; 2],
    ) {
        let whole = from.len() - from.len() % R;
        let c = [c_src, c_dst];
        // SAFETY: forwarded from the caller.
        unsafe {
            for p in (0..whole).step_by(R) {
                pair_tile::<R>(out, base, src, w, &from[p..p + R], &to[p..p + R], c);
            }
            let (f, t) = (&from[whole..], &to[whole..]);
            rest!(f.len(), pair_tile(out, base, src, w, f, t, c));
        }
    }

    /// `N` pairs, every panel: the reduction over `c_src` in registers, then
    /// `out[to[r]] += acc[r]`.
    ///
    /// # Safety
    /// As [`add_pairs`]; `from` and `to` hold `N` indices.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn pair_tile<const N: usize>(
        out: &mut [f32],
        base: usize,
        src: &[f32],
        w: &[f32],
        from: &[u32],
        to: &[u32],
        [c_src, c_dst]: [usize; 2],
    ) {
        let mut rows = [std::ptr::null::<f32>(); N];
        for (r, row) in rows.iter_mut().enumerate() {
            // SAFETY: `from[r]` is a row of `src`.
            *row = unsafe { src.as_ptr().add(from[r] as usize * c_src) };
        }
        let op = out.as_mut_ptr();
        for col in (0..c_dst).step_by(16) {
            let mut acc: [[__m256; 2]; N] = [[_mm256_setzero_ps(); 2]; N];
            // SAFETY: column `col + 15 < c_dst` of row `c < c_src` of `w`, column `c` of a
            // row of `src`, columns `col..col + 16` of a row of `out`.
            unsafe {
                let wp = w.as_ptr().add(col);
                for c in 0..c_src {
                    let w0 = _mm256_loadu_ps(wp.add(c * c_dst));
                    let w1 = _mm256_loadu_ps(wp.add(c * c_dst + 8));
                    for (r, accr) in acc.iter_mut().enumerate() {
                        let a = _mm256_set1_ps(*rows[r].add(c));
                        accr[0] = _mm256_fmadd_ps(a, w0, accr[0]);
                        accr[1] = _mm256_fmadd_ps(a, w1, accr[1]);
                    }
                }
                for (r, accr) in acc.iter().enumerate() {
                    let d = op.add((to[r] as usize - base) * c_dst + col);
                    _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), accr[0]));
                    let d = d.add(8);
                    _mm256_storeu_ps(d, _mm256_add_ps(_mm256_loadu_ps(d), accr[1]));
                }
            }
        }
    }

    /// [`super::weight_grad_pairs`] for `c_dst` a multiple of 16.
    ///
    /// # Safety
    /// As [`add_pairs`], `grad` in place of `out` and `dw` of `w`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn weight_grad(
        dw: &mut [f32],
        src: &[f32],
        grad: &[f32],
        from: &[u32],
        to: &[u32],
        [c_src, c_dst]: [usize; 2],
    ) {
        let whole = c_src - c_src % R;
        for (f, t) in from
            .chunks(super::WGRAD_CHUNK)
            .zip(to.chunks(super::WGRAD_CHUNK))
        {
            for col in (0..c_dst).step_by(16) {
                let at = [c_src, c_dst, col];
                // SAFETY: forwarded from the caller.
                unsafe {
                    for c0 in (0..whole).step_by(R) {
                        grad_tile::<R>(dw, src, grad, f, t, at, c0);
                    }
                    rest!(c_src - whole, grad_tile(dw, src, grad, f, t, at, whole));
                }
            }
        }
    }

    /// Rows `c0..c0 + N` x columns `col..col + 16` of `dw` in registers, over the pairs.
    ///
    /// # Safety
    /// As [`weight_grad`]; `c0 + N <= c_src`, `col + 16 <= c_dst`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn grad_tile<const N: usize>(
        dw: &mut [f32],
        src: &[f32],
        grad: &[f32],
        from: &[u32],
        to: &[u32],
        [c_src, c_dst, col]: [usize; 3],
        c0: usize,
    ) {
        let dp = dw.as_mut_ptr();
        let mut acc: [[__m256; 2]; N] = [[_mm256_setzero_ps(); 2]; N];
        // SAFETY: rows `c0 + r < c_src` of `dw`, columns `col..col + 16`; row `o` of `grad`
        // and columns `c0..c0 + N` of row `i` of `src`.
        unsafe {
            for (r, accr) in acc.iter_mut().enumerate() {
                let d = dp.add((c0 + r) * c_dst + col);
                accr[0] = _mm256_loadu_ps(d);
                accr[1] = _mm256_loadu_ps(d.add(8));
            }
            for (&i, &o) in from.iter().zip(to) {
                let g = grad.as_ptr().add(o as usize * c_dst + col);
                let x = src.as_ptr().add(i as usize * c_src + c0);
                let g0 = _mm256_loadu_ps(g);
                let g1 = _mm256_loadu_ps(g.add(8));
                for (r, accr) in acc.iter_mut().enumerate() {
                    let a = _mm256_set1_ps(*x.add(r));
                    accr[0] = _mm256_fmadd_ps(a, g0, accr[0]);
                    accr[1] = _mm256_fmadd_ps(a, g1, accr[1]);
                }
            }
            for (r, accr) in acc.iter().enumerate() {
                let d = dp.add((c0 + r) * c_dst + col);
                _mm256_storeu_ps(d, accr[0]);
                _mm256_storeu_ps(d.add(8), accr[1]);
            }
        }
    }
}

/// `w [K, cin, cout]` with each block transposed, `[K, cout, cin]` (the weight an input
/// gradient multiplies with).
pub(crate) fn transposed_blocks(w: &[f32], [kvol, cin, cout]: [usize; 3]) -> Vec<f32> {
    let block = cin * cout;
    let mut t = vec![0.0f32; kvol * block];
    for (src, dst) in w
        .chunks_exact(block)
        .zip(t.chunks_exact_mut(block))
        .take(kvol)
    {
        for c in 0..cin {
            for o in 0..cout {
                dst[o * cin + c] = src[c * cout + o];
            }
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use hyperdet_kernels::isa::available;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + seed) * 2654435761) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// `np` pairs over `n_from` and `n_to` rows (inputs repeat; outputs are distinct while
    /// `np <= n_to`, as 11 and 70 are coprime).
    fn pair_lists(np: usize, n_from: usize, n_to: usize) -> (Vec<u32>, Vec<u32>) {
        (
            (0..np).map(|p| ((p * 37 + 5) % n_from) as u32).collect(),
            (0..np).map(|p| ((p * 11 + 3) % n_to) as u32).collect(),
        )
    }

    fn assert_close(got: &[f32], want: &[f64], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (k, (a, b)) in got.iter().zip(want).enumerate() {
            assert!(
                (f64::from(*a) - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "[{k}] ({what}): {a} vs {b}"
            );
        }
    }

    /// Against the sum written out in `f64`, at every width with a kernel, with pair counts
    /// that leave partial tiles, input widths that are not multiples of anything, repeated
    /// inputs, and output rows that already hold values.
    #[test]
    fn add_pairs_equals_the_written_out_sum() {
        let isas = available();
        if isas.is_empty() {
            eprintln!("no AVX-512F or AVX2 here: the kernels are not run");
        }
        for (isa, (c_src, c_dst, np)) in isas.iter().flat_map(|&i| {
            [
                (5usize, 16usize, 37usize),
                (16, 16, 16),
                (16, 32, 25),
                (32, 64, 61),
                (64, 128, 20),
                (3, 64, 1),
                (128, 32, 13),
                (128, 128, 7),
            ]
            .map(|c| (i, c))
        }) {
            let (n_src, n_dst) = (90usize, 70usize);
            let src = values(n_src * c_src, 1);
            let w = values(c_src * c_dst, 2);
            let (from, to) = pair_lists(np, n_src, n_dst);
            let mut distinct = to.clone();
            distinct.sort_unstable();
            distinct.dedup();
            assert_eq!(distinct.len(), np, "outputs distinct");
            let base = values(n_dst * c_dst, 3);
            let mut want: Vec<f64> = base.iter().map(|&v| f64::from(v)).collect();
            for (&i, &o) in from.iter().zip(&to) {
                for c in 0..c_src {
                    for t in 0..c_dst {
                        want[o as usize * c_dst + t] +=
                            f64::from(src[i as usize * c_src + c]) * f64::from(w[c * c_dst + t]);
                    }
                }
            }
            let mut got = base.clone();
            add_pairs_on(isa, &mut got, 0, &src, &w, &from, &to, [c_src, c_dst]);
            assert_close(
                &got,
                &want,
                &format!("{isa:?} {c_src} -> {c_dst}, {np} pairs"),
            );
            // The two halves of the output filled apart, the upper one from its base row.
            let mid = n_dst / 2;
            let mut halves = base.clone();
            let (lo, hi) = halves.split_at_mut(mid * c_dst);
            for (part, first, keep) in [
                (
                    lo,
                    0,
                    Box::new(|o: u32| (o as usize) < mid) as Box<dyn Fn(u32) -> bool>,
                ),
                (hi, mid, Box::new(|o: u32| (o as usize) >= mid)),
            ] {
                let (f, t): (Vec<u32>, Vec<u32>) = from
                    .iter()
                    .zip(&to)
                    .filter(|p| keep(*p.1))
                    .map(|(a, b)| (*a, *b))
                    .unzip();
                add_pairs_on(isa, part, first, &src, &w, &f, &t, [c_src, c_dst]);
            }
            assert_eq!(halves, got, "{isa:?} {c_src} -> {c_dst}: halves");
        }
    }

    /// Against the sum written out in `f64`: partial chunks and tiles, repeated rows on both
    /// sides, a gradient that already holds values.
    #[test]
    fn weight_grad_pairs_equals_the_written_out_sum() {
        for (isa, (c_src, c_dst, np)) in available().iter().flat_map(|&i| {
            [
                (5usize, 16usize, 300usize),
                (16, 16, 129),
                (16, 32, 40),
                (64, 64, 257),
                (7, 128, 3),
                (128, 32, 1),
                (13, 64, 130),
            ]
            .map(|c| (i, c))
        }) {
            let (n_src, n_grad) = (90usize, 70usize);
            let src = values(n_src * c_src, 4);
            let grad = values(n_grad * c_dst, 5);
            let (from, to) = pair_lists(np, n_src, n_grad);
            let base = values(c_src * c_dst, 6);
            let mut want: Vec<f64> = base.iter().map(|&v| f64::from(v)).collect();
            for (&i, &o) in from.iter().zip(&to) {
                for c in 0..c_src {
                    for t in 0..c_dst {
                        want[c * c_dst + t] += f64::from(src[i as usize * c_src + c])
                            * f64::from(grad[o as usize * c_dst + t]);
                    }
                }
            }
            let mut got = base.clone();
            weight_grad_pairs_on(isa, &mut got, &src, &grad, &from, &to, [c_src, c_dst]);
            assert_close(
                &got,
                &want,
                &format!("{isa:?} {c_src} x {c_dst}, {np} pairs"),
            );
        }
    }

    #[test]
    fn bad_indices_and_widths_are_refused() {
        for isa in available() {
            let run = |to: Vec<u32>, c_dst: usize| {
                std::panic::catch_unwind(move || {
                    let mut out = vec![0.0f32; 2 * c_dst];
                    add_pairs_on(
                        isa,
                        &mut out,
                        0,
                        &[1.0; 8],
                        &vec![1.0; 4 * c_dst],
                        &[0, 1],
                        &to,
                        [4, c_dst],
                    );
                    out
                })
            };
            assert!(run(vec![0, 1], 16).is_ok());
            assert!(run(vec![0, 2], 16).is_err(), "an output row out of range");
            assert!(run(vec![0, 1], 24).is_err(), "no kernel for 24 columns");
            let below = std::panic::catch_unwind(move || {
                let mut out = vec![0.0f32; 2 * 16];
                add_pairs_on(
                    isa,
                    &mut out,
                    3,
                    &[1.0; 8],
                    &[1.0; 64],
                    &[0, 1],
                    &[3, 2],
                    [4, 16],
                );
            });
            assert!(below.is_err(), "an output row below the base");
        }
        assert!(!supported(24) && !supported(8));
    }

    #[test]
    fn transposed_blocks_by_hand() {
        // K 2, cin 2, cout 3.
        let w: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let t = transposed_blocks(&w, [2, 2, 3]);
        assert_eq!(
            t,
            vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0, 6.0, 9.0, 7.0, 10.0, 8.0, 11.0]
        );
    }
}
