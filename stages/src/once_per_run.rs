//! Fits that several nodes of one run compute alike, done once per process. A distill node's
//! body and clearance heads depend on the navigation field, the grasp and their own configs,
//! not on the distillation's other params, so a scene's distillation seeds (`steep`'s rows
//! `seed=1` and `seed=2` beside seed 0) fit the same heads. Each fit is deterministic for any thread count, so a node that reuses
//! one writes the bytes it would have computed: the node keys and the lock are untouched, and
//! only the time changes. Nodes run in other processes (Slurm jobs, another `npf run`) fit
//! their own. Fits are kept for the life of the process: a pair of heads is a few hundred kB,
//! and all the pipeline's studies together hold 52 distinct ones.

use std::any::Any;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use anyhow::Result;

/// A fit's identity: blake3 of everything it reads (its caller's to make complete).
pub(crate) type Key = [u8; 32];

type Slot = Arc<Mutex<Option<Box<dyn Any + Send>>>>;

fn slots() -> MutexGuard<'static, HashMap<Key, Slot>> {
    static SLOTS: OnceLock<Mutex<HashMap<Key, Slot>>> = OnceLock::new();
    // A panic elsewhere while holding the map leaves it whole (insertions are single calls).
    SLOTS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|e| e.into_inner())
}

/// Whether [`once`] fitted now or handed over an earlier node's fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Made {
    Now,
    Earlier,
}

/// What `key`'s fit gave an earlier node of this process, or `fit()`'s result now. One node at
/// a time fits a key: a second one with it waits and takes the first's result. A fit that
/// fails (or is cancelled) is not kept, so the next node with the key fits it itself.
pub(crate) fn once<T: Clone + Send + 'static>(
    key: Key,
    fit: impl FnOnce() -> Result<T>,
) -> Result<(T, Made)> {
    let slot = slots().entry(key).or_default().clone();
    let mut held = slot.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(v) = held.as_ref().and_then(|v| v.downcast_ref::<T>()) {
        return Ok((v.clone(), Made::Earlier));
    }
    let v = fit()?;
    *held = Some(Box::new(v.clone()));
    Ok((v, Made::Now))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn key(n: u8) -> Key {
        *blake3::hash(&[b'k', n, std::process::id() as u8]).as_bytes()
    }

    #[test]
    fn a_key_is_fitted_once_and_every_caller_gets_that_fits_value() {
        let fits = AtomicUsize::new(0);
        let fit = || {
            fits.fetch_add(1, Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(50));
            Ok(vec![1.5f32, 2.5])
        };
        let k = key(1);
        let got: Vec<(Vec<f32>, Made)> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4).map(|_| s.spawn(|| once(k, fit).unwrap())).collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(fits.load(Ordering::SeqCst), 1);
        assert!(got.iter().all(|(v, _)| v == &[1.5, 2.5]));
        let made: Vec<Made> = got.iter().map(|g| g.1).collect();
        assert_eq!(
            made.iter().filter(|&&m| m == Made::Now).count(),
            1,
            "{made:?}"
        );
        // Another key is its own fit.
        assert_eq!(once(key(2), || Ok(7u32)).unwrap(), (7, Made::Now));
    }

    #[test]
    fn a_failed_fit_is_not_kept_and_the_next_caller_fits_again() {
        let k = key(3);
        let err = once::<u32>(k, || anyhow::bail!("no blocked voxel")).unwrap_err();
        assert_eq!(err.to_string(), "no blocked voxel");
        assert_eq!(once(k, || Ok(5u32)).unwrap(), (5, Made::Now));
        assert_eq!(once(k, || Ok(6u32)).unwrap(), (5, Made::Earlier));
    }
}
