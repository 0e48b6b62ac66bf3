//! Helpers shared by the integration tests that kill or starve `hyperdet` (`kill_anywhere.rs`,
//! `disk_full.rs`, `kill_resume.rs`): the file walk, the smoke world, a small detector config
//! and the shortened every-stage experiment.

use std::path::{Path, PathBuf};

/// Every file below `dir`, as paths relative to it, sorted.
#[allow(dead_code)] // not every test file that includes this module walks a tree
pub fn files(dir: &Path) -> Vec<PathBuf> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                walk(base, &p, out);
            } else {
                out.push(p.strip_prefix(base).unwrap().to_path_buf());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// The built-in `smoke` world written under `dir/smoke`.
#[allow(dead_code)] // not every test file that includes this module writes one
pub fn smoke(dir: &Path) -> PathBuf {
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

/// `experiments/smoke_slurm.toml` (every stage kind) named `name`, without its sweep, with
/// shorter trainings (20 generator, 16 student steps, 2 detector epochs) and a checkpoint every
/// few steps; written to `dir/<name>.toml`.
#[allow(dead_code)] // not every test file that includes this module runs an experiment
pub fn small_experiment(dir: &Path, name: &str) -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(repo.join("experiments/smoke_slurm.toml")).unwrap();
    let text = text[..text.find("[[sweep]]").unwrap()]
        .replace("name = \"smoke_slurm\"", &format!("name = \"{name}\""))
        .replace("steps = 40\n", "steps = 20\n")
        .replace("steps = 30\n", "steps = 16\n")
        .replace("checkpoint_every = 10\n", "checkpoint_every = 4\n")
        .replace("epochs = 3\n", "epochs = 2\n")
        .replace("checkpoint_every = 5\n", "checkpoint_every = 2\n");
    assert!(text.contains("steps = 20\n") && text.contains("epochs = 2\n"));
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

/// A small VoxelNeXt run `name` on the `smoke` world: 3 epochs of 3 batches, a checkpoint
/// every step, augmentation on (so its random draws are covered).
#[allow(dead_code)] // not every test file that includes this module trains a detector
pub fn det_config(name: &str, root: &Path, out: &Path) -> String {
    format!(
        r#"
name = "{name}"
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
bn_momentum = 0.1
class_groups = [["car"], ["truck"], ["pedestrian"]]
[model.grid]
range = [-51.2, -51.2, -3.0, 51.2, 51.2, 5.0]
voxel_size = [0.4, 0.4, 0.25]
[train]
epochs = 3
batch_size = 2
lr = 3e-3
seed = 7
checkpoint_every = 1
[augment]
flip = true
rotate_deg = 22.5
scale = [0.95, 1.05]
copy_paste = {{ per_class = [2, 2, 1] }}
"#
    )
}
