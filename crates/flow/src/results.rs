//! Reading a study's finished results back from the store, for reports: which node each target
//! became, its record (with run-dependent `metrics`) and its output files, verified by hash as
//! they are opened. Generic: it knows targets, records and files, not what they mean.

use std::collections::{BTreeMap, HashSet};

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

    /// The node's record and files, or None when it is not computed.
    pub fn get(&self, node: NodeIndex) -> Option<Finished> {
        let st = self.states.get(&node)?;
        let record = self.store.read_record(st.key.as_ref()?).ok()??;
        let files = record
            .outputs
            .iter()
            .map(|(rel, e)| (rel.clone(), self.store.blob_path(&e.hash)))
            .collect();
        Some(Finished {
            files: InputFiles {
                node_name: record.name.clone(),
                files,
            },
            record,
        })
    }

    /// Like [`Results::get`], but each file is re-hashed first: a damaged blob is an error
    /// naming the node and the file, never read.
    pub fn get_verified(&self, node: NodeIndex) -> Result<Finished> {
        let name = &self.plan.node(node).name;
        let Some(f) = self.get(node) else {
            bail!("`{name}` is not computed: run the study first")
        };
        for (rel, e) in &f.record.outputs {
            if let Err(d) = self.store.verify_blob(rel, &e.hash) {
                bail!("`{name}`: output `{rel}` is damaged ({d}); a run recomputes it");
            }
        }
        Ok(f)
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
