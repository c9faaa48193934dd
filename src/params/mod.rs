//! `npf params`: docs/parameters.md, the table of every stage parameter — its default in the
//! code, what the pipeline's steps set it to, what it does (the field's doc comment in the
//! source) and the study rows that change it — generated from the stages' own defaults, the
//! sources and `pipeline.ron`, so that it cannot drift from them (`--check` in CI).

mod source_docs;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde_json::Value;

use source_docs::{inner_type, SourceDocs};

#[derive(clap::Args)]
pub struct ParamsArgs {
    /// Change nothing; fail if the file differs from what the code and the pipeline give.
    #[arg(long)]
    check: bool,
    /// The Markdown file (default: docs/parameters.md beside the pipeline).
    #[arg(long)]
    file: Option<PathBuf>,
    #[command(flatten)]
    common: flow::cli::Common,
}

/// Where the params structs live, relative to the pipeline's folder.
const SOURCE_ROOTS: &[&str] = &["crates", "stages", "src"];

/// Rows named per study before the rest are counted.
const ROWS_NAMED: usize = 3;

pub fn run(a: ParamsArgs, registry: &flow::Registry) -> Result<i32> {
    let dir = a.common.pipeline_dir();
    let file = a.file.unwrap_or_else(|| dir.join("docs/parameters.md"));
    let spec = flow::spec::Spec::load(&a.common.pipeline)?;
    let docs = SourceDocs::read(&dir, SOURCE_ROOTS)?;
    let tables = tables(registry, &spec, &docs)?;
    let text = render(&tables);
    let undocumented: Vec<String> = tables
        .iter()
        .flat_map(|t| {
            t.rows
                .iter()
                .filter(|r| r.doc.is_empty())
                .map(|r| format!("{}.{}", t.stage, r.path))
        })
        .collect();
    if !undocumented.is_empty() {
        eprintln!(
            "{} parameters have no doc comment in the source: {}",
            undocumented.len(),
            undocumented.join(", ")
        );
    }
    let old = std::fs::read_to_string(&file).unwrap_or_default();
    if a.check {
        if old == text && undocumented.is_empty() {
            println!("{}: equals the code and the pipeline", file.display());
            return Ok(0);
        }
        if old != text {
            eprintln!(
                "{}: differs from the code and the pipeline (`npf params` rewrites it)",
                file.display()
            );
        }
        return Ok(1);
    }
    if old != text {
        std::fs::write(&file, &text).with_context(|| format!("writing {}", file.display()))?;
    }
    println!(
        "{}: {} stages, {} parameters{}",
        file.display(),
        tables.len(),
        tables.iter().map(|t| t.rows.len()).sum::<usize>(),
        if old != text { " (rewritten)" } else { "" }
    );
    Ok(if undocumented.is_empty() { 0 } else { 1 })
}

/// One stage's parameters.
struct Table {
    stage: String,
    params_type: String,
    file: Option<PathBuf>,
    rows: Vec<Row>,
    /// What the node key leaves out, at which value (`Stage::key_omits`).
    key_omits: Vec<(&'static str, Value)>,
    /// What the node key keeps of fields removed, at which value (`Stage::key_retired`).
    key_retired: Vec<(&'static str, Value)>,
}

struct Row {
    /// Dotted, from the params root: `distill.rollout.fraction`.
    path: String,
    /// None: left out of the canonical params at its default (see the doc for what it is).
    default: Option<Value>,
    doc: String,
    /// What the pipeline's steps of this stage set it to: (step, value).
    steps: Vec<(String, Value)>,
    /// The study rows that change it: study → row names.
    rows: BTreeMap<String, Vec<String>>,
}

fn tables(
    registry: &flow::Registry,
    spec: &flow::spec::Spec,
    docs: &SourceDocs,
) -> Result<Vec<Table>> {
    let stage_of_step = stage_of_step(spec);
    let plan = flow::plan::Plan::build(spec, registry)?;
    let mut out = Vec::new();
    for name in registry.names() {
        let stage = registry.get(name).expect("a registered name");
        let defaults = stage
            .normalize_params(&Value::Object(Default::default()))
            .with_context(|| format!("the defaults of stage `{name}`"))?;
        let ty = inner_type(stage.params_type()).to_string();
        let steps: Vec<&String> = stage_of_step
            .iter()
            .filter(|(_, s)| s.as_str() == name)
            .map(|(step, _)| step)
            .collect();
        // A parameter left out of the canonical params at its default (so that keys made
        // before it existed hold) is found in what a step sets, or else in the source alone.
        let mut seen = defaults.clone();
        let mut step_values = Vec::new();
        for step in &steps {
            let given = spec
                .decl
                .steps
                .get(step)
                .expect("a declared step")
                .params
                .clone();
            let given = given.unwrap_or(Value::Object(Default::default()));
            let v = stage
                .normalize_params(&given)
                .with_context(|| format!("the params of step `{step}`"))?;
            merge_missing(&mut seen, &v);
            step_values.extend(
                leaves(&given, "")
                    .into_iter()
                    .map(|(path, v)| (*step, path, v)),
            );
        }
        let mut rows = Vec::new();
        let root = find_struct(docs, &ty, &defaults);
        walk(docs, root, &seen, Some(&defaults), "", &mut rows);
        rows.sort_by(|a, b| a.path.cmp(&b.path));
        for (step, path, v) in step_values {
            if let Some(r) = rows.iter_mut().find(|r| r.path == path) {
                r.steps.push((step.to_string(), v));
            }
        }
        note_rows(spec, &plan, &steps, &mut rows);
        out.push(Table {
            stage: name.to_string(),
            params_type: ty,
            file: root.map(|s| s.file.clone()),
            rows,
            key_omits: stage.key_omits(),
            key_retired: stage.key_retired(),
        });
    }
    Ok(out)
}

/// Adds to each row the study rows whose params change it (through any of `steps`).
fn note_rows(
    spec: &flow::spec::Spec,
    plan: &flow::plan::Plan,
    steps: &[&String],
    rows: &mut [Row],
) {
    for (study, s) in spec.decl.studies.iter() {
        // The steps the study runs: a preset's setting of another study's step is not this one's.
        let runs: std::collections::BTreeSet<&str> = plan
            .study_nodes(study)
            .map(|ns| ns.iter().map(|&n| plan.node(n).step.as_str()).collect())
            .unwrap_or_default();
        let mut note = |key: &str, value: &Value, row: &str| {
            let Some((step, param)) = key.split_once('.') else {
                return;
            };
            if !steps.iter().any(|s| s.as_str() == step) || !runs.contains(step) {
                return;
            }
            for (path, _) in leaves(value, param) {
                if let Some(r) = rows.iter_mut().find(|r| r.path == path) {
                    let names = r.rows.entry(study.to_string()).or_default();
                    if !names.iter().any(|n| n == row) {
                        names.push(row.to_string());
                    }
                }
            }
        };
        // What a study or row sets through its presets counts as its own.
        let with_presets = |presets: &[String], own: &flow::spec::UniqueMap<Value>| {
            flow::presets::layered(spec, presets, own, study).unwrap_or_default()
        };
        for (k, v) in &with_presets(&s.presets, &s.params) {
            note(k, v, "");
        }
        for v in &s.variants {
            for (k, val) in &with_presets(&v.presets, &v.params) {
                note(k, val, &v.name);
            }
        }
        for sw in &s.sweeps {
            for val in &sw.values {
                note(&sw.param, val, &format!("{}={val}", sw.param));
            }
        }
    }
}

/// Step name → stage name, for the pipeline's stage steps (command steps have no struct).
fn stage_of_step(spec: &flow::spec::Spec) -> BTreeMap<String, String> {
    spec.decl
        .steps
        .iter()
        .filter(|(_, d)| d.cmd.is_none())
        .map(|(step, d)| {
            let stage = d.stage.clone().unwrap_or_else(|| step.to_string());
            (step.to_string(), stage)
        })
        .collect()
}

fn find_struct<'a>(
    docs: &'a SourceDocs,
    ty: &str,
    v: &Value,
) -> Option<&'a source_docs::StructDoc> {
    let keys: Vec<&str> = match v {
        Value::Object(o) => o.keys().map(String::as_str).collect(),
        _ => Vec::new(),
    };
    docs.find(ty, &keys)
}

/// The leaf parameters of `v` (serialised from `ty`), each with its doc.
/// The leaf parameters of `v` (serialised from `ty`), each with its doc and its default
/// (`defaults`: the code's canonical params at this level; `None` where it leaves the parameter
/// out). Fields of `ty` in neither get a row of their own, their default `None` too.
fn walk(
    docs: &SourceDocs,
    ty: Option<&source_docs::StructDoc>,
    v: &Value,
    defaults: Option<&Value>,
    prefix: &str,
    out: &mut Vec<Row>,
) {
    let Value::Object(o) = v else { return };
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    for (k, child) in o {
        let path = join(k);
        let field = ty.and_then(|t| t.fields.iter().find(|f| f.name == *k));
        let nested = field.and_then(|f| find_struct(docs, inner_type(&f.ty), child));
        let default = defaults.and_then(|d| d.get(k));
        match (child, nested) {
            (Value::Object(_), Some(s)) => walk(docs, Some(s), child, default, &path, out),
            _ => out.push(Row {
                path,
                default: default.cloned(),
                doc: field.map(|f| f.doc.clone()).unwrap_or_default(),
                steps: Vec::new(),
                rows: BTreeMap::new(),
            }),
        }
    }
    for f in ty.map(|t| t.fields.as_slice()).unwrap_or_default() {
        if !o.contains_key(&f.name) {
            out.push(Row {
                path: join(&f.name),
                default: None,
                doc: f.doc.clone(),
                steps: Vec::new(),
                rows: BTreeMap::new(),
            });
        }
    }
}

/// Adds to `into` every key of `from` it lacks, at every depth.
fn merge_missing(into: &mut Value, from: &Value) {
    let (Value::Object(a), Value::Object(b)) = (into, from) else {
        return;
    };
    for (k, v) in b {
        match a.get_mut(k) {
            Some(existing) => merge_missing(existing, v),
            None => {
                a.insert(k.clone(), v.clone());
            }
        }
    }
}

/// The leaves of a params override under `prefix` (a dotted path).
fn leaves(v: &Value, prefix: &str) -> Vec<(String, Value)> {
    match v {
        Value::Object(o) if !o.is_empty() => o
            .iter()
            .flat_map(|(k, c)| {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(c, &p)
            })
            .collect(),
        Value::Null if prefix.is_empty() => Vec::new(),
        _ => vec![(prefix.to_string(), v.clone())],
    }
}

fn render(tables: &[Table]) -> String {
    let mut s = String::new();
    s.push_str(
        "# Parameters\n\n\
         Every parameter of every stage: its default in the code, what the steps of \
         `pipeline.ron` set it to (a step's `params` are merged over the stage's defaults), what \
         it does and the study rows that change it. Generated by `npf params` from the stages' \
         defaults, the doc comments of their params structs and `pipeline.ron`; CI fails when \
         this file differs (`npf params --check`). A parameter given as `null` is off; *left out*: \
         the params as written omit it at its default, and its doc says what that default \
         is.\n",
    );
    for t in tables {
        let _ = write!(s, "\n## {}\n\n`{}`", t.stage, t.params_type);
        if let Some(f) = &t.file {
            let _ = write!(s, " ({})", f.display());
        }
        s.push_str("\n\n");
        if t.rows.is_empty() {
            s.push_str("No parameters.\n");
            continue;
        }
        key_note(
            &mut s,
            "The node key leaves out (so that keys made before these existed hold)",
            &t.key_omits,
        );
        key_note(
            &mut s,
            "The node key keeps, so that older keys hold, fields the stage no longer has (it never read them)",
            &t.key_retired,
        );
        s.push_str("| parameter | default | in the pipeline's steps | what it does | rows that change it |\n|---|---|---|---|---|\n");
        for r in &t.rows {
            let steps: Vec<String> = r
                .steps
                .iter()
                .map(|(step, v)| format!("{step}: `{}`", compact(v)))
                .collect();
            let _ = writeln!(
                s,
                "| `{}` | {} | {} | {} | {} |",
                r.path,
                r.default
                    .as_ref()
                    .map_or("left out".to_string(), |v| format!("`{}`", compact(v))),
                cell(&steps.join(", ")),
                cell(&r.doc),
                cell(&rows_cell(&r.rows)),
            );
        }
    }
    s
}

fn rows_cell(rows: &BTreeMap<String, Vec<String>>) -> String {
    rows.iter()
        .map(|(study, names)| {
            if names.iter().any(|n| n.is_empty()) {
                return format!("{study}: every row");
            }
            let shown: Vec<String> = names
                .iter()
                .take(ROWS_NAMED)
                .map(|n| format!("`{n}`"))
                .collect();
            let more = names.len().saturating_sub(ROWS_NAMED);
            if more > 0 {
                format!("{study}: {} and {more} more", shown.join(", "))
            } else {
                format!("{study}: {}", shown.join(", "))
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// JSON, with an f32 written as the shortest decimal that reads back to it (`0.1`, not the
/// The sentence `lead: `path` at `value`, …` of a key's omitted or kept fields; nothing where
/// there are none.
fn key_note(s: &mut String, lead: &str, fields: &[(&'static str, Value)]) {
    if fields.is_empty() {
        return;
    }
    let listed: Vec<String> = fields
        .iter()
        .map(|(path, v)| format!("`{path}` at `{}`", compact(v)))
        .collect();
    let _ = writeln!(s, "{lead}: {}.\n", listed.join(", "));
}

/// f64 `0.10000000149011612` serde_json gives).
fn compact(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or(f64::NAN);
            let f = x as f32;
            if f as f64 == x {
                format!("{f:?}")
            } else {
                format!("{x:?}")
            }
        }
        Value::Array(a) => format!("[{}]", a.iter().map(compact).collect::<Vec<_>>().join(",")),
        Value::Object(o) => format!(
            "{{{}}}",
            o.iter()
                .map(|(k, v)| format!("{k:?}:{}", compact(v)))
                .collect::<Vec<_>>()
                .join(",")
        ),
        _ => serde_json::to_string(v).unwrap_or_default(),
    }
}

/// A table cell: pipes escaped, never empty.
fn cell(s: &str) -> String {
    if s.is_empty() {
        "–".to_string()
    } else {
        s.replace('|', "\\|")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use std::path::Path;

    const SOURCE: &str = "pub struct P {
    /// A.
    pub a: u8,
    /// B, left out of the params at 0.
    pub b: f32,
    /// Never set by any step.
    pub d: Option<f32>,
    pub c: Q,
}
pub struct Q {
    /// X.
    pub x: u8,
}
";

    #[test]
    fn a_parameter_the_canonical_params_leave_out_is_listed_from_a_step_or_from_the_source() {
        let mut docs = SourceDocs::default();
        for s in source_docs::parse(SOURCE, Path::new("p.rs")) {
            docs.structs.entry(s.name.clone()).or_default().push(s);
        }
        let defaults = json!({"a": 1, "c": {"x": 2}});
        // A step sets b, which the code's defaults leave out.
        let mut seen = defaults.clone();
        merge_missing(&mut seen, &json!({"a": 3, "b": 0.5, "c": {"x": 2}}));
        assert_eq!(seen, json!({"a": 1, "b": 0.5, "c": {"x": 2}}));
        let mut rows = Vec::new();
        let root = docs.find("P", &["a", "c"]);
        walk(&docs, root, &seen, Some(&defaults), "", &mut rows);
        rows.sort_by(|a, b| a.path.cmp(&b.path));
        let got: Vec<(&str, Option<&Value>, &str)> = rows
            .iter()
            .map(|r| (r.path.as_str(), r.default.as_ref(), r.doc.as_str()))
            .collect();
        assert_eq!(
            got,
            [
                ("a", Some(&json!(1)), "A."),
                ("b", None, "B, left out of the params at 0."),
                ("c.x", Some(&json!(2)), "X."),
                ("d", None, "Never set by any step."),
            ]
        );
        assert_eq!(compact(&json!(0.1f32)), "0.1");
        assert_eq!(compact(&json!({"r": [0.05f32, 1]})), "{\"r\":[0.05,1]}");
    }
}
