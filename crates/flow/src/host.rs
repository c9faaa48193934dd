//! This process's identity on a shared store: the host's name, liveness of a pid here, and
//! nonces for names no other process picks. The store (temp names) and the node locks (owners)
//! both use it; a pid means something only together with the host it was read on.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::SystemTime;

/// The kernel's host name (`gethostname`), or "unknown".
pub fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into buf.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr() as *mut libc::c_char, buf.len()) };
    if rc != 0 {
        return "unknown".into();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// 12 hex digits from the host, the time, the pid and a counter: unique among the processes of
/// every host sharing a store (two hosts' runners may have the same pid, e.g. pid 1 of a
/// container each).
pub fn nonce() -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let t = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let c = COUNTER.fetch_add(1, Ordering::Relaxed);
    let h = blake3::hash(format!("{}-{t}-{}-{c}", hostname(), std::process::id()).as_bytes());
    h.to_hex()[..12].to_string()
}

/// Whether `pid` names a live process *on this host* (in this pid namespace).
pub fn pid_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}
