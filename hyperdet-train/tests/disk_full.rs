//! A full disk and a read-only work directory in the middle of a stage: `hyperdet reproduce`
//! on a small tmpfs stops with one `error: ` line naming the file and the cause, leaves no
//! half-written file under a final name (every checkpoint there still reads, every
//! `scalars.jsonl` line is whole), and, once space is freed or the directory is writable again,
//! a rerun ends with the uninterrupted run's tables and checkpoints byte for byte.
//!
//! Mounting a tmpfs needs root (CAP_SYS_ADMIN): where `mount` fails the test says so on stderr
//! and checks nothing (`.ci/run` runs as root). The read-only directory is one whose write
//! permission is taken away mid-stage (a file system cannot be remounted read-only while a file
//! on it is open for writing); root ignores permissions, so as root that run is made as user
//! `nobody` (`setpriv`).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn hyperdet() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperdet"));
    c.env("RAYON_NUM_THREADS", "2").env("RUST_LOG", "off");
    c
}

/// Whether this process runs as root (the owner of `/proc/self` is the effective user).
fn root() -> bool {
    use std::os::unix::fs::MetadataExt;
    std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0)
}

/// `hyperdet` as a user that file permissions apply to: `nobody` when this test is root.
fn hyperdet_unprivileged() -> Command {
    if !root() {
        return hyperdet();
    }
    let mut c = Command::new("setpriv");
    c.args(["--reuid=65534", "--regid=65534", "--clear-groups"])
        .arg(env!("CARGO_BIN_EXE_hyperdet"))
        .env("RAYON_NUM_THREADS", "2")
        .env("RUST_LOG", "off");
    c
}

/// `chmod MODE` on `dir` and every directory below it.
fn chmod_dirs(dir: &Path, mode: &str) {
    let s = Command::new("find")
        .arg(dir)
        .args(["-type", "d", "-exec", "chmod", mode, "{}", "+"])
        .status()
        .unwrap();
    assert!(s.success(), "chmod {mode}");
}

struct Tmpfs(PathBuf);
impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Result<Self, String> {
        std::fs::create_dir_all(at).unwrap();
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .map_err(|e| format!("mount: {e}"))?;
        if !o.status.success() {
            return Err(String::from_utf8_lossy(&o.stderr).trim().to_string());
        }
        Ok(Self(at.to_path_buf()))
    }
}
impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn files(dir: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&e.path(), out);
            } else {
                out.push(e.path());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, &mut out);
    out.sort();
    out
}

/// `experiments/smoke_slurm.toml` without its sweep, trainings shortened, a checkpoint every
/// few steps.
fn small_experiment(dir: &Path) -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(repo.join("experiments/smoke_slurm.toml")).unwrap();
    let text = text[..text.find("[[sweep]]").unwrap()]
        .replace("name = \"smoke_slurm\"", "name = \"disk\"")
        .replace("steps = 40\n", "steps = 20\n")
        .replace("steps = 30\n", "steps = 16\n")
        .replace("checkpoint_every = 10\n", "checkpoint_every = 4\n")
        .replace("epochs = 3\n", "epochs = 2\n")
        .replace("checkpoint_every = 5\n", "checkpoint_every = 2\n");
    let p = dir.join("disk.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn args(exp: &Path, work: &Path) -> Vec<std::ffi::OsString> {
    vec![
        "reproduce".into(),
        exp.into(),
        "--work-dir".into(),
        work.into(),
        "--no-figures".into(),
    ]
}

fn run_to_end(exp: &Path, work: &Path, mut cmd: Command) -> String {
    let o = cmd.args(args(exp, work)).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        o.status.success(),
        "{}",
        &err[err.len().saturating_sub(3000)..]
    );
    err
}

/// A stage directory of kind `kind` with a checkpoint and no record yet.
fn stage_in_training(work: &Path, kind: &str) -> bool {
    std::fs::read_dir(work.join("stages")).is_ok_and(|rd| {
        rd.flatten().map(|e| e.path()).any(|p| {
            p.is_dir()
                && p.file_name().unwrap().to_string_lossy().starts_with(kind)
                && p.join("model/checkpoint.hdck").exists()
                && !p.join("done.json").exists()
        })
    })
}

/// Starts the experiment, calls `fault` once a `kind` stage is in training, and returns the
/// failed run's stderr (it must fail).
fn fails_mid_stage(
    exp: &Path,
    work: &Path,
    kind: &str,
    mut cmd: Command,
    fault: &dyn Fn(),
) -> String {
    let mut child = cmd
        .args(args(exp, work))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !stage_in_training(work, kind) {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before a {kind} stage trained"
        );
        assert!(t0.elapsed() < Duration::from_secs(600), "no {kind} stage");
        std::thread::sleep(Duration::from_millis(5));
    }
    fault();
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "the run did not fail: {err}");
    assert_ne!(o.status.code(), Some(101), "a panic: {err}");
    assert!(
        !err.contains("panicked") && !err.contains("stack backtrace"),
        "{err}"
    );
    let errors: Vec<&str> = err.lines().filter(|l| l.contains("error")).collect();
    assert_eq!(errors.len(), 1, "not one error line: {err}");
    assert!(errors[0].starts_with("error: "), "{err}");
    errors[0].to_string()
}

/// Nothing half-written under a final name: every checkpoint reads, every scalars line is a
/// whole JSON object, and no temporary file is left.
fn nothing_half_written(work: &Path) {
    for f in files(work) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            hyperdet_data::atomic::temp_writer(&name).is_none(),
            "temporary file left: {}",
            f.display()
        );
        if name == "checkpoint.hdck" {
            hyperdet_train::run::checkpoint::Checkpoint::read(&f)
                .unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        }
        if name == "scalars.jsonl" {
            let text = std::fs::read_to_string(&f).unwrap();
            for l in text.lines() {
                serde_json::from_str::<serde_json::Value>(l)
                    .unwrap_or_else(|e| panic!("{}: {l:?}: {e}", f.display()));
            }
            assert!(text.is_empty() || text.ends_with('\n'), "{}", f.display());
        }
    }
}

/// The tables and every stage's checkpoints, scalars and caches of two work directories.
fn same_results(reference: &Path, work: &Path) {
    let mut compared = 0;
    for f in files(reference) {
        let rel = f.strip_prefix(reference).unwrap();
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        let table = rel.starts_with("disk/tables")
            && ["table1.json", "table2.json", "table3.json"].contains(&name.as_str());
        let kept = table
            || name == "checkpoint.hdck"
            || name == "scalars.jsonl"
            || name.ends_with(".hdcl")
            || name == "manifest.json";
        if kept {
            let a = std::fs::read(&f).unwrap();
            let b =
                std::fs::read(work.join(rel)).unwrap_or_else(|e| panic!("{}: {e}", rel.display()));
            assert!(
                a == b,
                "{} differs from the uninterrupted run's",
                rel.display()
            );
            compared += 1;
        }
    }
    assert!(compared > 10, "{compared} files compared");
}

fn copy_dir(from: &Path, to: &Path) {
    let s = Command::new("cp")
        .arg("-a")
        .arg(from)
        .arg(to)
        .status()
        .unwrap();
    assert!(s.success());
}

#[test]
fn a_full_disk_or_a_read_only_work_directory_mid_stage_is_one_line_and_a_rerun_ends_the_same() {
    let d = tempfile::tempdir().unwrap();
    let exp = small_experiment(d.path());
    let disk = d.path().join("disk");
    let fs = match Tmpfs::mount(&disk, "512m") {
        Ok(fs) => fs,
        Err(why) => {
            eprintln!("disk_full: skipped: cannot mount a tmpfs here ({why})");
            return;
        }
    };
    let work = disk.join("work");
    // The uninterrupted run, at the same path (a stage's config holds its paths).
    run_to_end(&exp, &work, hyperdet());
    let reference = d.path().join("reference");
    copy_dir(&work, &reference);
    std::fs::remove_dir_all(&work).unwrap();

    // A full disk while a detector trains: the next write fails.
    let filler = disk.join("filler");
    let line = fails_mid_stage(&exp, &work, "train-det-", hyperdet(), &|| {
        use std::io::Write;
        let mut f = std::fs::File::create(&filler).unwrap();
        let chunk = vec![0u8; 1 << 20];
        while f.write_all(&chunk).is_ok() {}
        let _ = f.sync_all();
    });
    assert!(line.contains("No space left on device"), "{line}");
    eprintln!("disk_full: full disk: {line}");
    std::fs::remove_file(&filler).unwrap();
    nothing_half_written(&work);
    let err = run_to_end(&exp, &work, hyperdet());
    assert!(
        err.contains("resumes"),
        "the rerun resumes the stage: {err}"
    );
    same_results(&reference, &work);
    std::fs::remove_dir_all(&work).unwrap();

    // The work directory made read-only while a generator trains (the run as a user that
    // permissions apply to, on a tree it owns).
    if root() {
        let s = Command::new("chown")
            .args(["-R", "65534:65534"])
            .arg(&disk)
            .status()
            .unwrap();
        assert!(s.success());
        chmod_dirs(d.path(), "a+rx");
    }
    let line = fails_mid_stage(&exp, &work, "train-gen-", hyperdet_unprivileged(), &|| {
        chmod_dirs(&work, "a-w")
    });
    assert!(line.contains("Permission denied"), "{line}");
    chmod_dirs(&work, "u+w");
    nothing_half_written(&work);
    run_to_end(&exp, &work, hyperdet_unprivileged());
    same_results(&reference, &work);
    eprintln!("disk_full: read-only: {line}");
    drop(fs);
}
