//! plan_npf: plans by damped gradient descent on the learned SE(3) field from every start
//! (in parallel), through the fused evaluator. `plans.json`: per start the status (reached,
//! stall, max-iterations), iterations, final errors, the dense path and the decimated waypoints.
//! Per-query planning times are run-dependent, so they go to the node record (`metrics`), not
//! into the artifact.

use anyhow::Result;
use field::eval::PsiEval;
use flow::{file, Output, StageCtx, TypedStage};
use rayon::prelude::*;

use crate::artifacts::load_model;
use crate::artifacts::{Planner, PlansJson, StartPlan};
use crate::common::field_at;
use crate::planning::{
    plan_one, planner_body_head, planner_head, reach_of, record_plan_times, BodyPotential,
    PlanNpfParams,
};
use field::plan::GuardConfig;

pub struct PlanNpf;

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

    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            field_at("planner.turn_within_m", None::<f64>),
            field_at("planner.clip", field::plan::StepClip::Each),
            field_at("guard", None::<GuardConfig>),
            field_at("body", None::<BodyPotential>),
            field_at("body.with_tcp", false),
            field_at("body.floor_at_goal", false),
        ]
    }

    fn validate(&self, p: &PlanNpfParams) -> Result<()> {
        p.validate(Planner::Field, Self::NAME)
    }

    fn run(&self, p: &PlanNpfParams, ctx: &mut StageCtx) -> Result<()> {
        let model = load_model(ctx.input("model")?)?;
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let eval = PsiEval::new(&model);
        let head = planner_head(ctx.input("model")?, p)?.map(|h| h.eval());
        let body = planner_body_head(ctx.input("model")?, p)?.map(|h| h.eval());
        let goal = (grasp.position, grasp.quat_wxyz);
        let results: Vec<(StartPlan, f64)> = starts
            .par_iter()
            .map(|s| {
                let t0 = std::time::Instant::now();
                let plan = plan_one(&eval, (head.as_ref(), body.as_ref()), p, s, &goal);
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
                method: p.method,
                reach: reach_of(&eval),
                plans: results.into_iter().map(|r| r.0).collect(),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
