//! The one instruction-set dispatch of the host kernels, and the switch that turns the fast
//! paths off, both read once per process.
//!
//! - `HYPERDET_NO_FUSED` set (any value): [`disabled`] is true and [`isa`] is `None`. The
//!   passes that replace a chain of tensor operations (GroupNorm, VoxelNeXt's inference heads)
//!   and the sparse fused tiles step aside for the layers they replace; an A/B switch for
//!   measurements.
//! - `HYPERDET_FUSED=avx2`: [`isa`] is the AVX2 + FMA set on a CPU that also has AVX-512F
//!   (measurements of what a CPU without AVX-512 runs).
//! - Otherwise [`isa`] is the best set of this CPU: AVX-512F, else AVX2 + FMA, else none.
//!
//! Kernels written with intrinsics (hyperdet-det's sparse fused tiles) match on [`isa`];
//! plain loops compiled once per set go through [`multiversion!`](crate::multiversion). Not
//! here: the `gemm` crate's own dispatch (it picks its kernels itself).

/// An instruction set with kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F.
    Avx512,
    /// AVX2 and FMA.
    Avx2,
}

/// Whether this CPU runs `isa` (std caches the detection).
pub fn has(isa: Isa) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        match isa {
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = isa;
        false
    }
}

/// The instruction sets this CPU runs, best first (whatever the environment says: tests run
/// every set the CPU has).
pub fn available() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .filter(|&i| has(i))
        .collect()
}

/// Whether `HYPERDET_NO_FUSED` is set: the host passes that replace chains of tensor
/// operations and the fused kernels are off; read once.
pub fn disabled() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var_os("HYPERDET_NO_FUSED").is_some())
}

thread_local! {
    static GENERIC: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every host kernel of this crate stepped aside on the calling thread: the
/// convolutions, GroupNorm and the fused operations called inside `f` take burn's generic
/// layers (their backward included), as with `HYPERDET_NO_FUSED` for the passes it covers.
/// For tests that hold a whole network's host path against burn's generic one in one process.
pub fn generic<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            GENERIC.with(|g| g.set(self.0));
        }
    }
    let _restore = Restore(GENERIC.with(|g| g.replace(true)));
    f()
}

/// Whether the calling thread is inside [`generic`].
pub fn generic_only() -> bool {
    GENERIC.with(|g| g.get())
}

/// The set this process runs: the best of the CPU, AVX2 where `HYPERDET_FUSED=avx2` asks for
/// it (and the CPU has it), none where `HYPERDET_NO_FUSED` is set; decided once.
pub fn isa() -> Option<Isa> {
    static ON: std::sync::OnceLock<Option<Isa>> = std::sync::OnceLock::new();
    *ON.get_or_init(|| {
        choose(
            disabled(),
            std::env::var("HYPERDET_FUSED").is_ok_and(|v| v == "avx2"),
            &available(),
        )
    })
}

/// What [`isa`] decides from the switches and the sets the CPU has (best first).
fn choose(off: bool, avx2_asked: bool, have: &[Isa]) -> Option<Isa> {
    if off {
        return None;
    }
    if avx2_asked && have.contains(&Isa::Avx2) {
        return Some(Isa::Avx2);
    }
    have.first().copied()
}

/// Defines `fn $name(args) [-> ret]` as the loop `$body` compiled three times, for AVX-512F,
/// for AVX2 and for the baseline, picked at run time by [`isa`](crate::isa::isa) (so
/// `HYPERDET_FUSED` and `HYPERDET_NO_FUSED` steer it too). The three are the same source, so
/// they give the same bits: Rust contracts no `a * b + c` into a fused multiply-add and
/// reorders no floating-point sum, so only the width of the vectors differs.
#[macro_export]
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            #[allow(clippy::too_many_arguments)]
            fn wide($($arg: $ty),*) $(-> $ret)? {
                imp($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($arg: $ty),*) $(-> $ret)? {
                imp($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            match $crate::isa::isa() {
                // SAFETY: AVX-512F was detected on this CPU.
                Some($crate::isa::Isa::Avx512) => return unsafe { wide($($arg),*) },
                // SAFETY: AVX2 was detected on this CPU.
                Some($crate::isa::Isa::Avx2) => return unsafe { avx2($($arg),*) },
                None => {}
            }
            imp($($arg),*)
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The switches by hand: `HYPERDET_NO_FUSED` wins over everything, `HYPERDET_FUSED=avx2`
    /// picks AVX2 only where the CPU has it, otherwise the best set.
    #[test]
    fn the_switches_decide_as_documented() {
        let both = [Isa::Avx512, Isa::Avx2];
        assert_eq!(choose(false, false, &both), Some(Isa::Avx512));
        assert_eq!(choose(false, true, &both), Some(Isa::Avx2));
        assert_eq!(choose(true, true, &both), None);
        assert_eq!(choose(true, false, &both), None);
        assert_eq!(choose(false, true, &[Isa::Avx512]), Some(Isa::Avx512));
        assert_eq!(choose(false, false, &[Isa::Avx2]), Some(Isa::Avx2));
        assert_eq!(choose(false, true, &[]), None);
    }

    crate::multiversion! {
        /// `sum_i x_i y_i` in eight lanes (a test of the macro).
        fn lanes_dot(x: &[f32], y: &[f32]) -> f32 {
            let mut acc = [0.0f32; 8];
            for (a, b) in x.chunks_exact(8).zip(y.chunks_exact(8)) {
                for l in 0..8 {
                    acc[l] += a[l] * b[l];
                }
            }
            acc.iter().sum()
        }
    }

    /// The macro's function against the same loop written out (the same bits, whichever set
    /// ran), and the process's set is one the CPU has.
    #[test]
    fn multiversion_gives_the_loops_bits() {
        let x: Vec<f32> = (0..800).map(|i| (i as f32 * 0.37).sin()).collect();
        let y: Vec<f32> = (0..800).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut acc = [0.0f32; 8];
        for (a, b) in x.chunks_exact(8).zip(y.chunks_exact(8)) {
            for l in 0..8 {
                acc[l] += a[l] * b[l];
            }
        }
        let want: f32 = acc.iter().sum();
        assert_eq!(lanes_dot(&x, &y).to_bits(), want.to_bits());
        if let Some(i) = isa() {
            assert!(has(i), "{i:?} picked but not on this CPU");
        }
    }
}
