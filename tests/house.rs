//! The shape of the house (docs/architecture.md): no two sibling files of a library crate name
//! each other's items, as `tools/import_loops.py` finds them. The check is run on the tree and,
//! so that it can be seen to fail, on a crate written with such a loop.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `tools/import_loops.py` as it lies in `tree`, on `crates` (none: its default, the
/// library crates); exit status and stdout.
fn import_loops(tree: &Path, crates: &[&str]) -> (i32, String) {
    let out = Command::new("python3")
        .arg(tree.join("tools/import_loops.py"))
        .args(crates)
        .output()
        .expect("python3 on PATH (tools/ holds the Python reference scripts)");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

#[test]
fn the_library_crates_have_no_sibling_import_loop() {
    let (code, out) = import_loops(&root(), &[]);
    assert_eq!(code, 0, "tools/import_loops.py:\n{out}");
    assert!(out.contains("0 sibling loops"), "{out}");
}

#[test]
fn the_loop_finder_sees_a_sibling_loop() {
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("tools")).unwrap();
    std::fs::copy(
        root().join("tools/import_loops.py"),
        d.path().join("tools/import_loops.py"),
    )
    .unwrap();
    let src = d.path().join("looped/src");
    std::fs::create_dir_all(&src).unwrap();
    std::fs::write(src.join("lib.rs"), "pub mod a;\npub mod b;\npub mod c;\n").unwrap();
    std::fs::write(
        src.join("a.rs"),
        "use crate::b::B;\npub struct A;\npub fn f(_: B) {}\n",
    )
    .unwrap();
    std::fs::write(
        src.join("b.rs"),
        "pub struct B;\npub fn g(_: super::a::A) {}\n",
    )
    .unwrap();
    // c names b, b never names c: no loop.
    std::fs::write(src.join("c.rs"), "pub fn h(_: crate::b::B) {}\n").unwrap();
    let (code, out) = import_loops(d.path(), &["looped"]);
    assert_eq!(code, 1, "{out}");
    let loops: Vec<&str> = out.lines().filter(|l| l.starts_with("sibling")).collect();
    assert_eq!(
        loops,
        ["sibling: looped/src/a.rs <-> looped/src/b.rs"],
        "{out}"
    );
    assert!(out.contains("1 sibling loops"), "{out}");
}
