//! The code's shape, checked: no import circles among the modules of `stages` and
//! `crates/field`, no stage of `stages` uses another stage (they share only the artifact
//! layer and the helper modules), no function outside tests over 80 lines, and no artifact's
//! file name spelled outside the artifact layer. A module's imports are the `crate::NAME`
//! paths in its files.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module name → the modules of the same crate its source names (`crate::NAME`), and whether
/// it is a stage (`impl TypedStage for`). A folder module counts as one, named by its folder.
fn modules(src: &Path) -> BTreeMap<String, (BTreeSet<String>, bool)> {
    let mut out: BTreeMap<String, (BTreeSet<String>, bool)> = BTreeMap::new();
    let mut add = |name: String, text: &str| {
        let e = out.entry(name.clone()).or_default();
        e.1 |= text.contains("impl TypedStage for");
        let mut rest = text;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let used: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !used.is_empty() && used != name {
                e.0.insert(used);
            }
        }
    };
    for entry in std::fs::read_dir(src).expect("a source folder") {
        let path = entry.expect("an entry").path();
        let stem = path.file_stem().unwrap().to_string_lossy().to_string();
        if path.is_dir() {
            for f in std::fs::read_dir(&path).unwrap() {
                let f = f.unwrap().path();
                if f.extension().is_some_and(|e| e == "rs") {
                    add(stem.clone(), &std::fs::read_to_string(&f).unwrap());
                }
            }
        } else if path.extension().is_some_and(|e| e == "rs") && stem != "lib" {
            add(stem, &std::fs::read_to_string(&path).unwrap());
        }
    }
    out
}

/// A circle of imports, if there is one, as the modules along it.
fn circle(graph: &BTreeMap<String, (BTreeSet<String>, bool)>) -> Option<Vec<String>> {
    fn visit(
        m: &str,
        graph: &BTreeMap<String, (BTreeSet<String>, bool)>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut c = path[i..].to_vec();
            c.push(m.to_string());
            return Some(c);
        }
        if !done.insert(m.to_string()) {
            return None;
        }
        path.push(m.to_string());
        for next in graph.get(m).map(|e| &e.0).into_iter().flatten() {
            if graph.contains_key(next) {
                if let Some(c) = visit(next, graph, path, done) {
                    return Some(c);
                }
            }
        }
        path.pop();
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|m| visit(m, graph, &mut Vec::new(), &mut done))
}

#[test]
fn the_circle_finder_finds_a_hand_made_circle_and_none_in_a_chain() {
    let g = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, (BTreeSet<String>, bool)> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().0.insert(b.to_string());
            g.entry(b.to_string()).or_default();
        }
        g
    };
    assert_eq!(circle(&g(&[("a", "b"), ("b", "c")])), None);
    let c = circle(&g(&[("a", "b"), ("b", "c"), ("c", "a")])).expect("a circle");
    assert_eq!(c.first(), c.last());
    assert_eq!(c.len(), 4);
}

#[test]
fn no_module_of_stages_or_field_imports_one_that_imports_it_back() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for src in ["stages/src", "crates/field/src"] {
        let graph = modules(&root.join(src));
        assert!(graph.len() > 5, "{src}: {} modules", graph.len());
        assert_eq!(circle(&graph), None, "{src}: an import circle");
    }
}

#[test]
fn no_stage_uses_another_stage() {
    let graph = modules(&Path::new(env!("CARGO_MANIFEST_DIR")).join("stages/src"));
    let stages: BTreeSet<&String> = graph.iter().filter(|(_, e)| e.1).map(|(m, _)| m).collect();
    assert!(stages.len() > 15, "{stages:?}");
    let crossings: Vec<String> = graph
        .iter()
        .flat_map(|(m, (uses, _))| {
            uses.iter()
                .filter(|u| stages.contains(u))
                .map(move |u| format!("`{m}` uses the stage `{u}`"))
        })
        .collect();
    assert!(
        crossings.is_empty(),
        "{}: share it through `artifacts` or a helper module",
        crossings.join("; ")
    );
}

/// The longest a function outside tests may be, in lines (signature to closing brace).
const MAX_FN_LINES: usize = 80;

/// `text` with its comments, string literals and character literals blanked (newlines kept),
/// so that their braces and semicolons do not count.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = b.to_vec();
    let blank = |out: &mut Vec<u8>, from: usize, to: usize| {
        for c in &mut out[from..to.min(b.len())] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    let mut i = 0;
    while i < b.len() {
        let rest = &text[i..];
        let ident_before = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        if rest.starts_with("//") {
            let end = rest.find('\n').map_or(b.len(), |e| i + e);
            blank(&mut out, i, end);
            i = end;
        } else if let Some(inner) = rest.strip_prefix("/*") {
            let end = inner.find("*/").map_or(b.len(), |e| i + 2 + e + 2);
            blank(&mut out, i, end);
            i = end;
        } else if !ident_before
            && (rest.starts_with("r#") || rest.starts_with("r\"") || rest.starts_with("br"))
        {
            // A raw string: r"…", r#"…"#, br"…".
            let start = rest.find('r').unwrap() + 1;
            let hashes = rest[start..].bytes().take_while(|&c| c == b'#').count();
            if rest[start + hashes..].starts_with('"') {
                let close = format!("\"{}", "#".repeat(hashes));
                let body = start + hashes + 1;
                let end = rest[body..]
                    .find(&close)
                    .map_or(b.len(), |e| i + body + e + close.len());
                blank(&mut out, i, end);
                i = end;
            } else {
                i += 1;
            }
        } else if b[i] == b'"' {
            let mut j = i + 1;
            while j < b.len() && b[j] != b'"' {
                j += if b[j] == b'\\' { 2 } else { 1 };
            }
            blank(&mut out, i, j + 1);
            i = j + 1;
        } else if b[i] == b'\'' {
            // A character literal ('x', '\n', '\u{7f}'); a lifetime ('a) has no closing quote.
            let len = if rest[1..].starts_with('\\') {
                // The escaped character may itself be a quote ('\'').
                rest.get(3..).and_then(|r| r.find('\'')).map(|e| e + 4)
            } else {
                rest[1..].chars().next().and_then(|c| {
                    let after = 1 + c.len_utf8();
                    rest[after..].starts_with('\'').then_some(after + 1)
                })
            };
            match len {
                Some(n) if n <= 12 => {
                    blank(&mut out, i, i + n);
                    i += n;
                }
                _ => i += 1,
            }
        } else {
            i += rest.chars().next().map_or(1, char::len_utf8);
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// (name, first line, lines) of every function with a body in `text` before its
/// `#[cfg(test)]` module.
fn function_lengths(text: &str) -> Vec<(String, usize, usize)> {
    let code = code_only(text);
    let lines: Vec<&str> = code.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let l = lines[i].trim_start();
        if l.starts_with("#[cfg(test)]") {
            break;
        }
        let mut words = l.split_whitespace().skip_while(|w| {
            w.starts_with("pub") || ["const", "async", "unsafe", "extern"].contains(w)
        });
        let (Some("fn"), Some(name)) = (words.next(), words.next()) else {
            i += 1;
            continue;
        };
        let name: String = name
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        // To the brace that closes the body; a `;` before the body (outside brackets) ends a
        // declaration without one.
        let (mut depth, mut open, mut brackets) = (0i64, false, 0i64);
        let mut j = i;
        'scan: while j < lines.len() {
            for c in lines[j].chars() {
                match c {
                    '(' | '[' => brackets += 1,
                    ')' | ']' => brackets -= 1,
                    '{' => {
                        depth += 1;
                        open = true;
                    }
                    '}' => depth -= 1,
                    ';' if !open && brackets == 0 => break 'scan,
                    _ => {}
                }
                if open && depth == 0 {
                    break 'scan;
                }
            }
            j += 1;
        }
        if open {
            out.push((name, i + 1, j - i + 1));
        }
        i = j + 1;
    }
    out
}

#[test]
fn the_function_measure_counts_bodies_and_not_braces_in_strings_comments_or_declarations() {
    let src = "fn a(x: [u8; 3]) -> u8 {\n    let s = \"{ } }\"; // }\n    let c = ['{', '\\'', '\\u{7d}'];\n    x[0]\n}\n\ntrait T {\n    fn b(&self);\n    fn c<'a>(&'a self) -> &'a str {\n        r#\"}\"#\n    }\n}\n#[cfg(test)]\nfn d() {}\n";
    assert_eq!(
        function_lengths(src),
        vec![("a".to_string(), 1, 5), ("c".to_string(), 9, 3)]
    );
}

#[test]
fn no_function_outside_tests_is_over_80_lines() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut dirs = vec![root.join("src"), root.join("stages/src")];
    for c in std::fs::read_dir(root.join("crates")).unwrap() {
        dirs.push(c.unwrap().path().join("src"));
    }
    let files = rust_files(dirs);
    assert!(files.len() > 50, "{} source files", files.len());
    let mut long = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (name, line, n) in function_lengths(&text) {
            if n > MAX_FN_LINES {
                let rel = f.strip_prefix(root).unwrap().display();
                long.push(format!("{rel}:{line} `{name}` ({n} lines)"));
            }
        }
    }
    assert!(
        long.is_empty(),
        "functions over {MAX_FN_LINES} lines (split them by what they do): {}",
        long.join(", ")
    );
}

/// Every `.rs` file below `dirs`.
fn rust_files(mut dirs: Vec<std::path::PathBuf>) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|e| e == "rs") {
                files.push(p);
            }
        }
    }
    files
}

/// The artifact file names `stages/src/artifacts/mod.rs` declares (`pub const X: &str = "…";`).
fn artifact_names(root: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(root.join("stages/src/artifacts/mod.rs")).unwrap();
    text.lines()
        .filter_map(|l| l.trim().strip_prefix("pub const "))
        .filter(|l| l.contains(": &str = \""))
        .filter_map(|l| l.split('"').nth(1).map(str::to_string))
        .collect()
}

#[test]
fn every_artifact_file_name_is_written_in_the_artifact_layer_alone() {
    // A stage, the report, the view or a query that spelled a name itself could drift from the
    // file its producer writes; outside `artifacts` only its constants name them.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let names = artifact_names(root);
    assert!(names.len() > 25, "{names:?}");
    let artifacts = root.join("stages/src/artifacts");
    let files = rust_files(vec![root.join("src"), root.join("stages/src")]);
    let mut spelled = Vec::new();
    for f in files.iter().filter(|f| !f.starts_with(&artifacts)) {
        let text = std::fs::read_to_string(f).unwrap();
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for n in &names {
            // A folder's files (`images/*.png`) by their folder, however the rest is spelled.
            let spelling = match n.rfind('/') {
                Some(i) => format!("\"{}", &n[..=i]),
                None => format!("\"{n}\""),
            };
            if code.contains(&spelling) {
                let rel = f.strip_prefix(root).unwrap().display();
                spelled.push(format!("{rel}: {spelling}"));
            }
        }
    }
    assert!(
        spelled.is_empty(),
        "name them by `stages::artifacts`' constants: {}",
        spelled.join(", ")
    );
}
