//! starts: start poses above the table, clear of every object by the gripper radius, held by an
//! IK branch whose links and gripper are clear of the ground truth and the table (candidates
//! without one are turned down and counted), and tagged blocked/unblocked by the straight
//! segment to x*.

use anyhow::Result;
use flow::{file, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::checks;
use crate::common::{field_at, load_scene};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct StartsParams {
    /// Overrides the scene's count of blocked starts (e.g. the position-only protocol's 20).
    pub blocked: Option<usize>,
    /// Overrides the scene's count of unblocked starts.
    pub unblocked: Option<usize>,
    /// Overrides the scene's seed of the starts.
    pub seed: Option<u64>,
    /// Instead of the counts: this many starts drawn uniformly over the start region and tilt,
    /// blocked or not (the field probe).
    pub uniform: Option<usize>,
}

pub struct Starts;

impl TypedStage for Starts {
    type Params = StartsParams;
    const NAME: &'static str = "starts";
    // 3: a start needs an arm-free IK branch.
    const VERSION: u32 = 3;
    const INPUTS: &'static [&'static str] = &["scene", "grasp"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::STARTS)];

    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![field_at("uniform", None::<usize>)]
    }

    fn validate(&self, p: &StartsParams) -> Result<()> {
        if let Some(n) = p.uniform {
            checks::at_least("uniform", n, 1)?;
        }
        Ok(())
    }

    fn run(&self, p: &StartsParams, ctx: &mut StageCtx) -> Result<()> {
        let (mut scene, bodies) = load_scene(ctx)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        if let Some(b) = p.blocked {
            scene.starts.blocked = b;
        }
        if let Some(u) = p.unblocked {
            scene.starts.unblocked = u;
        }
        if let Some(s) = p.seed {
            scene.starts.seed = s;
        }
        let drawn = match p.uniform {
            Some(n) => geom::grasp::uniform_starts(&scene, &bodies, &grasp, n)?,
            None => geom::grasp::starts_for(&scene, &bodies, &grasp)?,
        };
        let starts = drawn.starts;
        let blocked = starts.iter().filter(|s| s.blocked).count();
        tracing::info!(
            "{} starts ({blocked} blocked); {} candidates turned down: every IK branch puts the arm into an obstacle or the table",
            starts.len(),
            drawn.arm_blocked
        );
        ctx.metric("arm_blocked_candidates", drawn.arm_blocked as f64);
        ctx.write_json(crate::artifacts::STARTS, &starts)
    }
}
