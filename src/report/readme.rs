//! `npf readme [--check]`: the figures a Markdown file quotes from the reports, generated.
//!
//! A file marks each generated table with `<!-- generated: NAME -->` … `<!-- end generated -->`;
//! the table between is rebuilt from the committed rows (`reports/STUDY/results.jsonl` beside the
//! pipeline), so that a quoted figure cannot drift from the report it quotes. `--check` changes
//! nothing and fails, naming the table and the first line that differs, when the file's copy is
//! not what the rows give (CI runs it).

use std::fmt::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::Value;

use stages::artifacts::{Method, Planner, Protocol};

use super::{cell, paper};

#[derive(Args)]
pub struct ReadmeArgs {
    /// Change nothing; fail if a generated table differs from what the reports give.
    #[arg(long)]
    check: bool,
    /// The Markdown file (default: README.md beside the pipeline).
    #[arg(long)]
    file: Option<PathBuf>,
    /// Where the reports are (default: reports/ beside the pipeline).
    #[arg(long)]
    reports: Option<PathBuf>,
    #[command(flatten)]
    common: flow::cli::Common,
}

/// The tables a file may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Table {
    /// The paper's two scenes, every method, both protocols, the paper's values in brackets.
    PaperScenes,
    /// SR_CF / SR executed per scene of the [`STUDIES`], every method.
    Executed,
    /// The navigation field with and without the planner's rescues, planning-only.
    FieldAlone,
    /// The 200-start probe of [`PROBE_STUDY`] per scene and distillation seed, both planners.
    Probe,
}

/// The studies whose scenes the executed and field-alone tables list, in order.
const STUDIES: [&str; 6] = ["main", "generalise", "heldout", "unseen", "fresh", "arm"];

/// The study of the probe table: the default's 200-start probe on every scene, seeds 0–2.
const PROBE_STUDY: &str = "steep";

/// The probe table's seeds: its rows `main` and `field_alone` are seed 0, `seed=K`… seed K.
const PROBE_SEEDS: [u32; 3] = [0, 1, 2];

const TABLES: [(&str, Table); 4] = [
    ("paper-scenes", Table::PaperScenes),
    ("executed", Table::Executed),
    ("field-alone", Table::FieldAlone),
    ("probe", Table::Probe),
];
const BEGIN: &str = "<!-- generated: ";
const END: &str = "<!-- end generated -->";

pub fn run(a: ReadmeArgs) -> Result<i32> {
    let dir = a.common.pipeline_dir();
    let file = a.file.unwrap_or_else(|| dir.join("README.md"));
    let reports = a.reports.unwrap_or_else(|| dir.join("reports"));
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let rows = Rows::load(&reports)?;
    let (fresh, diffs) = regenerate(&text, &rows, &file)?;
    if a.check {
        for d in &diffs {
            eprintln!("{d}");
        }
        if diffs.is_empty() {
            println!(
                "{}: every generated table equals the reports",
                file.display()
            );
            return Ok(0);
        }
        eprintln!(
            "{}: {} generated table(s) differ from the reports (`npf readme` rewrites them)",
            file.display(),
            diffs.len()
        );
        return Ok(1);
    }
    if !diffs.is_empty() {
        std::fs::write(&file, fresh).with_context(|| format!("writing {}", file.display()))?;
    }
    println!(
        "{}: {} generated table(s) rewritten",
        file.display(),
        diffs.len()
    );
    Ok(0)
}

/// The text with every generated table rebuilt, and one line per table that changed.
fn regenerate(text: &str, rows: &Rows, file: &Path) -> Result<(String, Vec<String>)> {
    let mut out = String::new();
    let mut diffs = Vec::new();
    let mut lines = text.split_inclusive('\n').enumerate();
    while let Some((i, line)) = lines.next() {
        out.push_str(line);
        let Some(rest) = line.trim().strip_prefix(BEGIN) else {
            continue;
        };
        let name = rest.trim_end_matches("-->").trim();
        let Some(&(_, table)) = TABLES.iter().find(|(n, _)| *n == name) else {
            let names: Vec<&str> = TABLES.iter().map(|t| t.0).collect();
            bail!(
                "{}:{}: no generated table `{name}` (tables: {})",
                file.display(),
                i + 1,
                names.join(", ")
            );
        };
        let mut old = String::new();
        let mut closed = false;
        for (_, l) in lines.by_ref() {
            if l.trim() == END {
                closed = true;
                let new = render(table, rows)?;
                if let Some(d) = first_difference(&old, &new) {
                    diffs.push(format!(
                        "{}:{}: table `{name}` differs from the reports: {d}",
                        file.display(),
                        i + 1
                    ));
                }
                out.push_str(&new);
                out.push_str(l);
                break;
            }
            old.push_str(l);
        }
        if !closed {
            bail!(
                "{}:{}: table `{name}` has no `{END}`",
                file.display(),
                i + 1
            );
        }
    }
    Ok((out, diffs))
}

fn first_difference(old: &str, new: &str) -> Option<String> {
    let (o, n): (Vec<&str>, Vec<&str>) = (old.lines().collect(), new.lines().collect());
    (0..o.len().max(n.len())).find_map(|k| {
        let (a, b) = (o.get(k).copied(), n.get(k).copied());
        (a != b).then(|| {
            format!(
                "line {} of the table is `{}`, the reports give `{}`",
                k + 1,
                a.unwrap_or("(none)"),
                b.unwrap_or("(none)")
            )
        })
    })
}

/// Every committed row of the studies the tables draw on.
struct Rows(Vec<Value>);

impl Rows {
    fn load(reports: &Path) -> Result<Rows> {
        let mut rows = Vec::new();
        for study in STUDIES.into_iter().chain([PROBE_STUDY]) {
            let path = reports.join(study).join("results.jsonl");
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?;
            for (i, l) in text.lines().enumerate() {
                rows.push(
                    serde_json::from_str(l)
                        .with_context(|| format!("{}:{}", path.display(), i + 1))?,
                );
            }
        }
        Ok(Rows(rows))
    }

    /// The row of (scene, method, protocol, variant) among the [`STUDIES`], if the reports
    /// have it.
    fn get(
        &self,
        scene: &str,
        method: Method,
        protocol: Protocol,
        variant: &str,
    ) -> Option<&Value> {
        self.get_in(STUDIES.as_slice(), scene, method, protocol, variant)
    }

    /// The row of (scene, method, protocol, variant) in one of `studies`.
    fn get_in(
        &self,
        studies: &[&str],
        scene: &str,
        method: Method,
        protocol: Protocol,
        variant: &str,
    ) -> Option<&Value> {
        self.0.iter().find(|r| {
            studies.iter().any(|s| r["study"] == *s)
                && r["scene"] == scene
                && r["method"] == method.as_str()
                && r["protocol"] == protocol.to_string().as_str()
                && r["variant"] == variant
        })
    }

    /// The scenes of `study`, in the order its rows have them.
    fn scenes(&self, study: &str) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for r in self.0.iter().filter(|r| r["study"] == study) {
            if let Some(s) = r["scene"].as_str() {
                if !out.iter().any(|o| o == s) {
                    out.push(s.to_string());
                }
            }
        }
        out
    }
}

fn pct(r: &Value, field: &str) -> String {
    r[field]
        .as_f64()
        .map_or("–".into(), |v| format!("{:.0}", v * 100.0))
}

/// A share of 200 starts in per cent: to its half point, without a trailing `.0`.
fn pct_half(r: &Value, field: &str) -> String {
    r[field].as_f64().map_or("–".into(), |v| {
        let p = format!("{:.1}", v * 100.0);
        match p.strip_suffix(".0") {
            Some(whole) => whole.to_string(),
            None => p,
        }
    })
}

fn num(r: &Value, field: &str, scale: f64, digits: usize) -> String {
    r[field]
        .as_f64()
        .map_or("–".into(), |v| format!("{:.*}", digits, v * scale))
}

fn render(table: Table, rows: &Rows) -> Result<String> {
    Ok(match table {
        Table::PaperScenes => paper_scenes(rows),
        Table::Executed => executed(rows),
        Table::FieldAlone => field_alone(rows),
        Table::Probe => probe(rows),
    })
}

/// The paper's two scenes: its four methods and the whole arm, both protocols.
fn paper_scenes(rows: &Rows) -> String {
    let mut s = String::new();
    s.push_str("| scene | method | protocol | **SR_CF** | SR alone | SR | CF_GT | clearance (cm) | OE (°) |\n|---|---|---|---|---|---|---|---|---|\n");
    for scene in ["book", "orange8"] {
        for protocol in [Protocol::Executed, Protocol::Planning] {
            // The paper's four methods and the whole arm; the joint-space baselines
            // are in the executed table.
            let methods = Method::ALL
                .into_iter()
                .filter(|m| m.planner() != Planner::RrtArm);
            for method in methods {
                let Some(r) = rows.get(scene, method, protocol, "main") else {
                    continue;
                };
                let p = |m: &str| match protocol {
                    Protocol::Executed => paper::executed(scene, method, m),
                    Protocol::Planning => paper::planning(scene, method, m),
                };
                let name = method.title();
                let _ = writeln!(
                    s,
                    "| {scene} | {name} | {protocol} | **{}** | {} | {} | {} | {} | {} |",
                    pct(r, "sr_cf"),
                    pct(r, "sr_alone"),
                    cell(pct(r, "sr"), p("SR")),
                    cell(pct(r, "cf_gt"), p("CFGT")),
                    num(r, "clearance_m", 100.0, 1),
                    cell(num(r, "oe_deg", 1.0, 1), p("OE")),
                );
            }
        }
    }
    s
}

/// SR_CF / SR executed per scene of the [`STUDIES`], every method.
fn executed(rows: &Rows) -> String {
    let mut s = String::new();
    s.push_str("| scene (study) |");
    for method in Method::ALL {
        let _ = write!(s, " {} |", method.title());
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(Method::ALL.len()));
    s.push('\n');
    for study in STUDIES {
        for scene in rows.scenes(study) {
            let _ = write!(s, "| {scene} ({study}) |");
            for method in Method::ALL {
                let cell = rows
                    .get(&scene, method, Protocol::Executed, "main")
                    .map_or("–".into(), |r| {
                        format!("**{}** / {}", pct(r, "sr_cf"), pct(r, "sr"))
                    });
                let _ = write!(s, " {cell} |");
            }
            s.push('\n');
        }
    }
    s
}

/// The navigation field with its rescues and alone, planning-only, per scene.
fn field_alone(rows: &Rows) -> String {
    let mut s = String::new();
    s.push_str("| scene (study) | method | default: **SR_CF** / SR alone / stall / stall before escapes | `field_alone`: **SR_CF** / stall |\n|---|---|---|---|\n");
    for study in STUDIES {
        for scene in rows.scenes(study) {
            for method in [Method::NpfNav, Method::NpfArm] {
                let (Some(d), Some(a)) = (
                    rows.get(&scene, method, Protocol::Planning, "main"),
                    rows.get(&scene, method, Protocol::Planning, "field_alone"),
                ) else {
                    continue;
                };
                let _ = writeln!(
                    s,
                    "| {scene} ({study}) | {method} | **{}** / {} / {} / {} | **{}** / {} |",
                    pct(d, "sr_cf"),
                    pct(d, "sr_alone"),
                    pct(d, "stall"),
                    pct(d, "stall_first"),
                    pct(a, "sr_cf"),
                    pct(a, "stall"),
                );
            }
        }
    }
    s
}

/// The default's probe per scene: SR_CF / SR alone by the default planner and SR_CF / stall
/// by the plain descent (`field_alone`), one column pair per distillation seed.
fn probe(rows: &Rows) -> String {
    let mut s = String::from("| scene |");
    for seed in PROBE_SEEDS {
        let _ = write!(
            s,
            " seed {seed}: default **SR_CF** / SR alone | `field_alone` **SR_CF** / stall |"
        );
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(2 * PROBE_SEEDS.len()));
    s.push('\n');
    let study = [PROBE_STUDY];
    for scene in rows.scenes(PROBE_STUDY) {
        let _ = write!(s, "| {scene} |");
        for seed in PROBE_SEEDS {
            let (default, alone) = match seed {
                0 => ("main".to_string(), "field_alone".to_string()),
                k => (format!("seed={k}"), format!("seed={k},field_alone")),
            };
            let get = |v: &str| rows.get_in(&study, &scene, Method::NpfNav, Protocol::Planning, v);
            let cell = |r: Option<&Value>, second: &str| {
                r.map_or("–".into(), |r| {
                    format!("**{}** / {}", pct_half(r, "sr_cf"), pct_half(r, second))
                })
            };
            let _ = write!(
                s,
                " {} | {} |",
                cell(get(&default), "sr_alone"),
                cell(get(&alone), "stall")
            );
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Rows {
        let row = |scene: &str, variant: &str, sr_cf: f64| {
            serde_json::json!({"study": "main", "scene": scene, "method": "npf_nav",
                "protocol": "planning", "variant": variant, "sr_cf": sr_cf, "sr": 1.0,
                "sr_alone": sr_cf, "stall": 0.0, "stall_first": 0.5})
        };
        Rows(vec![
            row("book", "main", 1.0),
            row("book", "field_alone", 0.5),
        ])
    }

    #[test]
    fn a_table_is_rebuilt_from_the_rows_and_a_planted_wrong_figure_is_named() {
        let table = render(Table::FieldAlone, &rows()).unwrap();
        assert!(
            table.contains("| book (main) | npf_nav | **100** / 100 / 0 / 50 | **50** / 0 |"),
            "{table}"
        );
        let good = format!(
            "intro\n<!-- generated: field-alone -->\n{table}<!-- end generated -->\nafter\n"
        );
        let (same, diffs) = regenerate(&good, &rows(), Path::new("R.md")).unwrap();
        assert!(diffs.is_empty() && same == good, "{diffs:?}");
        let planted = good.replace("**50** / 0", "**95** / 0");
        let (fixed, diffs) = regenerate(&planted, &rows(), Path::new("R.md")).unwrap();
        assert_eq!(fixed, good);
        let [d] = &diffs[..] else { panic!("{diffs:?}") };
        assert!(
            d.starts_with("R.md:2: table `field-alone`")
                && d.contains("**95**")
                && d.contains("**50**"),
            "{d}"
        );
    }

    #[test]
    fn the_probe_table_gives_each_seed_its_columns_to_the_half_point_and_a_missing_row_a_dash() {
        let row = |study: &str, variant: &str, sr_cf: f64, stall: f64| {
            serde_json::json!({"study": study, "scene": "wall", "method": "npf_nav",
                "protocol": "planning", "variant": variant, "sr_cf": sr_cf, "sr_alone": sr_cf,
                "stall": stall})
        };
        let rows = Rows(vec![
            // The same name in another study is not the probe's.
            row("main", "main", 0.0, 1.0),
            row(PROBE_STUDY, "main", 1.0, 0.0),
            row(PROBE_STUDY, "field_alone", 0.985, 0.015),
            row(PROBE_STUDY, "seed=1", 0.97, 0.0),
            row(PROBE_STUDY, "seed=1,field_alone", 0.955, 0.045),
            row(PROBE_STUDY, "seed=2,field_alone", 0.5, 0.5),
        ]);
        let table = render(Table::Probe, &rows).unwrap();
        assert!(
            table.contains(
                "| wall | **100** / 100 | **98.5** / 1.5 | **97** / 97 | **95.5** / 4.5 | – | **50** / 50 |"
            ),
            "{table}"
        );
        assert_eq!(table.lines().count(), 3, "{table}");
    }

    #[test]
    fn an_unknown_or_unclosed_table_is_an_error_naming_the_line() {
        let e = regenerate("a\n<!-- generated: nope -->\n", &rows(), Path::new("R.md"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("R.md:2") && e.contains("`nope`") && e.contains("field-alone"),
            "{e}"
        );
        let e = regenerate(
            "<!-- generated: executed -->\n| x |\n",
            &rows(),
            Path::new("R.md"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("R.md:1") && e.contains("no `<!-- end generated -->`"),
            "{e}"
        );
    }
}
