//! The project speaks of itself: no text file in the repository says how the work on it was
//! organised (the word built below, in any case, as a whole word), and the README stays a
//! product page of at most 250 lines (dated figures and history live in docs/benchmarks.md).

use std::path::{Path, PathBuf};

/// Directories that hold no project text: build outputs, VCS data, local runs and datasets.
const SKIP_DIRS: [&str; 9] = [
    "target",
    ".git",
    "runs",
    "data",
    "cache",
    "corpus",
    "artifacts",
    "__pycache__",
    "notes",
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn text_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        let Ok(ft) = e.file_type() else { continue };
        if ft.is_dir() {
            let hidden = name.starts_with('.') && name != ".ci";
            if !hidden && !SKIP_DIRS.contains(&name.as_str()) && !name.ends_with("venv") {
                text_files(&p, out);
            }
        } else if ft.is_file() && name != "Cargo.lock" {
            out.push(p);
        }
    }
}

/// Whole-word, case-insensitive occurrences of `word` in `text`, as (line number, line).
fn whole_word_hits(text: &str, word: &str) -> Vec<(usize, String)> {
    let mut hits = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let lower = line.to_ascii_lowercase();
        let bytes = lower.as_bytes();
        let mut from = 0;
        while let Some(k) = lower[from..].find(word) {
            let a = from + k;
            let b = a + word.len();
            let word_char = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
            let before = a == 0 || !word_char(bytes[a - 1]);
            // The plural (an "s" after it) is the same word; any other continuation is another word.
            let after = b >= bytes.len() || !word_char(bytes[b]) || lower[b..].starts_with("s");
            if before && after {
                hits.push((i + 1, line.trim().to_string()));
                break;
            }
            from = b;
        }
    }
    hits
}

#[test]
fn the_word_finder_sees_whole_words_only() {
    let w = ["ses", "sion"].concat();
    let text = format!("a {w}.\nthe {w}s of\n{w}al\npos{w}\nnothing\nSESSION start");
    let lines: Vec<usize> = whole_word_hits(&text, &w).iter().map(|h| h.0).collect();
    assert_eq!(lines, vec![1, 2, 6]);
}

#[test]
fn no_text_says_how_the_work_was_organised() {
    let word = ["ses", "sion"].concat();
    let mut files = Vec::new();
    text_files(&root(), &mut files);
    assert!(files.len() > 100, "walked only {} files", files.len());
    let mut found = Vec::new();
    for f in &files {
        let Ok(bytes) = std::fs::read(f) else {
            continue;
        };
        let Ok(text) = std::str::from_utf8(&bytes) else {
            continue; // binary fixture
        };
        for (n, line) in whole_word_hits(text, &word) {
            let rel = f.strip_prefix(root()).unwrap_or(f).display().to_string();
            found.push(format!("{rel}:{n}: {line}"));
        }
    }
    assert!(
        found.is_empty(),
        "name commits, dates and CPUs instead:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_readme_is_a_product_page() {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let n = readme.lines().count();
    assert!(n <= 250, "README.md has {n} lines (at most 250)");
    let mut blocks = readme.split("```");
    let first_block = blocks.nth(1).expect("the README opens with a code block");
    assert!(
        first_block.contains("reproduce experiments/smoke.toml")
            && first_block.contains("cargo test --release --workspace"),
        "the README's first code block must hold the main job and the test command"
    );
}
