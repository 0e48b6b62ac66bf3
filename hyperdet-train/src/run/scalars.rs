//! Training scalars (losses, learning rate, gradient norm, ...) written twice: as tensorboard
//! events under `<run>/tb` (for the tensorboard UI) and as JSON lines in
//! `<run>/scalars.jsonl`, one `{"step": S, "tag": "loss/total", "value": V}` per line (for
//! scripts and tests; a non-finite value is written as `null`).
//!
//! On resume the JSON-lines file keeps only the lines of steps before the resume step, so a
//! run killed between two checkpoints and resumed has every step once. The kept lines are
//! copied as the bytes they were written with (never parsed and printed again, which could
//! move a float by one unit in the last place), and the file is replaced atomically (a
//! temporary file, synced and renamed over it), never truncated in place: a kill while a run
//! opens its scalars loses nothing. A last line without its newline (a write cut short by a
//! kill) is dropped; it belongs to a step after the checkpoint, since the training loops flush
//! the scalars before they write a checkpoint.

use anyhow::{Context, Result};
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};
use tensorboard_rs::summary_writer::SummaryWriter;

/// One scalar, as a JSON line.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scalar {
    pub step: usize,
    pub tag: String,
    pub value: Option<f64>,
}

/// The scalar writer of a run.
pub struct Scalars {
    tb: SummaryWriter,
    lines: BufWriter<std::fs::File>,
    path: PathBuf,
}

/// The JSON-lines file of a run directory.
pub fn jsonl_path(run: &Path) -> PathBuf {
    run.join("scalars.jsonl")
}

/// Reads a JSON-lines scalar file.
pub fn read_jsonl(path: &Path) -> Result<Vec<Scalar>> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    std::io::BufReader::new(f)
        .lines()
        .enumerate()
        .map(|(i, l)| {
            let l = l.with_context(|| format!("reading {}", path.display()))?;
            serde_json::from_str(&l).with_context(|| format!("{} line {}", path.display(), i + 1))
        })
        .collect()
}

/// The bytes of the lines of `bytes` (a scalar file) with a step before `from_step`, each
/// exactly as written; an unterminated last line is dropped, any other line that does not
/// parse is an error naming `path` and the line.
fn kept_lines(bytes: &[u8], from_step: usize, path: &Path) -> Result<Vec<u8>> {
    #[derive(serde::Deserialize)]
    struct Step {
        step: usize,
    }
    let mut kept = Vec::with_capacity(bytes.len());
    let mut rest = bytes;
    let mut number = 0;
    while !rest.is_empty() {
        number += 1;
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            break; // cut short by a kill
        };
        let line = &rest[..=end];
        rest = &rest[end + 1..];
        let s: Step = serde_json::from_slice(&line[..end]).map_err(|e| {
            anyhow::anyhow!(
                "{} line {number}: not a scalar line ({e}); move the file away to start its history afresh",
                path.display()
            )
        })?;
        if s.step < from_step {
            kept.extend_from_slice(line);
        }
    }
    Ok(kept)
}

impl Scalars {
    /// Opens the writers of `run`; JSON lines of steps `>= from_step` are dropped (0: a fresh
    /// run starts an empty file).
    pub fn open(run: &Path, from_step: usize) -> Result<Self> {
        let path = jsonl_path(run);
        let kept = if from_step > 0 && path.exists() {
            let bytes =
                std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
            kept_lines(&bytes, from_step, &path)?
        } else {
            Vec::new()
        };
        hyperdet_data::atomic::write_atomic(&path, &kept)
            .with_context(|| format!("writing {}", path.display()))?;
        let f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(Self {
            tb: SummaryWriter::new(run.join("tb")),
            lines: BufWriter::new(f),
            path,
        })
    }

    fn line(&mut self, s: &Scalar) -> Result<()> {
        serde_json::to_writer(&mut self.lines, s)?;
        writeln!(self.lines).with_context(|| format!("writing {}", self.path.display()))
    }

    /// Records `value` of `tag` at `step` in both files.
    pub fn add(&mut self, tag: &str, value: f64, step: usize) -> Result<()> {
        self.tb.add_scalar(tag, value as f32, step);
        self.line(&Scalar {
            step,
            tag: tag.into(),
            value: value.is_finite().then_some(value),
        })
    }

    /// Flushes both files to the operating system (call before each checkpoint and at the
    /// end), so that every line of a step before a checkpoint is in the file once the
    /// checkpoint is.
    pub fn flush(&mut self) -> Result<()> {
        self.tb.flush();
        self.lines
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_both_and_resume_drops_later_steps() {
        let d = tempfile::tempdir().unwrap();
        let mut s = Scalars::open(d.path(), 0).unwrap();
        for step in 0..4 {
            s.add("loss/total", 1.0 / (step + 1) as f64, step).unwrap();
        }
        s.add("train/grad_norm", f64::NAN, 3).unwrap();
        s.flush().unwrap();
        drop(s);
        let v = read_jsonl(&jsonl_path(d.path())).unwrap();
        assert_eq!(v.len(), 5);
        assert_eq!(v[1].value, Some(0.5));
        assert_eq!(v[4].value, None);
        assert!(std::fs::read_dir(d.path().join("tb")).unwrap().count() > 0);
        // resume at step 2: steps 2 and 3 are dropped, new ones appended
        let mut s = Scalars::open(d.path(), 2).unwrap();
        s.add("loss/total", 9.0, 2).unwrap();
        s.flush().unwrap();
        let v = read_jsonl(&jsonl_path(d.path())).unwrap();
        let steps: Vec<usize> = v.iter().map(|x| x.step).collect();
        assert_eq!(steps, vec![0, 1, 2]);
        assert_eq!(v[2].value, Some(9.0));
        // a fresh run starts empty
        drop(Scalars::open(d.path(), 0).unwrap());
        assert!(read_jsonl(&jsonl_path(d.path())).unwrap().is_empty());
    }

    #[test]
    fn resume_keeps_lines_byte_identical_and_replaces_the_file() {
        use std::os::unix::fs::MetadataExt;
        let d = tempfile::tempdir().unwrap();
        let mut s = Scalars::open(d.path(), 0).unwrap();
        // 24.121976375579834 is a value of a smoke run that serde_json's default parser reads
        // one unit in the last place away (so printing it again gives 24.12197637557983).
        let values = [
            24.121976375579834,
            0.1 + 0.2,
            1e-300,
            5e-324,
            123456789.00000001,
        ];
        for (step, v) in values.iter().enumerate() {
            s.add("loss/heatmap", *v, step).unwrap();
            s.add("train/lr", f64::INFINITY, step).unwrap();
        }
        s.flush().unwrap();
        drop(s);
        let path = jsonl_path(d.path());
        let written = std::fs::read(&path).unwrap();
        let text = String::from_utf8(written.clone()).unwrap();
        assert!(text.contains("24.121976375579834"), "{text}");
        let before = std::fs::metadata(&path).unwrap().ino();
        // the last line cut short, as by a kill during a write
        let mut cut = written.clone();
        cut.extend_from_slice(br#"{"step":5,"tag":"loss/he"#);
        std::fs::write(&path, &cut).unwrap();
        let s = Scalars::open(d.path(), 3).unwrap();
        drop(s);
        let kept = std::fs::read(&path).unwrap();
        // the first 6 lines (steps 0..3) exactly as written
        let end = written
            .iter()
            .enumerate()
            .filter(|(_, b)| **b == b'\n')
            .nth(5)
            .unwrap()
            .0;
        assert_eq!(kept, written[..=end]);
        // replaced (a new inode), not truncated in place
        assert_ne!(std::fs::metadata(&path).unwrap().ino(), before);
        // no temporary file left
        let names: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.contains(".tmp-")), "{names:?}");
        // resuming again at the same step changes nothing
        drop(Scalars::open(d.path(), 3).unwrap());
        assert_eq!(std::fs::read(&path).unwrap(), written[..=end]);
    }

    #[test]
    fn a_broken_line_before_the_last_is_an_error_naming_file_and_line() {
        let d = tempfile::tempdir().unwrap();
        let path = jsonl_path(d.path());
        let good = "{\"step\":0,\"tag\":\"loss/total\",\"value\":1.5}\n";
        std::fs::write(&path, format!("{good}{{\"step\":1,\"ta\n{good}")).unwrap();
        let e = Scalars::open(d.path(), 1).err().unwrap().to_string();
        assert!(e.contains("scalars.jsonl line 2"), "{e}");
        assert!(!e.contains('\n'), "{e}");
        // the file is left as it was
        assert!(std::fs::read_to_string(&path).unwrap().contains("\"ta\n"));
    }
}
