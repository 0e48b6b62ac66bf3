//! Atomic file writes: a killed process never leaves a half-written file behind.
//!
//! Every file the project writes for later reading (checkpoints, caches, records, tables) goes
//! through [`write_atomic`]: the bytes go to a temporary file beside the target
//! (`.<name>.tmp-<pid>-<n>`), which is synced and then renamed over the target. A kill or a full
//! disk at any instant leaves either the old file or the new one under the final name, never a
//! mixture; the temporary file of a killed process is removed by the next writer of that
//! directory ([`remove_stale_temps`]).
//!
//! Test hook: `HYPERDET_TEST_WRITE_DELAY_MS=N` makes every write pause N ms after its first half
//! (synced), so that a test can kill a process inside a write (`tests/kill_anywhere.rs`).

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;

/// Writes `bytes` to `path` through a temporary file in the same directory, synced and renamed.
/// Creates the parent directory if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(
        ".{name}{TMP_TAG}{}-{}",
        std::process::id(),
        unique()
    ));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        match write_delay() {
            Some(delay) => {
                let half = bytes.len() / 2;
                f.write_all(&bytes[..half])?;
                f.sync_all()?;
                std::thread::sleep(delay);
                f.write_all(&bytes[half..])?;
            }
            None => f.write_all(bytes)?,
        }
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// What marks a temporary file of [`write_atomic`] (after the leading `.` and the target's name).
pub const TMP_TAG: &str = ".tmp-";

/// Whether `name` is a temporary file of [`write_atomic`]; its writer's process id if so.
pub fn temp_writer(name: &str) -> Option<u32> {
    let rest = name.strip_prefix('.')?;
    let at = rest.rfind(TMP_TAG)?;
    let (pid, n) = rest[at + TMP_TAG.len()..].split_once('-')?;
    n.parse::<u64>().ok()?;
    pid.parse().ok()
}

/// Removes the temporary files in `dir` and below that [`write_atomic`] left behind in a process
/// that no longer runs (killed mid-write); the count removed. Files of running processes, this
/// one included, are kept. A missing `dir` removes nothing. Called once when a command starts
/// on its output directory, so a kill leaves nothing behind for long.
pub fn remove_stale_temps(dir: &Path) -> std::io::Result<usize> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for entry in entries {
        let entry = entry?;
        if entry.file_type()?.is_dir() {
            removed += remove_stale_temps(&entry.path())?;
            continue;
        }
        let name = entry.file_name();
        let Some(pid) = temp_writer(&name.to_string_lossy()) else {
            continue;
        };
        if pid == std::process::id() || process_runs(pid) {
            continue;
        }
        match std::fs::remove_file(entry.path()) {
            Ok(()) => removed += 1,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
    Ok(removed)
}

/// Whether process `pid` runs on this machine (Linux: `/proc/<pid>` exists; elsewhere every
/// process is taken to run, so nothing is removed).
fn process_runs(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
}

fn write_delay() -> Option<std::time::Duration> {
    static DELAY: OnceLock<Option<std::time::Duration>> = OnceLock::new();
    *DELAY.get_or_init(|| {
        let ms: u64 = std::env::var("HYPERDET_TEST_WRITE_DELAY_MS")
            .ok()?
            .trim()
            .parse()
            .ok()?;
        (ms > 0).then(|| std::time::Duration::from_millis(ms))
    })
}

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_names_are_recognised_and_others_are_not() {
        assert_eq!(temp_writer(".checkpoint.hdck.tmp-1234-0"), Some(1234));
        assert_eq!(temp_writer(".a.tmp-b.tmp-77-12"), Some(77));
        assert_eq!(temp_writer("checkpoint.hdck"), None);
        assert_eq!(temp_writer(".checkpoint.hdck"), None);
        assert_eq!(temp_writer(".x.tmp-12"), None);
        assert_eq!(temp_writer(".x.tmp-ab-1"), None);
        assert_eq!(temp_writer(".x.tmp-12-z"), None);
    }

    #[test]
    fn stale_temps_of_dead_processes_go_and_live_ones_stay() {
        let d = tempfile::tempdir().unwrap();
        // A process id that runs no process: past the kernel's maximum.
        let dead = d.path().join(".c.hdck.tmp-4194305-3");
        let dead_below = d.path().join("model/.c.hdck.tmp-4194306-0");
        std::fs::create_dir_all(d.path().join("model")).unwrap();
        let mine = d
            .path()
            .join(format!(".c.hdck.tmp-{}-9", std::process::id()));
        let other = d.path().join(".c.hdck.tmp-1-0"); // init always runs
        let target = d.path().join("c.hdck");
        for p in [&dead, &dead_below, &mine, &other, &target] {
            std::fs::write(p, b"x").unwrap();
        }
        assert_eq!(remove_stale_temps(d.path()).unwrap(), 2);
        assert!(!dead.exists() && !dead_below.exists());
        assert!(mine.exists() && other.exists() && target.exists());
        assert_eq!(remove_stale_temps(&d.path().join("absent")).unwrap(), 0);
    }

    #[test]
    fn a_write_replaces_the_file_whole_and_leaves_no_temp() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("sub/f.bin");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(d.path().join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("f.bin")]);
    }
}
