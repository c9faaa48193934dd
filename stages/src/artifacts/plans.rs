//! `plans.json`: per start the status, the dense path, the waypoints, what rescued it and, for
//! a whole-arm plan, its joints.

use field::plan::PlanResult;
use geom::audit::Reach;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StartPlan {
    pub start_id: usize,
    pub blocked: bool,
    #[serde(flatten)]
    pub plan: PlanResult,
    /// The joints that carry the TCP path, for a whole-arm plan (absent: the TCP path alone,
    /// which the executor follows by IK).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<ArmTrace>,
}

/// What a whole-arm plan adds to its TCP path ([`field::arm_plan::ArmPlan`]).
impl StartPlan {
    /// Whether a heuristic beyond descent on the field made this plan: an escape from a stall,
    /// a start branch other than the first choice, or the joint-space fallback's path.
    pub fn rescued(&self) -> bool {
        !self.plan.rescues.escapes.is_empty() || self.arm_rescued()
    }

    /// Whether a whole-arm plan's path is a retried start branch's or the fallback's.
    fn arm_rescued(&self) -> bool {
        self.arm.as_ref().is_some_and(|a| {
            // A joint-space search is a fallback after descents; alone (`plan_rrt_arm`) it is
            // the method.
            let fell_back = !a.attempts.is_empty() && a.fallback.as_ref().is_some_and(|f| f.found);
            a.branch_rank > 0 || fell_back
        })
    }

    /// Whether this plan's result is its rescue's ([`rescue_needed`]).
    pub fn rescue_needed(&self, reach: Reach) -> bool {
        rescue_needed(
            self.rescued(),
            !self.arm_rescued(),
            self.first_stall(),
            reach,
        )
    }

    /// Where the first descent stalled (before any escape or retry), as (distance m, angle °)
    /// to the goal; None when it did not stall.
    pub fn first_stall(&self) -> Option<(f64, f64)> {
        match self.arm.as_ref().and_then(|a| a.attempts.first()) {
            Some(first) => (first.status == field::plan::Status::Stall)
                .then_some((first.final_distance, first.final_angle_deg)),
            None => self.plan.first_stall(),
        }
    }
}

/// Whether a rescue made a result: one was taken (`rescued`), and it was more than escapes
/// (`escapes_only`) from a first stall already within the audit's `reach` of the goal. The
/// planner's tolerance is tighter than the audit's, so it may escape from a pose the audit
/// counts as the goal: the path up to that pose is part of the audited one and ends there, so
/// the field reached alone. A retried branch or a fallback is always the rescue's: its path is
/// not the first descent's.
pub fn rescue_needed(
    rescued: bool,
    escapes_only: bool,
    first_stall: Option<(f64, f64)>,
    reach: Reach,
) -> bool {
    rescued && !(escapes_only && first_stall.is_some_and(|(m, deg)| reach.met(m, deg)))
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmTrace {
    /// Every joint state of the plan, one per TCP pose of its `path`.
    pub joints: Vec<geom::ur10::Joints>,
    /// The start branch's rank among those clear at the start, nearest home first (0: the
    /// first choice; more: a retry).
    pub branch_rank: usize,
    /// Branches clear at the start and at the goal by the plan-time geometry.
    pub branches_clear: usize,
    /// The body's smallest clearance along the plan by the plan-time geometry (m).
    pub min_clearance_m: f64,
    /// Every branch tried, in order, and how its descent ended.
    pub attempts: Vec<field::arm_plan::Attempt>,
    /// The joint-space fallback's search, when no descent reached (a rescue: the joints are
    /// then its path if it found one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback: Option<field::arm_plan::Fallback>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlansJson {
    pub method: super::Method,
    /// What the plans must reach (absent: the grasp pose).
    #[serde(default, skip_serializing_if = "Reach::is_pose")]
    pub reach: Reach,
    pub plans: Vec<StartPlan>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use field::arm_plan::{Attempt, Fallback};
    use field::plan::{EscapeKind, EscapeTaken, Status};

    fn plan(arm: Option<ArmTrace>) -> StartPlan {
        let pose = ([0.5, 0.0, 0.3], [0.0, 1.0, 0.0, 0.0]);
        let mut plan = PlanResult::no_path(&pose, &pose, 0);
        plan.status = Status::Reached;
        StartPlan {
            start_id: 0,
            blocked: true,
            plan,
            arm,
        }
    }

    fn arm(branch_rank: usize, attempts: usize, found: Option<bool>) -> ArmTrace {
        let attempt = Attempt {
            status: Status::Stall,
            iterations: 10,
            final_distance: 0.2,
            final_angle_deg: 0.0,
            min_clearance_m: 0.05,
        };
        ArmTrace {
            joints: vec![],
            branch_rank,
            branches_clear: 2,
            min_clearance_m: 0.05,
            attempts: vec![attempt; attempts],
            fallback: found.map(|found| Fallback {
                found,
                unsearched: None,
                iterations: 5,
                nodes: 5,
                checks: 5,
            }),
        }
    }

    /// The plan with an escape from a stall `m` metres and `deg` degrees from the goal.
    fn escaped_at(mut p: StartPlan, m: f64, deg: f64) -> StartPlan {
        p.plan.rescues.escapes.push(EscapeTaken {
            kind: EscapeKind::Jump { m: 0.1 },
            after_iterations: 200,
            at: ([0.4, 0.1, 0.3], [0.0, 1.0, 0.0, 0.0]),
            to_goal_m: m,
            to_goal_deg: deg,
            phi_from: 0.3,
            phi_to: 0.2,
            rise: 0.0,
        });
        p
    }

    #[test]
    fn a_plan_is_rescued_by_an_escape_a_retried_branch_or_a_fallback_after_descents() {
        assert!(!plan(None).rescued());
        let escaped = escaped_at(plan(None), 0.2, 10.0);
        assert!(escaped.rescued() && escaped.first_stall() == Some((0.2, 10.0)));
        // The turn gate shapes every step of a row that sets it: not a rescue of one plan.
        let mut gated = plan(None);
        gated.plan.rescues.gated_steps = 40;
        assert!(!gated.rescued() && gated.first_stall().is_none());
        assert!(!plan(Some(arm(0, 1, None))).rescued());
        assert!(plan(Some(arm(1, 2, None))).rescued());
        assert!(plan(Some(arm(0, 8, Some(true)))).rescued());
        assert!(!plan(Some(arm(0, 8, Some(false)))).rescued());
        // The joint-space baseline's own search is its method, not a fallback.
        let rrt = plan(Some(arm(0, 0, Some(true))));
        assert!(!rrt.rescued() && rrt.first_stall().is_none());
        assert_eq!(plan(Some(arm(0, 1, None))).first_stall(), Some((0.2, 0.0)));
    }

    #[test]
    fn an_escape_needs_crediting_only_where_its_first_stall_lies_beyond_the_audits_reach() {
        use geom::audit::{REACH_DEG, REACH_M};
        let pose = Reach::Pose;
        assert!(!plan(None).rescue_needed(pose));
        // Clutter's case: 3 mm and 3° from x*, short of the planner's 2° and inside the audit's
        // 3 cm and 15°.
        assert!(!escaped_at(plan(None), 0.003, 3.0).rescue_needed(pose));
        assert!(escaped_at(plan(None), REACH_M + 0.001, 3.0).rescue_needed(pose));
        assert!(escaped_at(plan(None), 0.003, REACH_DEG + 0.1).rescue_needed(pose));
        // A position-only field's reach ignores the angle.
        assert!(!escaped_at(plan(None), 0.003, 90.0).rescue_needed(Reach::Position));
        // A retried branch's or a fallback's path is never the first descent's, however near
        // that descent stalled.
        let near = Attempt {
            final_distance: 0.003,
            final_angle_deg: 1.0,
            ..arm(1, 2, None).attempts[0].clone()
        };
        let mut retried = arm(1, 2, None);
        retried.attempts = vec![near.clone(), near.clone()];
        assert!(plan(Some(retried)).rescue_needed(pose));
        let mut fell_back = arm(0, 8, Some(true));
        fell_back.attempts = vec![near; 8];
        assert!(plan(Some(fell_back)).rescue_needed(pose));
    }
}
