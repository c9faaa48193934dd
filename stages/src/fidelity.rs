//! fidelity: how each planned path runs on the navigation function D — the share of it inside
//! D's blocked voxels (the inflated hull and the floor) and the D it climbs. A descent that
//! followed D exactly would enter no blocked voxel and never climb, so these tell where the
//! distilled field's fit left D (a graze inside the blocked set is the field's; one from a
//! path that stays in the free set is the hull's). Measured against the training geometry,
//! not the ground truth: the audit does that. `fidelity.json`: per plan and aggregated.

use anyhow::{bail, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::voxel::{path_on_d, Grid};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::artifacts;
use crate::artifacts::fidelity::{aggregate, CLIMB_M};
use crate::artifacts::{FidelityJson, TrialFidelity};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct FidelityParams {}

pub struct Fidelity;

impl TypedStage for Fidelity {
    type Params = FidelityParams;
    const NAME: &'static str = "fidelity";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["trajectories", "navfn"];
    const OUTPUTS: &'static [Output] = &[file(artifacts::FIDELITY)];

    fn run(&self, _: &FidelityParams, ctx: &mut StageCtx) -> Result<()> {
        let input = ctx.input("trajectories")?;
        if !input.files.contains_key(artifacts::PLANS) {
            bail!(
                "fidelity: input `trajectories` (`{}`) has no {}: it measures planned paths (a plan_npf or plan_rrt step), not executed ones",
                input.node_name,
                artifacts::PLANS
            );
        }
        let plans = artifacts::read_plans(input)?;
        let nav_in = ctx.input("navfn")?;
        let (meta, d) = artifacts::read_navfn(nav_in)?;
        let grid: Grid = meta.grid;
        let trials: Vec<TrialFidelity> = plans
            .plans
            .iter()
            .map(|p| {
                let path: Vec<Point3<f64>> = p
                    .plan
                    .path
                    .iter()
                    .map(|(x, _)| Point3::new(x[0], x[1], x[2]))
                    .collect();
                let r = path_on_d(&d, &grid, &path);
                TrialFidelity {
                    start_id: p.start_id,
                    blocked: p.blocked,
                    samples: r.samples,
                    blocked_share: r.blocked_share,
                    ascent_m: r.ascent,
                    d_first: r.d_first,
                    d_last: r.d_last,
                }
            })
            .collect();
        let aggregate = aggregate(&trials);
        tracing::info!(
            "{} paths: {:.0} % enter D's blocked voxels ({:.1} % of their samples on average), {:.0} % climb more than {:.0} cm of D (mean climb {:.1} cm)",
            aggregate.n,
            aggregate.entered * 100.0,
            aggregate.blocked_share * 100.0,
            aggregate.climbing * 100.0,
            CLIMB_M * 100.0,
            aggregate.ascent_m * 100.0
        );
        artifacts::write_fidelity(
            ctx,
            &FidelityJson {
                method: plans.method,
                trials,
                aggregate,
            },
        )
    }
}
