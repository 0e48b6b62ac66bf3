//! Seeded randomness: one independent ChaCha stream per (seed, scene, purpose, index), so that a
//! scene's world and every one of its sensor readings are reproducible whatever the order in
//! which threads run them.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// The random stream for `parts` (e.g. `[seed, scene, purpose, index]`).
pub fn stream(parts: &[u64]) -> ChaCha8Rng {
    let mut h: u64 = 0x243f_6a88_85a3_08d3;
    for &p in parts {
        h = splitmix(h ^ p.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    }
    ChaCha8Rng::seed_from_u64(h)
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A Poisson count with mean `lambda` (0 for a non-positive or non-finite mean).
pub fn poisson<R: Rng>(rng: &mut R, lambda: f64) -> usize {
    if !(lambda.is_finite() && lambda > 0.0) {
        return 0;
    }
    match Poisson::new(lambda) {
        Ok(p) => {
            let x: f64 = p.sample(rng);
            x.max(0.0) as usize
        }
        Err(_) => 0,
    }
}

/// A normal draw; exactly `mean` when `std` is 0 (noise-free configurations stay exact).
pub fn normal<R: Rng>(rng: &mut R, mean: f64, std: f64) -> f64 {
    if std <= 0.0 || !std.is_finite() {
        return mean;
    }
    match Normal::new(mean, std) {
        Ok(n) => n.sample(rng),
        Err(_) => mean,
    }
}

/// Uniform in `[lo, hi)` (`lo` when the interval is empty).
pub fn uniform<R: Rng>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        lo + (hi - lo) * rng.random::<f64>()
    } else {
        lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(&[1, 2, 3]).random();
        let b: u64 = stream(&[1, 2, 3]).random();
        let c: u64 = stream(&[1, 2, 4]).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mut r = stream(&[9]);
        let n = 20000;
        let mean = (0..n).map(|_| poisson(&mut r, 3.5) as f64).sum::<f64>() / n as f64;
        assert!((mean - 3.5).abs() < 0.1, "{mean}");
        assert_eq!(normal(&mut r, 2.0, 0.0), 2.0);
    }
}
