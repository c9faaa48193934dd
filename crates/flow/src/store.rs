//! The content-addressed store.
//!
//! ```text
//! STORE/objects/ab/cdef…   blobs, named by the blake3 of their bytes, read-only
//! STORE/nodes/<key>.json   node records: params, inputs, output blobs, timings, host, log
//! STORE/logs/<key>.log     one log per node run
//! STORE/tmp/               staging; published into objects/ and nodes/ by atomic rename
//! STORE/locks/<key>.lock   per-node lock files (see `nodelock`)
//! ```
//!
//! Invariants: a record is written last, by rename, after every blob it names is in place (and
//! synced), so a record always names complete blobs; blobs are never modified in place; a blob
//! whose bytes no longer match its name is a cache miss, reported and removed, never used.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::host::hostname;
use crate::key::{Hash, Outputs};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct OutputEntry {
    pub hash: Hash,
    pub size: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InputRecord {
    pub name: String,
    pub key: Hash,
    pub outputs: Outputs,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    pub key: Hash,
    pub name: String,
    pub stage: String,
    pub version: u32,
    pub params: Value,
    pub inputs: BTreeMap<String, InputRecord>,
    pub outputs: BTreeMap<String, OutputEntry>,
    pub host: String,
    pub tool: String,
    pub started_unix_ms: u128,
    pub elapsed_ms: f64,
    /// Log path relative to the store.
    pub log: String,
    /// Run-dependent figures reported by the stage (timings); not part of any hash.
    #[serde(default)]
    pub metrics: BTreeMap<String, Value>,
    /// blake3 of the record's JSON with this field empty: a record edited or damaged anywhere
    /// (not only in its hashes) is detected. Set by [`Store::write_record`]; empty in records
    /// of stores written before it existed (accepted, with the structural checks only).
    #[serde(default)]
    pub checksum: String,
}

const CHECKSUM_FIELD: &[u8] = b"\"checksum\": \"";

/// Where the last `"checksum": "` of a record file starts: the checksum covers the bytes before.
fn checksum_field_at(bytes: &[u8]) -> Option<usize> {
    bytes
        .windows(CHECKSUM_FIELD.len())
        .rposition(|w| w == CHECKSUM_FIELD)
}

impl Record {
    /// The record's file: pretty JSON whose last field, `checksum`, is the blake3 of every byte
    /// before it. Hashing bytes, not a re-serialisation, keeps the check exact (serde_json's
    /// float parsing does not round-trip every value).
    pub fn to_file_bytes(&self) -> Result<Vec<u8>> {
        let mut r = self.clone();
        r.checksum.clear();
        let text = serde_json::to_string_pretty(&r)?;
        let at = checksum_field_at(text.as_bytes())
            .ok_or_else(|| anyhow!("record serialisation has no checksum field"))?;
        let prefix = &text.as_bytes()[..at];
        let h = blake3::hash(prefix).to_hex();
        let mut out = prefix.to_vec();
        out.extend_from_slice(format!("\"checksum\": \"{h}\"\n}}\n").as_bytes());
        Ok(out)
    }
    pub fn output_hashes(&self) -> Outputs {
        self.outputs
            .iter()
            .map(|(k, v)| (k.clone(), v.hash.clone()))
            .collect()
    }
}

fn is_hash(h: &str) -> bool {
    h.len() == 64
        && h.bytes()
            .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
}

/// A relative output path inside a node's outputs: no `..`, no absolute or empty parts.
fn is_safe_rel(rel: &str) -> bool {
    !rel.is_empty()
        && !rel.starts_with('/')
        && rel.split('/').all(|c| {
            !c.is_empty() && c != "." && c != ".." && !c.contains('\\') && !c.contains('\0')
        })
}

/// Parses and checks a node record: JSON of the right shape, hashes that are hashes (a blob
/// path is built from them) and output names that stay inside the node's folder.
pub fn parse_record(bytes: &[u8], path: &Path) -> std::result::Result<Record, Damage> {
    let bad = |error: String| Damage::RecordUnreadable {
        path: path.to_path_buf(),
        error,
    };
    let r: Record = serde_json::from_slice(bytes).map_err(|e| bad(e.to_string()))?;
    // Records written before checksums existed carry none; they get the structural checks only.
    if !r.checksum.is_empty() {
        let at = checksum_field_at(bytes)
            .ok_or_else(|| bad("the checksum field is not where it belongs".into()))?;
        if blake3::hash(&bytes[..at]).to_hex().as_str() != r.checksum {
            return Err(bad(
                "the record's checksum does not match its content (edited or damaged)".into(),
            ));
        }
    }
    if !is_hash(&r.key) {
        return Err(bad(format!("key {:?} is not a blake3 hash", r.key)));
    }
    for (rel, e) in &r.outputs {
        if !is_safe_rel(rel) {
            return Err(bad(format!(
                "output name {rel:?} is not a safe relative path"
            )));
        }
        if !is_hash(&e.hash) {
            return Err(bad(format!(
                "output `{rel}`: {:?} is not a blake3 hash",
                e.hash
            )));
        }
    }
    for (slot, i) in &r.inputs {
        for (rel, h) in &i.outputs {
            if !is_hash(h) || !is_safe_rel(rel) {
                return Err(bad(format!("input `{slot}`: output `{rel}` is malformed")));
            }
        }
    }
    Ok(r)
}

/// Why a cached node cannot be used.
#[derive(Debug, Clone)]
pub enum Damage {
    RecordUnreadable {
        path: PathBuf,
        error: String,
    },
    BlobMissing {
        file: String,
        hash: Hash,
        path: PathBuf,
    },
    BlobMismatch {
        file: String,
        hash: Hash,
        path: PathBuf,
        actual: Hash,
    },
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Damage::RecordUnreadable { path, error } => {
                write!(f, "record {} unreadable: {error}", path.display())
            }
            Damage::BlobMissing { file, path, .. } => {
                write!(f, "output `{file}`: blob {} missing", path.display())
            }
            Damage::BlobMismatch {
                file, path, actual, ..
            } => {
                write!(
                    f,
                    "output `{file}`: blob {} corrupt (content hashes to {})",
                    path.display(),
                    &actual[..12]
                )
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Store {
    pub root: PathBuf,
}

pub fn now_ms() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis())
        .unwrap_or(0)
}

/// Hashes a file by streaming it through blake3.
pub fn hash_file(path: &Path) -> std::io::Result<Hash> {
    let mut f = File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// All files under `dir` as sorted relative paths with `/` separators. Symlinks are refused
/// (an output must be bytes the stage wrote).
pub fn walk_files(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    fn go(base: &Path, dir: &Path, out: &mut Vec<(String, PathBuf)>) -> Result<()> {
        let mut entries: Vec<_> = fs::read_dir(dir)?.collect::<std::io::Result<_>>()?;
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let p = e.path();
            let ft = e.file_type()?;
            if ft.is_symlink() {
                bail!("{}: symlinks are not allowed in artifacts", p.display());
            } else if ft.is_dir() {
                go(base, &p, out)?;
            } else {
                let rel = p.strip_prefix(base)?.to_string_lossy().replace('\\', "/");
                out.push((rel, p));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    if dir.is_file() {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        out.push((name, dir.to_path_buf()));
        return Ok(out);
    }
    go(dir, dir, &mut out)?;
    Ok(out)
}

fn fsync_dir(dir: &Path) {
    if let Ok(f) = File::open(dir) {
        let _ = f.sync_all();
    }
}

impl Store {
    pub fn open(root: &Path) -> Result<Store> {
        for sub in ["objects", "nodes", "logs", "tmp", "locks"] {
            fs::create_dir_all(root.join(sub)).with_context(|| {
                format!("cannot create store directory {}", root.join(sub).display())
            })?;
        }
        Ok(Store {
            root: root.to_path_buf(),
        })
    }

    /// A store opened for reading only (status, explain, show, reports): it creates nothing, so
    /// a mistyped `--store` leaves no directory behind; a missing store reads as empty.
    pub fn read_only(root: &Path) -> Store {
        Store {
            root: root.to_path_buf(),
        }
    }

    pub fn blob_path(&self, hash: &str) -> PathBuf {
        let (a, b) = hash.split_at(2.min(hash.len()));
        self.root.join("objects").join(a).join(b)
    }
    pub fn record_path(&self, key: &str) -> PathBuf {
        self.root.join("nodes").join(format!("{key}.json"))
    }
    pub fn log_rel(&self, key: &str) -> String {
        format!("logs/{key}.log")
    }
    pub fn lock_path(&self, key: &str) -> PathBuf {
        self.root.join("locks").join(format!("{key}.lock"))
    }

    /// The record of `key`: `Ok(None)` when absent, `Err` with the damage when unreadable.
    pub fn read_record(&self, key: &str) -> std::result::Result<Option<Record>, Damage> {
        let path = self.record_path(key);
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(Damage::RecordUnreadable {
                    path,
                    error: e.to_string(),
                })
            }
        };
        match parse_record(&bytes, &path)? {
            r if r.key == key => Ok(Some(r)),
            r => Err(Damage::RecordUnreadable {
                path,
                error: format!("names key {} instead", r.key),
            }),
        }
    }

    /// Checks a blob's bytes against its name.
    pub fn verify_blob(&self, file: &str, hash: &str) -> std::result::Result<(), Damage> {
        let path = self.blob_path(hash);
        match hash_file(&path) {
            Ok(actual) if actual == hash => Ok(()),
            Ok(actual) => Err(Damage::BlobMismatch {
                file: file.into(),
                hash: hash.into(),
                path,
                actual,
            }),
            Err(_) => Err(Damage::BlobMissing {
                file: file.into(),
                hash: hash.into(),
                path,
            }),
        }
    }

    /// Checks every output blob of a record against its name, skipping those in `verified` (the
    /// caller's record of what it already checked) and adding those that pass.
    pub fn verify_outputs(
        &self,
        outputs: &BTreeMap<String, OutputEntry>,
        verified: &std::sync::Mutex<std::collections::HashSet<Hash>>,
    ) -> std::result::Result<(), Damage> {
        for (file, e) in outputs {
            if verified.lock().expect("verified").contains(&e.hash) {
                continue;
            }
            self.verify_blob(file, &e.hash)?;
            verified.lock().expect("verified").insert(e.hash.clone());
        }
        Ok(())
    }

    /// Removes a damaged node (record, and the bad blob) so that it is recomputed.
    pub fn discard(&self, key: &str, damage: &Damage) {
        let _ = fs::remove_file(self.record_path(key));
        if let Damage::BlobMismatch { path, .. } = damage {
            let _ = make_writable(path);
            let _ = fs::remove_file(path);
        }
    }

    /// A fresh staging directory, named so that its owner can be told (host, pid).
    pub fn staging_dir(&self, key: &str) -> Result<PathBuf> {
        let dir = self
            .root
            .join("tmp")
            .join(TempName::ours(key, TempKind::Staging).to_string());
        fs::create_dir_all(dir.join("out"))?;
        Ok(dir)
    }

    /// Moves every file of `out_dir` into objects/ (by hash) and returns the outputs.
    pub fn publish_blobs(&self, out_dir: &Path) -> Result<BTreeMap<String, OutputEntry>> {
        let mut outputs = BTreeMap::new();
        for (rel, path) in walk_files(out_dir)? {
            let hash = hash_file(&path).with_context(|| format!("hashing output {rel}"))?;
            let size = fs::metadata(&path)?.len();
            let dest = self.blob_path(&hash);
            if dest.exists() && self.verify_blob(&rel, &hash).is_ok() {
                let _ = fs::remove_file(&path);
            } else {
                File::open(&path)?.sync_all()?;
                let parent = dest.parent().expect("blob path has a parent");
                fs::create_dir_all(parent)?;
                set_readonly(&path)?;
                fs::rename(&path, &dest).with_context(|| {
                    format!("publishing {} -> {}", path.display(), dest.display())
                })?;
                fsync_dir(parent);
            }
            outputs.insert(rel, OutputEntry { hash, size });
        }
        Ok(outputs)
    }

    /// Writes a node record atomically (temp file, fsync, rename).
    pub fn write_record(&self, rec: &Record) -> Result<()> {
        let bytes = rec.to_file_bytes()?;
        let tmp = self.record_temp_path(&rec.key);
        {
            let mut f = File::create(&tmp)?;
            f.write_all(&bytes)?;
            f.sync_all()?;
        }
        fs::rename(&tmp, self.record_path(&rec.key))?;
        fsync_dir(&self.root.join("nodes"));
        Ok(())
    }

    /// Where a record is written before its rename into `nodes/`; the name carries this host and
    /// pid so that [`Store::clean_stale_staging`] on another host leaves it alone.
    pub fn record_temp_path(&self, key: &str) -> PathBuf {
        self.root
            .join("tmp")
            .join(TempName::ours(key, TempKind::Record).to_string())
    }

    /// Whether `root` holds a store (a read-only one may name a folder that does not exist).
    pub fn exists(&self) -> bool {
        self.root.join("objects").is_dir() && self.root.join("nodes").is_dir()
    }

    /// The keys of every record; none when the store does not exist.
    pub fn list_records(&self) -> Result<Vec<String>> {
        let mut keys = Vec::new();
        if !self.exists() {
            return Ok(keys);
        }
        for e in fs::read_dir(self.root.join("nodes"))? {
            let name = e?.file_name().to_string_lossy().into_owned();
            if let Some(k) = name.strip_suffix(".json") {
                keys.push(k.to_string());
            }
        }
        keys.sort();
        Ok(keys)
    }

    /// Every blob and its path; none when the store does not exist.
    pub fn list_blobs(&self) -> Result<Vec<(Hash, PathBuf)>> {
        let mut out = Vec::new();
        if !self.exists() {
            return Ok(out);
        }
        for d in fs::read_dir(self.root.join("objects"))? {
            let d = d?;
            if !d.file_type()?.is_dir() {
                continue;
            }
            let prefix = d.file_name().to_string_lossy().into_owned();
            for f in fs::read_dir(d.path())? {
                let f = f?;
                out.push((
                    format!("{prefix}{}", f.file_name().to_string_lossy()),
                    f.path(),
                ));
            }
        }
        out.sort();
        Ok(out)
    }

    /// Finds records whose key starts with `prefix`.
    pub fn find_key(&self, prefix: &str) -> Result<Option<String>> {
        let hits: Vec<String> = self
            .list_records()?
            .into_iter()
            .filter(|k| k.starts_with(prefix))
            .collect();
        match hits.len() {
            0 => Ok(None),
            1 => Ok(hits.into_iter().next()),
            n => Err(anyhow!("key prefix `{prefix}` is ambiguous ({n} records)")),
        }
    }

    /// Removes staging directories and record temp files left by dead processes of this host.
    ///
    /// A pid means nothing on another host (a shared store sees several), so only names that
    /// carry this host's name are candidates; names this version did not write are left alone.
    pub fn clean_stale_staging(&self) {
        let host = hostname();
        let Ok(rd) = fs::read_dir(self.root.join("tmp")) else {
            return;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(t) = TempName::parse(&name) else {
                continue;
            };
            if t.host == host && t.pid > 0 && !crate::host::pid_alive(t.pid) {
                let p = e.path();
                let _ = make_writable_tree(&p);
                if p.is_dir() {
                    let _ = fs::remove_dir_all(&p);
                } else {
                    let _ = fs::remove_file(&p);
                }
            }
        }
    }
}

/// What a file in `STORE/tmp/` is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TempKind {
    /// A node's staging directory (its `out/` is published into `objects/`).
    Staging,
    /// A node record before its rename into `nodes/`.
    Record,
}

impl TempKind {
    fn word(self) -> &'static str {
        match self {
            TempKind::Staging => "stage",
            TempKind::Record => "record",
        }
    }
}

/// The name of a temp entry, `<key>.<kind>.<host>.<pid>.<nonce>`: enough to tell its owner.
/// Keys and nonces are hex and pids decimal, so a host name may hold dots.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TempName {
    pub key: String,
    pub kind: TempKind,
    pub host: String,
    pub pid: i32,
    pub nonce: String,
}

impl TempName {
    /// A fresh name owned by this process on this host.
    pub fn ours(key: &str, kind: TempKind) -> TempName {
        TempName {
            key: key.to_string(),
            kind,
            host: hostname(),
            pid: std::process::id() as i32,
            nonce: crate::host::nonce(),
        }
    }

    pub fn parse(name: &str) -> Option<TempName> {
        let (key, rest) = name.split_once('.')?;
        let (kind, rest) = rest.split_once('.')?;
        let kind = [TempKind::Staging, TempKind::Record]
            .into_iter()
            .find(|k| k.word() == kind)?;
        let (rest, nonce) = rest.rsplit_once('.')?;
        let (host, pid) = rest.rsplit_once('.')?;
        Some(TempName {
            key: key.to_string(),
            kind,
            host: host.to_string(),
            pid: pid.parse().ok()?,
            nonce: nonce.to_string(),
        })
    }
}

impl std::fmt::Display for TempName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let TempName {
            key,
            kind,
            host,
            pid,
            nonce,
        } = self;
        write!(f, "{key}.{}.{host}.{pid}.{nonce}", kind.word())
    }
}

pub(crate) fn set_readonly(p: &Path) -> std::io::Result<()> {
    let mut perm = fs::metadata(p)?.permissions();
    perm.set_readonly(true);
    fs::set_permissions(p, perm)
}

#[allow(clippy::permissions_set_readonly_false)]
pub fn make_writable(p: &Path) -> std::io::Result<()> {
    let mut perm = fs::metadata(p)?.permissions();
    perm.set_readonly(false);
    fs::set_permissions(p, perm)
}

fn make_writable_tree(p: &Path) -> std::io::Result<()> {
    if p.is_dir() {
        for e in fs::read_dir(p)?.flatten() {
            let _ = make_writable_tree(&e.path());
        }
    }
    make_writable(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dead_pid() -> i32 {
        let mut c = std::process::Command::new("true").spawn().unwrap();
        c.wait().unwrap();
        c.id() as i32
    }

    #[test]
    fn temp_names_round_trip_with_dots_in_the_host() {
        let t = TempName {
            key: "ab12".into(),
            kind: TempKind::Record,
            host: "node7.cluster.example".into(),
            pid: 4242,
            nonce: "0f0f".into(),
        };
        assert_eq!(t.to_string(), "ab12.record.node7.cluster.example.4242.0f0f");
        assert_eq!(TempName::parse(&t.to_string()), Some(t));
        assert_eq!(TempName::parse("ab12.unknown.h.1.n"), None);
        assert_eq!(TempName::parse("ab12.record.1.n"), None, "no host");
    }

    #[test]
    fn start_up_cleaning_removes_only_this_hosts_dead_temp_files() {
        let dir = std::env::temp_dir().join(format!("flow-store-clean-{}", std::process::id()));
        let store = Store::open(&dir).unwrap();
        let pid = dead_pid();
        let name = |host: &str, kind| TempName {
            key: "k".into(),
            kind,
            host: host.into(),
            pid,
            nonce: "n".into(),
        };
        let here = hostname();
        let other = format!("{here}-other");
        let mine_rec = dir
            .join("tmp")
            .join(name(&here, TempKind::Record).to_string());
        let theirs_rec = dir
            .join("tmp")
            .join(name(&other, TempKind::Record).to_string());
        let mine_stage = dir
            .join("tmp")
            .join(name(&here, TempKind::Staging).to_string());
        let theirs_stage = dir
            .join("tmp")
            .join(name(&other, TempKind::Staging).to_string());
        fs::write(&mine_rec, "r").unwrap();
        fs::write(&theirs_rec, "r").unwrap();
        fs::create_dir_all(mine_stage.join("out")).unwrap();
        fs::create_dir_all(theirs_stage.join("out")).unwrap();
        store.clean_stale_staging();
        assert!(
            !mine_rec.exists() && !mine_stage.exists(),
            "this host's dead pid"
        );
        assert!(
            theirs_rec.exists() && theirs_stage.exists(),
            "another host's pid says nothing about liveness here"
        );
        let _ = fs::remove_dir_all(&dir);
    }
}
