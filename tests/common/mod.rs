//! A copy of the project in a temporary folder, and `npf` run in it: what the binary's
//! integration tests share.
// Each test binary compiles this module and uses part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// Copies the pipeline, its lock, the scenes and the scripts into a fresh folder named `tag`.
pub fn copy_project(tag: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("npf-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["pipeline.ron", "pipeline.lock"] {
        std::fs::copy(root.join(f), dir.join(f)).unwrap();
    }
    for d in ["scenes", "scripts"] {
        copy_tree(&root.join(d), &dir.join(d));
    }
    dir
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

pub fn npf(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_npf"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap()
}

/// Runs `npf ARGS` in `dir` and panics with its stderr unless it succeeds.
pub fn npf_ok(dir: &Path, args: &[&str]) -> std::process::Output {
    let out = npf(dir, args);
    assert!(
        out.status.success(),
        "npf {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The path of output `rel` of `node` (from `npf show --path`).
pub fn output_path(dir: &Path, node: &str, rel: &str) -> PathBuf {
    let listing = String::from_utf8(npf_ok(dir, &["show", node, "--path"]).stdout).unwrap();
    let line = listing
        .lines()
        .find(|l| l.split_whitespace().next() == Some(rel))
        .unwrap_or_else(|| panic!("{node} has no {rel}: {listing}"));
    // `show` prints paths as the store names them (relative to the project when it is).
    dir.join(line.split_whitespace().nth(1).unwrap())
}
