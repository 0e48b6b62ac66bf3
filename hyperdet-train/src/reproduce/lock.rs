//! One lock per stage directory, so that several `hyperdet reproduce` processes (or cluster
//! jobs) on one work directory share it: a stage runs in one process at a time, and stages of
//! different directories run side by side. There is no lock of the whole work directory.
//!
//! The lock is an advisory `flock` on `<stage dir>.lock` (a file beside the stage directory,
//! holding the holder's process id for the message of a waiting run). The kernel releases it
//! when its holder exits for any reason, SIGKILL included, so a killed run never leaves a stale
//! lock: the next run takes it at once and resumes the stage. A run that finds a stage held
//! says so on one line and waits; once it holds the lock it looks at the stage's record
//! again, and a stage the other run finished meanwhile is not run twice.

use anyhow::{Context, Result};
use std::fs::{File, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// The lock file of stage directory `dir`.
pub fn lock_path(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".lock");
    dir.with_file_name(name)
}

/// A held stage lock (released on drop, or when the process ends).
#[derive(Debug)]
pub struct StageLock {
    _file: File,
}

impl StageLock {
    /// Takes the lock of stage directory `dir` (label `label` in the message), waiting for
    /// another process that holds it; `said` gets the one line said when it waits.
    pub fn acquire(dir: &Path, label: &str, said: &mut dyn FnMut(&str)) -> Result<Self> {
        let path = lock_path(dir);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening the stage lock {}", path.display()))?;
        match f.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = f.read_to_string(&mut holder);
                let holder = holder.trim();
                let who = if holder.is_empty() {
                    "another process".to_string()
                } else {
                    format!("process {holder}")
                };
                said(&format!(
                    "stage {label} is being run by {who} on this work directory ({}): waiting for it",
                    path.display()
                ));
                f.lock()
                    .with_context(|| format!("locking {}", path.display()))?;
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()));
            }
        }
        // Who holds it, for the message of a run that waits.
        f.set_len(0)
            .and_then(|_| f.rewind())
            .and_then(|_| write!(f, "{}", std::process::id()))
            .and_then(|_| f.flush())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Self { _file: f })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;
    use std::time::Duration;

    #[test]
    fn a_held_stage_makes_the_second_taker_wait_and_say_so() {
        let d = tempfile::tempdir().unwrap();
        let stage = d.path().join("stages/train-det-0123");
        assert_eq!(
            lock_path(&stage),
            d.path().join("stages/train-det-0123.lock")
        );
        let first = StageLock::acquire(&stage, "a", &mut |_| panic!("not held")).unwrap();
        // Another directory's lock is free while this one is held.
        let other = d.path().join("stages/train-gen-4567");
        drop(StageLock::acquire(&other, "b", &mut |_| panic!("not held")).unwrap());
        let (tx, rx) = mpsc::channel();
        let s2 = stage.clone();
        let t = std::thread::spawn(move || {
            let mut lines = Vec::new();
            // A second open file description: flock excludes it as it would another process.
            let l = StageLock::acquire(&s2, "a", &mut |m| lines.push(m.to_string())).unwrap();
            tx.send(()).unwrap();
            drop(l);
            lines
        });
        assert!(
            rx.recv_timeout(Duration::from_millis(300)).is_err(),
            "took a held lock"
        );
        drop(first);
        rx.recv_timeout(Duration::from_secs(10))
            .expect("the lock was released");
        let lines = t.join().unwrap();
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(
            lines[0].contains("stage a is being run by process ")
                && lines[0].contains(&std::process::id().to_string())
                && lines[0].ends_with("waiting for it"),
            "{lines:?}"
        );
    }
}
