//! plan_rrt_arm: the whole-arm baseline (beyond the paper, whose RRT* plans the TCP alone):
//! RRT-Connect in the UR10's joint space (`geom::rrt_joint`) with every link and the gripper
//! checked against a point set's surface samples (ground truth's or the reconstruction's, as
//! plan_rrt's) and the table, from the start branch the whole-arm planner would take (by the
//! same rule, on this geometry) to every clear IK solution of the grasp. `plans.json` as
//! plan_arm's; `no-path` when the budget runs out, and, where nothing could be searched, why:
//! `no-start-configuration` (no IK branch at the start), `start-not-clear`, `no-clear-goal`.

use anyhow::{bail, Result};
use field::arm_plan::{plan_of_joints, solutions, start_branches, ArmConfig, Fallback};
use field::plan::{PlanConfig, PlanResult, Status};
use flow::{file, Output, StageCtx, TypedStage};
use geom::arm_body::Posed;
use geom::rrt::Checker;
use geom::rrt_joint::{rrt_connect, JointRrtConfig, Unsearched};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::artifacts::{read_surface_points, ArmTrace, Method, Planner, PlansJson, StartPlan};
use crate::common::load_scene;
use crate::planning::{pose_seed, record_plan_times};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanRrtArmParams {
    pub rrt: JointRrtConfig,
    /// The body points, the clearance they keep (`hard_m`) and the start-branch rule: the
    /// whole-arm planner's (its descent settings are not used).
    pub arm: ArmConfig,
    /// Seed of the search's samples.
    pub seed: u64,
    /// The method in plans.json and the reports: `rrt_arm_gt` or `rrt_arm_recon`.
    pub method: Method,
}

impl Default for PlanRrtArmParams {
    fn default() -> Self {
        PlanRrtArmParams {
            rrt: JointRrtConfig::default(),
            // 1 cm off the samples: a surface sampled about 7 mm apart has gaps between them.
            arm: ArmConfig {
                hard_m: 0.01,
                ..ArmConfig::default()
            },
            seed: 0,
            method: Method::RrtArmGt,
        }
    }
}

pub struct PlanRrtArm;

/// One query: RRT-Connect from the first start branch to the grasp's clear solutions, on the
/// surface samples of `checker` (distances to the nearest sample) and the table.
pub fn plan_one(
    scene: &geom::scene::Scene,
    checker: &Checker,
    p: &PlanRrtArmParams,
    s: &geom::grasp::Start,
    goal: &([f64; 3], [f64; 4]),
) -> StartPlan {
    let dist = |x: &Point3<f64>| (checker.clearance(x), Vector3::zeros());
    let start = (s.position, s.quat_wxyz);
    let (branches, clear) = start_branches(scene, &dist, &start, goal, &p.arm);
    let free = |q: &geom::ur10::Joints| {
        field::arm_plan::body_clearance(&Posed::new(scene, q), &dist, &p.arm) >= p.arm.hard_m
    };
    let mut search = branches.first().map(|q0| {
        let goals = solutions(scene, goal, q0);
        (
            q0,
            rrt_connect(&free, q0, &goals, &p.rrt, p.seed ^ pose_seed(s)),
        )
    });
    let fallback = search.as_ref().map(|(_, r)| Fallback::of(r));
    let cfg = PlanConfig::default();
    match search.as_mut().and_then(|(_, r)| r.path.take()) {
        Some(joints) => {
            let a = plan_of_joints(scene, &dist, joints, goal, &cfg, &p.arm);
            StartPlan {
                start_id: s.id,
                blocked: s.blocked,
                plan: PlanResult {
                    iterations: fallback.as_ref().map_or(0, |f| f.iterations),
                    ..a.plan
                },
                arm: Some(ArmTrace {
                    joints: a.joints,
                    branch_rank: 0,
                    branches_clear: clear,
                    min_clearance_m: a.min_clearance_m,
                    attempts: vec![],
                    fallback,
                }),
            }
        }
        None => {
            let status = match &search {
                None => Status::NoStartConfiguration,
                Some((_, r)) => match r.unsearched {
                    None => Status::NoPath,
                    Some(Unsearched::StartNotFree) => Status::StartNotClear,
                    Some(Unsearched::NoGoalFree) => Status::NoClearGoal,
                },
            };
            let iterations = fallback.as_ref().map_or(0, |f| f.iterations);
            StartPlan {
                start_id: s.id,
                blocked: s.blocked,
                plan: PlanResult::without_path(status, &start, goal, iterations),
                arm: None,
            }
        }
    }
}

impl TypedStage for PlanRrtArm {
    type Params = PlanRrtArmParams;
    const NAME: &'static str = "plan_rrt_arm";
    const VERSION: u32 = 3;
    const INPUTS: &'static [&'static str] = &["geometry", "starts", "grasp", "scene"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::PLANS)];

    fn validate(&self, p: &PlanRrtArmParams) -> Result<()> {
        p.method.check_planner(Planner::RrtArm, Self::NAME)?;
        p.rrt.validate()?;
        p.arm.validate()
    }

    fn run(&self, p: &PlanRrtArmParams, ctx: &mut StageCtx) -> Result<()> {
        let pts = read_surface_points(ctx.input("geometry")?)?;
        if pts.is_empty() {
            bail!(
                "plan_rrt_arm: the geometry `{}` has no surface samples: planning on it would pass through everything",
                ctx.input("geometry")?.node_name
            );
        }
        let (scene, _) = load_scene(ctx)?;
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let goal = (grasp.position, grasp.quat_wxyz);
        let checker = Checker::new(&pts, 0.0, f64::NEG_INFINITY);
        let results: Vec<(StartPlan, f64)> = starts
            .par_iter()
            .map(|s| {
                let t0 = std::time::Instant::now();
                let plan = plan_one(&scene, &checker, p, s, &goal);
                (plan, t0.elapsed().as_secs_f64() * 1e3)
            })
            .collect();
        let median = record_plan_times(ctx, results.iter().map(|r| r.1).collect());
        let found = results
            .iter()
            .filter(|r| r.0.plan.status == Status::Reached)
            .count();
        tracing::info!(
            "plan_rrt_arm: {found}/{} found; median {median:.1} ms per query",
            results.len()
        );
        crate::artifacts::write_plans(
            ctx,
            &PlansJson {
                method: p.method,
                reach: geom::audit::Reach::Pose,
                plans: results.into_iter().map(|r| r.0).collect(),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOWN: [f64; 4] = [0.0, 1.0, 0.0, 0.0];

    fn wall() -> geom::scene::Scene {
        let none = |p: &str| -> Result<String> { bail!("no mesh {p}") };
        geom::scene::Scene::parse(include_str!("../../scenes/wall.ron"), "wall", &none).unwrap()
    }

    fn start_at(position: [f64; 3]) -> geom::grasp::Start {
        geom::grasp::Start {
            id: 0,
            position,
            quat_wxyz: DOWN,
            blocked: false,
            clearance: 1.0,
            joints: [0.0; 6],
        }
    }

    /// One query in free space but for one surface sample at `sample`.
    fn plan_beside(sample: [f64; 3], start: [f64; 3], goal: [f64; 3]) -> StartPlan {
        let checker = Checker::new(&[sample], 0.0, f64::NEG_INFINITY);
        plan_one(
            &wall(),
            &checker,
            &PlanRrtArmParams::default(),
            &start_at(start),
            &(goal, DOWN),
        )
    }

    #[test]
    fn a_query_with_its_goal_or_start_on_the_geometry_says_which_and_is_refused_for_that() {
        let (start, goal) = ([0.6, 0.45, 0.4], [0.7, 0.2, 0.25]);
        let reached = plan_beside([0.0, -0.8, 1.5], start, goal);
        assert_eq!(reached.plan.status, Status::Reached, "{:?}", reached.plan);
        let far = [0.0, 0.0, -1.0];
        let cases = [
            (goal, start, Status::NoClearGoal, "no goal configuration"),
            (
                start,
                start,
                Status::StartNotClear,
                "the start is not clear",
            ),
            // Beyond the UR10's reach: no configuration to start from.
            (
                far,
                [2.5, 0.0, 0.4],
                Status::NoStartConfiguration,
                "joint limits",
            ),
        ];
        for (sample, start, status, why) in cases {
            let p = plan_beside(sample, start, goal);
            assert_eq!(p.plan.status, status);
            assert_eq!(p.plan.iterations, 0, "nothing searched");
            assert!(p.arm.is_none() && p.plan.path.len() == 1);
            assert!(status.refusal().unwrap().contains(why), "{status:?}");
        }
        assert!(Status::NoPath
            .refusal()
            .unwrap()
            .contains("within its budget"));
    }
}
