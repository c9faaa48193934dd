//! Per-node lock files that work on a shared (network) filesystem.
//!
//! A lock is a file holding `host pid nonce`, written whole to a temp file and then hard-linked to
//! the lock's name (`link(2)` fails when the name exists: atomic on local filesystems and on NFS),
//! so that no lock is ever seen empty or half-written; content that is not an owner (what a crash
//! of an older runner, or damage, leaves) is judged stale after a short grace. No `flock`/`fcntl` locking is relied on. The holder refreshes the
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
        if fs::read(&self.path)
            .map(|c| c == self.content.as_bytes())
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

/// A lock file's bytes as an owner line, when they are one (empty or non-UTF-8 bytes are not).
fn as_text(bytes: &[u8]) -> &str {
    std::str::from_utf8(bytes).unwrap_or("")
}

fn is_stale(path: &Path, content: &str) -> bool {
    let age = fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|m| SystemTime::now().duration_since(m).ok());
    match owner(content) {
        Some((host, pid)) if host == hostname() && !pid_alive(pid) => return true,
        Some(_) => {}
        // Not a lock this runner wrote (empty, garbage, a truncated copy): nobody holds it. A
        // second's grace covers an older runner's lock caught between its creation and its write.
        None => return age.map(|a| a > GARBAGE_GRACE).unwrap_or(false),
    }
    age.map(|a| a > STALE_AFTER).unwrap_or(false)
}

/// How long an unreadable lock file is left alone before it is taken over.
const GARBAGE_GRACE: Duration = Duration::from_secs(1);

/// After this long waiting for a lock, say so once, naming its holder.
const SAY_WAITING_AFTER: Duration = Duration::from_secs(2);

/// Creates the lock file at `path` holding `content`, whole or not at all: the content goes to a
/// temp file first, which is then hard-linked to `path`. `Ok(false)` when `path` exists.
fn create_whole(path: &Path, content: &str) -> std::io::Result<bool> {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = path.with_file_name(format!("{name}.new.{}.{}", hostname(), nonce()));
    let written = (|| {
        let mut f = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        f.write_all(content.as_bytes())?;
        f.sync_all()
    })();
    let linked = written.and_then(|()| match fs::hard_link(&tmp, path) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        // NFS may report a link that was made as failed (a lost reply): the link count says.
        Err(e) => {
            use std::os::unix::fs::MetadataExt;
            match fs::metadata(&tmp) {
                Ok(m) if m.nlink() == 2 => Ok(true),
                _ => Err(e),
            }
        }
    });
    let _ = fs::remove_file(&tmp);
    linked
}

/// Takes the lock at `path`, waiting while a live process holds it, taking over a stale one,
/// and returning early when `done()` says the work was finished by the holder.
pub fn acquire(path: &Path, cancel: &AtomicBool, done: impl Fn() -> bool) -> Result<Acquired> {
    let content = format!("{} {} {}\n", hostname(), std::process::id(), nonce());
    let mut wait = Duration::from_millis(5);
    let started = std::time::Instant::now();
    let mut said = false;
    loop {
        match create_whole(path, &content) {
            Ok(true) => {
                held()
                    .lock()
                    .expect("lock registry")
                    .insert(path.to_path_buf());
                return Ok(Acquired::Locked(NodeLock {
                    path: path.to_path_buf(),
                    content,
                }));
            }
            Ok(false) => {
                if done() {
                    return Ok(Acquired::DoneByOther);
                }
                let other = match fs::read(path) {
                    Ok(b) => b,
                    // Released between our attempt and this read: try again at once.
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                    Err(e) => bail!("cannot read lock {}: {e}", path.display()),
                };
                if is_stale(path, as_text(&other)) {
                    let aside = path.with_extension(format!("stale.{}.{}", hostname(), nonce()));
                    if fs::rename(path, &aside).is_ok() {
                        // If what we moved is not the stale lock we judged, put it back.
                        let moved = fs::read(&aside).unwrap_or_default();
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
                    match owner(as_text(&other)) {
                        Some((host, pid)) => eprintln!(
                            "waiting for lock {}: held by process {pid} on host `{host}`; taken over if that process dies (or after {} s without a heartbeat)",
                            path.display(),
                            STALE_AFTER.as_secs()
                        ),
                        None => eprintln!(
                            "waiting for lock {}: it names no owner ({:?}); taken over {} s after it was last written",
                            path.display(),
                            String::from_utf8_lossy(&other).trim(),
                            GARBAGE_GRACE.as_secs()
                        ),
                    }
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
            && fs::read(&p)
                .map(|c| !is_stale(&p, as_text(&c)))
                .unwrap_or(false)
    })
}

/// Used by tests: true while a flag is unset.
pub static NEVER: AtomicBool = AtomicBool::new(false);

#[cfg(test)]
mod tests {
    use super::*;

    /// `acquire` on a lock file holding `bytes`, last written a minute ago; None if it did not
    /// return within 10 s (it used to wait for ever on an empty or non-UTF-8 lock).
    fn acquire_over(bytes: &'static [u8]) -> Option<bool> {
        let dir = std::env::temp_dir().join(format!("flow-nodelock-{}", nonce()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("k.lock");
        fs::write(&path, bytes).unwrap();
        let old = SystemTime::now() - Duration::from_secs(60);
        fs::File::options()
            .append(true)
            .open(&path)
            .unwrap()
            .set_modified(old)
            .unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let p = path.clone();
        std::thread::spawn(move || {
            let got = matches!(acquire(&p, &NEVER, || false), Ok(Acquired::Locked(_)));
            let _ = tx.send(got);
        });
        let got = rx.recv_timeout(Duration::from_secs(10)).ok();
        let _ = fs::remove_dir_all(&dir);
        got
    }

    #[test]
    fn an_empty_or_non_utf8_lock_file_is_taken_over_after_the_grace_instead_of_hanging() {
        assert_eq!(acquire_over(b""), Some(true), "empty lock");
        assert_eq!(
            acquire_over(b"\xff\xfe\x00lock"),
            Some(true),
            "non-UTF-8 lock"
        );
        assert_eq!(
            acquire_over(b"half a li"),
            Some(true),
            "truncated owner line"
        );
    }

    #[test]
    fn a_lock_is_created_whole_and_only_once() {
        let dir = std::env::temp_dir().join(format!("flow-nodelock-{}", nonce()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("k.lock");
        assert!(create_whole(&path, "h 1 n\n").unwrap());
        assert!(!create_whole(&path, "h 2 n\n").unwrap(), "the name exists");
        assert_eq!(fs::read_to_string(&path).unwrap(), "h 1 n\n");
        let left: Vec<_> = fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(left.len(), 1, "temp files left beside the lock");
        let _ = fs::remove_dir_all(&dir);
    }
}
