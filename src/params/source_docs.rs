//! The doc comments of struct fields, read from the workspace's Rust sources: the `///` lines
//! above each `pub name: Type,` of a `pub struct Name {`. The sources follow rustfmt's layout
//! (one field per line, attributes on their own lines), which is all this reads.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

#[derive(Debug, Clone, PartialEq)]
pub struct FieldDoc {
    /// The name serde gives it (`rename = "…"` honoured).
    pub name: String,
    /// The Rust type as written.
    pub ty: String,
    /// Its `///` lines joined (empty when it has none).
    pub doc: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StructDoc {
    pub name: String,
    pub file: PathBuf,
    pub fields: Vec<FieldDoc>,
}

/// Every documented struct of the sources under `roots`, by name (a name may be defined more
/// than once, in different crates).
#[derive(Debug, Default)]
pub struct SourceDocs {
    pub structs: BTreeMap<String, Vec<StructDoc>>,
}

impl SourceDocs {
    pub fn read(base: &Path, roots: &[&str]) -> Result<SourceDocs> {
        let mut files = Vec::new();
        for r in roots {
            collect_rs(&base.join(r), &mut files)?;
        }
        files.sort();
        let mut docs = SourceDocs::default();
        for f in files {
            let text =
                std::fs::read_to_string(&f).with_context(|| format!("reading {}", f.display()))?;
            let rel = f.strip_prefix(base).unwrap_or(&f).to_path_buf();
            for s in parse(&text, &rel) {
                docs.structs.entry(s.name.clone()).or_default().push(s);
            }
        }
        Ok(docs)
    }

    /// The struct `name` that has a field of every one of `keys` (the one a JSON object of
    /// those keys was serialised from), if there is exactly such a one or a first.
    pub fn find(&self, name: &str, keys: &[&str]) -> Option<&StructDoc> {
        self.structs
            .get(name)?
            .iter()
            .find(|s| keys.iter().all(|k| s.fields.iter().any(|f| f.name == *k)))
    }
}

fn collect_rs(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() {
            if p.file_name().is_some_and(|n| n != "target") {
                collect_rs(&p, out)?;
            }
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
    Ok(())
}

/// The structs with named fields in one source file.
pub fn parse(text: &str, file: &Path) -> Vec<StructDoc> {
    let mut out = Vec::new();
    let mut lines = text.lines();
    while let Some(line) = lines.next() {
        let t = line.trim();
        let Some(rest) = t.strip_prefix("pub struct ") else {
            continue;
        };
        if !t.ends_with('{') {
            continue;
        }
        let name: String = rest
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let mut fields: Vec<FieldDoc> = Vec::new();
        let mut doc: Vec<String> = Vec::new();
        let mut rename: Option<String> = None;
        for line in lines.by_ref() {
            let t = line.trim();
            if t.starts_with('}') {
                break;
            }
            if let Some(d) = t.strip_prefix("///") {
                doc.push(d.trim().to_string());
            } else if t.starts_with("#[") {
                if let Some(r) = serde_rename(t) {
                    rename = Some(r);
                }
            } else if let Some((field, ty)) = field_line(t) {
                fields.push(FieldDoc {
                    name: rename.take().unwrap_or(field),
                    ty,
                    doc: doc.join(" "),
                });
                doc.clear();
            } else if !t.starts_with("//") {
                doc.clear();
            }
        }
        out.push(StructDoc {
            name,
            file: file.to_path_buf(),
            fields,
        });
    }
    out
}

/// `pub name: Type,` → (name, Type).
fn field_line(t: &str) -> Option<(String, String)> {
    let rest = t.strip_prefix("pub ")?;
    let (name, ty) = rest.split_once(':')?;
    let name = name.trim();
    if name.is_empty() || !name.chars().all(|c| c.is_alphanumeric() || c == '_') {
        return None;
    }
    Some((
        name.to_string(),
        ty.trim().trim_end_matches(',').trim().to_string(),
    ))
}

fn serde_rename(attr: &str) -> Option<String> {
    let i = attr.find("rename = \"")? + "rename = \"".len();
    let j = attr[i..].find('"')?;
    Some(attr[i..i + j].to_string())
}

/// The struct a field's type names: `Option<GuardConfig>` → `GuardConfig`.
pub fn inner_type(ty: &str) -> &str {
    let mut t = ty.trim();
    for wrapper in ["Option<", "Box<"] {
        if let Some(inner) = t.strip_prefix(wrapper) {
            t = inner.strip_suffix('>').unwrap_or(inner);
        }
    }
    t.rsplit("::").next().unwrap_or(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SOURCE: &str = r#"
/// Not a field.
pub struct Outer {
    /// The first: one line,
    /// and a second.
    #[serde(default)]
    pub first: Option<Inner>,
    /// Width and depth of the trunk.
    pub width: usize,
    pub depth: usize,

    pub alone: f32,
    // A plain comment.
    /// Renamed.
    #[serde(rename = "other-name")]
    pub renamed: bool,
    private: u8,
}

pub struct Tuple(u8);

pub struct Inner {
    /// An inner field.
    pub x: f32,
}
"#;

    #[test]
    fn field_docs_are_the_doc_lines_right_above_each_field() {
        let s = parse(SOURCE, Path::new("x.rs"));
        let names: Vec<&str> = s.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["Outer", "Inner"]);
        let f = &s[0].fields;
        let got: Vec<(&str, &str, &str)> = f
            .iter()
            .map(|f| (f.name.as_str(), f.ty.as_str(), f.doc.as_str()))
            .collect();
        assert_eq!(
            got,
            [
                (
                    "first",
                    "Option<Inner>",
                    "The first: one line, and a second."
                ),
                ("width", "usize", "Width and depth of the trunk."),
                ("depth", "usize", ""),
                ("alone", "f32", ""),
                ("other-name", "bool", "Renamed."),
            ]
        );
        assert_eq!(inner_type(&f[0].ty), "Inner");
        assert_eq!(inner_type("Option<crate::a::GuardConfig>"), "GuardConfig");
    }
}
