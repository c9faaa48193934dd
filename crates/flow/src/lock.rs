//! `pipeline.lock`: the committed record of every declared node's key and output hashes, like
//! Cargo.lock or dvc.lock. Sorted by node name, pretty JSON, one field per line: diff-friendly.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use petgraph::graph::NodeIndex;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::exec::RunReport;
use crate::key::{Hash, Outputs};
use crate::plan::Plan;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockEntry {
    pub key: Hash,
    pub stage: String,
    pub params: Value,
    /// Slot -> input node name.
    pub inputs: BTreeMap<String, String>,
    pub outputs: Outputs,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockFile {
    pub version: u32,
    pub nodes: BTreeMap<String, LockEntry>,
}

impl LockFile {
    pub fn read(path: &Path) -> Result<LockFile> {
        match std::fs::read_to_string(path) {
            Ok(s) => serde_json::from_str(&s)
                .with_context(|| format!("{}: malformed lock file", path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(LockFile {
                version: 1,
                nodes: BTreeMap::new(),
            }),
            Err(e) => bail!("{}: {e}", path.display()),
        }
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        // Host and nonce in the name: runners on two hosts of a shared checkout may share a pid.
        let tmp = path.with_extension(format!(
            "lock.tmp.{}.{}",
            crate::host::hostname(),
            crate::host::nonce()
        ));
        let mut s = serde_json::to_string_pretty(self)?;
        s.push('\n');
        std::fs::write(&tmp, s)?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Records the nodes that completed in `report`, keeps entries of other declared nodes, and
    /// drops entries whose names no study declares any more.
    pub fn update(&mut self, plan: &Plan, report: &RunReport) {
        self.version = 1;
        for r in &report.results {
            if let (Some(key), Some(outputs)) = (&r.key, &r.outputs) {
                self.nodes.insert(
                    r.name.clone(),
                    entry(plan, r.ix, key.clone(), outputs.clone()),
                );
            }
        }
        let declared: std::collections::HashSet<&str> = plan
            .all_nodes()
            .iter()
            .map(|n| plan.node(*n).name.as_str())
            .collect();
        self.nodes.retain(|k, _| declared.contains(k.as_str()));
    }
}

pub fn entry(plan: &Plan, ix: NodeIndex, key: Hash, outputs: Outputs) -> LockEntry {
    let node = plan.node(ix);
    LockEntry {
        key,
        stage: node.stage.clone(),
        params: node.key_params.clone(),
        inputs: node
            .inputs
            .iter()
            .map(|(s, i)| (s.clone(), plan.node(*i).name.clone()))
            .collect(),
        outputs,
    }
}
