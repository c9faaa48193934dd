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
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, SystemTime};

use anyhow::{bail, Result};

use crate::host::{hostname, nonce, pid_alive};

pub const HEARTBEAT: Duration = Duration::from_secs(5);
pub const STALE_AFTER: Duration = Duration::from_secs(60);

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

/// The owner a lock file names: "HOST PID NONCE\n", as [`acquire`] writes it.
fn owner(content: &str) -> Option<(&str, i32)> {
    let line = content.strip_suffix('\n')?;
    let mut it = line.split(' ');
    let (host, pid, nonce) = (it.next()?, it.next()?.parse().ok()?, it.next()?);
    (it.next().is_none() && !host.is_empty() && !nonce.is_empty()).then_some((host, pid))
}

fn is_stale(path: &Path, content: &str) -> bool {
    let age = fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|m| SystemTime::now().duration_since(m).ok());
    match owner(content) {
        Some((host, pid)) if host == hostname() && !pid_alive(pid) => return true,
        Some(_) => {}
        // Not a lock this runner wrote (garbage, a truncated copy): nobody holds it. A second's
        // grace covers a lock caught between its creation and its one write.
        None => return age.map(|a| a > GARBAGE_GRACE).unwrap_or(false),
    }
    age.map(|a| a > STALE_AFTER).unwrap_or(false)
}

/// How long an unreadable lock file is left alone before it is taken over.
const GARBAGE_GRACE: Duration = Duration::from_secs(1);

/// After this long waiting for a lock, say so once, naming its holder.
const SAY_WAITING_AFTER: Duration = Duration::from_secs(2);

/// Takes the lock at `path`, waiting while a live process holds it, taking over a stale one,
/// and returning early when `done()` says the work was finished by the holder.
pub fn acquire(path: &Path, cancel: &AtomicBool, done: impl Fn() -> bool) -> Result<Acquired> {
    let content = format!("{} {} {}\n", hostname(), std::process::id(), nonce());
    let mut wait = Duration::from_millis(5);
    let started = std::time::Instant::now();
    let mut said = false;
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
                if !said && started.elapsed() > SAY_WAITING_AFTER {
                    said = true;
                    let holder = match owner(&other) {
                        Some((host, pid)) => format!("process {pid} on host `{host}`"),
                        None => format!("an unreadable owner ({:?})", other.trim()),
                    };
                    eprintln!(
                        "waiting for lock {}: held by {holder}; taken over if that process dies (or after {} s without a heartbeat)",
                        path.display(),
                        STALE_AFTER.as_secs()
                    );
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
