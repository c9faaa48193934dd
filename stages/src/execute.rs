//! execute: the kinematic UR10 runs each plan's waypoints from the start's IK solution nearest
//! home, or a whole-arm plan's own joint path (`geom::execute`); `executed.json` records per trial the joint trajectory, time stamps,
//! the TCP path by FK of the recorded joints, or the refusal and its reason.

use anyhow::{Context, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::execute::{execute, execute_joints, ExecConfig};
use serde::{Deserialize, Serialize};

use crate::artifacts::{ExecutedJson, Trial};
use crate::checks;
use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ExecuteParams {
    pub executor: ExecConfig,
}

pub struct Execute;

impl TypedStage for Execute {
    type Params = ExecuteParams;
    const NAME: &'static str = "execute";
    // 5: trials carry the plan's rescue record.
    const VERSION: u32 = 5;
    const INPUTS: &'static [&'static str] = &["plans", "starts", "scene"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::EXECUTED)];

    fn validate(&self, p: &ExecuteParams) -> Result<()> {
        let e = &p.executor;
        checks::positive("executor.max_step", e.max_step)?;
        checks::positive("executor.max_rot_step_deg", e.max_rot_step_deg)?;
        checks::positive("executor.jump_threshold", e.jump_threshold)?;
        checks::positive("executor.acc_limit", e.acc_limit)
    }

    fn run(&self, p: &ExecuteParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, _) = load_scene(ctx)?;
        let plans = crate::artifacts::read_plans(ctx.input("plans")?)?;
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let mut trials = Vec::new();
        for plan in &plans.plans {
            let start = starts
                .iter()
                .find(|s| s.id == plan.start_id)
                .with_context(|| format!("plan for unknown start {}", plan.start_id))?;
            // A planner's no-path is not a motion: nothing runs, and the trial is refused.
            let e = if let Some(why) = plan.plan.status.refusal() {
                geom::execute::Executed::refusal(why.into(), vec![])
            } else if let Some(arm) = &plan.arm {
                // A whole-arm plan: its own joints, from its own start branch.
                execute_joints(&scene, &arm.joints, &p.executor)
            } else {
                execute(&scene, &start.joints, &plan.plan.waypoints, &p.executor)
            };
            match &e.refused {
                Some(why) => tracing::info!("start {}: refused: {why}", plan.start_id),
                None => tracing::info!(
                    "start {}: executed {} joint states in {:.2} s",
                    plan.start_id,
                    e.joints.len(),
                    e.execution_time
                ),
            }
            trials.push(Trial {
                start_id: plan.start_id,
                blocked: plan.blocked,
                stall: plan.plan.status == field::plan::Status::Stall,
                rescued: plan.rescued(),
                first_stall: plan.first_stall(),
                executed: e,
            });
        }
        crate::artifacts::write_executed(
            ctx,
            &ExecutedJson {
                method: plans.method,
                reach: plans.reach,
                trials,
            },
        )
    }
}
