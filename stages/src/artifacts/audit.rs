//! `audit.json`: per trial and aggregated figures (docs/audit.md), and the aggregation the
//! report pools rows with.

use geom::audit::{Band, TrialAudit};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct MeanStd {
    pub mean: Option<f64>,
    pub std: Option<f64>,
}

/// Mean and (population) standard deviation; both None for no values.
pub fn mean_std(xs: &[f64]) -> MeanStd {
    if xs.is_empty() {
        return MeanStd::default();
    }
    let m = xs.iter().sum::<f64>() / xs.len() as f64;
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64;
    MeanStd {
        mean: Some(m),
        std: Some(v.sqrt()),
    }
}

/// A study row's figures. Denominators: SR, `sr_cf` and stall over all N trials (a refused or
/// no-path trial is a failure); CF_GT and the bands over the N_exec trials with a trajectory;
/// means ± std over successful trials, as the paper does.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Aggregate {
    pub n: usize,
    pub n_exec: usize,
    pub sr: f64,
    /// Reached and collision-free against ground truth (the TCP path, the gripper and every link,
    /// against the obstacles and the table).
    pub sr_cf: f64,
    pub cf_gt: f64,
    pub band_collide: f64,
    pub band_graze: f64,
    pub band_clear: f64,
    pub stall: f64,
    /// Reached and collision-free with no rescue that made the result (no retried branch or
    /// fallback, and no escape but from a first stall already within the audit's reach; by the
    /// rule `audit.alone: any-rescue`, no rescue at all): what the field did alone, over all N.
    #[serde(default)]
    pub sr_alone: f64,
    /// The first descent stalled, before any escape (over all N).
    #[serde(default)]
    pub stall_first: f64,
    /// A rescue acted on the trajectory, needed or not (over all N).
    #[serde(default)]
    pub rescued: f64,
    /// Over successful trials.
    pub clearance_m: MeanStd,
    pub link_coll: MeanStd,
    /// Share of states with the gripper in contact (over successful trials).
    #[serde(default)]
    pub gripper_coll: MeanStd,
    pub traj_m: MeanStd,
    pub exec_s: MeanStd,
    pub oe_deg: MeanStd,
    /// Mean |orientation error| about tool x, y, z (degrees) over the trials with a trajectory
    /// (not just the successful ones: a blind axis shows in the failures).
    pub oe_axes_deg: Option<[f64; 3]>,
    /// Trials without a trajectory and why: "start 3: pose 12 of 40 is unreachable".
    pub refusals: Vec<String>,
}

/// How the trials were obtained: the executor's joint trajectories, or the plans themselves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// `executed.json`: the kinematic UR10's joint states, links audited at each.
    Executed,
    /// `plans.json`: the dense planned path (joints only where the plan has them).
    Planning,
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Protocol::Executed => "executed",
            Protocol::Planning => "planning",
        })
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AuditJson {
    pub method: super::Method,
    pub protocol: Protocol,
    pub trials: Vec<TrialAudit>,
    pub aggregate: Aggregate,
}

pub fn aggregate(trials: &[TrialAudit]) -> Aggregate {
    let n = trials.len();
    let of_all = |f: &dyn Fn(&TrialAudit) -> bool| {
        trials.iter().filter(|t| f(t)).count() as f64 / n.max(1) as f64
    };
    let n_exec = trials.iter().filter(|t| t.executed).count();
    let of_exec = |f: &dyn Fn(&TrialAudit) -> bool| {
        trials.iter().filter(|t| t.executed && f(t)).count() as f64 / n_exec.max(1) as f64
    };
    let ok: Vec<&TrialAudit> = trials.iter().filter(|t| t.success).collect();
    let col = |f: &dyn Fn(&TrialAudit) -> Option<f64>| {
        mean_std(&ok.iter().filter_map(|t| f(t)).collect::<Vec<_>>())
    };
    Aggregate {
        n,
        n_exec,
        sr: of_all(&|t| t.success),
        sr_cf: of_all(&|t| t.success_cf),
        cf_gt: of_exec(&|t| t.cf_gt == Some(true)),
        band_collide: of_exec(&|t| t.band == Some(Band::Collide)),
        band_graze: of_exec(&|t| t.band == Some(Band::Graze)),
        band_clear: of_exec(&|t| t.band == Some(Band::Clear)),
        stall: of_all(&|t| t.stall),
        sr_alone: of_all(&|t| t.success_cf && !t.rescue_needed.unwrap_or(t.rescued)),
        stall_first: of_all(&|t| t.stalled_first),
        rescued: of_all(&|t| t.rescued),
        clearance_m: col(&|t| t.clearance_m),
        link_coll: col(&|t| t.link_collision),
        gripper_coll: col(&|t| t.gripper_collision),
        traj_m: col(&|t| t.trajectory_m),
        exec_s: col(&|t| t.execution_s),
        oe_deg: col(&|t| t.orientation_error_deg),
        oe_axes_deg: {
            let axes: Vec<[f64; 3]> = trials
                .iter()
                .filter_map(|t| t.orientation_error_axes_deg)
                .collect();
            (!axes.is_empty()).then(|| {
                [0, 1, 2].map(|k| axes.iter().map(|a| a[k].abs()).sum::<f64>() / axes.len() as f64)
            })
        },
        refusals: trials
            .iter()
            .filter_map(|t| {
                t.refused
                    .as_ref()
                    .map(|why| format!("start {}: {why}", t.start_id))
            })
            .collect(),
    }
}
