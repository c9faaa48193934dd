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
        !self.plan.rescues.escapes.is_empty()
            || self.arm.as_ref().is_some_and(|a| {
                // A joint-space search is a fallback after descents; alone (`plan_rrt_arm`) it
                // is the method.
                let fell_back =
                    !a.attempts.is_empty() && a.fallback.as_ref().is_some_and(|f| f.found);
                a.branch_rank > 0 || fell_back
            })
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

    #[test]
    fn a_plan_is_rescued_by_an_escape_a_retried_branch_or_a_fallback_after_descents() {
        assert!(!plan(None).rescued());
        let mut escaped = plan(None);
        escaped.plan.rescues.escapes.push(EscapeTaken {
            kind: EscapeKind::Jump { m: 0.1 },
            after_iterations: 200,
            at: ([0.4, 0.1, 0.3], [0.0, 1.0, 0.0, 0.0]),
            to_goal_m: 0.2,
            to_goal_deg: 10.0,
            phi_from: 0.3,
            phi_to: 0.2,
            rise: 0.0,
        });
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
}
