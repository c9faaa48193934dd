//! The stage API: what a stage declares and what it receives when it runs.
//!
//! A stage is a pure function `(inputs, params) -> outputs`. It never touches the store: it
//! reads its inputs through [`Inputs`] (read-only blob paths, already verified against their
//! hashes) and writes its outputs as files under [`StageCtx::out_dir`], a private staging
//! directory that the runner publishes atomically when `run` returns `Ok`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::outputs::Output;

/// What the runner needs to know about a stage. Implement [`TypedStage`] instead: it gives
/// typed params with unknown fields rejected.
pub trait Stage: Send + Sync {
    fn name(&self) -> &'static str;
    /// Bumped when the stage's output semantics change; part of every node key.
    fn version(&self) -> u32;
    /// Named input slots, wired to upstream steps in `pipeline.ron`.
    fn inputs(&self) -> &'static [&'static str];
    /// The files it writes: the runner fails a node whose output folder holds a required one
    /// less or an undeclared one more.
    fn outputs(&self) -> Vec<Output>;
    /// Merges `overrides` over the stage's defaults, checks them against the params type and
    /// returns the canonical params (the typed struct serialised again).
    fn normalize_params(&self, overrides: &Value) -> Result<Value>;
    /// See [`TypedStage::key_omits`].
    fn key_omits(&self) -> Vec<(&'static str, Value)> {
        Vec::new()
    }
    /// See [`TypedStage::key_retired`].
    fn key_retired(&self) -> Vec<(&'static str, Value)> {
        Vec::new()
    }
    /// The canonical params as they enter the node's key (and the lock and the store's record):
    /// `params` less the fields [`Stage::key_omits`] names at their old values, with those
    /// [`Stage::key_retired`] names put back at theirs.
    fn key_params(&self, params: &Value) -> Value {
        let kept = crate::key::omit(params, &self.key_omits());
        crate::key::restore(&kept, &self.key_retired())
    }
    /// The Rust path of the params type (for generated documentation of the parameters).
    fn params_type(&self) -> &'static str;
    fn run(&self, ctx: &mut StageCtx) -> Result<()>;
    /// Optional pictures for people (the `show` command): writes files into `dir`, returns their paths.
    fn show(&self, _outputs: &InputFiles, _dir: &Path) -> Result<Vec<PathBuf>> {
        Ok(Vec::new())
    }
    /// The files of input `slot` the stage reads, when it reads fewer than all (one scene's
    /// meshes of a folder every scene shares), chosen from its inputs' files; `None`: all. Only
    /// these enter the node's key and only these are handed to `run`, so a file it does not
    /// read changes nothing. Answer `None` when unsure (a file that cannot be parsed): `run`
    /// then sees everything and reports the problem.
    fn reads(
        &self,
        _slot: &str,
        _inputs: &BTreeMap<String, InputFiles>,
    ) -> Option<BTreeSet<String>> {
        None
    }
}

/// A stage with a typed params struct. Params structs should use
/// `#[serde(default, deny_unknown_fields)]` so that a typo in `pipeline.ron` is an error that
/// lists the valid fields.
pub trait TypedStage: Send + Sync {
    type Params: Serialize + DeserializeOwned + Default;
    const NAME: &'static str;
    const VERSION: u32;
    const INPUTS: &'static [&'static str];
    /// What it writes (see [`crate::outputs`]).
    const OUTPUTS: &'static [Output];
    fn run(&self, params: &Self::Params, ctx: &mut StageCtx) -> Result<()>;
    /// Fields added to the params after keys were made, each with the value that computes what
    /// was computed before it existed (dotted paths from the params' root, as
    /// [`crate::key::omit`] takes them): the key leaves a field out while it holds that value,
    /// so older keys hold whatever the defaults are. None by default.
    fn key_omits(&self) -> Vec<(&'static str, Value)> {
        Vec::new()
    }
    /// Fields removed from the params after keys were made, fields the stage never read, each
    /// with the value every older key holds (dotted paths, as [`crate::key::restore`] takes
    /// them): the key puts them back at that value, so older keys hold. None by default.
    fn key_retired(&self) -> Vec<(&'static str, Value)> {
        Vec::new()
    }
    /// Checks ranges the types cannot express; called when the plan is built (so `status`
    /// and `run` refuse a bad value before anything runs) and again before `run`.
    fn validate(&self, _params: &Self::Params) -> Result<()> {
        Ok(())
    }
    fn show(&self, _outputs: &InputFiles, _dir: &Path) -> Result<Vec<PathBuf>> {
        Ok(Vec::new())
    }
    /// See [`Stage::reads`].
    fn reads(
        &self,
        _slot: &str,
        _inputs: &BTreeMap<String, InputFiles>,
    ) -> Option<BTreeSet<String>> {
        None
    }
}

impl<T: TypedStage> Stage for T {
    fn name(&self) -> &'static str {
        T::NAME
    }
    fn version(&self) -> u32 {
        T::VERSION
    }
    fn inputs(&self) -> &'static [&'static str] {
        T::INPUTS
    }
    fn outputs(&self) -> Vec<Output> {
        T::OUTPUTS.to_vec()
    }
    fn normalize_params(&self, overrides: &Value) -> Result<Value> {
        let mut merged = serde_json::to_value(T::Params::default())?;
        merge_into(&mut merged, overrides);
        let typed: T::Params = serde_json::from_value(merged)
            .map_err(|e| anyhow::anyhow!("params of stage `{}`: {e}", T::NAME))?;
        self.validate(&typed)
            .map_err(|e| anyhow::anyhow!("params of stage `{}`: {e:#}", T::NAME))?;
        Ok(serde_json::to_value(typed)?)
    }
    fn key_omits(&self) -> Vec<(&'static str, Value)> {
        TypedStage::key_omits(self)
    }
    fn key_retired(&self) -> Vec<(&'static str, Value)> {
        TypedStage::key_retired(self)
    }
    fn params_type(&self) -> &'static str {
        std::any::type_name::<T::Params>()
    }
    fn run(&self, ctx: &mut StageCtx) -> Result<()> {
        let params: T::Params = serde_json::from_value(ctx.params.clone())
            .with_context(|| format!("params of stage `{}`", T::NAME))?;
        self.validate(&params)
            .with_context(|| format!("params of stage `{}`", T::NAME))?;
        TypedStage::run(self, &params, ctx)
    }
    fn show(&self, outputs: &InputFiles, dir: &Path) -> Result<Vec<PathBuf>> {
        TypedStage::show(self, outputs, dir)
    }
    fn reads(&self, slot: &str, inputs: &BTreeMap<String, InputFiles>) -> Option<BTreeSet<String>> {
        TypedStage::reads(self, slot, inputs)
    }
}

/// Narrows each input's outputs to the files `stage` reads of it ([`Stage::reads`]).
/// `path_of(slot, rel, hash)` is where that file's bytes are now.
pub fn narrow_inputs(
    stage: &dyn Stage,
    inputs: &mut BTreeMap<String, crate::key::Outputs>,
    names: &BTreeMap<String, String>,
    path_of: impl Fn(&str, &str, &str) -> PathBuf,
) {
    let files: BTreeMap<String, InputFiles> = inputs
        .iter()
        .map(|(slot, outs)| {
            let files = outs
                .iter()
                .map(|(rel, h)| (rel.clone(), path_of(slot, rel, h)))
                .collect();
            let node_name = names.get(slot).cloned().unwrap_or_default();
            (slot.clone(), InputFiles { node_name, files })
        })
        .collect();
    for (slot, outs) in inputs.iter_mut() {
        if let Some(keep) = stage.reads(slot, &files) {
            outs.retain(|rel, _| keep.contains(rel));
        }
    }
}

/// Deep-merges `over` into `base` (objects merge key by key; anything else replaces).
pub fn merge_into(base: &mut Value, over: &Value) {
    match (base, over) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(k) {
                    Some(slot) => merge_into(slot, v),
                    None => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (b, o) => *b = o.clone(),
    }
}

/// One input slot's files: relative path -> verified, read-only blob path.
#[derive(Debug, Clone, Default)]
pub struct InputFiles {
    pub node_name: String,
    pub files: BTreeMap<String, PathBuf>,
}

impl InputFiles {
    /// The blob path of `rel`, with an error naming the node when it has no such output.
    pub fn path(&self, rel: &str) -> Result<&Path> {
        match self.files.get(rel) {
            Some(p) => Ok(p),
            None => bail!(
                "input `{}` has no output file `{rel}` (it has: {})",
                self.node_name,
                self.files.keys().cloned().collect::<Vec<_>>().join(", ")
            ),
        }
    }
    pub fn read(&self, rel: &str) -> Result<Vec<u8>> {
        let p = self.path(rel)?;
        std::fs::read(p).with_context(|| format!("reading `{rel}` of `{}`", self.node_name))
    }
    pub fn read_string(&self, rel: &str) -> Result<String> {
        String::from_utf8(self.read(rel)?)
            .with_context(|| format!("`{rel}` of `{}` is not UTF-8", self.node_name))
    }
    /// Files under a relative directory prefix, sorted.
    pub fn under<'a>(&'a self, prefix: &'a str) -> impl Iterator<Item = (&'a str, &'a Path)> + 'a {
        self.files
            .iter()
            .filter(move |(k, _)| k.starts_with(prefix))
            .map(|(k, v)| (k.as_str(), v.as_path()))
    }
}

/// Progress reports from a stage to whoever displays them.
pub trait ProgressSink: Send + Sync {
    fn set(&self, done: u64, total: u64, message: &str);
    /// The work is over (a bar is cleared).
    fn finish(&self) {}
}

/// How a run shows its progress. The runner draws nothing itself: a front end (the `cli`
/// feature's terminal bars, a GUI, a log) implements this and passes it in the run options.
pub trait RunProgress: Send + Sync {
    /// The whole run: `total` nodes (or Slurm jobs), labelled `what`.
    fn overall(&self, what: &str, total: u64) -> Arc<dyn ProgressSink>;
    /// One node that started running: its stage reports to the returned sink.
    fn node(&self, name: &str) -> Arc<dyn ProgressSink>;
}

struct NoProgress;
impl ProgressSink for NoProgress {
    fn set(&self, _: u64, _: u64, _: &str) {}
}

/// Everything a running stage may use.
pub struct StageCtx {
    pub node_name: String,
    pub params: Value,
    pub inputs: BTreeMap<String, InputFiles>,
    out_dir: PathBuf,
    progress: Arc<dyn ProgressSink>,
    cancel: Arc<AtomicBool>,
    /// Figures that are not artifacts (timings, throughput): kept in the node record, never in a
    /// key or an output hash, so they may differ between runs.
    pub metrics: BTreeMap<String, Value>,
}

impl StageCtx {
    pub fn new(
        node_name: String,
        params: Value,
        inputs: BTreeMap<String, InputFiles>,
        out_dir: PathBuf,
        progress: Option<Arc<dyn ProgressSink>>,
        cancel: Arc<AtomicBool>,
    ) -> Self {
        StageCtx {
            node_name,
            params,
            inputs,
            out_dir,
            progress: progress.unwrap_or_else(|| Arc::new(NoProgress)),
            cancel,
            metrics: BTreeMap::new(),
        }
    }
    pub fn input(&self, slot: &str) -> Result<&InputFiles> {
        self.inputs
            .get(slot)
            .with_context(|| format!("stage has no input slot `{slot}`"))
    }
    /// The staging directory the stage writes its outputs into.
    pub fn out_dir(&self) -> &Path {
        &self.out_dir
    }
    /// A private folder for the stage's working files, beside its outputs but never published
    /// (removed with the staging directory).
    pub fn scratch_dir(&self) -> Result<PathBuf> {
        let dir = self
            .out_dir
            .parent()
            .unwrap_or(&self.out_dir)
            .join("scratch");
        std::fs::create_dir_all(&dir)?;
        Ok(dir)
    }
    /// Path for an output file (parent directories are created).
    pub fn out_path(&self, rel: &str) -> Result<PathBuf> {
        if rel.is_empty()
            || rel.starts_with('/')
            || rel.split('/').any(|c| c == ".." || c.is_empty())
        {
            bail!("invalid output path `{rel}`");
        }
        let p = self.out_dir.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        Ok(p)
    }
    pub fn write(&self, rel: &str, bytes: &[u8]) -> Result<()> {
        let p = self.out_path(rel)?;
        std::fs::write(&p, bytes).with_context(|| format!("writing output `{rel}`"))
    }
    pub fn write_json<T: Serialize>(&self, rel: &str, value: &T) -> Result<()> {
        let mut s = serde_json::to_string_pretty(value)?;
        s.push('\n');
        self.write(rel, s.as_bytes())
    }
    /// Reports progress; returns an error when the run was cancelled (Ctrl-C), so that a
    /// stage can stop with `ctx.progress(..)?`.
    pub fn progress(&self, done: u64, total: u64, message: &str) -> Result<()> {
        self.progress.set(done, total, message);
        self.check_cancelled()
    }
    /// Records a run-dependent figure (a timing) in the node record.
    pub fn metric(&mut self, name: &str, value: impl Into<Value>) {
        self.metrics.insert(name.to_string(), value.into());
    }
    pub fn check_cancelled(&self) -> Result<()> {
        if self.cancel.load(Ordering::Relaxed) {
            return Err(Cancelled.into());
        }
        Ok(())
    }
}

/// The error a stage stops with when the run is cancelled: the runner reports such a node as
/// cancelled, not failed.
#[derive(Debug, Clone, Copy)]
pub struct Cancelled;
impl std::fmt::Display for Cancelled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("cancelled")
    }
}
impl std::error::Error for Cancelled {}

/// Whether `e` (or anything in its chain of causes) is a [`Cancelled`].
pub fn is_cancelled(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<Cancelled>())
}
