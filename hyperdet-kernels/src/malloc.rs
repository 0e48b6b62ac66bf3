//! glibc's allocator kept from returning memory between training steps and keyframes.
//!
//! By default glibc serves a request above its dynamic mmap threshold (128 KiB to start) with
//! a fresh `mmap` and unmaps it on free, and gives the heap's free top back to the kernel
//! beyond 128 KiB. A training step allocates and frees the same few hundred buffers of
//! 0.1-10 MB every step (activations, unfolded inputs, gradients), so each step paid the page
//! faults and zeroing of fresh pages again: 20 % of the perf samples of a CenterPoint smoke
//! `bench det` were in the kernel, most in its page-fault, unmap, page-clearing and memory
//! accounting paths (5.7 % after). With large blocks taken from the heap and the heap kept,
//! the pages are reused: the step went 182-190 -> 149-154 ms and the forward 27.2-28.4 ->
//! 23.9-24.7 ms (three interleaved rounds, one thread, Zen 5 "AMD EPYC"; the PyTorch + spconv
//! reference measured 248-250 ms either way).
//!
//! [`configure`] sets `M_MMAP_THRESHOLD` to 32 MiB (glibc's largest; bigger blocks are still
//! mapped and returned) and `M_TRIM_THRESHOLD` to 1 GiB, once, at start. The process keeps what
//! it freed up to its peak until it exits. Not applied where the user already chose
//! (`MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`, `MALLOC_TOP_PAD_` or
//! `MALLOC_ARENA_MAX` set in the environment) or opted out with `HYPERDET_SYSTEM_MALLOC=1`;
//! elsewhere than glibc Linux it does nothing.

/// Largest block served from the heap (glibc caps the threshold at 32 MiB on 64-bit).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// Free memory at the top of the heap kept before any is returned to the kernel.
pub const TRIM_THRESHOLD: usize = 1 << 30;

/// What [`configure`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Both thresholds set.
    Set,
    /// The environment chose (a `MALLOC_*` tuning variable, or `HYPERDET_SYSTEM_MALLOC=1`).
    LeftToEnvironment,
    /// Not glibc Linux, or glibc refused a value.
    Unavailable,
}

/// Whether the environment (`var` looks a name up) already decides the allocator's tuning.
pub fn environment_decides(var: impl Fn(&str) -> Option<String>) -> bool {
    var("HYPERDET_SYSTEM_MALLOC").is_some_and(|v| v == "1")
        || [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_TOP_PAD_",
            "MALLOC_ARENA_MAX",
        ]
        .iter()
        .any(|k| var(k).is_some())
}

/// Sets the thresholds unless the environment decides ([`environment_decides`]). Call once,
/// first thing in `main`, before threads start.
pub fn configure() -> Outcome {
    if environment_decides(|k| std::env::var(k).ok()) {
        return Outcome::LeftToEnvironment;
    }
    set_thresholds()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set_thresholds() -> Outcome {
    // SAFETY: `mallopt` only changes the allocator's parameters; both values are in the
    // ranges glibc documents (it returns 0 and changes nothing for one that is not).
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int) == 1
    };
    if ok {
        Outcome::Set
    } else {
        Outcome::Unavailable
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set_thresholds() -> Outcome {
    Outcome::Unavailable
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_environment_decides_only_when_it_says_so() {
        let none = |_: &str| None;
        assert!(!environment_decides(none));
        assert!(environment_decides(|k: &str| (k
            == "HYPERDET_SYSTEM_MALLOC")
            .then(|| "1".into())));
        assert!(!environment_decides(|k: &str| (k
            == "HYPERDET_SYSTEM_MALLOC")
            .then(|| "0".into())));
        assert!(environment_decides(
            |k: &str| (k == "MALLOC_TOP_PAD_").then(|| "0".into())
        ));
    }

    /// glibc accepts both values (it returns 0 for a threshold above its cap, so a wrong
    /// constant fails here).
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_accepts_the_thresholds() {
        assert_eq!(set_thresholds(), Outcome::Set);
    }
}
