//! A real interruption: `hyperdet train-det` is killed with SIGKILL between checkpoints (or
//! while writing one), the same command is run again, and the run it finishes must end with
//! the same checkpoint, byte for byte (weights, optimiser state, position, config), as an
//! uninterrupted run of that command. Augmentation is on, so the random draws are covered. The
//! generator loop (`hyperdet train-gen`) is held to the same.

use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::smoke;

fn hyperdet(args: &[&std::ffi::OsStr]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperdet"));
    c.args(args);
    c
}

fn run_to_end(args: &[&std::ffi::OsStr]) -> String {
    let out = hyperdet(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{args:?} failed: {err}");
    err
}

/// Runs `args` to the end, then again killed with SIGKILL once two checkpoints have been
/// written at `ck`, then once more: the last run's checkpoint must equal the uninterrupted
/// run's byte for byte. `out` is removed between the runs.
fn sigkill_then_rerun(args: &[&std::ffi::OsStr], out: &Path, ck: &Path, resumed_says: &str) {
    let t = Instant::now();
    run_to_end(args);
    let straight = std::fs::read(ck).unwrap();
    let straight_s = t.elapsed().as_secs_f64();
    std::fs::remove_dir_all(out).unwrap();

    // Kill once two checkpoints have been written (each save renames a new file into place,
    // so a new inode is a new checkpoint).
    let mut child = hyperdet(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut inodes: Vec<u64> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    while inodes.len() < 2 {
        assert!(Instant::now() < deadline, "no second checkpoint in 120 s");
        if let Some(status) = child.try_wait().unwrap() {
            panic!("{args:?} ended ({status}) before it could be killed");
        }
        if let Ok(m) = std::fs::metadata(ck)
            && inodes.last() != Some(&m.ino())
        {
            inodes.push(m.ino());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert!(!status.success(), "killed, not finished: {status}");
    let at_kill = std::fs::read(ck).unwrap();
    assert_ne!(at_kill, straight, "the run was killed before its end");

    let err = run_to_end(args);
    assert!(err.contains(resumed_says), "{err}");
    let resumed = std::fs::read(ck).unwrap();
    assert_eq!(resumed.len(), straight.len());
    assert!(
        resumed == straight,
        "the resumed run's checkpoint differs from the uninterrupted run's"
    );
    eprintln!(
        "uninterrupted run {straight_s:.1} s; killed after {} checkpoints; {} bytes identical",
        inodes.len(),
        straight.len()
    );
}

#[test]
fn sigkill_between_checkpoints_then_rerun_gives_identical_weights() {
    let dir = tempfile::tempdir().unwrap();
    let root = smoke(dir.path());
    // One out_dir for both runs, one after the other: the config (which the checkpoint
    // holds) is then the same file.
    let out = dir.path().join("runs");
    let cfg = dir.path().join("kill.toml");
    std::fs::write(&cfg, common::det_config("kill", &root, &out)).unwrap();
    let args = ["train-det".as_ref(), cfg.as_os_str(), "--no-eval".as_ref()];
    sigkill_then_rerun(
        &args,
        &out,
        &out.join("kill/checkpoint.hdck"),
        "resuming at epoch",
    );
}

/// The generator loop (`hyperdet train-gen`, EDM, EMA on) under the same interruption.
#[test]
fn sigkill_of_train_gen_then_rerun_gives_identical_weights() {
    let dir = tempfile::tempdir().unwrap();
    let root = smoke(dir.path());
    let out = dir.path().join("runs");
    let cfg = dir.path().join("gen.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
name = "killgen"
out_dir = {out:?}
formulation = "edm"
[data]
root = {root:?}
train_split = "mini_train"
[views]
resolution = 16
[net]
base_channels = 16
channel_mult = [1, 2]
res_blocks = 1
attention_levels = []
groups = 8
[train]
steps = 24
batch_size = 2
lr = 2e-3
ema = 0.9
seed = 5
checkpoint_every = 2
"#
        ),
    )
    .unwrap();
    let args = ["train-gen".as_ref(), cfg.as_os_str()];
    sigkill_then_rerun(
        &args,
        &out,
        &out.join("killgen/checkpoint.hdck"),
        "resuming at step",
    );
}
