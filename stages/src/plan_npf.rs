//! plan_npf: plans by damped gradient descent on the learned SE(3) field from every start
//! (in parallel), through the fused evaluator. `plans.json`: per start the status (reached,
//! stall, max-iterations), iterations, final errors, the dense path and the decimated waypoints.
//! Per-query planning times are run-dependent, so they go to the node record (`metrics`), not
//! into the artifact.

use anyhow::Result;
use field::eval::PsiEval;
use field::plan::{descend, PlanConfig, PlanResult};
use flow::{StageCtx, TypedStage};
use nalgebra::UnitQuaternion;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::train::load_model;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanNpfParams {
    pub planner: PlanConfig,
    /// The method's name in plans and audits (`npf_nav`, `npf_img`).
    pub method: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StartPlan {
    pub start_id: usize,
    pub blocked: bool,
    #[serde(flatten)]
    pub plan: PlanResult,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlansJson {
    pub method: String,
    pub plans: Vec<StartPlan>,
}

impl Default for PlanNpfParams {
    fn default() -> Self {
        PlanNpfParams {
            planner: PlanConfig::default(),
            method: "npf".into(),
        }
    }
}

pub struct PlanNpf;

/// One query: descent on the field from a start to the goal pose.
pub fn plan_one(
    eval: &PsiEval,
    s: &geom::grasp::Start,
    goal: &([f64; 3], [f64; 4]),
    cfg: &PlanConfig,
) -> PlanResult {
    let grad = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let m = q.to_rotation_matrix();
        let rot: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32));
        let (_, gx, gr) = eval.se3(&[x[0] as f32, x[1] as f32, x[2] as f32], &rot);
        (gx.map(|v| v as f64), gr.map(|v| v as f64))
    };
    descend(&grad, &(s.position, s.quat_wxyz), goal, cfg)
}

impl TypedStage for PlanNpf {
    type Params = PlanNpfParams;
    const NAME: &'static str = "plan_npf";
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["model", "starts", "grasp"];

    fn run(&self, p: &PlanNpfParams, ctx: &mut StageCtx) -> Result<()> {
        let model = load_model(ctx.input("model")?)?;
        let starts = crate::starts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::grasp::read_grasp(ctx.input("grasp")?)?;
        let eval = PsiEval::new(&model);
        let goal = (grasp.position, grasp.quat_wxyz);
        let results: Vec<(StartPlan, f64)> = starts
            .par_iter()
            .map(|s| {
                let t0 = std::time::Instant::now();
                let plan = plan_one(&eval, s, &goal, &p.planner);
                (
                    StartPlan {
                        start_id: s.id,
                        blocked: s.blocked,
                        plan,
                    },
                    t0.elapsed().as_secs_f64() * 1e3,
                )
            })
            .collect();
        let mut ms: Vec<f64> = results.iter().map(|r| r.1).collect();
        ctx.metric("plan_ms", ms.clone());
        ms.sort_by(f64::total_cmp);
        let median = ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN);
        ctx.metric("median_ms", median);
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
        ctx.write_json(
            "plans.json",
            &PlansJson {
                method: p.method.clone(),
                plans: results.into_iter().map(|r| r.0).collect(),
            },
        )
    }
}
