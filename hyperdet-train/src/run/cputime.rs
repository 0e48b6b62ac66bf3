//! Process CPU time (all threads, user + system), for benchmarks on shared machines: a VM's
//! steal time and other tenants stretch wall time, not the CPU time the work itself used.

/// CPU seconds this process has used so far (`CLOCK_PROCESS_CPUTIME_ID`); `None` where the
/// clock is not available.
pub fn process_cpu_seconds() -> Option<f64> {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec; the call only writes it.
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
        (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
    }
    #[cfg(not(unix))]
    {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Busy work advances the clock: spinning until it has moved by 0.1 s ends well within
    /// 10 s of wall time (a clock that does not count this process's work never ends the spin),
    /// and it never runs backwards. (Other tests run in this process at the same time, so only
    /// lower bounds hold.)
    #[test]
    fn counts_this_process_work() {
        let Some(t0) = process_cpu_seconds() else {
            return;
        };
        let start = std::time::Instant::now();
        let mut x = 0u64;
        let mut last = t0;
        loop {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            let now = process_cpu_seconds().unwrap();
            assert!(now >= last, "the clock ran backwards: {last} -> {now}");
            last = now;
            if now - t0 >= 0.1 {
                break;
            }
            assert!(
                start.elapsed().as_secs() < 10,
                "0.1 s of CPU not counted in 10 s"
            );
        }
    }
}
