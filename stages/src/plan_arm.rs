//! plan_arm: the whole-arm planner (`field::arm_plan`, beyond the paper) from every start, in
//! parallel: the field steers the TCP as plan_npf's does, and every link and the gripper keep
//! clear of the visual hull's signed distance (plan-time geometry from the images: a
//! reconstruction at plan time, where the paper's planner has none) and of the table top.
//! `plans.json` as plan_npf's, each plan with its joint path (`arm`); the executor follows
//! those joints.

use anyhow::{Context, Result};
use field::arm_plan::{plan_arm, ArmConfig};
use field::eval::PsiEval;
use field::plan::{EscapeConfig, GuardConfig, PlanConfig, PlanResult, Status};
use flow::{file, Output, StageCtx, TypedStage};
use geom::voxel::DistanceField;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::artifacts::{load_model, ArmTrace, Method, Planner, PlansJson, StartPlan};
use crate::common::{field_at, load_scene};
use crate::planning::{
    gated_and_guarded, planner_config, planner_gradient, planner_head, pose_seed, reach_of,
    record_plan_times, PlanNpfParams,
};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanArmParams {
    /// The field's descent at the TCP: plan_npf's planner, head and guard (its escapes are not
    /// used: a stalled branch gives way to the next).
    pub field: PlanNpfParams,
    pub arm: ArmConfig,
}

impl Default for PlanArmParams {
    fn default() -> Self {
        let (planner, guard) = gated_and_guarded(PlanConfig::default());
        PlanArmParams {
            field: PlanNpfParams {
                method: Method::NpfArm,
                // The whole arm's descent keeps the turn gate and the guard: it has not been
                // measured without them (its field-alone row drops both and its fallback).
                planner,
                guard,
                // Not used here (a stalled branch gives way to the next): left at the
                // library's settings, so that every key made before the deployed ones holds.
                escape: EscapeConfig::default(),
                // The arm keeps its body clear by its own points.
                body: None,
                ..PlanNpfParams::default()
            },
            arm: ArmConfig::default(),
        }
    }
}

pub struct PlanArm;

/// One query: [`plan_arm`] from a start to the goal pose with the field's gradient
/// ([`planner_gradient`]) at the TCP and `sdf` (the plan-time geometry) at the body.
pub fn plan_one(
    scene: &geom::scene::Scene,
    eval: &PsiEval,
    head: Option<&field::clearance::ClearanceEval>,
    p: &PlanArmParams,
    sdf: &DistanceField,
    s: &geom::grasp::Start,
    goal: &([f64; 3], [f64; 4]),
) -> StartPlan {
    let cfg = planner_config(eval, &p.field.planner);
    let guarded = std::cell::Cell::new(0);
    let grad = planner_gradient(eval, (head, None), &p.field, goal, &guarded);
    let dist = |x: &nalgebra::Point3<f64>| sdf.at(x);
    let plan = plan_arm(
        scene,
        &grad,
        &dist,
        &(s.position, s.quat_wxyz),
        goal,
        &cfg,
        &p.arm,
        pose_seed(s),
    );
    match plan {
        Some(mut a) => StartPlan {
            start_id: s.id,
            blocked: s.blocked,
            plan: {
                // Over every branch's descent.
                a.plan.rescues.guarded_steps = guarded.get();
                a.plan
            },
            arm: Some(ArmTrace {
                joints: a.joints,
                branch_rank: a.branch_rank,
                branches_clear: a.branches_clear,
                min_clearance_m: a.min_clearance_m,
                attempts: a.attempts,
                fallback: a.fallback,
            }),
        },
        // No IK solution within the limits at the start: nothing to plan from (a path of the
        // start alone, as a sampling planner's no-path).
        None => StartPlan {
            start_id: s.id,
            blocked: s.blocked,
            plan: PlanResult::no_path(&(s.position, s.quat_wxyz), goal, 0),
            arm: None,
        },
    }
}

/// The plan-time geometry of a hull input: the signed distance to its blocked voxels
/// ([`arm_blocked`]).
pub fn hull_distance(input: &flow::InputFiles) -> Result<DistanceField> {
    let (hull, occ) = crate::artifacts::read_hull(input)?;
    Ok(DistanceField::new(
        &arm_blocked(&occ, &hull.grid),
        &hull.grid,
    ))
}

/// The hull's voxels the arm must keep off: the occupied ones (seen or not) connected to the
/// table through occupied voxels. Objects rest on the table, so every part of one connects down
/// to it (an overhang through what holds it up); a blob that does not is carving's artefact
/// where few views look — the grid's top layers, seen by the edge of a few views and unseen by
/// the rest, a ceiling over the whole table that the arm's links pass through and the gripper's
/// centre, kept lower, does not reach.
pub fn arm_blocked(occ: &[u8], grid: &geom::voxel::Grid) -> Vec<bool> {
    let [nx, ny, nz] = grid.dims;
    let mut blocked = vec![false; occ.len()];
    let mut queue: Vec<[usize; 3]> = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            let n = grid.idx(i, j, 0);
            if occ[n] != 0 {
                blocked[n] = true;
                queue.push([i, j, 0]);
            }
        }
    }
    while let Some([i, j, k]) = queue.pop() {
        let steps: [(isize, isize, isize); 6] = [
            (1, 0, 0),
            (-1, 0, 0),
            (0, 1, 0),
            (0, -1, 0),
            (0, 0, 1),
            (0, 0, -1),
        ];
        for (di, dj, dk) in steps {
            let (a, b, c) = (i as isize + di, j as isize + dj, k as isize + dk);
            if a < 0 || b < 0 || c < 0 || a >= nx as isize || b >= ny as isize || c >= nz as isize {
                continue;
            }
            let (a, b, c) = (a as usize, b as usize, c as usize);
            let n = grid.idx(a, b, c);
            if occ[n] != 0 && !blocked[n] {
                blocked[n] = true;
                queue.push([a, b, c]);
            }
        }
    }
    blocked
}

impl TypedStage for PlanArm {
    type Params = PlanArmParams;
    const NAME: &'static str = "plan_arm";
    // 12: plans record their rescues (gated and guarded steps); 13: a fallback that could not
    // search says why.
    const VERSION: u32 = 13;
    const INPUTS: &'static [&'static str] = &["model", "starts", "grasp", "scene", "hull"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::PLANS)];

    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            field_at("field.planner.turn_within_m", None::<f64>),
            field_at("field.planner.clip", field::plan::StepClip::Each),
            field_at("field.guard", None::<GuardConfig>),
            field_at("field.body", None::<crate::planning::BodyPotential>),
        ]
    }

    fn validate(&self, p: &PlanArmParams) -> Result<()> {
        p.field.validate(Planner::FieldArm, Self::NAME)?;
        if p.field.body.is_some() {
            anyhow::bail!("plan_arm: field.body is plan_npf's alone (the arm keeps its body clear by its own points)");
        }
        p.arm.validate()
    }

    fn run(&self, p: &PlanArmParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, _) = load_scene(ctx)?;
        let model = load_model(ctx.input("model")?)?;
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let sdf = hull_distance(ctx.input("hull")?)?;
        let eval = PsiEval::new(&model);
        let head = planner_head(ctx.input("model")?, &p.field)?.map(|h| h.eval());
        let goal = (grasp.position, grasp.quat_wxyz);
        let results: Vec<(StartPlan, f64)> = starts
            .par_iter()
            .map(|s| {
                let t0 = std::time::Instant::now();
                let plan = plan_one(&scene, &eval, head.as_ref(), p, &sdf, s, &goal);
                (plan, t0.elapsed().as_secs_f64() * 1e3)
            })
            .collect();
        let median = record_plan_times(ctx, results.iter().map(|r| r.1).collect());
        for (r, t) in &results {
            let arm = r.arm.as_ref();
            tracing::info!(
                "start {}: {:?} after {} iterations, {:.3} m / {:.1}° left, branch rank {} of {} clear, body clearance ≥ {:.3} m, {t:.2} ms",
                r.start_id,
                r.plan.status,
                r.plan.iterations,
                r.plan.final_distance,
                r.plan.final_angle_deg,
                arm.map_or(0, |a| a.branch_rank),
                arm.map_or(0, |a| a.branches_clear),
                arm.map_or(f64::NAN, |a| a.min_clearance_m),
            );
        }
        let reached = results
            .iter()
            .filter(|r| r.0.plan.status == Status::Reached)
            .count();
        let retried = results
            .iter()
            .filter(|r| r.0.arm.as_ref().is_some_and(|a| a.branch_rank > 0))
            .count();
        tracing::info!(
            "plan_arm: {reached}/{} reached ({retried} on a branch after the first); median {median:.2} ms per query",
            results.len()
        );
        crate::artifacts::write_plans(
            ctx,
            &PlansJson {
                method: p.field.method,
                reach: reach_of(&eval),
                plans: results.into_iter().map(|r| r.0).collect(),
            },
        )
        .context("plan_arm: plans.json")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use geom::voxel::Grid;

    #[test]
    fn the_arm_keeps_off_what_rests_on_the_table_and_not_off_a_floating_blob() {
        let grid = Grid {
            origin: [0.005, 0.005, 0.005],
            voxel: 0.01,
            dims: [10, 10, 10],
        };
        let mut occ = vec![0u8; grid.len()];
        // A column on the table, an overhang from its top, unseen voxels above it, and a
        // floating blob (seen and unseen) that touches neither the table nor the column.
        for k in 0..5 {
            occ[grid.idx(2, 2, k)] = 1;
        }
        occ[grid.idx(3, 2, 4)] = 1;
        occ[grid.idx(2, 2, 5)] = 2;
        occ[grid.idx(7, 7, 8)] = 1;
        occ[grid.idx(7, 7, 9)] = 2;
        let blocked = arm_blocked(&occ, &grid);
        for k in 0..6 {
            assert!(blocked[grid.idx(2, 2, k)], "column voxel {k}");
        }
        assert!(blocked[grid.idx(3, 2, 4)], "the overhang");
        assert!(
            !blocked[grid.idx(7, 7, 8)] && !blocked[grid.idx(7, 7, 9)],
            "the blob"
        );
        assert_eq!(blocked.iter().filter(|b| **b).count(), 7);
    }
}
