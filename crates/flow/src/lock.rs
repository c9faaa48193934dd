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

#[cfg(test)]
mod tests {
    use super::*;

    /// Parameters whose f64 a fast, not correctly rounded decimal parse reads one unit in the
    /// last place off: f32 0.03 and 0.999 widened, as the lock holds every f32 parameter.
    const HARD_FLOATS: [&str; 2] = ["0.029999999329447746", "0.9990000128746033"];

    fn lock_with_floats() -> LockFile {
        let params: serde_json::Map<String, Value> = HARD_FLOATS
            .iter()
            .enumerate()
            .map(|(i, s)| (format!("p{i}"), Value::from(s.parse::<f64>().unwrap())))
            .collect();
        let entry = LockEntry {
            key: "ab".repeat(32),
            stage: "stage".into(),
            params: Value::Object(params),
            inputs: BTreeMap::new(),
            outputs: Outputs::new(),
        };
        LockFile {
            version: 1,
            nodes: BTreeMap::from([("node".to_string(), entry)]),
        }
    }

    #[test]
    fn a_lock_read_and_written_back_is_the_same_bytes_and_every_float_the_same_value() {
        let dir = std::env::temp_dir().join(format!("flow-lock-{}", crate::host::nonce()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("pipeline.lock");
        let lock = lock_with_floats();
        lock.write(&path).unwrap();
        let first = std::fs::read(&path).unwrap();
        let back = LockFile::read(&path).unwrap();
        for (i, s) in HARD_FLOATS.iter().enumerate() {
            let read = back.nodes["node"].params[format!("p{i}")].as_f64().unwrap();
            assert_eq!(read.to_bits(), s.parse::<f64>().unwrap().to_bits(), "{s}");
        }
        back.write(&path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), first);
        assert_eq!(back, lock);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
