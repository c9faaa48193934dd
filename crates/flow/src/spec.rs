//! `pipeline.ron`: the declarative spec — sources, steps (instances of stages with inputs and
//! default params), and studies (scenes × variants, sweeps expanding one param over a list).
//!
//! Parsing is strict: unknown fields, unknown names, duplicate names and cycles are errors that
//! name `file:line:column` and list the valid choices.

use std::collections::BTreeMap;
use std::fmt;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::Deserialize;
use serde_json::Value;

/// A variant's name labels node names (`step[scene=…,variant=NAME]`), table rows and Slurm
/// job names, so it must be one readable token there: not empty, no brackets (they close the
/// label), no control characters (a line break ends a line of a batch script or a table).
/// Commas are allowed: rows such as `orient=0,rounds=8` name several overrides, and node names
/// are matched whole, never split.
pub fn check_variant_name(name: &str) -> std::result::Result<(), String> {
    if name.trim().is_empty() {
        return Err("it is empty".into());
    }
    if let Some(c) = name.chars().find(|c| c.is_control() || "[]".contains(*c)) {
        return Err(format!(
            "{c:?} is not allowed in a variant name (no `[`, `]` or control characters: node names are built from it)"
        ));
    }
    if name.trim() != name {
        return Err("it starts or ends with a space".into());
    }
    Ok(())
}

/// A map that rejects duplicate keys and keeps declaration order; lookups by name are hashed,
/// so a pipeline loads in time linear in its size.
#[derive(Debug, Clone)]
pub struct UniqueMap<T> {
    items: Vec<(String, T)>,
    index: std::collections::HashMap<String, usize>,
}

impl<T> Default for UniqueMap<T> {
    fn default() -> Self {
        UniqueMap {
            items: Vec::new(),
            index: Default::default(),
        }
    }
}

impl<T> UniqueMap<T> {
    pub fn get(&self, k: &str) -> Option<&T> {
        self.index.get(k).map(|&i| &self.items[i].1)
    }
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.items.iter().map(|(k, _)| k.as_str())
    }
    pub fn iter(&self) -> impl Iterator<Item = (&str, &T)> {
        self.items.iter().map(|(k, v)| (k.as_str(), v))
    }
    /// Adds an entry under a name not yet taken (the caller checks, to report the duplicate).
    fn insert(&mut self, k: String, v: T) {
        self.index.insert(k.clone(), self.items.len());
        self.items.push((k, v));
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for UniqueMap<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V<T>(PhantomData<T>);
        impl<'de, T: Deserialize<'de>> Visitor<'de> for V<T> {
            type Value = UniqueMap<T>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of unique names")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Self::Value, A::Error> {
                let mut out = UniqueMap::default();
                while let Some(k) = m.next_key::<String>()? {
                    if out.get(&k).is_some() {
                        return Err(de::Error::custom(format!("duplicate name `{k}`")));
                    }
                    let v = m.next_value::<T>()?;
                    out.insert(k, v);
                }
                Ok(out)
            }
        }
        d.deserialize_map(V(PhantomData))
    }
}

/// Cluster resources for a step (used by the Slurm executor; never part of a key).
#[derive(Debug, Clone, Default, Deserialize, serde::Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Resources {
    pub cpus: Option<u32>,
    /// Slurm memory spec, e.g. "4G".
    pub mem: Option<String>,
    /// Slurm time limit, e.g. "00:30:00".
    pub time: Option<String>,
    pub partition: Option<String>,
    /// Extra `sbatch` flags, verbatim.
    pub extra: Vec<String>,
}

impl Resources {
    /// `self` where set, else `defaults` (extra flags: both, defaults first).
    pub fn over(&self, defaults: &Resources) -> Resources {
        Resources {
            cpus: self.cpus.or(defaults.cpus),
            mem: self.mem.clone().or_else(|| defaults.mem.clone()),
            time: self.time.clone().or_else(|| defaults.time.clone()),
            partition: self
                .partition
                .clone()
                .or_else(|| defaults.partition.clone()),
            extra: defaults.extra.iter().chain(&self.extra).cloned().collect(),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepDecl {
    /// The code stage this step instantiates; defaults to the step's name.
    #[serde(default)]
    pub stage: Option<String>,
    /// Input slot -> upstream step or source name.
    #[serde(default)]
    pub inputs: UniqueMap<String>,
    /// Default params (merged over the stage's own defaults).
    #[serde(default)]
    pub params: Option<Value>,
    #[serde(default)]
    pub resources: Option<Resources>,
    /// A command step: the program and its arguments, with `{in.SLOT}`, `{out}` and
    /// `{params.NAME}` placeholders (see [`crate::command`]). Excludes `stage`.
    #[serde(default)]
    pub cmd: Option<Vec<String>>,
    /// A command step's output files, relative to `{out}`: exactly what it must write.
    #[serde(default)]
    pub outputs: Option<Vec<String>>,
    /// Files (relative to the pipeline) whose content enters a command step's key.
    #[serde(default)]
    pub code: Option<Vec<String>>,
    /// Environment variables a command step receives besides PATH (values are not keyed).
    #[serde(default)]
    pub env: Option<Vec<String>>,
}

impl StepDecl {
    /// The command, when this is a command step.
    pub fn command(&self) -> Option<crate::command::CommandDecl> {
        self.cmd.as_ref().map(|cmd| crate::command::CommandDecl {
            cmd: cmd.clone(),
            outputs: self.outputs.clone().unwrap_or_default(),
            code: self.code.clone().unwrap_or_default(),
            env: self.env.clone().unwrap_or_default(),
        })
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantDecl {
    pub name: String,
    /// Presets applied before its own params ([`crate::presets`]).
    #[serde(default)]
    pub presets: Vec<String>,
    /// `"step.param"` -> value, merged over the study's.
    #[serde(default)]
    pub params: UniqueMap<Value>,
    /// `"step.slot"` -> upstream step or source: rewires an input for this variant.
    #[serde(default)]
    pub inputs: UniqueMap<String>,
    /// Overrides the study's targets for this variant.
    #[serde(default)]
    pub targets: Option<Vec<String>>,
    /// The row of the study's tables this variant's results join (default: its own name).
    /// Variants sharing a row are pooled, e.g. RRT* seeds. Not part of any node key.
    #[serde(default)]
    pub row: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PresetDecl {
    /// Presets applied before its own params.
    #[serde(default)]
    pub presets: Vec<String>,
    /// `"step.param"` -> value.
    #[serde(default)]
    pub params: UniqueMap<Value>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepDecl {
    /// `"step.param"` swept over `values`; each value becomes a variant named `step.param=value`.
    pub param: String,
    pub values: Vec<Value>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyDecl {
    #[serde(default)]
    pub description: String,
    /// Values of `{scene}` in source paths; empty means one unnamed scene.
    #[serde(default)]
    pub scenes: Vec<String>,
    /// Steps to build (with everything upstream of them).
    pub targets: Vec<String>,
    /// Presets applied to every variant of the study, before its params.
    #[serde(default)]
    pub presets: Vec<String>,
    /// `"step.param"` -> value, applied to every variant of the study.
    #[serde(default)]
    pub params: UniqueMap<Value>,
    #[serde(default)]
    pub variants: Vec<VariantDecl>,
    #[serde(default)]
    pub sweeps: Vec<SweepDecl>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineDecl {
    /// The study `run` runs when none is named.
    #[serde(default)]
    pub default: Option<String>,
    /// Source name -> path (file or directory) relative to the pipeline file; may contain `{scene}`.
    #[serde(default)]
    pub sources: UniqueMap<String>,
    pub steps: UniqueMap<StepDecl>,
    /// Named sets of `"step.param"` values that studies and variants apply
    /// ([`crate::presets`]).
    #[serde(default)]
    pub presets: UniqueMap<PresetDecl>,
    #[serde(default)]
    pub studies: UniqueMap<StudyDecl>,
    /// Default cluster resources of every step; a step's own `resources` override them field
    /// by field.
    #[serde(default)]
    pub resources: Option<Resources>,
}

/// A parsed pipeline with its text, for error positions.
#[derive(Debug, Clone)]
pub struct Spec {
    pub decl: PipelineDecl,
    pub path: PathBuf,
    pub text: String,
}

impl Spec {
    pub fn load(path: &Path) -> Result<Spec> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow!("{}: cannot read pipeline: {e}", path.display()))?;
        Spec::parse(path, &text)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Spec> {
        let opts = ron::Options::default()
            .with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME);
        let decl: PipelineDecl = opts.from_str(text).map_err(|e| {
            anyhow!(
                "{}:{}:{}: {}",
                path.display(),
                e.span.start.line,
                e.span.start.col,
                e.code
            )
        })?;
        let spec = Spec {
            decl,
            path: path.to_path_buf(),
            text: text.to_string(),
        };
        spec.check_names()?;
        Ok(spec)
    }

    pub fn dir(&self) -> PathBuf {
        self.path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
    }

    /// `file:line:col` of the first `"needle"` after the first `"anchor"` (or of `anchor`).
    pub fn pos(&self, anchor: Option<&str>, needle: &str) -> String {
        let start = anchor
            .and_then(|a| self.text.find(&format!("\"{a}\"")))
            .unwrap_or(0);
        let q = format!("\"{needle}\"");
        let at = self.text[start..]
            .find(&q)
            .map(|i| i + start)
            .or_else(|| self.text.find(needle));
        match at {
            Some(i) => self.line_col(i),
            None => self.path.display().to_string(),
        }
    }

    /// `file:line:col` of the key `"key"` as study `study` (and within it, variant `variant`;
    /// a sweep's variant is found by its key) writes it; else of the study.
    pub fn pos_in_study(&self, study: &str, variant: Option<&str>, key: &str) -> String {
        let studies = self.text.find("studies:").unwrap_or(0);
        let study_at = self.text[studies..]
            .find(&format!("\"{study}\":"))
            .map(|i| i + studies)
            .unwrap_or(studies);
        let variant_at = variant
            .and_then(|v| self.text[study_at..].find(&format!("\"{v}\"")))
            .map(|i| i + study_at);
        let q = format!("\"{key}\"");
        let at = variant_at
            .and_then(|from| self.text[from..].find(&q).map(|i| i + from))
            .or_else(|| self.text[study_at..].find(&q).map(|i| i + study_at))
            .unwrap_or(study_at);
        self.line_col(at)
    }

    fn line_col(&self, i: usize) -> String {
        let before = &self.text[..i];
        let line = before.matches('\n').count() + 1;
        let col = i - before.rfind('\n').map(|j| j + 1).unwrap_or(0) + 1;
        format!("{}:{line}:{col}", self.path.display())
    }

    pub fn err(&self, anchor: Option<&str>, needle: &str, msg: String) -> anyhow::Error {
        anyhow!("{}: {msg}", self.pos(anchor, needle))
    }

    /// Name checks that need no stage registry: references between steps, sources and studies,
    /// and cycles.
    fn check_names(&self) -> Result<()> {
        let d = &self.decl;
        for (s, _) in d.sources.iter() {
            if d.steps.get(s).is_some() {
                bail!(self.err(Some(s), s, format!("`{s}` is both a source and a step")));
            }
        }
        let valid_upstream = || {
            d.steps
                .keys()
                .chain(d.sources.keys())
                .collect::<Vec<_>>()
                .join(", ")
        };
        for (name, step) in d.steps.iter() {
            for (slot, up) in step.inputs.iter() {
                if d.steps.get(up).is_none() && d.sources.get(up).is_none() {
                    bail!(self.err(
                        Some(name),
                        up,
                        format!(
                            "step `{name}`, input `{slot}`: unknown step or source `{up}` (valid: {})",
                            valid_upstream()
                        )
                    ));
                }
            }
        }
        self.check_cycles()?;
        crate::presets::check(self)?;
        for (sname, study) in d.studies.iter() {
            self.check_study_names(sname, study)?;
        }
        if let Some(def) = &d.default {
            if d.studies.get(def).is_none() {
                bail!(self.err(
                    None,
                    def,
                    format!(
                        "default study `{def}` is not declared (studies: {})",
                        d.studies.keys().collect::<Vec<_>>().join(", ")
                    )
                ));
            }
        }
        Ok(())
    }

    /// Every step a study names (targets, variants' targets, params, inputs, sweeps) exists,
    /// and its variants' names are valid and distinct.
    fn check_study_names(&self, sname: &str, study: &StudyDecl) -> Result<()> {
        let d = &self.decl;
        let check_step = |t: &str| -> Result<()> {
            if d.steps.get(t).is_none() {
                bail!(self.err(
                    Some(sname),
                    t,
                    format!(
                        "study `{sname}`: unknown step `{t}` (valid: {})",
                        d.steps.keys().collect::<Vec<_>>().join(", ")
                    )
                ));
            }
            Ok(())
        };
        for t in &study.targets {
            check_step(t)?;
        }
        let mut seen = Vec::new();
        for v in &study.variants {
            if let Err(why) = check_variant_name(&v.name) {
                bail!(self.err(
                    Some(sname),
                    "variants",
                    format!("study `{sname}`: variant name {:?}: {why}", v.name)
                ));
            }
            if seen.contains(&v.name) {
                bail!(self.err(
                    Some(sname),
                    &v.name,
                    format!("study `{sname}`: duplicate variant `{}`", v.name)
                ));
            }
            seen.push(v.name.clone());
            for t in v.targets.iter().flatten() {
                check_step(t)?;
            }
            for (k, _) in v.params.iter() {
                check_step(split_dotted(self, sname, k)?.0)?;
            }
            for (k, up) in v.inputs.iter() {
                check_step(split_dotted(self, sname, k)?.0)?;
                if d.steps.get(up).is_none() && d.sources.get(up).is_none() {
                    let valid = d.steps.keys().chain(d.sources.keys()).collect::<Vec<_>>();
                    bail!(self.err(
                        Some(sname),
                        up,
                        format!(
                            "study `{sname}`, variant `{}`: unknown step or source `{up}` (valid: {})",
                            v.name,
                            valid.join(", ")
                        )
                    ));
                }
            }
        }
        for (k, _) in study.params.iter() {
            check_step(split_dotted(self, sname, k)?.0)?;
        }
        crate::presets::expand(self, &study.presets, &format!("study `{sname}`"))?;
        for v in &study.variants {
            let within = format!("study `{sname}`, variant `{}`", v.name);
            crate::presets::expand(self, &v.presets, &within)?;
        }
        for sw in &study.sweeps {
            check_step(split_dotted(self, sname, &sw.param)?.0)?;
        }
        Ok(())
    }

    fn check_cycles(&self) -> Result<()> {
        // Colour DFS over step -> input edges; a grey hit is a cycle, reported in order.
        let d = &self.decl;
        let names: Vec<&str> = d.steps.keys().collect();
        let mut colour: BTreeMap<&str, u8> = names.iter().map(|n| (*n, 0u8)).collect();
        fn visit<'a>(
            spec: &'a Spec,
            n: &'a str,
            colour: &mut BTreeMap<&'a str, u8>,
            stack: &mut Vec<&'a str>,
        ) -> Result<()> {
            colour.insert(n, 1);
            stack.push(n);
            if let Some(step) = spec.decl.steps.get(n) {
                for (_, up) in step.inputs.iter() {
                    match colour.get(up.as_str()).copied() {
                        Some(1) => {
                            let i = stack.iter().position(|s| *s == up).unwrap_or(0);
                            let mut cyc: Vec<&str> = stack[i..].to_vec();
                            cyc.push(up);
                            bail!(spec.err(None, up, format!("cycle: {}", cyc.join(" -> "))));
                        }
                        Some(0) => visit(spec, up, colour, stack)?,
                        _ => {}
                    }
                }
            }
            stack.pop();
            colour.insert(n, 2);
            Ok(())
        }
        for n in names {
            if colour[n] == 0 {
                visit(self, n, &mut colour, &mut Vec::new())?;
            }
        }
        Ok(())
    }
}

/// Splits `"step.param"`.
pub fn split_dotted<'a>(spec: &Spec, study: &str, k: &'a str) -> Result<(&'a str, &'a str)> {
    match k.split_once('.') {
        Some((a, b)) if !a.is_empty() && !b.is_empty() => Ok((a, b)),
        _ => Err(spec.err(
            Some(study),
            k,
            format!("study `{study}`: `{k}` must be written `step.param`"),
        )),
    }
}

/// Renders a JSON value compactly for labels (`0.07`, `true`, `"hull"` -> `hull`).
pub fn value_label(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}
