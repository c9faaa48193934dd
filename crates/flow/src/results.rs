//! Reading a study's finished results back from the store, for reports: which node each target
//! became, its record (with run-dependent `metrics`) and its output files, verified by hash as
//! they are opened. Generic: it knows targets, records and files, not what they mean.
//!
//! Every read goes through [`Results::get`], which re-hashes each blob (once per `Results`)
//! before handing out its path: a report, a figure, a recording or a query never reads a damaged
//! artifact; it is refused with the node and the file named.

use std::collections::{BTreeMap, HashSet};
use std::sync::Mutex;

use anyhow::{bail, Result};
use petgraph::graph::NodeIndex;

use crate::inspect::{resolve, NodeState, State};
use crate::lock::LockFile;
use crate::plan::{Plan, Target};
use crate::stage::InputFiles;
use crate::store::{Record, Store};

pub struct Results<'a> {
    pub plan: &'a Plan,
    pub store: &'a Store,
    pub study: String,
    states: BTreeMap<NodeIndex, NodeState>,
    /// Blobs already re-hashed by this reader.
    verified: Mutex<HashSet<String>>,
}

/// A computed node: its record and its files.
pub struct Finished {
    pub record: Record,
    pub files: InputFiles,
}

impl<'a> Results<'a> {
    pub fn open(plan: &'a Plan, store: &'a Store, lock: &LockFile, study: &str) -> Result<Self> {
        let nodes = plan.study_nodes(study)?.to_vec();
        let mut r = Results::of_nodes(plan, store, lock, &nodes);
        r.study = study.to_string();
        Ok(r)
    }

    /// The results of `nodes` and everything they need, outside any study (no targets).
    pub fn of_nodes(
        plan: &'a Plan,
        store: &'a Store,
        lock: &LockFile,
        nodes: &[NodeIndex],
    ) -> Self {
        let nodes = plan.closure(nodes);
        Results {
            plan,
            store,
            study: String::new(),
            states: resolve(plan, &nodes, store, lock),
            verified: Mutex::new(HashSet::new()),
        }
    }

    pub fn targets(&self) -> &[Target] {
        self.plan
            .targets
            .get(&self.study)
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// Nodes of the study that are not computed (pending, missing or stale), by name.
    pub fn not_computed(&self) -> Vec<String> {
        self.states
            .values()
            .filter(|s| s.state != State::Cached)
            .map(|s| s.name.clone())
            .collect()
    }

    /// The node's record and files, each blob re-hashed first; `Ok(None)` when the node is not
    /// computed. A damaged record or blob is an error naming the node and the file, never read.
    pub fn get(&self, node: NodeIndex) -> Result<Option<Finished>> {
        let name = &self.plan.node(node).name;
        let Some(key) = self.states.get(&node).and_then(|s| s.key.as_ref()) else {
            return Ok(None);
        };
        let record = match self.store.read_record(key) {
            Ok(Some(r)) => r,
            Ok(None) => return Ok(None),
            Err(d) => bail!("`{name}`: {d}; a run recomputes it"),
        };
        if let Err(d) = self.store.verify_outputs(&record.outputs, &self.verified) {
            bail!("`{name}`: {d}; refusing to read it (a run recomputes it)");
        }
        let files = record
            .outputs
            .iter()
            .map(|(rel, e)| (rel.clone(), self.store.blob_path(&e.hash)))
            .collect();
        Ok(Some(Finished {
            files: InputFiles {
                node_name: record.name.clone(),
                files,
            },
            record,
        }))
    }

    /// [`Results::get`] of a node that may not exist (an optional upstream or input).
    pub fn get_opt(&self, node: Option<NodeIndex>) -> Result<Option<Finished>> {
        node.map_or(Ok(None), |n| self.get(n))
    }

    /// Like [`Results::get`], for a node that must be computed.
    pub fn get_verified(&self, node: NodeIndex) -> Result<Finished> {
        match self.get(node)? {
            Some(f) => Ok(f),
            None => bail!(
                "`{}` is not computed: run the study first",
                self.plan.node(node).name
            ),
        }
    }

    /// The nearest node upstream of `node` (itself included, breadth first) whose stage is one
    /// of `stages`.
    pub fn upstream(&self, node: NodeIndex, stages: &[&str]) -> Option<NodeIndex> {
        let mut seen = HashSet::new();
        let mut queue = std::collections::VecDeque::from([node]);
        while let Some(n) = queue.pop_front() {
            if !seen.insert(n) {
                continue;
            }
            let nd = self.plan.node(n);
            if stages.contains(&nd.stage.as_str()) {
                return Some(n);
            }
            queue.extend(nd.inputs.iter().map(|(_, i)| *i));
        }
        None
    }

    /// The node feeding `slot` of `node`.
    pub fn input(&self, node: NodeIndex, slot: &str) -> Option<NodeIndex> {
        self.plan
            .node(node)
            .inputs
            .iter()
            .find(|(s, _)| s == slot)
            .map(|(_, i)| *i)
    }
}
