//! audit: every metric of `docs/audit.md` against the scene's ground truth, per trial and aggregated
//! (mean ± std over successful trials, as the paper does). It audits `executed.json` (the
//! executed protocol) or `plans.json` directly (the planning-only protocol: the dense planned
//! path, no executor; joint states only where the plan has them, a whole-arm plan's).

use anyhow::{bail, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::audit::{audit_trial, Band, Trial, TrialAudit};
use serde::{Deserialize, Serialize};

use crate::artifacts;
use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AuditParams {}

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
    /// Reached and collision-free with no rescue (no escape, retried branch or fallback): what
    /// the field did alone, over all N.
    #[serde(default)]
    pub sr_alone: f64,
    /// The first descent stalled, before any escape (over all N).
    #[serde(default)]
    pub stall_first: f64,
    /// A rescue made the trajectory (over all N).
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
    pub method: String,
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
        sr_alone: of_all(&|t| t.success_cf && !t.rescued),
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

pub struct Audit;

/// A first descent's stall short of the goal by the audit's own reach (a stall within 3 cm and
/// 15°, short of the planner's tighter tolerance, is a reach as the audit counts it).
fn stopped_short(first_stall: Option<(f64, f64)>, reach: geom::audit::Reach) -> bool {
    first_stall.is_some_and(|(m, deg)| !reach.met(m, deg))
}

impl TypedStage for Audit {
    type Params = AuditParams;
    const NAME: &'static str = "audit";
    // 6: the body's links are the capsules fitted to the URDF meshes; the gripper and the
    // table are counted, links and gripper apart.
    const VERSION: u32 = 6;
    const INPUTS: &'static [&'static str] = &["trajectories", "scene", "grasp"];
    const OUTPUTS: &'static [Output] = &[file(artifacts::AUDIT)];

    fn run(&self, _: &AuditParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, bodies) = load_scene(ctx)?;
        let goal = crate::grasp::read_grasp(ctx.input("grasp")?)?.tcp_pose();
        let input = ctx.input("trajectories")?;
        let (method, protocol, trials): (String, Protocol, Vec<TrialAudit>) =
            if input.files.contains_key(artifacts::EXECUTED) {
                let ex = artifacts::read_executed(input)?;
                let trials = ex
                    .trials
                    .iter()
                    .map(|t| {
                        let e = &t.executed;
                        let audit = audit_trial(
                            &scene,
                            &bodies,
                            &goal,
                            ex.reach,
                            &Trial {
                                start_id: t.start_id,
                                blocked: t.blocked,
                                stalled: t.stall,
                                tcp: &e.tcp,
                                joints: Some(&e.joints),
                                refused: e.refused.clone(),
                                execution_s: e.refused.is_none().then_some(e.execution_time),
                            },
                        );
                        TrialAudit {
                            rescued: t.rescued,
                            stalled_first: stopped_short(t.first_stall, ex.reach),
                            ..audit
                        }
                    })
                    .collect();
                (ex.method, Protocol::Executed, trials)
            } else if input.files.contains_key(artifacts::PLANS) {
                let plans = artifacts::read_plans(input)?;
                let trials = plans
                    .plans
                    .iter()
                    .map(|p| {
                        let audit = audit_trial(
                            &scene,
                            &bodies,
                            &goal,
                            plans.reach,
                            &Trial {
                                start_id: p.start_id,
                                blocked: p.blocked,
                                stalled: p.plan.status == field::plan::Status::Stall,
                                tcp: &p.plan.path,
                                // A whole-arm plan's body is audited at its planned joints.
                                joints: p.arm.as_ref().map(|a| &a.joints[..]),
                                refused: p.plan.status.refusal().map(String::from),
                                execution_s: None,
                            },
                        );
                        TrialAudit {
                            rescued: p.rescued(),
                            stalled_first: stopped_short(p.first_stall(), plans.reach),
                            ..audit
                        }
                    })
                    .collect();
                (plans.method, Protocol::Planning, trials)
            } else {
                bail!(
                    "audit: input `{}` has neither executed.json nor plans.json",
                    input.node_name
                );
            };
        let agg = aggregate(&trials);
        tracing::info!(
            "audit {method} ({protocol}): SR {:.2}, SR_CF {:.2} (alone {:.2}), executed {}/{}, CF_GT {:.2}, bands {:.2}/{:.2}/{:.2}, stall {:.2} (before escapes {:.2})",
            agg.sr, agg.sr_cf, agg.sr_alone, agg.n_exec, agg.n, agg.cf_gt, agg.band_collide, agg.band_graze, agg.band_clear, agg.stall, agg.stall_first
        );
        artifacts::write_audit(
            ctx,
            &AuditJson {
                method,
                protocol,
                trials,
                aggregate: agg,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trial that reached the goal clear of everything (or, `reached` false, one that stalled).
    fn trial(reached: bool, rescued: bool, stalled_first: bool) -> TrialAudit {
        TrialAudit {
            start_id: 0,
            blocked: true,
            executed: true,
            refused: None,
            stall: !reached,
            success: reached,
            success_cf: reached,
            final_distance_m: Some(if reached { 0.0 } else { 0.3 }),
            orientation_error_deg: Some(0.0),
            orientation_error_axes_deg: Some([0.0; 3]),
            cf_gt: Some(true),
            clearance_m: Some(0.1),
            band: Some(Band::Clear),
            link_collision: None,
            gripper_collision: Some(0.0),
            contact_states: Vec::new(),
            trajectory_m: Some(0.5),
            execution_s: None,
            rescued,
            stalled_first,
        }
    }

    #[test]
    fn a_success_a_rescue_made_counts_in_sr_cf_but_not_in_sr_alone() {
        let trials = [
            trial(true, false, false),
            // Stalled, escaped, reached.
            trial(true, true, true),
            // Stalled, no escape found.
            trial(false, false, true),
            trial(true, false, false),
        ];
        let a = aggregate(&trials);
        assert_eq!((a.sr_cf, a.sr_alone), (0.75, 0.5));
        assert_eq!((a.stall, a.stall_first, a.rescued), (0.25, 0.5, 0.25));
    }

    #[test]
    fn a_first_stall_within_the_audits_reach_is_not_short_of_the_goal() {
        use geom::audit::{Reach, REACH_DEG, REACH_M};
        assert!(!stopped_short(None, Reach::Pose));
        // The planner's 5 mm / 2° are tighter than the audit's 3 cm / 15°.
        assert!(!stopped_short(Some((0.01, 4.0)), Reach::Pose));
        assert!(stopped_short(Some((REACH_M + 0.01, 0.0)), Reach::Pose));
        assert!(stopped_short(Some((0.0, REACH_DEG + 1.0)), Reach::Pose));
        assert!(!stopped_short(Some((0.0, 90.0)), Reach::Position));
    }
}
