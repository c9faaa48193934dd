//! Looking without running: which nodes are cached, what their keys would be, and why a node
//! would re-run (compared with the lock).

use std::collections::{BTreeMap, HashMap};

use petgraph::graph::NodeIndex;
use serde::Serialize;

use crate::key::{hash_bytes, node_key, source_key, Hash, Outputs};
use crate::lock::LockFile;
use crate::plan::{NodeKind, Plan};
use crate::stage::narrow_inputs;
use crate::store::{hash_file, walk_files, Store};
use std::path::PathBuf;

#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum State {
    /// In the store (record present; blobs are verified when the node is used).
    Cached,
    /// Its key is known and differs from the lock's: something it depends on changed.
    Stale,
    /// Its key is known and it has never been computed (not in the lock, or the lock agrees).
    Missing,
    /// An input is not computed yet, so its key cannot be known.
    Pending,
}

#[derive(Debug, Clone, Serialize)]
pub struct NodeState {
    pub name: String,
    pub stage: String,
    pub state: State,
    pub key: Option<Hash>,
    pub lock_key: Option<Hash>,
    /// Whether its key is the lock's: None when either is unknown. A cached node whose key
    /// differs is stale against the lock: a `--locked` run fails where its outputs differ too.
    pub matches_lock: Option<bool>,
    #[serde(skip)]
    pub outputs: Option<Outputs>,
}

/// Computes each node's key where its inputs are known (in the store), and its cache state.
pub fn resolve(
    plan: &Plan,
    nodes: &[NodeIndex],
    store: &Store,
    lock: &LockFile,
) -> BTreeMap<NodeIndex, NodeState> {
    resolve_with(plan, nodes, store, lock, Through::Store)
}

/// As [`resolve`], and a node the store lacks whose key is the lock's has the lock's outputs
/// (a key determines its outputs): every node is keyed without a store, so `status` says
/// what a change to the code or the pipeline would re-run before anything is computed.
pub fn resolve_through_lock(
    plan: &Plan,
    nodes: &[NodeIndex],
    store: &Store,
    lock: &LockFile,
) -> BTreeMap<NodeIndex, NodeState> {
    resolve_with(plan, nodes, store, lock, Through::Lock)
}

/// Where [`resolve_with`] finds a node's outputs.
#[derive(Clone, Copy, PartialEq)]
enum Through {
    Store,
    /// The store, else the lock where the node's key is the lock's.
    Lock,
}

fn resolve_with(
    plan: &Plan,
    nodes: &[NodeIndex],
    store: &Store,
    lock: &LockFile,
    through: Through,
) -> BTreeMap<NodeIndex, NodeState> {
    let mut out: BTreeMap<NodeIndex, NodeState> = BTreeMap::new();
    let mut known: HashMap<NodeIndex, Outputs> = HashMap::new();
    for &n in nodes {
        let node = plan.node(n);
        let (key, source_outputs) = key_now(plan, store, n, &known);
        let lock_key = lock.nodes.get(&node.name).map(|e| e.key.clone());
        let rec = key
            .as_ref()
            .and_then(|k| store.read_record(k).ok().flatten());
        let state = match (&key, &rec) {
            (Some(_), Some(_)) => State::Cached,
            (None, _) => State::Pending,
            (Some(k), None) => {
                if lock_key.as_ref().map(|l| l != k).unwrap_or(false) {
                    State::Stale
                } else {
                    State::Missing
                }
            }
        };
        let locked = || {
            let entry = lock.nodes.get(&node.name)?;
            (through == Through::Lock && key.as_ref() == Some(&entry.key))
                .then(|| entry.outputs.clone())
        };
        let outputs = source_outputs
            .or_else(|| rec.map(|r| r.output_hashes()))
            .or_else(locked);
        if let Some(o) = &outputs {
            known.insert(n, o.clone());
        }
        out.insert(
            n,
            NodeState {
                name: node.name.clone(),
                stage: node.stage.clone(),
                state,
                matches_lock: key.as_ref().zip(lock_key.as_ref()).map(|(k, l)| k == l),
                key,
                lock_key,
                outputs,
            },
        );
    }
    out
}

/// A node's key where its inputs' outputs are `known` (None otherwise) and, for a source, its
/// outputs: its files as they are now, whether or not a run recorded them.
fn key_now(
    plan: &Plan,
    store: &Store,
    n: NodeIndex,
    known: &HashMap<NodeIndex, Outputs>,
) -> (Option<Hash>, Option<Outputs>) {
    let node = plan.node(n);
    match &node.kind {
        NodeKind::Source { path } => {
            let Ok(files) = walk_files(path) else {
                return (None, None);
            };
            let mut o = Outputs::new();
            for (rel, p) in files {
                let Ok(h) = hash_file(&p) else {
                    return (None, None);
                };
                o.insert(rel, h);
            }
            (Some(source_key(&node.step, &o)), Some(o))
        }
        NodeKind::Stage(stage) => {
            let mut ins = BTreeMap::new();
            for (slot, up) in &node.inputs {
                match known.get(up) {
                    Some(o) => ins.insert(slot.clone(), o.clone()),
                    None => return (None, None),
                };
            }
            narrow_inputs(
                stage.as_ref(),
                &mut ins,
                &input_names(plan, n),
                |slot, rel, h| where_now(plan, store, n, slot, rel, h),
            );
            let key = node_key(&node.stage, node.version, &node.key_params, &ins);
            (Some(key), None)
        }
    }
}

/// Slot -> the name of the node feeding it.
fn input_names(plan: &Plan, n: NodeIndex) -> BTreeMap<String, String> {
    plan.node(n)
        .inputs
        .iter()
        .map(|(slot, up)| (slot.clone(), plan.node(*up).name.clone()))
        .collect()
}

/// Where input file `rel` (of `slot` of node `n`) is now: a source's file where the project
/// keeps it (a source need not be in the store yet), anything else's blob.
fn where_now(
    plan: &Plan,
    store: &Store,
    n: NodeIndex,
    slot: &str,
    rel: &str,
    hash: &str,
) -> PathBuf {
    let up = plan.node(n).inputs.iter().find(|(s, _)| s == slot);
    match up.map(|(_, u)| &plan.node(*u).kind) {
        Some(NodeKind::Source { path }) if path.is_dir() => path.join(rel),
        Some(NodeKind::Source { path }) => path.clone(),
        _ => store.blob_path(hash),
    }
}

/// Why `ix` would (or would not) re-run, compared with the lock: one line per reason. An
/// input that is not computed under its new key is explained in turn, down to what changed
/// (a source's files, a param, a stage's version), however far upstream.
pub fn explain(
    plan: &Plan,
    ix: NodeIndex,
    states: &BTreeMap<NodeIndex, NodeState>,
    lock: &LockFile,
) -> Vec<String> {
    let mut e = Explain {
        plan,
        states,
        lock,
        seen: std::collections::HashSet::new(),
        why: Vec::new(),
    };
    e.node(ix, "");
    e.why
}

/// [`explain`]'s walk upstream: each node explained once, its lines indented by depth.
struct Explain<'a> {
    plan: &'a Plan,
    states: &'a BTreeMap<NodeIndex, NodeState>,
    lock: &'a LockFile,
    seen: std::collections::HashSet<NodeIndex>,
    why: Vec<String>,
}

impl Explain<'_> {
    fn say(&mut self, indent: &str, line: String) {
        self.why.push(format!("{indent}{line}"));
    }

    fn node(&mut self, ix: NodeIndex, indent: &str) {
        let node = self.plan.node(ix);
        let st = &self.states[&ix];
        let Some(entry) = self.lock.nodes.get(&node.name) else {
            self.say(
                indent,
                format!(
                    "`{}` is not in the lock: it was never run (or its name changed)",
                    node.name
                ),
            );
            if st.state == State::Cached {
                let line = "it is in the store all the same: it would not re-run";
                self.say(indent, line.into());
            }
            return;
        };
        if st.key.as_deref() == Some(entry.key.as_str()) {
            let line = match st.state {
                State::Cached => format!(
                    "unchanged since the lock (key {}) and cached: would not re-run",
                    &entry.key[..12]
                ),
                _ => format!(
                    "unchanged since the lock (key {}) but not in this store: would be computed",
                    &entry.key[..12]
                ),
            };
            self.say(indent, line);
            return;
        }
        if let NodeKind::Source { path } = &node.kind {
            if let Some(now) = &st.outputs {
                self.say(
                    indent,
                    source_changed(&node.name, path, now, &entry.outputs),
                );
            }
            return;
        }
        let before = self.why.len();
        if entry.stage != node.stage {
            self.say(
                indent,
                format!("stage changed: {} -> {}", entry.stage, node.stage),
            );
        }
        let mut params = Vec::new();
        diff_values("", &entry.params, &node.key_params, &mut params);
        for line in params {
            self.say(indent, line);
        }
        for (slot, up) in &node.inputs {
            match entry.inputs.get(slot) {
                Some(old) if *old != self.plan.node(*up).name => self.say(
                    indent,
                    format!(
                        "input `{slot}` rewired: {old} -> {}",
                        self.plan.node(*up).name
                    ),
                ),
                None => self.say(
                    indent,
                    format!("new input `{slot}` <- {}", self.plan.node(*up).name),
                ),
                _ => self.input(slot, *up, indent),
            }
        }
        if self.why.len() == before {
            // Params, inputs and the inputs' outputs are the lock's: only the version is left.
            self.say(
                indent,
                format!(
                    "stage version changed ({} is at version {})",
                    node.stage, node.version
                ),
            );
        }
    }

    /// Input `slot`, wired as the lock has it, from node `up`: its outputs changed, or it is not
    /// computed yet (explained in turn, once).
    fn input(&mut self, slot: &str, up: NodeIndex, indent: &str) {
        let upn = self.plan.node(up);
        let up_state = &self.states[&up];
        match (&up_state.outputs, self.lock.nodes.get(&upn.name)) {
            (Some(now), Some(l)) if *now != l.outputs => {
                let line = match &upn.kind {
                    NodeKind::Source { path } => source_changed(&upn.name, path, now, &l.outputs),
                    NodeKind::Stage(_) => format!(
                        "input `{slot}` ({}) has different outputs: {}",
                        upn.name,
                        changed_files(now, &l.outputs)
                    ),
                };
                self.say(indent, line);
            }
            (None, _) => {
                let first = self.seen.insert(up);
                let end = if first { ", because:" } else { ": as above" };
                self.say(
                    indent,
                    format!(
                        "input `{slot}` ({}) is not computed yet ({:?}){end}",
                        upn.name, up_state.state
                    ),
                );
                if first {
                    self.node(up, &format!("{indent}  "));
                }
            }
            _ => {}
        }
    }
}

/// "source `NAME` (PATH) changed: FILES".
fn source_changed(name: &str, path: &std::path::Path, now: &Outputs, then: &Outputs) -> String {
    format!(
        "source `{name}` ({}) changed: {}",
        path.display(),
        changed_files(now, then)
    )
}

/// The files whose hashes differ between `now` and `then`, marked new or removed.
fn changed_files(now: &Outputs, then: &Outputs) -> String {
    now.keys()
        .chain(then.keys())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .filter(|k| now.get(*k) != then.get(*k))
        .map(|k| match (now.get(k), then.get(k)) {
            (Some(_), None) => format!("{k} (new)"),
            (None, Some(_)) => format!("{k} (removed)"),
            _ => k.to_string(),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn diff_values(
    path: &str,
    old: &serde_json::Value,
    new: &serde_json::Value,
    out: &mut Vec<String>,
) {
    use serde_json::Value::Object;
    match (old, new) {
        (Object(a), Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for k in keys {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match (a.get(k), b.get(k)) {
                    (Some(x), Some(y)) => diff_values(&p, x, y, out),
                    (None, Some(y)) => out.push(format!("param `{p}` added: {y}")),
                    (Some(x), None) => out.push(format!("param `{p}` removed (was {x})")),
                    (None, None) => {}
                }
            }
        }
        (a, b) if a != b => out.push(format!(
            "param `{}` changed: {a} -> {b}",
            if path.is_empty() { "params" } else { path }
        )),
        _ => {}
    }
}

/// A short, stable fingerprint of a set of outputs (for display).
pub fn outputs_digest(o: &Outputs) -> String {
    hash_bytes(serde_json::to_string(o).unwrap_or_default().as_bytes())[..12].to_string()
}
