//! Helpers shared by the integration tests that kill or starve `hyperdet` (`kill_anywhere.rs`,
//! `disk_full.rs`): the file walk, the smoke world, and the shortened every-stage experiment.

use std::path::{Path, PathBuf};

/// Every file below `dir`, as paths relative to it, sorted.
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
