//! `fidelity.json`: per plan how its path runs on D, and the aggregation.

use serde::{Deserialize, Serialize};

/// A path "climbs" D when it ascends more than this in all (m of D).
pub const CLIMB_M: f64 = 0.05;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrialFidelity {
    pub start_id: usize,
    pub blocked: bool,
    /// Samples of the dense path inside the grid (every half voxel).
    pub samples: usize,
    /// Share of them in a blocked or unreachable voxel of D.
    pub blocked_share: f64,
    /// D climbed along the path's free stretches (m of D).
    pub ascent_m: f64,
    pub d_first: Option<f64>,
    pub d_last: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct FidelityAggregate {
    pub n: usize,
    /// Share of the paths with a sample in a blocked voxel.
    pub entered: f64,
    /// Mean share of a path's samples in blocked voxels.
    pub blocked_share: f64,
    /// Mean D climbed per path (m), and the share of paths climbing more than [`CLIMB_M`].
    pub ascent_m: f64,
    pub climbing: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FidelityJson {
    pub method: super::Method,
    pub trials: Vec<TrialFidelity>,
    pub aggregate: FidelityAggregate,
}

pub fn aggregate(trials: &[TrialFidelity]) -> FidelityAggregate {
    let n = trials.len();
    let share = |f: &dyn Fn(&TrialFidelity) -> bool| {
        trials.iter().filter(|t| f(t)).count() as f64 / n.max(1) as f64
    };
    let mean =
        |f: &dyn Fn(&TrialFidelity) -> f64| trials.iter().map(f).sum::<f64>() / n.max(1) as f64;
    FidelityAggregate {
        n,
        entered: share(&|t| t.blocked_share > 0.0),
        blocked_share: mean(&|t| t.blocked_share),
        ascent_m: mean(&|t| t.ascent_m),
        climbing: share(&|t| t.ascent_m > CLIMB_M),
    }
}
