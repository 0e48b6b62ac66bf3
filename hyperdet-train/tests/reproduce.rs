//! `hyperdet reproduce` end to end: the committed smoke experiment runs every stage and writes
//! every table and figure with finite numbers, a rerun computes nothing, `hyperdet tables`
//! re-renders the same tables from the stored results; a run killed with SIGKILL (twice, in
//! the middle of a generator's and a detector's training) and rerun ends with the same tables
//! as an uninterrupted run.

use hyperdet_train::figures::decode_png;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn hyperdet() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_hyperdet"));
    c.env("RUST_LOG", "off");
    c
}

fn reproduce(exp: &Path, work: &Path) -> Output {
    hyperdet()
        .arg("reproduce")
        .arg(exp)
        .arg("--work-dir")
        .arg(work)
        .output()
        .unwrap()
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        o.status.success(),
        "failed: {}",
        &err[err.len().saturating_sub(3000)..]
    );
    err
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// The numbers of `columns` in every row of a table's JSON.
fn column_numbers(t: &Value, columns: &[&str]) -> Vec<(String, Option<f64>)> {
    let mut out = Vec::new();
    for r in t["rows"].as_array().unwrap() {
        for c in columns {
            out.push((c.to_string(), r.get(*c).and_then(Value::as_f64)));
        }
    }
    out
}

fn assert_finite(t: &Value, columns: &[&str]) {
    let nums = column_numbers(t, columns);
    assert!(!nums.is_empty());
    for (c, v) in nums {
        assert!(
            v.is_some_and(f64::is_finite),
            "{}: column {c} is {v:?}",
            t["title"]
        );
    }
}

#[test]
fn the_smoke_experiment_writes_every_table_and_figure_and_a_rerun_computes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let exp = repo().join("experiments/smoke.toml");
    let err = ok(&reproduce(&exp, &work));
    assert!(err.contains("25 of 25 stages ran"), "{err}");
    let run = work.join("smoke");
    let t = |n: &str| json(&run.join("tables").join(format!("{n}.json")));
    for n in [
        "table1",
        "table2",
        "table3",
        "runtime",
        "sweep-1-recovery-threshold",
    ] {
        for ext in ["md", "csv", "json"] {
            assert!(
                run.join("tables").join(format!("{n}.{ext}")).exists(),
                "{n}.{ext}"
            );
        }
    }
    let t1 = t("table1");
    assert_eq!(
        t1["rows"].as_array().unwrap().len(),
        10,
        "2 detectors x 5 inputs"
    );
    assert_finite(&t1, &["mAP", "score"]);
    // VoxelNeXt's single-sweep and refined rows ran three seeds (mean +- std), the others one;
    // every row but single sweep says how it stands against its reference row.
    let rows1 = t1["rows"].as_array().unwrap();
    let seeds: Vec<f64> = rows1.iter().map(|r| r["seeds"].as_f64().unwrap()).collect();
    assert_eq!(seeds, [3.0, 3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]);
    for r in &rows1[..2] {
        assert!(r["mAP std"].as_f64().is_some_and(f64::is_finite), "{r}");
    }
    assert!(rows1[2]["mAP std"].is_null(), "one seed: no std");
    let note = |i: usize| rows1[i]["what the row shows"].as_str().unwrap().to_string();
    assert!(note(1).starts_with("vs single sweep: mAP "), "{}", note(1));
    assert!(note(2).starts_with("vs refined: one seed"), "{}", note(2));
    // The run ends with what its tables can show.
    let tail = err.trim_end().lines().last().unwrap();
    assert!(tail.contains("not what the method does"), "{tail}");
    assert!(
        err.contains("Table 1: of the 8 rows read against a reference row"),
        "{err}"
    );
    assert_finite(
        &t("table2"),
        &["accumulated", "+ validation", "+ compensation"],
    );
    let t3 = t("table3");
    let rows3 = t3["rows"].as_array().unwrap();
    let cell = |r: &Value, c: &str| r[c].as_str().unwrap_or_default().to_string();
    let shape: Vec<(String, String)> = rows3
        .iter()
        .map(|r| {
            let setting = cell(r, "setting");
            (
                setting[..setting.find(' ').unwrap()].into(),
                cell(r, "scored"),
            )
        })
        .collect();
    let want: Vec<(String, String)> = [
        ("condition", "P~"),
        ("oracle:", "P~ + F^"),
        ("oracle:", "F^ alone"),
        ("diffusion", "P~ + F^"),
        ("diffusion", "F^ alone"),
        ("flow", "P~ + F^"),
        ("flow", "F^ alone"),
        ("1-step", "P~ + F^"),
        ("1-step", "F^ alone"),
    ]
    .map(|(a, b)| (a.to_string(), b.to_string()))
    .to_vec();
    assert_eq!(
        shape, want,
        "condition alone, one oracle (one resolution and recovery), 3 generators x 2 sets"
    );
    assert_finite(
        &t3,
        &["F@0.25", "F@0.5", "F@1.0", "generated points / keyframe"],
    );
    // CD, CD-L2 and HD are defined wherever the scored set is not empty: P~ + F^ holds the
    // measured foreground, which the smoke world's validation keyframes have.
    let whole = |t: &Value| -> Value {
        let mut t = t.clone();
        let rows: Vec<Value> = t["rows"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["scored"] != "F^ alone")
            .cloned()
            .collect();
        t["rows"] = Value::Array(rows);
        t
    };
    assert_finite(&whole(&t3), &["CD", "CD-L2", "HD"]);
    // The squared form is below the plain one where every distance is under 1 m on average
    // and above it past; either way both are non-negative and CD-L2 <= HD * CD.
    for r in whole(&t3)["rows"].as_array().unwrap() {
        let (cd, l2, hd) = (
            r["CD"].as_f64().unwrap(),
            r["CD-L2"].as_f64().unwrap(),
            r["HD"].as_f64().unwrap(),
        );
        assert!(cd >= 0.0 && l2 >= 0.0 && l2 <= hd * cd + 1e-9, "{r}");
    }
    let sw = t("sweep-1-recovery-threshold");
    assert_finite(&whole(&sw), &["CD", "CD-L2", "HD", "F@0.5"]);
    // Fewer points survive a higher threshold (the same samples, two thresholds); the
    // oracle's perfect views are exactly -1 or 1, which every threshold reads alike.
    let pts = |oracle: bool| -> Vec<f64> {
        sw["rows"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| {
                r["scored"] == "P~ + F^" && cell(r, "setting").starts_with("oracle") == oracle
            })
            .map(|r| r["generated points / keyframe"].as_f64().unwrap())
            .collect()
    };
    let oracle = pts(true);
    assert!(
        oracle.len() == 2 && oracle[0] == oracle[1],
        "the oracle is the same at thresholds 40 and 80: {oracle:?}"
    );
    let pts = pts(false);
    assert!(pts[0] > pts[1], "threshold 40 keeps more than 80: {pts:?}");
    let rt = t("runtime");
    let infer_rows: Vec<&Value> = rt["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["stage"].as_str().unwrap().starts_with("infer:"))
        .collect();
    assert_eq!(
        infer_rows.len(),
        14,
        "paced latency, 10 stages, their sum, queued end to end, wall per keyframe"
    );
    assert!(
        infer_rows[0]["stage"]
            .as_str()
            .unwrap()
            .contains("released every 500 ms"),
        "the headline is the paced latency: {}",
        infer_rows[0]
    );
    for r in infer_rows {
        assert!(
            r["median ms"]
                .as_f64()
                .is_some_and(|v| v.is_finite() && v >= 0.0),
            "{r}"
        );
    }
    for (f, w, h) in [
        ("bev.png", 0, 0),
        ("curves_generators.png", 900, 520),
        ("curves_detectors.png", 900, 520),
        ("lr_detectors.png", 900, 520),
        ("range_ap.png", 900, 520),
    ] {
        let img = decode_png(&std::fs::read(run.join("figures").join(f)).unwrap()).unwrap();
        if w > 0 {
            assert_eq!((img.width, img.height), (w, h), "{f}");
        } else {
            assert!(
                img.width > 3 * img.height / 2,
                "{f}: three panels side by side"
            );
        }
    }
    // A rerun computes nothing and prints the same tables.
    let first = std::fs::read_to_string(run.join("tables/tables.md")).unwrap();
    let o = reproduce(&exp, &work);
    let err = ok(&o);
    assert!(err.contains("0 of 25 stages ran, 25 cached"), "{err}");
    assert_eq!(
        std::fs::read_to_string(run.join("tables/tables.md")).unwrap(),
        first
    );
    // A stage whose record has another key, then one whose record does not parse: that stage
    // alone reruns, with a line saying why, and the tables come out the same.
    let quality = std::fs::read_dir(work.join("stages"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            // Stage directories, not their lock files beside them (`<stage>.lock`).
            p.is_dir()
                && p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with("quality-")
        })
        .unwrap();
    let record = quality.join("done.json");
    let tables_json =
        |n: &str| std::fs::read(run.join("tables").join(format!("{n}.json"))).unwrap();
    let before: Vec<Vec<u8>> = ["table1", "table2", "table3"].map(tables_json).to_vec();
    let mut r = json(&record);
    r["key"] = Value::String("another key".into());
    std::fs::write(&record, r.to_string()).unwrap();
    let err = ok(&reproduce(&exp, &work));
    assert!(
        err.contains("(its record has another key: reruns)"),
        "{err}"
    );
    assert!(err.contains("1 of 25 stages ran, 24 cached"), "{err}");
    std::fs::write(&record, "{\"key\": ").unwrap();
    let err = ok(&reproduce(&exp, &work));
    assert!(
        err.contains(&format!("(its record {} is corrupt (", record.display()))
            && err.contains("): reruns)"),
        "{err}"
    );
    assert!(err.contains("1 of 25 stages ran, 24 cached"), "{err}");
    let after: Vec<Vec<u8>> = ["table1", "table2", "table3"].map(tables_json).to_vec();
    assert!(before == after, "tables differ after the reruns");
    assert_eq!(
        json(&record)["key"],
        json(&quality.join("stage.json"))["key"]
    );
    // The plan says so too, and `hyperdet tables` re-renders the same Markdown.
    let o = hyperdet()
        .args(["reproduce", "--dry-run", "--work-dir"])
        .arg(&work)
        .arg(&exp)
        .output()
        .unwrap();
    let err = ok(&o);
    assert_eq!(err.matches("  cached  ").count(), 25, "{err}");
    let o = hyperdet().arg("tables").arg(&run).output().unwrap();
    ok(&o);
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).trim_end(),
        first.trim_end()
    );
    // The BEV figure's boxes: ground truth read back through the submission path (global
    // frame) lands where the dataset loader puts it in the ego frame.
    let root = std::fs::read_dir(work.join("stages"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            // Stage directories, not their lock files beside them (`<stage>.lock`).
            p.is_dir()
                && p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with("dataset-")
        })
        .unwrap()
        .join("data");
    let ds = hyperdet_data::Dataset::open(&root).unwrap();
    let gt = hyperdet_det::eval::load_gt(&ds, "mini_val").unwrap();
    let mut checked = 0;
    for tok in ds.split_keyframes("mini_val").unwrap() {
        let frame = ds
            .frame(tok, &hyperdet_data::FrameOptions::default())
            .unwrap();
        let boxes: Vec<&hyperdet_det::eval::EvalBox> = gt.get(tok).iter().collect();
        let bev =
            hyperdet_train::reproduce::figures_out::ego_boxes(&frame.global_from_ego, &boxes, true);
        for b in bev {
            let a = frame
                .annotations
                .iter()
                .min_by(|p, q| {
                    let d = |a: &hyperdet_data::dataset::Annotation| {
                        (a.box_ego.center.x - b.x).hypot(a.box_ego.center.y - b.y)
                    };
                    d(p).total_cmp(&d(q))
                })
                .unwrap();
            assert!(
                (a.box_ego.center.x - b.x).abs() < 1e-6 && (a.box_ego.center.y - b.y).abs() < 1e-6
            );
            let dyaw = (a.box_ego.yaw - b.yaw).rem_euclid(std::f64::consts::TAU);
            assert!(
                dyaw.min(std::f64::consts::TAU - dyaw) < 1e-6,
                "yaw {} vs {}",
                a.box_ego.yaw,
                b.yaw
            );
            assert!(
                (a.box_ego.wlh.y - b.length).abs() < 1e-9
                    && (a.box_ego.wlh.x - b.width).abs() < 1e-9
            );
            checked += 1;
        }
    }
    assert!(checked > 10, "{checked} boxes checked");
}

/// A small experiment: the smoke settings with short training (40 generator, 30 student steps,
/// 3 detector epochs) and two Table 1 rows of one seed each.
fn small_experiment(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("experiments/smoke.toml")).unwrap();
    let text: String = text
        .lines()
        .filter(|l| !l.starts_with("seeds = ") && !l.starts_with("seeded_"))
        .map(|l| format!("{l}\n"))
        .collect();
    let text = text
        .replace("steps = 200\n", "steps = 40\n")
        .replace("steps = 100\n", "steps = 30\n")
        .replace("checkpoint_every = 50\n", "checkpoint_every = 20\n")
        .replace("epochs = 20\n", "epochs = 3\n")
        .replace("checkpoint_every = 20\n", "checkpoint_every = 5\n")
        .replace(
            "inputs = [\"single_sweep\", \"refined\", \"edm\", \"flow\", \"student\"]",
            "inputs = [\"refined\", \"student\"]",
        )
        .replace(
            "detectors = [\"voxelnext\", \"centerpoint\"]",
            "detectors = [\"voxelnext\"]",
        )
        .replace(
            "generators = [\"edm\", \"flow\", \"student\"]",
            "generators = [\"edm\", \"student\"]",
        );
    let text =
        text[..text.find("[runtime]").unwrap()].to_string() + "[distill.sample]\ntaus = []\n";
    let p = dir.join("small.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Starts `reproduce` and SIGKILLs it once a file matching `pattern` (a stage-kind prefix and a
/// path inside the stage) exists while that stage has no record yet.
fn kill_when(exp: &Path, work: &Path, kind: &str, inside: &str) {
    let mut child = hyperdet()
        .arg("reproduce")
        .arg(exp)
        .arg("--work-dir")
        .arg(work)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let hit = std::fs::read_dir(work.join("stages")).ok().and_then(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path())).find(|p| {
                p.file_name().unwrap().to_string_lossy().starts_with(kind)
                    && p.join(inside).exists()
                    && !p.join("done.json").exists()
            })
        });
        if hit.is_some() {
            break;
        }
        if let Some(s) = child.try_wait().unwrap() {
            panic!("reproduce ended ({s}) before {kind}*/{inside} appeared");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(900),
            "timed out waiting for {kind}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    let s = child.wait().unwrap();
    assert!(!s.success());
}

#[test]
fn a_killed_run_resumes_and_ends_with_the_tables_of_an_uninterrupted_one() {
    let d = tempfile::tempdir().unwrap();
    let exp = small_experiment(d.path());
    let clean = d.path().join("clean");
    ok(&reproduce(&exp, &clean));
    let work = d.path().join("killed");
    kill_when(&exp, &work, "train-gen-", "model/checkpoint.hdck");
    kill_when(&exp, &work, "train-det-", "model/checkpoint.hdck");
    let err = ok(&reproduce(&exp, &work));
    assert!(
        err.contains("resumes"),
        "the rerun resumes the killed stage: {err}"
    );
    for t in ["table1", "table2", "table3"] {
        let a =
            std::fs::read_to_string(clean.join("smoke/tables").join(format!("{t}.json"))).unwrap();
        let b =
            std::fs::read_to_string(work.join("smoke/tables").join(format!("{t}.json"))).unwrap();
        assert_eq!(a, b, "{t} differs after kill -9 and resume");
    }
    let err = ok(&reproduce(&exp, &work));
    assert!(
        err.contains(" stages ran, ") && err.contains("run summary: 0 of"),
        "{err}"
    );

    // Two runs on one work directory at once: the second starts while the first is inside a
    // generator's training, waits for that stage (saying so), skips what the first finished
    // meanwhile, and the two share the rest; every stage runs once, and the tables are the
    // uninterrupted run's.
    let shared = d.path().join("shared");
    let spawn = || {
        hyperdet()
            .arg("reproduce")
            .arg(&exp)
            .arg("--work-dir")
            .arg(&shared)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let first = spawn();
    let t0 = Instant::now();
    while !std::fs::read_dir(shared.join("stages")).is_ok_and(|rd| {
        rd.filter_map(|e| e.ok().map(|e| e.path())).any(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("train-gen-")
                && p.join("model/checkpoint.hdck").exists()
                && !p.join("done.json").exists()
        })
    }) {
        assert!(
            t0.elapsed() < Duration::from_secs(900),
            "no generator training"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let second = spawn();
    let (a, b) = (
        first.wait_with_output().unwrap(),
        second.wait_with_output().unwrap(),
    );
    let (ea, eb) = (ok(&a), ok(&b));
    assert!(
        eb.contains("is being run by process ") && eb.contains("waiting for it"),
        "the second run did not wait: {eb}"
    );
    assert!(
        eb.contains("was finished by the other run: not run again"),
        "{eb}"
    );
    let all = ea.clone() + &eb;
    // "experiment smoke (PATH): N stages, ..."
    let stages: usize = ea
        .lines()
        .find(|l| l.starts_with("experiment "))
        .and_then(|l| {
            l.split(" stages, ")
                .next()?
                .rsplit(' ')
                .next()?
                .parse()
                .ok()
        })
        .unwrap();
    let runs =
        all.matches(" done in ").count() - all.matches("was finished by the other run").count();
    assert_eq!(runs, stages, "each stage runs once: {ea}\n{eb}");
    for t in ["table1", "table2", "table3"] {
        let a =
            std::fs::read_to_string(clean.join("smoke/tables").join(format!("{t}.json"))).unwrap();
        let b =
            std::fs::read_to_string(shared.join("smoke/tables").join(format!("{t}.json"))).unwrap();
        assert_eq!(a, b, "{t} differs after two runs on one work directory");
    }
}

/// Exit code 2 and one `error: ` line naming every needle.
#[track_caller]
fn fails(args: &[&std::ffi::OsStr], needles: &[&str]) {
    let o = hyperdet().args(args).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{args:?}: not one line: {err}");
    assert!(
        lines[0].starts_with("error: ") && !err.contains("panicked"),
        "{err}"
    );
    for n in needles {
        assert!(err.contains(n), "{args:?}: does not name {n:?}: {err}");
    }
}

#[test]
fn bad_experiments_and_run_directories_are_one_line_errors() {
    let d = tempfile::tempdir().unwrap();
    let os = |s: &str| std::ffi::OsString::from(s);
    let p = |name: &str, text: &str| {
        let p = d.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.into_os_string()
    };
    let run = |args: &[std::ffi::OsString], needles: &[&str]| {
        let a: Vec<&std::ffi::OsStr> = args.iter().map(|s| s.as_os_str()).collect();
        fails(&a, needles)
    };
    let missing = d.path().join("missing.toml").into_os_string();
    run(&[os("reproduce"), missing], &["missing.toml"]);
    let typo = p(
        "typo.toml",
        "name = \"x\"\nbogus = 1\n[dataset]\nsynth = \"smoke\"\n",
    );
    run(&[os("reproduce"), typo, os("--dry-run")], &["bogus"]);
    let sweep = p(
        "sweep.toml",
        "name = \"x\"\n[dataset]\nsynth = \"smoke\"\n[[sweep]]\ntable = \"table2\"\n\"refine.validate.tau\" = [1.0]\n",
    );
    run(
        &[os("reproduce"), sweep, os("--dry-run")],
        &["refine.validate.tau", "`tau`"],
    );
    let real = p(
        "real.toml",
        "name = \"x\"\n[dataset]\nroot = \"/nonexistent/ts\"\n",
    );
    run(
        &[os("reproduce"), real, os("--dry-run")],
        &["/nonexistent/ts does not exist", "--data"],
    );
    let nowhere = d.path().join("no-run").into_os_string();
    run(&[os("tables"), nowhere.clone()], &["plan.json"]);
    run(&[os("render"), nowhere], &["plan.json"]);
    run(
        &[os("tables"), d.path().join("missing.toml").into_os_string()],
        &["experiment file", "missing.toml", "does not exist"],
    );
    let bad = d.path().join("bad-run");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("plan.json"), "{").unwrap();
    run(
        &[os("tables"), bad.clone().into_os_string()],
        &["parsing", "plan.json"],
    );
    // A plan whose stages never finished (written before rows had seeds: a row is a
    // `[detector, input, stage]` triple, read as one seed): not an error; the Table 1 row says
    // pending, Table 2 waits, and stderr says how many rows are pending and what resumes them.
    std::fs::write(
        bad.join("plan.json"),
        r#"{"experiment":"x","source":"x.toml","stages":[],"base":{"table1":[["voxelnext","refined","train-det-0"]],"table2":"quality-0"},"sweeps":[],"render":null}"#,
    )
    .unwrap();
    let o = hyperdet()
        .args([os("tables"), bad.clone().into_os_string()])
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{err}");
    assert!(
        out.contains("| voxelnext | refined | 1 | pending |  | pending |")
            && !out.contains("Table 2"),
        "{out}"
    );
    assert!(
        err.contains("1 row(s) pending") && err.contains("hyperdet reproduce"),
        "{err}"
    );
    // A record that is there but unreadable is an error naming it.
    let stage = d.path().join("stages").join("train-det-0");
    std::fs::create_dir_all(&stage).unwrap();
    std::fs::write(stage.join("done.json"), "{").unwrap();
    run(
        &[os("tables"), bad.clone().into_os_string()],
        &["parsing", "done.json"],
    );
    run(
        &[os("render"), bad.into_os_string()],
        &["no [render] table"],
    );
}
