//! The few NumPy and Python semantics the devkit's numbers depend on, reproduced operation for
//! operation so that our metrics agree with the devkit's to the last bits wherever the inputs
//! allow: `np.linspace`, `np.interp`, NumPy's pairwise summation (behind `np.sum`, `np.mean`,
//! `np.nanmean`), the devkit's `cummean`, Python's float `%` and `round`.

/// `np.linspace(0, 1, n)`: NumPy computes `i * (1 / (n - 1))` and sets the last point to 1.
pub(crate) fn linspace_unit(n: usize) -> Vec<f64> {
    if n == 0 {
        return Vec::new();
    }
    if n == 1 {
        return vec![0.0];
    }
    let step = 1.0 / (n - 1) as f64;
    let mut v: Vec<f64> = (0..n).map(|i| i as f64 * step).collect();
    v[n - 1] = 1.0;
    v
}

/// `np.interp(x, xp, fp, left, right)` for non-decreasing `xp` (NumPy's compiled `arr_interp`).
///
/// For each `x`: NaN gives NaN; below `xp[0]` gives `left` (default `fp[0]`); above the last
/// `xp` gives `right` (default the last `fp`); otherwise `j` is the **last** index with
/// `xp[j] <= x`, so a repeated `xp` value takes the `fp` of its last occurrence, and an exact hit
/// returns `fp[j]` without interpolating. Between points the slope form
/// `slope * (x - xp[j]) + fp[j]` is used, retried from the right end when it gives NaN (as NumPy
/// does for infinite `fp`). An empty `xp` (an error in NumPy) gives NaN everywhere.
pub(crate) fn interp(
    x: &[f64],
    xp: &[f64],
    fp: &[f64],
    left: Option<f64>,
    right: Option<f64>,
) -> Vec<f64> {
    let n = xp.len().min(fp.len());
    if n == 0 {
        return vec![f64::NAN; x.len()];
    }
    let (xp, fp) = (&xp[..n], &fp[..n]);
    let lval = left.unwrap_or(fp[0]);
    let rval = right.unwrap_or(fp[n - 1]);
    if n == 1 {
        // NumPy's single-point branch compares directly (and maps NaN to fp[0]).
        return x
            .iter()
            .map(|&v| {
                if v < xp[0] {
                    lval
                } else if v > xp[0] {
                    rval
                } else {
                    fp[0]
                }
            })
            .collect();
    }
    x.iter()
        .map(|&v| {
            if v.is_nan() {
                return v;
            }
            if v > xp[n - 1] {
                return rval;
            }
            if v < xp[0] {
                return lval;
            }
            let j = xp.partition_point(|&p| p <= v) - 1;
            if j == n - 1 || xp[j] == v {
                return fp[j];
            }
            let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
            let mut r = slope * (v - xp[j]) + fp[j];
            if r.is_nan() {
                r = slope * (v - xp[j + 1]) + fp[j + 1];
                if r.is_nan() && fp[j] == fp[j + 1] {
                    r = fp[j];
                }
            }
            r
        })
        .collect()
}

/// NumPy's pairwise summation of float64 (`np.add.reduce` on a contiguous array): blocks of
/// up to 128 values summed with 8 interleaved accumulators, larger arrays split in halves.
pub(crate) fn sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let mut i = 8;
        while i < n - n % 8 {
            for (k, acc) in r.iter_mut().enumerate() {
                *acc += a[i + k];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        sum(&a[..n2]) + sum(&a[n2..])
    }
}

/// `np.mean`: pairwise sum over the count; NaN for an empty array (NumPy warns and returns NaN).
pub(crate) fn mean(a: &[f64]) -> f64 {
    if a.is_empty() {
        return f64::NAN;
    }
    sum(a) / a.len() as f64
}

/// `np.nanmean`: NaNs replaced by 0 in the pairwise sum, divided by the count of non-NaNs
/// (NaN when every value is NaN).
pub(crate) fn nanmean(a: &[f64]) -> f64 {
    let count = a.iter().filter(|v| !v.is_nan()).count();
    if count == 0 {
        return f64::NAN;
    }
    let filled: Vec<f64> = a
        .iter()
        .map(|&v| if v.is_nan() { 0.0 } else { v })
        .collect();
    sum(&filled) / count as f64
}

/// The devkit's `cummean`: the running mean ignoring NaNs; all ones when every value is NaN,
/// and 0 at positions before the first non-NaN value.
pub(crate) fn cummean(x: &[f64]) -> Vec<f64> {
    if x.iter().all(|v| v.is_nan()) {
        return vec![1.0; x.len()];
    }
    let mut total = 0.0;
    let mut count = 0usize;
    x.iter()
        .map(|&v| {
            if !v.is_nan() {
                total += v;
                count += 1;
            }
            if count == 0 {
                0.0
            } else {
                total / count as f64
            }
        })
        .collect()
}

/// Python's float `a % b`: the result takes the sign of `b`.
pub(crate) fn py_mod(a: f64, b: f64) -> f64 {
    let mut m = a % b;
    if m != 0.0 {
        if (b < 0.0) != (m < 0.0) {
            m += b;
        }
    } else {
        m = 0.0_f64.copysign(b);
    }
    m
}

/// Python's `round(x)` to an integer: ties go to the even neighbour.
pub(crate) fn py_round(x: f64) -> i64 {
    x.round_ties_even() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Expected values computed with NumPy 2.4.6 (`np.interp`).
    #[test]
    fn interp_matches_numpy_corner_cases() {
        // A repeated xp value takes the fp of its last occurrence; right=0 beyond the end.
        assert_eq!(
            interp(
                &[0.0, 0.5, 1.0, 1.5],
                &[0.0, 0.5, 0.5, 1.0],
                &[1.0, 0.8, 0.4, 0.2],
                None,
                Some(0.0)
            ),
            vec![1.0, 0.4, 0.2, 0.0]
        );
        // Below the first point: fp[0] by default; exactly at the last point: its fp.
        assert_eq!(
            interp(
                &[-1.0, 0.0, 0.25, 2.0, 1.0],
                &[0.0, 1.0],
                &[3.0, 5.0],
                None,
                Some(0.0)
            ),
            vec![3.0, 3.0, 3.5, 0.0, 5.0]
        );
        // A single sample point.
        assert_eq!(
            interp(&[0.2, 0.3, 0.3, 0.9], &[0.3], &[7.0], None, Some(0.0)),
            vec![7.0, 7.0, 7.0, 0.0]
        );
        // Every xp equal: left below, the last fp at and above (default right = last fp).
        assert_eq!(
            interp(
                &[0.1, 0.2, 0.2, 0.3, 0.4],
                &[0.2, 0.2, 0.2],
                &[1.0, 2.0, 3.0],
                None,
                None
            ),
            vec![1.0, 3.0, 3.0, 3.0, 3.0]
        );
        // Runs of repeats inside the range, interpolation between the last of a run and the next.
        assert_eq!(
            interp(
                &[0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
                &[0.0, 0.1, 0.1, 0.1, 0.3, 0.3, 0.5, 0.6],
                &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
                None,
                Some(0.0)
            ),
            vec![1.0, 4.0, 4.5, 6.0, 6.5, 7.0, 8.0]
        );
        // Infinite fp: the NaN slope falls back to the equal neighbours.
        assert_eq!(
            interp(
                &[0.05, 0.15],
                &[0.1, 0.2],
                &[f64::INFINITY, f64::INFINITY],
                None,
                None
            ),
            vec![f64::INFINITY, f64::INFINITY]
        );
        // NaN x stays NaN (general branch); an empty xp gives NaN instead of an error.
        assert!(interp(&[f64::NAN], &[0.0, 1.0], &[1.0, 2.0], None, None)[0].is_nan());
        assert!(interp(&[0.5], &[], &[], None, None)[0].is_nan());
    }

    #[test]
    fn linspace_is_numpy_bits() {
        let v = linspace_unit(101);
        assert_eq!(v.len(), 101);
        assert_eq!(v[0], 0.0);
        assert_eq!(v[100], 1.0);
        assert_eq!(v[7], 7.0 * 0.01);
        assert_eq!(v[29], 29.0 * 0.01);
    }

    #[test]
    fn pairwise_sum_blocks() {
        // Sequential below 8 values, 8 accumulators up to 128, halves above: all exact here.
        let a: Vec<f64> = (1..=300).map(|i| i as f64).collect();
        assert_eq!(sum(&a[..5]), 15.0);
        assert_eq!(sum(&a[..90]), 4095.0);
        assert_eq!(sum(&a), 45150.0);
        // The blocked order differs from a left fold; expected values from NumPy 2.4.6.
        let b: Vec<f64> = (0..300)
            .map(|i| 0.1 * (i % 7) as f64 + 1e-3 * i as f64)
            .collect();
        assert_eq!(b[..90].iter().fold(0.0, |s, v| s + v), 30.705000000000002);
        assert_eq!(sum(&b[..90]), 30.705);
        assert_eq!(sum(&b), 134.55);
        assert_eq!(mean(&b), 0.44850000000000007);
        assert!(mean(&[]).is_nan());
    }

    #[test]
    fn nan_aware_means() {
        assert_eq!(nanmean(&[1.0, f64::NAN, 3.0]), 2.0);
        assert!(nanmean(&[f64::NAN, f64::NAN]).is_nan());
        assert_eq!(
            cummean(&[f64::NAN, 2.0, f64::NAN, 4.0]),
            vec![0.0, 2.0, 2.0, 3.0]
        );
        assert_eq!(cummean(&[f64::NAN, f64::NAN]), vec![1.0, 1.0]);
    }

    #[test]
    fn python_mod_and_round() {
        assert_eq!(py_mod(-1.0, 3.0), 2.0);
        assert_eq!(py_mod(1.0, -3.0), -2.0);
        assert_eq!(py_mod(-0.0, 3.0), 0.0);
        assert_eq!(py_round(10.5), 10);
        assert_eq!(py_round(11.5), 12);
        assert_eq!(py_round(100.0 * 0.1), 10);
    }
}
