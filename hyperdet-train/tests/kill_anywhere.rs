//! SIGKILL at any instant: `train-det`, `train-gen`, `distill`, `enhance` and `reproduce` are
//! killed at seeded random instants, half of them inside a file write, each rerun until one run
//! ends; the files the finished run leaves (checkpoints, caches, `scalars.jsonl`, evaluation
//! reports, Tables 1-3) must equal an uninterrupted run's byte for byte, on the same thread
//! count, and no temporary file of a killed writer may be left behind.
//!
//! Two kinds of instant, alternating: a uniform random instant of the uninterrupted run's
//! duration, and the first file write (a temporary file of `hyperdet_data::atomic` appearing)
//! after such an instant. For the second kind every write of the killed run pauses 100 ms after
//! its first half (`HYPERDET_TEST_WRITE_DELAY_MS`), and the kill counts as inside a write only
//! when the temporary file is still there after it (else it came just after one).
//!
//! An instant is drawn from what is left of the work; where the machine's load still lets a run
//! end before its kill, that run's files are checked like a last run's and the chain of kills
//! starts again from nothing. `HYPERDET_KILL_SEED` (default: per test) and `HYPERDET_KILLS`
//! (default 3 per command) vary the schedule; `docs/reliability.md` has a soak of 50+ kills run
//! that way.

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{files, small_experiment, smoke};

/// Every run of these tests uses this many threads (the byte-identity holds per thread count).
const THREADS: &str = "2";
const WRITE_DELAY_MS: &str = "100";

fn hyperdet(args: &[OsString]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperdet"));
    c.args(args)
        .env("RAYON_NUM_THREADS", THREADS)
        .env("RUST_LOG", "off");
    c
}

fn run_to_end(args: &[OsString]) -> (String, Duration) {
    let t = Instant::now();
    let out = hyperdet(args).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        &err[err.len().saturating_sub(3000)..]
    );
    (err, t.elapsed())
}

/// SplitMix64: the kill schedule's random numbers.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().and_then(|v| v.trim().parse().ok())
}

/// A temporary file of `hyperdet_data::atomic::write_atomic` written by process `pid`, below
/// `dir` (relative to it); the walk stops at the first.
fn temp_of(dir: &Path, pid: u32) -> Option<PathBuf> {
    fn walk(base: &Path, dir: &Path, pid: u32) -> Option<PathBuf> {
        for e in std::fs::read_dir(dir).ok()?.flatten() {
            let p = e.path();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                if let Some(f) = walk(base, &p, pid) {
                    return Some(f);
                }
            } else if e
                .file_name()
                .to_str()
                .and_then(hyperdet_data::atomic::temp_writer)
                == Some(pid)
            {
                return Some(p.strip_prefix(base).unwrap().to_path_buf());
            }
        }
        None
    }
    walk(dir, dir, pid)
}

/// What ended a killed run.
#[derive(Debug, PartialEq)]
enum Kill {
    /// Killed at a random instant.
    Instant,
    /// Killed while its temporary file was being written (the file outlived the kill).
    InsideWrite,
    /// It ended by itself before the kill.
    Finished,
}

/// Starts `args` and kills it after `after`, at once (`inside_write` false) or at its first
/// file write after that (true); what ended it and how long it ran. `watch` is where its files
/// go.
fn one_kill(
    args: &[OsString],
    watch: &Path,
    after: Duration,
    inside_write: bool,
) -> (Kill, Duration) {
    let mut cmd = hyperdet(args);
    cmd.stdout(Stdio::null()).stderr(Stdio::null());
    if inside_write {
        cmd.env("HYPERDET_TEST_WRITE_DELAY_MS", WRITE_DELAY_MS);
    }
    let mut child: Child = cmd.spawn().unwrap();
    let pid = child.id();
    let t0 = Instant::now();
    while t0.elapsed() < after {
        if let Some(s) = child.try_wait().unwrap() {
            assert!(s.success(), "{args:?} failed on its own: {s}");
            return (Kill::Finished, t0.elapsed());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    if inside_write {
        let deadline = Instant::now() + Duration::from_secs(600);
        loop {
            if let Some(tmp) = temp_of(watch, pid) {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                // Renamed between the look and the kill: the kill came just after the write.
                let inside = watch.join(&tmp).exists();
                let k = if inside {
                    Kill::InsideWrite
                } else {
                    Kill::Instant
                };
                return (k, t0.elapsed());
            }
            if let Some(s) = child.try_wait().unwrap() {
                assert!(s.success(), "{args:?} failed on its own: {s}");
                return (Kill::Finished, t0.elapsed());
            }
            assert!(Instant::now() < deadline, "{args:?}: no write in 600 s");
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    child.kill().unwrap();
    let s = child.wait().unwrap();
    let k = if s.success() {
        Kill::Finished
    } else {
        Kill::Instant
    };
    (k, t0.elapsed())
}

/// Runs `args` uninterrupted (its files under `out`, moved to `reference`), then killed at
/// `kills` seeded instants, rerun after each; `compared` (paths relative to `out`, or
/// directories whose every file is compared) must hold the uninterrupted run's bytes whenever a
/// run ends by itself: after the last kill (run to its end then), and wherever a run ended before
/// its kill could land, after which the chain starts again from nothing. Returns the outcomes.
fn killed_anywhere(
    name: &str,
    seed: u64,
    args: &[OsString],
    out: &Path,
    reference: &Path,
    compared: &[&str],
) -> Vec<Kill> {
    let (_, mut straight) = run_to_end(args);
    std::fs::rename(out, reference).unwrap();

    let seed = env_u64("HYPERDET_KILL_SEED").unwrap_or(seed);
    let kills = env_u64("HYPERDET_KILLS").unwrap_or(3) as usize;
    let mut rng = Rng(seed);
    let mut outcomes = Vec::new();
    // What is left of the work, at most: each killed run may have done (and kept) at most as
    // much as its time before the kill, so drawing the instant from what is left keeps the
    // kills before the end (a resumed run also starts up again, which only leaves more). The
    // machine's load can still make a run end first: then the chain is checked and restarted.
    let mut left = straight;
    let mut fresh = true;
    let mut chains = 0;
    for k in 0..kills {
        let after = left
            .max(straight.mul_f64(0.1))
            .mul_f64(rng.uniform(0.05, 0.9));
        let inside_write = k % 2 == 1;
        let (o, lasted) = one_kill(args, out, after, inside_write);
        eprintln!("{name}: kill {k} at {after:.2?} (inside a write: {inside_write}): {o:?}");
        if o == Kill::Finished {
            same_as_reference(name, seed, out, reference, compared, &outcomes);
            std::fs::remove_dir_all(out).unwrap();
            chains += 1;
            if fresh {
                // A whole run took `lasted` now: the machine is faster than when measured.
                straight = lasted;
            }
            left = straight;
            fresh = true;
        } else {
            left = left.saturating_sub(after);
            fresh = false;
        }
        outcomes.push(o);
    }
    if kills >= 2 {
        assert!(
            outcomes.contains(&Kill::Instant) && outcomes.contains(&Kill::InsideWrite),
            "{name} (seed {seed}): the kills did not land, both kinds wanted: {outcomes:?}"
        );
    }
    run_to_end(args);
    same_as_reference(name, seed, out, reference, compared, &outcomes);
    eprintln!(
        "{name} (seed {seed}): uninterrupted {straight:.1?}; {outcomes:?}; {} chains; {} paths identical",
        chains + 1,
        compared.len()
    );
    outcomes
}

/// `compared` under `out` holds the bytes it holds under `reference`, and `out` holds no
/// temporary file.
fn same_as_reference(
    name: &str,
    seed: u64,
    out: &Path,
    reference: &Path,
    compared: &[&str],
    outcomes: &[Kill],
) {
    for c in compared {
        let (a, b) = (reference.join(c), out.join(c));
        let paths = if a.is_dir() {
            let (fa, fb) = (files(&a), files(&b));
            assert_eq!(fa, fb, "{name}: the files under {c} differ");
            fa.into_iter().map(|f| Path::new(c).join(f)).collect()
        } else {
            vec![PathBuf::from(c)]
        };
        for p in paths {
            let (x, y) = (reference.join(&p), out.join(&p));
            let read = |f: &Path| {
                comparable(
                    &std::fs::read(f).unwrap_or_else(|e| panic!("{}: {e}", f.display())),
                    &p,
                )
            };
            assert!(
                read(&x) == read(&y),
                "{name} (seed {seed}): {} differs from the uninterrupted run's after {outcomes:?}",
                p.display()
            );
        }
    }
    let left: Vec<_> = files(out)
        .into_iter()
        .filter(|p| {
            p.file_name()
                .and_then(OsStr::to_str)
                .and_then(hyperdet_data::atomic::temp_writer)
                .is_some()
        })
        .collect();
    assert!(left.is_empty(), "{name}: temporary files left: {left:?}");
}

/// A file's bytes as compared: all of them, except the devkit's `eval_time` (seconds the
/// evaluation took) in a detection metrics file, which is dropped.
fn comparable(bytes: &[u8], path: &Path) -> Vec<u8> {
    let name = path.file_name().unwrap().to_string_lossy();
    if name.starts_with("metrics_") && name.ends_with(".json") {
        let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
        assert!(v.as_object_mut().unwrap().remove("eval_time").is_some());
        return serde_json::to_vec(&v).unwrap();
    }
    bytes.to_vec()
}

fn os(v: &[&dyn AsRef<OsStr>]) -> Vec<OsString> {
    v.iter().map(|a| a.as_ref().to_os_string()).collect()
}

/// A small EDM generator on `root` (16 px, 30 steps, a checkpoint every 3).
fn gen_config(dir: &Path, root: &Path, out: &Path) -> PathBuf {
    let p = dir.join("gen.toml");
    std::fs::write(
        &p,
        format!(
            r#"
name = "gen"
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
[edm]
steps = 18
[train]
steps = 30
batch_size = 2
lr = 2e-3
ema = 0.9
seed = 5
checkpoint_every = 3
"#
        ),
    )
    .unwrap();
    p
}

#[test]
fn train_det_killed_anywhere_ends_byte_identical() {
    let d = tempfile::tempdir().unwrap();
    let root = smoke(d.path());
    let out = d.path().join("runs");
    let cfg = d.path().join("det.toml");
    std::fs::write(&cfg, common::det_config("det", &root, &out)).unwrap();
    // With evaluation: the detections and metrics written after training are compared too.
    let args = os(&[&"train-det", &cfg]);
    killed_anywhere(
        "train-det",
        11,
        &args,
        &out,
        &d.path().join("reference"),
        &[
            "det/checkpoint.hdck",
            "det/scalars.jsonl",
            "det/config.json",
            "det/results_mini_val.json",
            "det/metrics_mini_val.json",
        ],
    );
}

#[test]
fn train_gen_distill_and_enhance_killed_anywhere_end_byte_identical() {
    let d = tempfile::tempdir().unwrap();
    let root = smoke(d.path());
    let out = d.path().join("runs");
    let gen_cfg = gen_config(d.path(), &root, &out);
    killed_anywhere(
        "train-gen",
        22,
        &os(&[&"train-gen", &gen_cfg]),
        &out,
        &d.path().join("reference-gen"),
        &[
            "gen/checkpoint.hdck",
            "gen/scalars.jsonl",
            "gen/config.json",
        ],
    );
    // The teacher of what follows: the resumed run's generator, which is the uninterrupted
    // run's byte for byte.

    // Distillation of that teacher into a one-step student.
    let students = d.path().join("students");
    let distill = d.path().join("distill.toml");
    std::fs::write(
        &distill,
        format!(
            r#"
name = "student"
out_dir = {students:?}
teacher = "gen.toml"
[consistency]
steps = 10
ema = 0.95
[train]
steps = 24
batch_size = 2
lr = 2e-4
checkpoint_every = 3
"#
        ),
    )
    .unwrap();
    killed_anywhere(
        "distill",
        33,
        &os(&[&"distill", &distill]),
        &students,
        &d.path().join("reference-student"),
        &[
            "student/checkpoint.hdck",
            "student/scalars.jsonl",
            "student/config.json",
        ],
    );

    // Enhancement with the teacher (multi-step EDM sampling, NFE 35): every keyframe of the
    // training split, its cache compared whole.
    let caches = d.path().join("caches");
    killed_anywhere(
        "enhance",
        44,
        &os(&[
            &"enhance",
            &gen_cfg,
            &"--split",
            &"train",
            &"--out",
            &caches.join("edm"),
        ]),
        &caches,
        &d.path().join("reference-caches"),
        &["edm"],
    );
}

#[test]
fn reproduce_killed_anywhere_ends_with_the_same_tables() {
    let d = tempfile::tempdir().unwrap();
    let exp = small_experiment(d.path(), "killed");
    let work = d.path().join("work");
    let args = os(&[&"reproduce", &exp, &"--work-dir", &work, &"--no-figures"]);
    killed_anywhere(
        "reproduce",
        55,
        &args,
        &work,
        &d.path().join("reference"),
        &[
            "killed/tables/table1.json",
            "killed/tables/table2.json",
            "killed/tables/table3.json",
        ],
    );
    // Every stage's checkpoints and caches too: stage directories are content-addressed, so the
    // two work directories name them alike.
    let reference = d.path().join("reference/stages");
    let mut compared = 0;
    for f in files(&reference) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        let kept = name == "checkpoint.hdck"
            || name == "scalars.jsonl"
            || name.ends_with(".hdcl")
            || name == "manifest.json";
        if kept {
            let a = std::fs::read(reference.join(&f)).unwrap();
            let b = std::fs::read(work.join("stages").join(&f))
                .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            assert!(a == b, "reproduce: stages/{} differs", f.display());
            compared += 1;
        }
    }
    assert!(compared > 10, "{compared} stage files compared");
}
