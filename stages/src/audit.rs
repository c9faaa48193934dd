//! audit: every metric of `docs/audit.md` against the scene's ground truth, per trial and aggregated
//! (mean ± std over successful trials, as the paper does). It audits `executed.json` (the
//! executed protocol) or `plans.json` directly (the planning-only protocol: the dense planned
//! path, no executor; joint states only where the plan has them, a whole-arm plan's).

use anyhow::{bail, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::audit::{audit_trial, Trial, TrialAudit};
use serde::{Deserialize, Serialize};

use crate::artifacts::{self, audit::aggregate, AuditJson, ExecutedJson, PlansJson, Protocol};
use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct AuditParams {
    /// How SR alone judges a trial a rescue acted on.
    pub alone: AloneRule,
}

/// How SR alone (what the field reached alone) judges a trial a rescue acted on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AloneRule {
    /// Where the rescue left from: an escape from a first stall the audit already counts as
    /// reached leaves the success the field's ([`artifacts::rescue_needed`]).
    #[default]
    WhereRescued,
    /// Any rescue makes the trial the rescue's (the rule before; preset `field=before`).
    AnyRescue,
}

pub struct Audit;

/// A first descent's stall short of the goal by the audit's own reach (a stall within 3 cm and
/// 15°, short of the planner's tighter tolerance, is a reach as the audit counts it).
fn stopped_short(first_stall: Option<(f64, f64)>, reach: geom::audit::Reach) -> bool {
    first_stall.is_some_and(|(m, deg)| !reach.met(m, deg))
}

/// Whether a method's rescues are the gripper planner's escapes alone.
fn method_escapes(method: artifacts::Method) -> bool {
    method.planner() == artifacts::Planner::Field
}

/// What the trials are audited against.
struct Truth<'a> {
    scene: &'a geom::scene::Scene,
    bodies: &'a [geom::scene::Body],
    goal: &'a nalgebra::Isometry3<f64>,
}

/// The executor's trials: the TCP of its joint states and the links at each.
fn executed_trials(truth: &Truth, ex: &ExecutedJson, rule: AloneRule) -> Vec<TrialAudit> {
    ex.trials
        .iter()
        .map(|t| {
            let e = &t.executed;
            let audit = audit_trial(
                truth.scene,
                truth.bodies,
                truth.goal,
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
                // Only the gripper's descents escape; a whole-arm plan's rescues are a retried
                // branch or the fallback.
                rescue_needed: (rule == AloneRule::WhereRescued).then(|| {
                    artifacts::rescue_needed(
                        t.rescued,
                        method_escapes(ex.method),
                        t.first_stall,
                        ex.reach,
                    )
                }),
                stalled_first: stopped_short(t.first_stall, ex.reach),
                ..audit
            }
        })
        .collect()
}

/// The plans themselves: the dense planned path, and a whole-arm plan's body at its joints.
fn planned_trials(truth: &Truth, plans: &PlansJson, rule: AloneRule) -> Vec<TrialAudit> {
    plans
        .plans
        .iter()
        .map(|p| {
            let audit = audit_trial(
                truth.scene,
                truth.bodies,
                truth.goal,
                plans.reach,
                &Trial {
                    start_id: p.start_id,
                    blocked: p.blocked,
                    stalled: p.plan.status == field::plan::Status::Stall,
                    tcp: &p.plan.path,
                    joints: p.arm.as_ref().map(|a| &a.joints[..]),
                    refused: p.plan.status.refusal().map(String::from),
                    execution_s: None,
                },
            );
            TrialAudit {
                rescued: p.rescued(),
                rescue_needed: (rule == AloneRule::WhereRescued)
                    .then(|| p.rescue_needed(plans.reach)),
                stalled_first: stopped_short(p.first_stall(), plans.reach),
                ..audit
            }
        })
        .collect()
}

impl TypedStage for Audit {
    type Params = AuditParams;
    const NAME: &'static str = "audit";
    // 6: the body's links are the capsules fitted to the URDF meshes; the gripper and the
    // table are counted, links and gripper apart.
    const VERSION: u32 = 6;
    const INPUTS: &'static [&'static str] = &["trajectories", "scene", "grasp"];
    const OUTPUTS: &'static [Output] = &[file(artifacts::AUDIT)];

    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![crate::common::field_at("alone", AloneRule::AnyRescue)]
    }

    fn run(&self, p: &AuditParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, bodies) = load_scene(ctx)?;
        let goal = crate::artifacts::read_grasp(ctx.input("grasp")?)?.tcp_pose();
        let input = ctx.input("trajectories")?;
        let truth = Truth {
            scene: &scene,
            bodies: &bodies,
            goal: &goal,
        };
        let (method, protocol, trials) = if input.files.contains_key(artifacts::EXECUTED) {
            let ex = artifacts::read_executed(input)?;
            let trials = executed_trials(&truth, &ex, p.alone);
            (ex.method, Protocol::Executed, trials)
        } else if input.files.contains_key(artifacts::PLANS) {
            let plans = artifacts::read_plans(input)?;
            let trials = planned_trials(&truth, &plans, p.alone);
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
    use geom::audit::Band;

    /// A trial that reached the goal clear of everything (or, `reached` false, one that stalled).
    fn trial(reached: bool, rescued: bool, stalled_first: bool) -> TrialAudit {
        TrialAudit {
            rescue_needed: Some(rescued),
            ..judged(reached, rescued, stalled_first)
        }
    }

    /// That trial, its rescue not yet judged.
    fn judged(reached: bool, rescued: bool, stalled_first: bool) -> TrialAudit {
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
            rescue_needed: None,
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
    fn an_escape_from_a_pose_the_audit_counts_as_reached_leaves_the_success_the_fields_alone() {
        let trials = [
            // Escaped from a stall 3 mm and 3° from the goal: inside the audit's reach.
            TrialAudit {
                rescue_needed: Some(false),
                ..judged(true, true, false)
            },
            // Escaped from a stall 30 cm short.
            trial(true, true, true),
        ];
        let a = aggregate(&trials);
        assert_eq!((a.sr_cf, a.sr_alone, a.rescued), (1.0, 0.5, 1.0));
        // Judged by the rule before (`AloneRule::AnyRescue`: not judged), any rescue counts.
        let before = trials.map(|t| TrialAudit {
            rescue_needed: None,
            ..t
        });
        assert_eq!(aggregate(&before).sr_alone, 0.0);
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
