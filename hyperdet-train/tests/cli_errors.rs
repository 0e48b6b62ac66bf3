//! Bad input through the `hyperdet` binary, for every subcommand: a missing path, an unknown
//! config key and a corrupt file each end with exit code 2 and one line on stderr that names
//! the file or key, with no panic text and no backtrace (RUST_BACKTRACE unset).

use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};
use std::path::Path;
use std::process::Command;

/// Runs `hyperdet args` and checks the failure contract; returns stderr.
#[track_caller]
fn fails(args: &[&str], needles: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_hyperdet"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(
        o.status.code(),
        Some(2),
        "{args:?}: exit {:?}, stderr {err}",
        o.status
    );
    assert!(
        !err.contains("panicked") && !err.contains("backtrace") && !err.contains("RUST_BACKTRACE"),
        "{args:?}: {err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{args:?}: not one line: {err}");
    assert!(lines[0].starts_with("error: "), "{args:?}: {err}");
    for n in needles {
        assert!(
            err.contains(n),
            "{args:?}: stderr does not name {n:?}: {err}"
        );
    }
    err
}

struct World {
    _dir: tempfile::TempDir,
    /// A valid closed-form dataset.
    good: String,
    /// The same with a malformed `sample.json`.
    corrupt: String,
    /// A directory that does not exist.
    missing: String,
    /// A file that is not JSON/TOML.
    garbage: String,
    dir: std::path::PathBuf,
}

fn world() -> World {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    let spec = TinySpec {
        scenes: 1,
        keyframes_per_scene: 2,
        ..TinySpec::default()
    };
    write_tiny(&good, &spec).unwrap();
    let corrupt = dir.path().join("corrupt");
    write_tiny(&corrupt, &spec).unwrap();
    std::fs::write(corrupt.join("v1.2-mini/sample.json"), "[{\"token\": ").unwrap();
    let garbage = dir.path().join("garbage.bin");
    std::fs::write(&garbage, [0xffu8, 0x00, 0x7b, 0x5b, 0x22]).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    World {
        good: s(&good),
        corrupt: s(&corrupt),
        missing: s(&dir.path().join("nope")),
        garbage: s(&garbage),
        dir: dir.path().to_path_buf(),
        _dir: dir,
    }
}

fn write(w: &World, name: &str, text: &str) -> String {
    let p = w.dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_string()
}

/// The smoke experiment config pointed at `root`, with `extra` prepended (top-level keys).
fn experiment(w: &World, name: &str, extra: &str) -> String {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments/voxelnext_smoke.toml"),
    )
    .unwrap();
    let text = format!(
        "{extra}\n{}",
        base.replace("root = \"data/smoke\"", &format!("root = {:?}", w.good))
            .replace(
                "out_dir = \"runs\"",
                &format!("out_dir = {:?}", w.dir.join("runs"))
            )
    );
    write(w, name, &text)
}

#[test]
fn dataset_commands() {
    let w = world();
    let corrupt_json = w.corrupt.clone() + "/v1.2-mini/sample.json";
    for cmd in [
        &["info"][..],
        &["stats"],
        &["quality"],
        &["bench", "refine"],
    ] {
        fails(&join(cmd, &[&w.missing]), &[&w.missing]);
        fails(&join(cmd, &[&w.corrupt]), &[&corrupt_json, "line 1"]);
    }
    let out = w.dir.join("cache");
    let out = out.to_str().unwrap();
    fails(&["refine", &w.missing, "--out", out], &[&w.missing]);
    fails(&["refine", &w.corrupt, "--out", out], &[&corrupt_json]);
}

#[test]
fn refine_configs() {
    let w = world();
    let unknown = write(&w, "unknown.toml", "[refine]\nbogus_knob = 1\n");
    let broken = write(&w, "broken.toml", "[refine\n");
    let out = w.dir.join("cache");
    let out = out.to_str().unwrap();
    for cmd in [
        &["refine", &w.good, "--out", out][..],
        &["quality", &w.good],
        &["bench", "refine", &w.good],
    ] {
        fails(&join(cmd, &["--config", &w.missing]), &[&w.missing]);
        fails(
            &join(cmd, &["--config", &unknown]),
            &[&unknown, "bogus_knob"],
        );
        fails(&join(cmd, &["--config", &broken]), &[&broken]);
        fails(&join(cmd, &["--config", &w.garbage]), &[&w.garbage]);
    }
}

#[test]
fn synth_presets() {
    let w = world();
    let out = w.dir.join("world");
    let out = out.to_str().unwrap();
    let unknown = write(&w, "preset.toml", "bogus_knob = 1\n");
    let broken = write(&w, "broken_preset.toml", "name = \n");
    fails(
        &["synth", "--preset", &w.missing, "--out", out],
        &[&w.missing],
    );
    fails(
        &["synth", "--preset", &unknown, "--out", out],
        &[&unknown, "bogus_knob"],
    );
    fails(&["synth", "--preset", &broken, "--out", out], &[&broken]);
    fails(
        &["synth", "--preset", &w.garbage, "--out", out],
        &[&w.garbage],
    );
}

#[test]
fn detector_commands() {
    let w = world();
    let unknown = experiment(&w, "unknown.toml", "bogus_knob = 1");
    let broken = write(&w, "broken.toml", "name = \"x\"\n[data\n");
    let no_data = experiment(&w, "no_data.toml", "");
    std::fs::write(
        &no_data,
        std::fs::read_to_string(&no_data).unwrap().replace(
            &format!("root = {:?}", w.good),
            &format!("root = {:?}", w.missing),
        ),
    )
    .unwrap();
    let good_cfg = experiment(&w, "good.toml", "");
    let sub = w.dir.join("sub.json");
    let sub = sub.to_str().unwrap();
    for cmd in [
        &["train-det"][..],
        &["bench", "det"],
        &[
            "detect",
            "--checkpoint",
            &w.garbage,
            "--out",
            sub,
            "--config",
        ],
    ] {
        fails(&join(cmd, &[&w.missing]), &[&w.missing]);
        fails(&join(cmd, &[&unknown]), &[&unknown, "bogus_knob"]);
        fails(&join(cmd, &[&broken]), &[&broken]);
        fails(&join(cmd, &[&w.garbage]), &[&w.garbage]);
        fails(&join(cmd, &[&no_data]), &[&w.missing]);
    }
    // A corrupt or missing checkpoint.
    for ck in [&w.garbage, &w.missing] {
        fails(
            &[
                "detect",
                "--config",
                &good_cfg,
                "--checkpoint",
                ck,
                "--out",
                sub,
                "--split",
                "mini_val",
            ],
            &[ck],
        );
    }
}

#[test]
fn eval_inputs() {
    let w = world();
    let broken = write(
        &w,
        "broken.json",
        "{\"meta\": {\"use_radar\": true}, \"results\": {",
    );
    let args = |data: &str, results: &str| {
        [
            "eval",
            "--data",
            data,
            "--split",
            "mini_val",
            "--results",
            results,
            "--protocol",
            "truckscenes",
        ]
        .map(String::from)
    };
    let run = |a: [String; 9], needles: &[&str]| {
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        fails(&a, needles);
    };
    run(args(&w.good, &w.missing), &[&w.missing]);
    run(args(&w.good, &broken), &[&broken]);
    run(args(&w.good, &w.garbage), &[&w.garbage]);
    let ok = write(&w, "empty.json", "{\"meta\": {}, \"results\": {}}");
    run(args(&w.missing, &ok), &[&w.missing]);
    run(args(&w.corrupt, &ok), &["sample.json"]);
}

/// `cmd` followed by `tail`.
fn join<'a>(cmd: &[&'a str], tail: &[&'a str]) -> Vec<&'a str> {
    [cmd, tail].concat()
}

/// `experiments/NAME.toml` pointed at the world (data root, out_dir), `extra` prepended.
fn gen_config(w: &World, name: &str, file: &str, extra: &str) -> String {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../experiments/{name}.toml")),
    )
    .unwrap();
    let text = format!(
        "{extra}\n{}",
        base.replace("root = \"data/smoke\"", &format!("root = {:?}", w.good))
            .replace(
                "out_dir = \"runs\"",
                &format!("out_dir = {:?}", w.dir.join("runs"))
            )
    );
    write(w, file, &text)
}

/// The generator's commands (`train-gen`, `distill`, `enhance`, `infer`) under the same
/// contract: a missing path, an unknown config key, a malformed or binary config, a missing
/// dataset or teacher and a corrupt checkpoint each give exit code 2 and one line.
#[test]
fn generator_commands() {
    let w = world();
    let unknown = gen_config(&w, "gen_smoke_edm", "gen_unknown.toml", "bogus_knob = 1");
    let broken = write(&w, "gen_broken.toml", "name = \"x\"\n[views\n");
    let good = gen_config(&w, "gen_smoke_edm", "gen_smoke_edm.toml", "");
    let no_data = write(
        &w,
        "gen_no_data.toml",
        &std::fs::read_to_string(&good).unwrap().replace(
            &format!("root = {:?}", w.good),
            &format!("root = {:?}", w.missing),
        ),
    );
    let out = w.dir.join("enh");
    let out = out.to_str().unwrap();
    // train-gen and enhance take a generator config
    for cmd in [&["train-gen"][..], &["enhance", "--out", out]] {
        fails(&join(cmd, &[&w.missing]), &[&w.missing]);
        fails(&join(cmd, &[&unknown]), &[&unknown, "bogus_knob"]);
        fails(&join(cmd, &[&broken]), &[&broken]);
        fails(&join(cmd, &[&w.garbage]), &[&w.garbage]);
    }
    fails(&["train-gen", &no_data], &[&w.missing]);
    // enhance with a corrupt or missing checkpoint
    for ck in [&w.garbage, &w.missing] {
        fails(&["enhance", &good, "--out", out, "--checkpoint", ck], &[ck]);
    }
    // distill: its own config, and the teacher it names
    let d_unknown = gen_config(&w, "distill_smoke", "d_unknown.toml", "bogus_knob = 1");
    let d_broken = write(&w, "d_broken.toml", "name = \"x\"\n[train\n");
    let d_no_teacher = write(
        &w,
        "d_no_teacher.toml",
        &std::fs::read_to_string(gen_config(&w, "distill_smoke", "d.toml", ""))
            .unwrap()
            .replace("gen_smoke_edm.toml", "no_such_teacher.toml"),
    );
    let d_teacher_broken = write(
        &w,
        "d_teacher_broken.toml",
        &std::fs::read_to_string(gen_config(&w, "distill_smoke", "d2.toml", ""))
            .unwrap()
            .replace("gen_smoke_edm.toml", "gen_broken.toml"),
    );
    fails(&["distill", &w.missing], &[&w.missing]);
    fails(&["distill", &d_unknown], &[&d_unknown, "bogus_knob"]);
    fails(&["distill", &d_broken], &[&d_broken]);
    fails(&["distill", &w.garbage], &[&w.garbage]);
    fails(&["distill", &d_no_teacher], &["no_such_teacher.toml"]);
    fails(&["distill", &d_teacher_broken], &[&broken]);
    // no teacher checkpoint yet: names it and the command that writes it
    fails(
        &["distill", &gen_config(&w, "distill_smoke", "d3.toml", "")],
        &["checkpoint.hdck", "train-gen"],
    );
    // infer: the detector config, its checkpoint, the generator config
    let det = experiment(&w, "det.toml", "");
    let det_unknown = experiment(&w, "det_unknown.toml", "bogus_knob = 1");
    let infer = |detector: &str, ck: &str, extra: &[&str], needles: &[&str]| {
        let mut a = vec![
            "infer",
            "--detector",
            detector,
            "--checkpoint",
            ck,
            "--out",
            out,
        ];
        a.extend_from_slice(extra);
        a.extend_from_slice(&["--split", "mini_val"]);
        fails(&a, needles);
    };
    infer(&w.missing, &w.garbage, &[], &[&w.missing]);
    infer(&det_unknown, &w.garbage, &[], &[&det_unknown, "bogus_knob"]);
    infer(&broken, &w.garbage, &[], &[&broken]);
    infer(&w.garbage, &w.garbage, &[], &[&w.garbage]);
    infer(&det, &w.garbage, &[], &[&w.garbage]);
    infer(&det, &w.missing, &[], &[&w.missing]);
    infer(
        &det,
        &w.garbage,
        &["--generator", &unknown],
        &[&unknown, "bogus_knob"],
    );
    infer(
        &det,
        &w.garbage,
        &["--generator", &w.missing],
        &[&w.missing],
    );
    // --untrained starts from initial weights: a checkpoint beside it, or --eval, is refused
    // before anything is read.
    infer(
        &det,
        &w.garbage,
        &["--untrained"],
        &["--untrained", "--checkpoint"],
    );
    infer(
        &det,
        &w.garbage,
        &["--untrained", "--eval"],
        &["--untrained", "--eval"],
    );
}
