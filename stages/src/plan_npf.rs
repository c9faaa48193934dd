//! plan_npf: plans by damped gradient descent on the learned SE(3) field from every start
//! (in parallel), through the fused evaluator. `plans.json`: per start the status (reached,
//! stall, max-iterations), iterations, final errors, the dense path and the decimated waypoints.
//! Per-query planning times are run-dependent, so they go to the node record (`metrics`), not
//! into the artifact.

use std::cell::Cell;

use anyhow::{bail, Context, Result};
use field::clearance::ClearanceEval;
use field::eval::{pose_f32, PsiEval};
use field::plan::{descend_with_escapes, EscapeConfig, GuardConfig, PlanConfig, PlanResult};
use flow::{file, Output, StageCtx, TypedStage};
use geom::audit::Reach;
use nalgebra::UnitQuaternion;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::train::load_model;

/// The clearance head a distill node wrote beside its model.
pub fn load_clearance(input: &flow::InputFiles) -> Result<field::clearance::Clearance> {
    let meta: crate::distill::ClearanceJson = serde_json::from_str(
        &input
            .read_string("clearance.json")
            .with_context(|| format!("plan_npf: `repulsive` and `guard` need the clearance head, and the model input `{}` has none (distill writes it when clearance.enabled)", input.node_name))?,
    )
    .with_context(|| format!("{}: clearance.json", input.node_name))?;
    field::clearance::from_safetensors(
        &meta.config,
        meta.centre,
        &input.read("clearance.safetensors")?,
        &format!("{}: clearance.safetensors", input.node_name),
    )
}

/// The clearance head the planner steers with when `repulsive` ≠ 0 or guards with when
/// `guard` is set (None otherwise).
pub fn planner_head(
    input: &flow::InputFiles,
    p: &PlanNpfParams,
) -> Result<Option<field::clearance::Clearance>> {
    if p.repulsive == 0.0 && p.guard.is_none() {
        return Ok(None);
    }
    if !p.repulsive.is_finite() {
        bail!("plan_npf: repulsive must be finite, got {}", p.repulsive);
    }
    load_clearance(input).map(Some)
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanNpfParams {
    pub planner: PlanConfig,
    /// Escapes from stalls (beyond the paper).
    pub escape: EscapeConfig,
    /// Weight w of the repulsive clearance head: descent on φ + w·ρ̂ (0, the default, leaves
    /// it off for steering, as the paper does). Needs a distill output with the head.
    pub repulsive: f64,
    /// The clearance guard (beyond the paper; [`GuardConfig`]): descent may not climb ρ̂ in the
    /// inflation margin. Needs the head. Absent from the params when off, so keys made before
    /// it still hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub guard: Option<GuardConfig>,
    /// The method's name in plans and audits (`npf_nav`, `npf_img`).
    pub method: String,
}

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
    pub method: String,
    /// What the plans must reach (absent: the grasp pose).
    #[serde(default, skip_serializing_if = "Reach::is_pose")]
    pub reach: Reach,
    pub plans: Vec<StartPlan>,
}

impl Default for PlanNpfParams {
    fn default() -> Self {
        PlanNpfParams {
            planner: PlanConfig::default(),
            escape: EscapeConfig::default(),
            repulsive: 0.0,
            guard: None,
            method: "npf".into(),
        }
    }
}

pub struct PlanNpf;

/// The gradient the planner descends at a TCP pose: ∇φ of the field (plus `w`·∇ρ̂ when
/// `p.repulsive` = w ≠ 0, and guarded by ρ̂ when `p.guard` is set, both of which need the head),
/// as (∇ₓ, ∇_r). Each step the guard changes counts one in `guarded`.
pub fn planner_gradient<'a>(
    eval: &'a PsiEval,
    head: Option<&'a ClearanceEval>,
    p: &'a PlanNpfParams,
    goal: &'a ([f64; 3], [f64; 4]),
    guarded: &'a Cell<usize>,
) -> impl Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) + 'a {
    // The head is evaluated once a step, for the weight and the guard alike.
    let steer = head.filter(|_| p.repulsive != 0.0 || p.guard.is_some());
    move |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (xf, rot) = pose_f32(x, q);
        let (_, gx, gr) = eval.se3(&xf, &rot);
        let mut gx = gx.map(|v| v as f64);
        if let Some((rho, grad_rho)) = steer.map(|h| h.value_grad(&xf)) {
            let grad_rho = grad_rho.map(|v| v as f64);
            if p.repulsive != 0.0 {
                for j in 0..3 {
                    gx[j] += p.repulsive * grad_rho[j];
                }
            }
            if let Some(g) = &p.guard {
                let to_goal = (0..3)
                    .map(|j| (x[j] - goal.0[j]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let kept = g.apply(gx, rho as f64, grad_rho, to_goal);
                if kept != gx {
                    guarded.set(guarded.get() + 1);
                }
                gx = kept;
            }
        }
        (gx, gr.map(|v| v as f64))
    }
}

/// The planner's settings for a field: a position-only field cannot turn the gripper, so its
/// reach and progress are judged by position alone.
pub fn planner_config(eval: &PsiEval, planner: &PlanConfig) -> PlanConfig {
    match reach_of(eval) {
        Reach::Pose => planner.clone(),
        Reach::Position => PlanConfig {
            eps_rot_deg: f64::INFINITY,
            c: 0.0,
            ..planner.clone()
        },
    }
}

/// One query: descent on the field ([`planner_gradient`]) from a start to the goal pose, with
/// `p.escape`'s escapes from stalls.
pub fn plan_one(
    eval: &PsiEval,
    head: Option<&ClearanceEval>,
    p: &PlanNpfParams,
    s: &geom::grasp::Start,
    goal: &([f64; 3], [f64; 4]),
) -> PlanResult {
    // The head steers only at a non-zero weight.
    let repel = head
        .filter(|_| p.repulsive != 0.0)
        .map(|h| (h, p.repulsive));
    let guarded = Cell::new(0);
    let grad = planner_gradient(eval, head, p, goal, &guarded);
    let value = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (xf, rot) = pose_f32(x, q);
        let mut v = eval.se3(&xf, &rot).0 as f64;
        if let Some((h, w)) = repel {
            v += w * h.value_grad(&xf).0 as f64;
        }
        v
    };
    let mut plan = descend_with_escapes(
        &grad,
        &value,
        &(s.position, s.quat_wxyz),
        goal,
        &planner_config(eval, &p.planner),
        &p.escape,
    );
    plan.rescues.guarded_steps = guarded.get();
    plan
}

/// Records per-query planning times (ms) in the node's metrics (`plan_ms`, `median_ms`: they
/// depend on the machine, so they stay out of the artifact) and returns the median.
pub fn record_plan_times(ctx: &mut StageCtx, mut ms: Vec<f64>) -> f64 {
    ctx.metric("plan_ms", ms.clone());
    ms.sort_by(f64::total_cmp);
    let median = ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN);
    ctx.metric("median_ms", median);
    median
}

/// What a field's plans must reach: a position-only field cannot turn the gripper.
pub fn reach_of(eval: &PsiEval) -> Reach {
    if eval.position_only {
        Reach::Position
    } else {
        Reach::Pose
    }
}

impl TypedStage for PlanNpf {
    type Params = PlanNpfParams;
    const NAME: &'static str = "plan_npf";
    // 4: success needs eps_pos and eps_rot_deg both (was d_SE3 < eps).
    // 5: a position-only field's plans reach by position alone (they stalled on orientation).
    // 6: escapes from stalls (`escape`).
    // 8: each plan records its rescues (escapes taken and where, gated and guarded steps).
    const VERSION: u32 = 8;
    const INPUTS: &'static [&'static str] = &["model", "starts", "grasp"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::PLANS)];

    fn validate(&self, p: &PlanNpfParams) -> Result<()> {
        p.planner.validate()?;
        if let Some(g) = &p.guard {
            g.validate()?;
        }
        p.escape.validate()
    }

    fn run(&self, p: &PlanNpfParams, ctx: &mut StageCtx) -> Result<()> {
        let model = load_model(ctx.input("model")?)?;
        let starts = crate::starts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::grasp::read_grasp(ctx.input("grasp")?)?;
        let eval = PsiEval::new(&model);
        let head = planner_head(ctx.input("model")?, p)?.map(|h| h.eval());
        let goal = (grasp.position, grasp.quat_wxyz);
        let results: Vec<(StartPlan, f64)> = starts
            .par_iter()
            .map(|s| {
                let t0 = std::time::Instant::now();
                let plan = plan_one(&eval, head.as_ref(), p, s, &goal);
                (
                    StartPlan {
                        start_id: s.id,
                        blocked: s.blocked,
                        plan,
                        arm: None,
                    },
                    t0.elapsed().as_secs_f64() * 1e3,
                )
            })
            .collect();
        let median = record_plan_times(ctx, results.iter().map(|r| r.1).collect());
        for (r, t) in &results {
            tracing::info!("start {} ({}): {:?} after {} iterations, {:.3} m / {:.1}° left, {} waypoints, {t:.2} ms", r.start_id, if r.blocked { "blocked" } else { "unblocked" }, r.plan.status, r.plan.iterations, r.plan.final_distance, r.plan.final_angle_deg, r.plan.waypoints.len());
        }
        let reached = results
            .iter()
            .filter(|r| r.0.plan.status == field::plan::Status::Reached)
            .count();
        tracing::info!(
            "plan_npf: {reached}/{} reached; median {median:.2} ms per query",
            results.len()
        );
        crate::artifacts::write_plans(
            ctx,
            &PlansJson {
                method: p.method.clone(),
                reach: reach_of(&eval),
                plans: results.into_iter().map(|r| r.0).collect(),
            },
        )
    }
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

    #[test]
    fn a_turn_radius_that_is_not_positive_is_refused_by_name() {
        let with = |r: f64| {
            let mut p = PlanNpfParams::default();
            p.planner.turn_within_m = Some(r);
            PlanNpf.validate(&p)
        };
        for r in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            let e = with(r).unwrap_err().to_string();
            assert!(e.contains("planner.turn_within_m"), "{e}");
        }
        with(0.25).unwrap();
    }
}
