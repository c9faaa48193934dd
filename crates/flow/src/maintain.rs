//! Store maintenance the commands share: checking every blob and record (`verify --store`, the
//! reliability benches) and finding and removing what nothing reaches (`gc`).

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use crate::inspect::resolve;
use crate::lock::LockFile;
use crate::plan::Plan;
use crate::store::Store;

/// What `verify --store` found.
pub struct StoreCheck {
    pub blobs: usize,
    pub records: usize,
    /// One line per problem, naming the blob path or the node (name and key) and file.
    pub problems: Vec<String>,
}

/// Re-hashes every blob and checks every record and that its blobs exist.
pub fn check_store(dir: &Path) -> Result<StoreCheck> {
    if !dir.join("objects").is_dir() {
        bail!("{}: not a store (no objects/)", dir.display());
    }
    let store = Store::open(dir)?;
    let mut problems = Vec::new();
    let blobs = store.list_blobs()?;
    for (hash, path) in &blobs {
        match crate::store::hash_file(path) {
            Ok(h) if h == *hash => {}
            Ok(h) => problems.push(format!(
                "blob {}: content hashes to {}",
                path.display(),
                &h[..12]
            )),
            Err(e) => problems.push(format!("blob {}: {e}", path.display())),
        }
    }
    let keys = store.list_records()?;
    for k in &keys {
        match store.read_record(k) {
            Err(d) => problems.push(format!("node {k}: {d}")),
            Ok(None) => {}
            Ok(Some(r)) => {
                for (file, e) in &r.outputs {
                    if !store.blob_path(&e.hash).exists() {
                        problems.push(format!(
                            "node {} ({k}): output `{file}`: blob {} missing",
                            r.name,
                            store.blob_path(&e.hash).display()
                        ));
                    }
                }
            }
        }
    }
    Ok(StoreCheck {
        blobs: blobs.len(),
        records: keys.len(),
        problems,
    })
}

/// What no declared node and no lock entry reaches: records (key, node name when readable)
/// and blobs (hash, path).
pub struct Unreached {
    pub records: Vec<(String, Option<String>)>,
    pub blobs: Vec<(String, PathBuf)>,
}

impl Unreached {
    /// The blobs' total size.
    pub fn bytes(&self) -> u64 {
        self.blobs
            .iter()
            .map(|(_, p)| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
            .sum()
    }
}

pub fn unreached(plan: &Plan, store: &Store, lock: &LockFile) -> Result<Unreached> {
    let states = resolve(plan, &plan.all_nodes(), store, lock);
    let mut keep: HashSet<String> = lock.nodes.values().map(|e| e.key.clone()).collect();
    keep.extend(states.values().filter_map(|s| s.key.clone()));
    let mut keep_blobs = HashSet::new();
    let mut records = Vec::new();
    for k in store.list_records()? {
        let rec = store.read_record(&k).ok().flatten();
        match rec {
            Some(r) if keep.contains(&k) => {
                keep_blobs.extend(r.outputs.values().map(|e| e.hash.clone()));
            }
            r => records.push((k, r.map(|r| r.name))),
        }
    }
    let blobs = store
        .list_blobs()?
        .into_iter()
        .filter(|(h, _)| !keep_blobs.contains(h))
        .collect();
    Ok(Unreached { records, blobs })
}

/// Removes the unreached records (and their logs) and blobs, then stale staging folders.
pub fn remove(store: &Store, unreached: &Unreached) {
    for (k, _) in &unreached.records {
        let _ = std::fs::remove_file(store.record_path(k));
        let _ = std::fs::remove_file(store.root.join(store.log_rel(k)));
    }
    for (_, p) in &unreached.blobs {
        let _ = crate::store::make_writable(p);
        let _ = std::fs::remove_file(p);
    }
    store.clean_stale_staging();
}
