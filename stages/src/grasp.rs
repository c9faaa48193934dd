//! grasp: the target grasp (x*, q*, finger offsets o_l, o_r), a deterministic stand-in for
//! AnyGrasp: top-down across the goal's narrowest horizontal extent, reachable by the UR10.

use anyhow::Result;
use flow::{file, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct GraspParams {}

pub struct Grasp;

impl TypedStage for Grasp {
    type Params = GraspParams;
    const NAME: &'static str = "grasp";
    // 3: the grasp's arm check uses the capsules fitted to the URDF meshes and counts the table.
    const VERSION: u32 = 3;
    const INPUTS: &'static [&'static str] = &["scene"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::GRASP)];

    fn run(&self, _: &GraspParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, bodies) = load_scene(ctx)?;
        let g = geom::grasp::grasp_for(&scene, &bodies)?;
        tracing::info!("grasp at {:?}, q {:?}", g.position, g.quat_wxyz);
        ctx.write_json(crate::artifacts::GRASP, &g)
    }
}
