//! Per-node lock files that work on a shared (network) filesystem.
//!
//! A lock is a file created with `O_CREAT|O_EXCL` (atomic on local filesystems and on NFSv3+),
//! holding `host pid nonce`. No `flock`/`fcntl` locking is relied on. The holder refreshes the
//! file's mtime every [`HEARTBEAT`]; a lock is *stale* when its owner is on this host and its pid
//! is dead, or when its mtime is older than [`STALE_AFTER`] (an owner on another host that died).
//! A stale lock is taken over by renaming it aside (only one taker's rename succeeds) and
//! creating a fresh one.
//!
//! Locks only prevent duplicate work: correctness never depends on them, because publishing is
//! atomic and a node's bytes are a function of its key.

use std::collections::HashSet;
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, SystemTime};

use anyhow::{bail, Result};

pub const HEARTBEAT: Duration = Duration::from_secs(5);
pub const STALE_AFTER: Duration = Duration::from_secs(60);

pub fn nonce() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let t = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let c = COUNTER.fetch_add(1, Ordering::Relaxed);
    let h = blake3::hash(format!("{t}-{}-{c}", std::process::id()).as_bytes());
    h.to_hex()[..12].to_string()
}

pub fn pid_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

fn held() -> &'static Mutex<HashSet<PathBuf>> {
    static HELD: OnceLock<Mutex<HashSet<PathBuf>>> = OnceLock::new();
    HELD.get_or_init(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(HEARTBEAT);
            let paths: Vec<PathBuf> = held()
                .lock()
                .map(|h| h.iter().cloned().collect())
                .unwrap_or_default();
            for p in paths {
                if let Ok(f) = OpenOptions::new().append(true).open(&p) {
                    let _ = f.set_modified(SystemTime::now());
                }
            }
        });
        Mutex::new(HashSet::new())
    })
}

/// A held node lock; released on drop.
#[derive(Debug)]
pub struct NodeLock {
    path: PathBuf,
    content: String,
}

impl Drop for NodeLock {
    fn drop(&mut self) {
        if let Ok(mut h) = held().lock() {
            h.remove(&self.path);
        }
        // Only remove the file if it is still ours.
        if fs::read_to_string(&self.path)
            .map(|c| c == self.content)
            .unwrap_or(false)
        {
            let _ = fs::remove_file(&self.path);
        }
    }
}

pub enum Acquired {
    Locked(NodeLock),
    /// `done()` became true while waiting: another process finished the node.
    DoneByOther,
}

fn is_stale(path: &Path, content: &str) -> bool {
    let mut it = content.split_whitespace();
    let (host, pid) = (
        it.next().unwrap_or(""),
        it.next().and_then(|p| p.parse::<i32>().ok()),
    );
    if host == crate::store::hostname() {
        if let Some(pid) = pid {
            if !pid_alive(pid) {
                return true;
            }
        }
    }
    let age = fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|m| SystemTime::now().duration_since(m).ok());
    age.map(|a| a > STALE_AFTER).unwrap_or(false)
}

/// Takes the lock at `path`, waiting while a live process holds it, taking over a stale one,
/// and returning early when `done()` says the work was finished by the holder.
pub fn acquire(path: &Path, cancel: &AtomicBool, done: impl Fn() -> bool) -> Result<Acquired> {
    let content = format!(
        "{} {} {}\n",
        crate::store::hostname(),
        std::process::id(),
        nonce()
    );
    let mut wait = Duration::from_millis(5);
    loop {
        match OpenOptions::new().write(true).create_new(true).open(path) {
            Ok(mut f) => {
                f.write_all(content.as_bytes())?;
                f.sync_all()?;
                held()
                    .lock()
                    .expect("lock registry")
                    .insert(path.to_path_buf());
                return Ok(Acquired::Locked(NodeLock {
                    path: path.to_path_buf(),
                    content,
                }));
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                if done() {
                    return Ok(Acquired::DoneByOther);
                }
                let other = fs::read_to_string(path).unwrap_or_default();
                if !other.is_empty() && is_stale(path, &other) {
                    let aside = path.with_extension(format!("stale.{}", nonce()));
                    if fs::rename(path, &aside).is_ok() {
                        // If what we moved is not the stale lock we judged, put it back.
                        let moved = fs::read_to_string(&aside).unwrap_or_default();
                        if moved != other && fs::hard_link(&aside, path).is_err() {
                            tracing::warn!("lock {} changed hands during takeover", path.display());
                        }
                        let _ = fs::remove_file(&aside);
                    }
                    continue;
                }
                if cancel.load(Ordering::Relaxed) {
                    return Err(anyhow::Error::new(crate::stage::Cancelled)
                        .context(format!("while waiting for lock {}", path.display())));
                }
                std::thread::sleep(wait);
                wait = (wait * 2).min(Duration::from_millis(200));
            }
            Err(e) => bail!("cannot create lock {}: {e}", path.display()),
        }
    }
}

/// Whether any lock under `dir` is held by a live owner (used by `gc`).
pub fn any_live(dir: &Path) -> bool {
    let Ok(rd) = fs::read_dir(dir) else {
        return false;
    };
    rd.flatten().any(|e| {
        let p = e.path();
        p.extension().map(|x| x == "lock").unwrap_or(false)
            && fs::read_to_string(&p)
                .map(|c| !is_stale(&p, &c))
                .unwrap_or(false)
    })
}

/// Used by tests: true while a flag is unset.
pub static NEVER: AtomicBool = AtomicBool::new(false);
