//! Training scalars (losses, learning rate, gradient norm, ...) written twice: as tensorboard
//! events under `<run>/tb` (for the tensorboard UI) and as JSON lines in
//! `<run>/scalars.jsonl`, one `{"step": S, "tag": "loss/total", "value": V}` per line (for
//! scripts and tests; a non-finite value is written as `null`).
//!
//! On resume the JSON-lines file keeps only the lines of steps before the resume step, so a
//! run killed between two checkpoints and resumed has every step once.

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

impl Scalars {
    /// Opens the writers of `run`; JSON lines of steps `>= from_step` are dropped (0: a fresh
    /// run starts an empty file).
    pub fn open(run: &Path, from_step: usize) -> Result<Self> {
        let path = jsonl_path(run);
        let kept: Vec<Scalar> = if from_step > 0 && path.exists() {
            read_jsonl(&path)?
                .into_iter()
                .filter(|s| s.step < from_step)
                .collect()
        } else {
            Vec::new()
        };
        let f =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut s = Self {
            tb: SummaryWriter::new(run.join("tb")),
            lines: BufWriter::new(f),
            path,
        };
        for k in &kept {
            s.line(k)?;
        }
        Ok(s)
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

    /// Flushes both files (call at checkpoints and at the end).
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
}
