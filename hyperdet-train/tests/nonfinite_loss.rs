//! A diverged run: a NaN training loss (forced at one step through the test hook
//! `HYPERDET_TEST_NONFINITE_LOSS`, `hyperdet_train::run::NONFINITE_LOSS_ENV`) stops
//! `train-det`, `train-gen` and `distill` with exit code 2 and one `error: ` line (the last line;
//! the lines before it are what the run loaded) that names the
//! step, the loss and the last checkpoint; the checkpoint left behind is byte for byte the one
//! a run stopped cleanly at the last checkpoint step writes (the bad step changed nothing on
//! disk), and `scalars.jsonl` holds no line of the bad step.

use hyperdet_train::generator::config::GenConfig;
use hyperdet_train::generator::{Distill, DistillOptions, GenTrainOptions, distill, train_gen};
use hyperdet_train::run::NONFINITE_LOSS_ENV;
use hyperdet_train::run::scalars::{jsonl_path, read_jsonl};
use std::path::{Path, PathBuf};
use std::process::Command;

fn smoke(dir: &Path) -> PathBuf {
    let root = dir.join("smoke");
    let preset = hyperdet_data::synth::Preset::builtin("smoke").unwrap();
    hyperdet_data::synth::generate(
        &root,
        &preset,
        hyperdet_data::synth::OutputPolicy::default(),
        &|_| {},
    )
    .unwrap();
    root
}

/// Runs `hyperdet args` with a NaN loss at step `bad`: exit 2, one line naming the NaN loss
/// and the checkpoint, no panic or backtrace.
#[track_caller]
fn diverges(args: &[&std::ffi::OsStr], bad: usize, step_words: &str) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_hyperdet"))
        .args(args)
        .env(NONFINITE_LOSS_ENV, bad.to_string())
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );
    // The run said what it loaded before it diverged; its error is one line, the last.
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error: ")).collect();
    assert_eq!(errors.len(), 1, "not one error line: {err}");
    let l = errors[0];
    assert_eq!(err.lines().last(), Some(l), "{err}");
    assert!(l.starts_with("error: "), "{l}");
    assert!(l.contains("loss is NaN"), "{l}");
    assert!(l.contains(step_words), "{l}");
    assert!(
        l.contains("last checkpoint: ") && l.contains("checkpoint.hdck"),
        "{l}"
    );
    err
}

fn no_line_of_step(run: &Path, bad: usize) {
    let s = read_jsonl(&jsonl_path(run)).unwrap();
    assert!(!s.is_empty());
    assert!(
        s.iter().all(|x| x.step < bad),
        "a line of step {bad} or later"
    );
}

#[test]
fn nan_loss_of_train_det_stops_and_keeps_the_last_checkpoint() {
    use hyperdet_train::det::config::ExperimentConfig;
    use hyperdet_train::det::train::{TrainOptions, checkpoint_path, train};
    let dir = tempfile::tempdir().unwrap();
    let root = smoke(dir.path());
    let out = dir.path().join("runs");
    let cfg = dir.path().join("nan.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
name = "nan"
out_dir = {out:?}
[data]
root = {root:?}
train_split = "mini_train"
val_split = "mini_val"
input = "refined"
[model]
arch = "voxelnext"
backbone_channels = [16, 16, 32, 32, 32, 32]
blocks_per_stage = 1
head_channels = 32
class_groups = [["car"], ["truck"], ["pedestrian"]]
[model.grid]
range = [-51.2, -51.2, -3.0, 51.2, 51.2, 5.0]
voxel_size = [0.4, 0.4, 0.25]
[train]
epochs = 3
batch_size = 2
lr = 3e-3
seed = 7
checkpoint_every = 2
[augment]
flip = true
"#
        ),
    )
    .unwrap();
    let c = ExperimentConfig::load(&cfg).unwrap();
    let ck = checkpoint_path(&c.run_dir());
    // 3 batches an epoch: checkpoints after steps 2 and 3 (epoch end); step 4 diverges.
    diverges(
        &["train-det".as_ref(), cfg.as_os_str(), "--no-eval".as_ref()],
        4,
        "(step 4)",
    );
    let left = std::fs::read(&ck).unwrap();
    no_line_of_step(&c.run_dir(), 4);
    std::fs::remove_dir_all(&out).unwrap();
    let clean = train(
        &c,
        &TrainOptions {
            stop_after_steps: Some(4),
            no_eval: true,
            quiet: true,
            ..TrainOptions::default()
        },
    )
    .unwrap();
    assert_eq!(clean.steps, 4);
    assert!(
        std::fs::read(&ck).unwrap() == left,
        "the diverged run's checkpoint is not the step-4 checkpoint"
    );
}

fn gen_text(root: &Path, out: &Path) -> String {
    format!(
        r#"
name = "teacher"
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
mid_attention = false
groups = 8
[edm]
steps = 4
[train]
steps = 10
batch_size = 2
lr = 2e-3
ema = 0.9
seed = 3
checkpoint_every = 3
"#
    )
}

fn gen_opts(stop: Option<usize>) -> GenTrainOptions {
    GenTrainOptions {
        resume: true,
        stop_after_steps: stop,
        quiet: true,
        device: None,
    }
}

#[test]
fn nan_loss_of_train_gen_and_distill_stops_and_keeps_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let root = smoke(dir.path());
    let out = dir.path().join("runs");
    let teacher = dir.path().join("teacher.toml");
    std::fs::write(&teacher, gen_text(&root, &out)).unwrap();
    let g = GenConfig::load(&teacher).unwrap();
    let ck = g.run_dir().join("checkpoint.hdck");
    // checkpoints after steps 3 and 6; step 7 diverges
    diverges(&["train-gen".as_ref(), teacher.as_os_str()], 7, "step 7: ");
    let left = std::fs::read(&ck).unwrap();
    no_line_of_step(&g.run_dir(), 7);
    std::fs::remove_dir_all(g.run_dir()).unwrap();
    assert_eq!(train_gen(&g, &gen_opts(Some(6))).unwrap().steps, 6);
    assert!(
        std::fs::read(&ck).unwrap() == left,
        "train-gen checkpoint differs"
    );

    // The teacher to the end, then a distillation that diverges at step 5 (checkpoint at 3).
    train_gen(&g, &gen_opts(None)).unwrap();
    let dpath = dir.path().join("distill.toml");
    std::fs::write(
        &dpath,
        format!(
            "name = \"student\"\nout_dir = {out:?}\nteacher = \"teacher.toml\"\n[consistency]\nsteps = 8\n[train]\nsteps = 8\nbatch_size = 2\nlr = 1e-3\nseed = 4\ncheckpoint_every = 3\n"
        ),
    )
    .unwrap();
    let d = Distill::load(&dpath, None, None).unwrap();
    let dck = d.run_dir().join("checkpoint.hdck");
    diverges(&["distill".as_ref(), dpath.as_os_str()], 5, "step 5: ");
    let left = std::fs::read(&dck).unwrap();
    no_line_of_step(&d.run_dir(), 5);
    std::fs::remove_dir_all(d.run_dir()).unwrap();
    let clean = distill(
        &d,
        &DistillOptions {
            resume: true,
            stop_after_steps: Some(3),
            quiet: true,
            device: None,
        },
    )
    .unwrap();
    assert_eq!(clean.steps, 3);
    assert!(
        std::fs::read(&dck).unwrap() == left,
        "distill checkpoint differs"
    );
}
