//! The code's shape, checked: no import circles among the modules of `stages` and
//! `crates/field`, and no stage of `stages` uses another stage (they share only the artifact
//! layer and the helper modules). A module's imports are the `crate::NAME` paths in its files.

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
