//! The generator end to end on the synthetic `smoke` world: `train-gen` (EDM and flow matching)
//! learns (the loss falls), two runs are bit-identical, an interrupted run resumes to
//! bit-identical weights (raw and EMA), `enhance` writes a keyed cache of hyper clouds whose
//! measured part is exactly the refined cloud, the Table 3 metrics come out finite, the
//! detector trains on `data.input = "hyper"`, and bad configs, checkpoints and caches are
//! errors naming the key or file.

use hyperdet_data::cloud::Origin;
use hyperdet_train::generator::config::{Formulation, GenConfig};
use hyperdet_train::generator::{GenTrainOptions, train_gen};
use std::path::{Path, PathBuf};
use std::process::Command;

fn smoke_world() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("smoke");
    let preset = hyperdet_data::synth::Preset::builtin("smoke").unwrap();
    hyperdet_data::synth::generate(
        &root,
        &preset,
        hyperdet_data::synth::OutputPolicy::default(),
        &|_| {},
    )
    .unwrap();
    (dir, root)
}

/// A 16 px generator: base 16, two levels, one block, `steps` steps.
fn config_text(root: &Path, out: &Path, name: &str, formulation: &str, steps: usize) -> String {
    format!(
        r#"
name = "{name}"
out_dir = {out:?}
formulation = "{formulation}"
[data]
root = {root:?}
train_split = "mini_train"
val_split = "mini_val"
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
[flow]
steps = 4
[train]
steps = {steps}
batch_size = 2
lr = 2e-3
ema = 0.9
seed = 3
checkpoint_every = 5
"#
    )
}

fn config(root: &Path, out: &Path, name: &str, f: &str, steps: usize) -> GenConfig {
    GenConfig::from_toml(&config_text(root, out, name, f, steps), name).unwrap()
}

fn quiet() -> GenTrainOptions {
    GenTrainOptions {
        resume: true,
        stop_after_steps: None,
        quiet: true,
        device: None,
    }
}

fn hyperdet(args: &[&str]) -> std::process::Output {
    eprintln!("$ hyperdet {}", args.join(" "));
    Command::new(env!("CARGO_BIN_EXE_hyperdet"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap()
}

/// As [`fails`], but `train-det` may say its device before it reads its data (a line before
/// the error; not yet moved after the input checks as in `enhance` and `infer`).
#[track_caller]
fn fails_after_device(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    let error = lines.last().copied().unwrap_or_default();
    assert!(error.starts_with("error: "), "{err}");
    assert!(
        lines.len() == 1 || (lines.len() == 2 && lines[0].starts_with("device ")),
        "{err}"
    );
    error.to_string()
}

fn ok(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "hyperdet failed: {err}");
    String::from_utf8_lossy(&out.stdout).into_owned() + &err
}

/// The failure contract of `cli_errors.rs`: exit code 2 and exactly one stderr line, `error: `
/// then the reason, with no panic text and no backtrace (`hyperdet` runs with RUST_BACKTRACE
/// unset); the line.
#[track_caller]
fn fails(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace") && !err.contains("RUST_BACKTRACE"),
        "{err}"
    );
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "not one line: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0].to_string()
}

#[test]
fn both_formulations_learn_and_runs_are_bit_identical() {
    let (dir, root) = smoke_world();
    for f in ["edm", "flow"] {
        let out = dir.path().join(format!("runs_{f}"));
        let a = train_gen(&config(&root, &out, "a", f, 60), &quiet()).unwrap();
        let b = train_gen(&config(&root, &out, "b", f, 60), &quiet()).unwrap();
        assert_eq!(a.steps, 60);
        assert!(
            a.model_tensors == b.model_tensors && a.ema_tensors == b.ema_tensors,
            "{f}: two runs of one config differ"
        );
        assert_eq!(a.losses, b.losses, "{f}: losses differ between runs");
        // The loss falls: mean of the last 15 steps well below the first 15 (the sigmas and
        // times are random per step, so single losses are noisy).
        let mean = |s: &[(usize, f64)]| s.iter().map(|x| x.1).sum::<f64>() / s.len() as f64;
        let (first, last) = (mean(&a.losses[..15]), mean(&a.losses[45..]));
        eprintln!("{f}: loss {first:.4} -> {last:.4}");
        assert!(last < 0.8 * first, "{f}: loss {first:.4} -> {last:.4}");
        // The EMA weights are not the raw weights (the EMA is applied).
        assert_ne!(a.model_tensors, a.ema_tensors);
    }
}

#[test]
fn interrupted_training_resumes_bit_identically() {
    let (dir, root) = smoke_world();
    let straight_out = dir.path().join("straight");
    let cut_out = dir.path().join("cut");
    let straight = train_gen(&config(&root, &straight_out, "g", "edm", 17), &quiet()).unwrap();
    let cfg = config(&root, &cut_out, "g", "edm", 17);
    let first = train_gen(
        &cfg,
        &GenTrainOptions {
            stop_after_steps: Some(7),
            ..quiet()
        },
    )
    .unwrap();
    assert_eq!(first.steps, 7);
    let resumed = train_gen(&cfg, &quiet()).unwrap();
    assert_eq!(resumed.steps, 17);
    assert_eq!(resumed.losses.first().map(|l| l.0), Some(7));
    assert!(resumed.model_tensors == straight.model_tensors);
    assert!(resumed.ema_tensors == straight.ema_tensors);
    let losses: Vec<_> = first
        .losses
        .iter()
        .chain(&resumed.losses)
        .copied()
        .collect();
    assert_eq!(losses, straight.losses);
    // The scalars file holds each step once after the resume.
    let scalars =
        hyperdet_train::run::scalars::read_jsonl(&cut_out.join("g/scalars.jsonl")).unwrap();
    let steps: Vec<usize> = scalars
        .iter()
        .filter(|s| s.tag == "loss/total")
        .map(|s| s.step)
        .collect();
    assert_eq!(steps, (0..17).collect::<Vec<_>>());
    // A checkpoint of another config is refused, naming the file.
    let other = config(&root, &cut_out, "g", "flow", 17);
    let e = train_gen(&other, &quiet()).unwrap_err();
    assert!(
        format!("{e:#}").contains("checkpoint.hdck was written with another config"),
        "{e:#}"
    );
}

#[test]
fn enhance_writes_hyper_clouds_and_the_detector_trains_on_them() {
    let (dir, root) = smoke_world();
    let out = dir.path().join("runs");
    let cfg_path = dir.path().join("gen.toml");
    std::fs::write(&cfg_path, config_text(&root, &out, "gen", "edm", 20)).unwrap();
    let cfg = cfg_path.to_str().unwrap();
    let t = ok(&hyperdet(&["train-gen", cfg]));
    assert!(t.contains("20 steps in all"), "{t}");

    // Refined clouds, independently of the generator, to compare the measured part against.
    let refined = dir.path().join("refined");
    ok(&hyperdet(&[
        "refine",
        root.to_str().unwrap(),
        "--out",
        refined.to_str().unwrap(),
        "--no-targets",
    ]));

    let enh = dir.path().join("enhanced");
    let e = enh.to_str().unwrap();
    for split in ["mini_train", "mini_val"] {
        let mut args = vec!["enhance", cfg, "--split", split, "--out", e];
        if split == "mini_val" {
            args.extend(["--eval", "--sweep-thresholds", "40,100", "--sweep-filling"]);
            args.push("--json");
        }
        let o = hyperdet(&args);
        let text = ok(&o);
        if split == "mini_val" {
            let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            assert_eq!(report["nfe"], 7, "{text}");
            let rows = report["quality"].as_array().unwrap();
            // the config's recovery, then 2 thresholds x (none, z_run)
            assert_eq!(rows.len(), 5, "{text}");
            for r in rows {
                let f = r["summary"]["generated"]["f_score"].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&f), "{r}");
                let c = r["summary"]["condition"]["f_score"].as_f64().unwrap();
                assert!((0.0..=1.0).contains(&c), "{r}");
            }
            // A higher threshold never recovers more points (same samples).
            let g = |i: usize| rows[i]["generated_per_frame"].as_f64().unwrap();
            assert!(g(1) >= g(3), "{text}");
            assert!(g(2) >= g(1), "filling adds points: {text}");
        }
    }
    // Every entry: the measured points are exactly the refined cloud, then generated points.
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(enh.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["kind"], "enhanced");
    assert_eq!(manifest["complete"], true);
    let tokens = manifest["keyframes"].as_array().unwrap();
    assert!(tokens.len() >= 4);
    let mut generated = 0;
    for t in tokens {
        let t = t.as_str().unwrap();
        let (hyper, _) = hyperdet_data::cloud_file::read(&enh.join(format!("{t}.hdcl"))).unwrap();
        let (refd, _) =
            hyperdet_data::cloud_file::read(&refined.join(format!("{t}.hdcl"))).unwrap();
        let measured: Vec<_> = hyper
            .points
            .iter()
            .filter(|p| p.origin == Origin::Measured)
            .copied()
            .collect();
        assert_eq!(measured, refd.points, "keyframe {t}: measured part");
        assert!(
            hyper.points[..measured.len()]
                .iter()
                .all(|p| p.origin == Origin::Measured)
        );
        generated += hyper.len() - measured.len();
    }
    eprintln!(
        "{generated} generated points over {} keyframes",
        tokens.len()
    );
    // A rerun reuses every entry.
    let again = ok(&hyperdet(&[
        "enhance", cfg, "--split", "mini_val", "--out", e,
    ]));
    assert!(again.contains("(0 sampled)"), "{again}");
    // A keyframe's noise, and so its sample, does not depend on its batch: mini_val enhanced
    // one keyframe a batch (the config's batch is 4) gives the same cloud, point for point.
    let one = dir.path().join("gen_batch1.toml");
    std::fs::write(
        &one,
        config_text(&root, &out, "gen", "edm", 20) + "[sample]\nbatch_size = 1\n",
    )
    .unwrap();
    let enh1 = dir.path().join("enhanced_batch1");
    ok(&hyperdet(&[
        "enhance",
        one.to_str().unwrap(),
        "--split",
        "mini_val",
        "--out",
        enh1.to_str().unwrap(),
    ]));
    let m1: serde_json::Value =
        serde_json::from_slice(&std::fs::read(enh1.join("manifest.json")).unwrap()).unwrap();
    let val = m1["keyframes"].as_array().unwrap();
    assert!(val.len() >= 2, "{m1}");
    let mut compared = 0;
    for t in val {
        let t = t.as_str().unwrap();
        let (a, _) = hyperdet_data::cloud_file::read(&enh.join(format!("{t}.hdcl"))).unwrap();
        let (b, _) = hyperdet_data::cloud_file::read(&enh1.join(format!("{t}.hdcl"))).unwrap();
        assert_eq!(
            a.points, b.points,
            "keyframe {t}: batch 4 and batch 1 differ"
        );
        compared += a.len();
    }
    assert!(compared > 0);

    // The detector on the hyper input.
    let det = dir.path().join("det.toml");
    let det_text = format!(
        r#"
name = "det_hyper"
out_dir = {out:?}
[data]
root = {root:?}
train_split = "mini_train"
val_split = "mini_val"
input = "hyper"
enhanced = {enh:?}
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
epochs = 1
batch_size = 2
lr = 3e-3
"#
    );
    std::fs::write(&det, &det_text).unwrap();
    let d = ok(&hyperdet(&["train-det", det.to_str().unwrap()]));
    assert!(d.contains("mAP"), "{d}");

    // Errors: hyper input without the cache; a cache of other refinement parameters.
    let no_cache = det_text.replace(&format!("enhanced = {enh:?}\n"), "");
    std::fs::write(&det, no_cache).unwrap();
    let m = fails_after_device(&hyperdet(&["train-det", det.to_str().unwrap()]));
    assert!(m.contains("data.enhanced"), "{m}");
    let other = format!("{det_text}[data.refine]\nwindow_s = 0.2\n");
    std::fs::write(&det, other).unwrap();
    let m = fails_after_device(&hyperdet(&["train-det", det.to_str().unwrap()]));
    assert!(m.contains("enhanced") && m.contains("refine"), "{m}");
    // The refinement cache is not an enhanced cache.
    let wrong = det_text.replace(&format!("{enh:?}"), &format!("{refined:?}"));
    std::fs::write(&det, wrong).unwrap();
    let m = fails_after_device(&hyperdet(&["train-det", det.to_str().unwrap()]));
    assert!(m.contains(refined.to_str().unwrap()), "{m}");
}

#[test]
fn bad_configs_and_checkpoints_are_errors_naming_the_key_or_file() {
    let (dir, root) = smoke_world();
    let out = dir.path().join("runs");
    let base = config_text(&root, &out, "bad", "edm", 3);
    let cases = [
        (
            base.replace("[views]", "[views]\nresolutoin = 3"),
            "resolutoin",
        ),
        (
            base.replace("resolution = 16", "resolution = 15"),
            "views.resolution",
        ),
        (
            base.replace("formulation = \"edm\"", "formulation = \"gan\""),
            "gan",
        ),
        (base.replace("lr = 2e-3", "lr = -1.0"), "train.lr"),
        (base.replace("ema = 0.9", "ema = 1.5"), "train.ema"),
        (base.replace("groups = 8", "groups = 5"), "groups"),
        (
            base.replace("[edm]\nsteps = 4", "[edm]\nsteps = 0"),
            "edm.steps",
        ),
        (
            base.replace("[train]", "[recovery]\nthreshold = 300.0\n[train]"),
            "recovery",
        ),
    ];
    let path = dir.path().join("bad.toml");
    for (text, needle) in cases {
        std::fs::write(&path, &text).unwrap();
        let m = fails(&hyperdet(&["train-gen", path.to_str().unwrap()]));
        assert!(m.contains(needle), "{needle}: {m}");
    }
    // enhance without a trained checkpoint names it and the command that writes it.
    std::fs::write(&path, &base).unwrap();
    let e = dir.path().join("enh");
    let m = fails(&hyperdet(&[
        "enhance",
        path.to_str().unwrap(),
        "--out",
        e.to_str().unwrap(),
    ]));
    assert!(
        m.contains("checkpoint.hdck") && m.contains("train-gen"),
        "{m}"
    );
    // A checkpoint of another network is refused.
    ok(&hyperdet(&["train-gen", path.to_str().unwrap()]));
    let other = base.replace("base_channels = 16", "base_channels = 8");
    std::fs::write(&path, other).unwrap();
    let m = fails(&hyperdet(&[
        "enhance",
        path.to_str().unwrap(),
        "--out",
        e.to_str().unwrap(),
    ]));
    assert!(m.contains("another config"), "{m}");
    // A truncated checkpoint is refused, naming the file.
    std::fs::write(&path, &base).unwrap();
    let ck = out.join("bad/checkpoint.hdck");
    let bytes = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &bytes[..bytes.len() / 2]).unwrap();
    let m = fails(&hyperdet(&[
        "enhance",
        path.to_str().unwrap(),
        "--out",
        e.to_str().unwrap(),
    ]));
    assert!(m.contains("checkpoint.hdck"), "{m}");
    // infer's release period must be a positive duration (checked before anything is read).
    for p in ["0", "-5", "NaN", "inf"] {
        let period = format!("--period-ms={p}");
        let m = fails(&hyperdet(&[
            "infer",
            "--detector",
            "missing.toml",
            "--checkpoint",
            "missing.hdck",
            "--out",
            e.to_str().unwrap(),
            &period,
        ]));
        assert!(m.contains("--period-ms"), "{p}: {m}");
    }
    // Paper-scale and smoke configs parse.
    for name in [
        "gen_smoke_edm",
        "gen_smoke_flow",
        "gen_paper_edm",
        "gen_paper_flow",
    ] {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../experiments/{name}.toml"));
        let c = GenConfig::load(&p).unwrap();
        assert_eq!(
            c.formulation,
            if name.ends_with("flow") {
                Formulation::Flow
            } else {
                Formulation::Edm
            }
        );
    }
}

/// What CI runs of the generative stage: the committed smoke configs train EDM and flow
/// matching on the `smoke` world, enhance both splits, and the smoke detector trains and
/// evaluates on the hyper input.
#[test]
fn smoke_configs_train_enhance_and_detect() {
    let (dir, root) = smoke_world();
    let exp = Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments");
    let out = dir.path().join("runs");
    let (r, o) = (root.to_str().unwrap(), out.to_str().unwrap());
    for f in ["edm", "flow"] {
        let cfg = exp.join(format!("gen_smoke_{f}.toml"));
        let c = cfg.to_str().unwrap();
        let t = ok(&hyperdet(&["train-gen", c, "--data", r, "--out-dir", o]));
        assert!(t.contains("200 steps in all"), "{t}");
        let cache = dir.path().join(format!("smoke_{f}"));
        for split in ["train", "mini_val"] {
            let mut args = vec![
                "enhance",
                c,
                "--data",
                r,
                "--out-dir",
                o,
                "--split",
                split,
                "--out",
                cache.to_str().unwrap(),
            ];
            if split == "mini_val" {
                args.push("--eval");
            }
            let e = ok(&hyperdet(&args));
            eprintln!("{e}");
        }
    }
    let det = std::fs::read_to_string(exp.join("voxelnext_smoke_hyper.toml"))
        .unwrap()
        .replace(
            "enhanced = \"cache/smoke_edm\"",
            &format!("enhanced = {:?}", dir.path().join("smoke_edm")),
        );
    let det_path = dir.path().join("det.toml");
    std::fs::write(&det_path, det).unwrap();
    let d = ok(&hyperdet(&[
        "train-det",
        det_path.to_str().unwrap(),
        "--data",
        r,
        "--out-dir",
        o,
    ]));
    assert!(d.contains("mAP"), "{d}");
    eprintln!("{d}");
}

/// Consistency distillation: the student starts as the teacher, training moves it, an
/// interrupted run resumes bit-identically, the student samples in one network evaluation
/// through `enhance`, and a flow teacher or a missing teacher checkpoint is refused.
#[test]
fn distillation_resumes_bit_identically_and_samples_in_one_step() {
    use hyperdet_train::generator::{Distill, DistillOptions, distill};
    let (dir, root) = smoke_world();
    let out = dir.path().join("runs");
    let teacher = dir.path().join("teacher.toml");
    std::fs::write(&teacher, config_text(&root, &out, "teacher", "edm", 10)).unwrap();
    let dcfg = |name: &str, teacher: &str| {
        format!(
            "name = \"{name}\"\nout_dir = {out:?}\nteacher = \"{teacher}\"\n[consistency]\nsteps = 8\n[train]\nsteps = 12\nbatch_size = 2\nlr = 1e-3\nseed = 4\ncheckpoint_every = 3\n"
        )
    };
    let dpath = dir.path().join("distill.toml");
    std::fs::write(&dpath, dcfg("student", "teacher.toml")).unwrap();
    // No teacher checkpoint yet.
    let m = fails(&hyperdet(&["distill", dpath.to_str().unwrap()]));
    assert!(
        m.contains("teacher checkpoint") && m.contains("train-gen"),
        "{m}"
    );
    let teacher_run = train_gen(&GenConfig::load(&teacher).unwrap(), &quiet()).unwrap();
    let d = Distill::load(&dpath, None, None).unwrap();
    let q = DistillOptions {
        resume: true,
        stop_after_steps: None,
        quiet: true,
        device: None,
    };
    let straight = distill(&d, &q).unwrap();
    assert_eq!(straight.steps, 12);
    assert_ne!(
        straight.student_tensors, teacher_run.ema_tensors,
        "distillation did not move the student"
    );
    // Interrupted at step 5 and resumed, in another run directory.
    std::fs::write(&dpath, dcfg("student2", "teacher.toml")).unwrap();
    let d2 = Distill::load(&dpath, None, None).unwrap();
    let first = distill(
        &d2,
        &DistillOptions {
            stop_after_steps: Some(5),
            ..q.clone()
        },
    )
    .unwrap();
    assert_eq!(first.steps, 5);
    let resumed = distill(&d2, &q).unwrap();
    assert!(resumed.student_tensors == straight.student_tensors);
    assert!(resumed.target_tensors == straight.target_tensors);
    let losses: Vec<_> = first
        .losses
        .iter()
        .chain(&resumed.losses)
        .copied()
        .collect();
    assert_eq!(losses, straight.losses);
    // The student samples through enhance in one evaluation.
    let enh = dir.path().join("student_cache");
    let o = hyperdet(&[
        "enhance",
        dpath.to_str().unwrap(),
        "--split",
        "mini_val",
        "--out",
        enh.to_str().unwrap(),
        "--eval",
        "--json",
    ]);
    ok(&o);
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["nfe"], 1);
    assert_eq!(report["formulation"], "consistency");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(enh.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["key"]["generator"]["model"], "consistency");
    // A flow teacher is refused.
    let flow = dir.path().join("flow.toml");
    std::fs::write(&flow, config_text(&root, &out, "flowt", "flow", 2)).unwrap();
    std::fs::write(&dpath, dcfg("student3", "flow.toml")).unwrap();
    let m = fails(&hyperdet(&["distill", dpath.to_str().unwrap()]));
    assert!(m.contains("needs an EDM teacher"), "{m}");
}

/// `hyperdet infer` streams raw radar sweeps to boxes with the student: its boxes equal those
/// of the batch path (`enhance` with the student, then `detect` on the cache), it reports every
/// stage, and deleting every LiDAR file from the dataset changes nothing (no LiDAR is read).
#[test]
fn infer_streams_to_the_same_boxes_without_lidar() {
    let (dir, root) = smoke_world();
    let out = dir.path().join("runs");
    let teacher = dir.path().join("teacher.toml");
    // One keyframe per sampling batch, so the batch path evaluates the network on the same
    // shapes as the stream.
    let text = config_text(&root, &out, "teacher", "edm", 8)
        .replace("[train]", "[sample]\nbatch_size = 1\n[train]");
    std::fs::write(&teacher, text).unwrap();
    ok(&hyperdet(&["train-gen", teacher.to_str().unwrap()]));
    let student = dir.path().join("student.toml");
    std::fs::write(
        &student,
        format!(
            "name = \"student\"\nout_dir = {out:?}\nteacher = \"teacher.toml\"\n[consistency]\nsteps = 8\n[train]\nsteps = 4\nbatch_size = 2\nlr = 1e-3\n"
        ),
    )
    .unwrap();
    let s = student.to_str().unwrap();
    ok(&hyperdet(&["distill", s]));
    let enh = dir.path().join("student_cache");
    let e = enh.to_str().unwrap();
    for split in ["mini_train", "mini_val"] {
        ok(&hyperdet(&["enhance", s, "--split", split, "--out", e]));
    }
    let det = dir.path().join("det.toml");
    std::fs::write(
        &det,
        format!(
            r#"
name = "det"
out_dir = {out:?}
[data]
root = {root:?}
train_split = "mini_train"
val_split = "mini_val"
input = "hyper"
enhanced = {enh:?}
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
epochs = 1
batch_size = 1
lr = 3e-3
"#
        ),
    )
    .unwrap();
    let d = det.to_str().unwrap();
    ok(&hyperdet(&["train-det", d, "--no-eval"]));
    let ck = out.join("det/checkpoint.hdck");
    let batch = dir.path().join("batch.json");
    ok(&hyperdet(&[
        "detect",
        "--config",
        d,
        "--checkpoint",
        ck.to_str().unwrap(),
        "--split",
        "mini_val",
        "--out",
        batch.to_str().unwrap(),
    ]));
    let infer = |root: &Path, out_json: &Path, extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--detector",
            d,
            "--checkpoint",
            ck.to_str().unwrap(),
            "--generator",
            s,
            "--data",
            root.to_str().unwrap(),
            "--split",
            "mini_val",
            "--out",
            out_json.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        let o = hyperdet(&args);
        ok(&o);
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let streamed = dir.path().join("stream.json");
    let report = infer(&root, &streamed, &[]);
    assert_eq!(report["nfe"], 1, "{report}");
    let stages: Vec<&str> = report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(
        stages,
        [
            "read",
            "accumulate",
            "validate",
            "compensate",
            "views",
            "generator",
            "recovery",
            "voxelize",
            "detector",
            "decode"
        ]
    );
    let results = |p: &Path| -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(p).unwrap()).unwrap()["results"]
            .clone()
    };
    // Same keyframes, same boxes (the detector's batch is 1 in both paths: batching keyframes
    // changes the scores' float rounding, ~1e-8).
    let (a, b) = (results(&streamed), results(&batch));
    let (a, b) = (a.as_object().unwrap(), b.as_object().unwrap());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, v) in a {
        assert!(
            v == &b[k],
            "keyframe {k}: the stream's boxes differ from enhance + detect"
        );
    }
    assert!(
        results(&streamed)
            .as_object()
            .unwrap()
            .values()
            .any(|b| !b.as_array().unwrap().is_empty()),
        "no boxes at all: the comparison proves nothing"
    );
    // Without any LiDAR file (a copy of the dataset, LiDAR folders removed): the same output.
    let bare = dir.path().join("bare");
    let copy = Command::new("cp")
        .args(["-r", root.to_str().unwrap(), bare.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(copy.success());
    let mut removed = 0;
    for part in ["samples", "sweeps"] {
        for e in std::fs::read_dir(bare.join(part)).unwrap() {
            let p = e.unwrap().path();
            if p.file_name()
                .unwrap()
                .to_str()
                .unwrap()
                .starts_with("LIDAR")
            {
                std::fs::remove_dir_all(&p).unwrap();
                removed += 1;
            }
        }
    }
    assert!(removed >= 6, "removed {removed} LiDAR folders");
    // The detector config's data.root is not read by infer (--data wins), so the dataset
    // identity in the cache keys does not matter here: infer reads no cache.
    // Released at a sensor's period instead of all at once: the same boxes.
    let bare_json = dir.path().join("bare.json");
    let paced = infer(&bare, &bare_json, &["--period-ms", "20"]);
    assert_eq!(paced["period_ms"], 20.0, "{paced}");
    assert_eq!(results(&bare_json), results(&streamed));
}
