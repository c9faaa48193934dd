//! hull: the visual hull of the obstacle masks on a voxel grid over the table (silhouette
//! carving; the goal is not an obstacle). Where the goal occludes an obstacle its pixels are no
//! evidence of free space behind it: `geom::voxel::carve_with_occluder` uses the goal's own hull
//! as a depth buffer (views whose goal mask is empty — a dropped detection — say nothing about
//! the goal). `hull.npy` (u8 [nx, ny, nz]: 0 free, 1 occupied,
//! 2 occupied because no view sees it) and `hull.json` (grid, and figures against the ground
//! truth: the fraction of true obstacle volume covered, the excess volume).

use anyhow::{bail, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::voxel::{carve_with_occluder, Grid};
use serde::{Deserialize, Serialize};

use crate::artifacts::{hull_figures, write_hull};
use crate::artifacts::{read_masks, Views};
use crate::checks;
use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HullParams {
    /// Voxel size (m).
    pub voxel: f64,
    /// Height of the grid above the table (m).
    pub z_max: f64,
    /// Dilation of the goal masks (px) when carving the goal's own hull.
    pub goal_dilate_px: i32,
    /// Dilation of the obstacle masks (px): a voxel centre within half a pixel of a silhouette
    /// edge may fall on a background pixel; one pixel keeps the hull conservative.
    pub obstacle_dilate_px: i32,
    /// Occupied voxels this close to the goal's hull (m) are freed (see carve_with_occluder).
    pub goal_shell: f64,
}
impl Default for HullParams {
    fn default() -> Self {
        HullParams {
            voxel: 0.01,
            z_max: 0.45,
            obstacle_dilate_px: 1,
            goal_dilate_px: 2,
            goal_shell: 0.03,
        }
    }
}

pub struct Hull;

impl TypedStage for Hull {
    type Params = HullParams;
    const NAME: &'static str = "hull";
    const VERSION: u32 = 4;
    const INPUTS: &'static [&'static str] = &["views", "masks", "scene"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::HULL),
        file(crate::artifacts::HULL_JSON),
    ];

    fn validate(&self, p: &HullParams) -> Result<()> {
        checks::within("voxel", p.voxel, 0.002, 0.2)?;
        if !(p.z_max.is_finite() && p.z_max > p.voxel) {
            bail!(
                "z_max must be finite and above voxel ({}), got {}",
                p.voxel,
                p.z_max
            );
        }
        checks::morph_px("goal_dilate_px", p.goal_dilate_px)?;
        checks::morph_px("obstacle_dilate_px", p.obstacle_dilate_px)?;
        checks::non_negative("goal_shell", p.goal_shell)
    }

    fn run(&self, p: &HullParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, bodies) = load_scene(ctx)?;
        let v = Views::read(ctx.input("views")?)?;
        let masks_in = ctx.input("masks")?;
        let mut masks = Vec::new();
        let mut goal_masks = Vec::new();
        for (vi, name) in v.names.iter().enumerate() {
            let m = read_masks(masks_in, name, &v.objects.objects)?;
            let (w, h) = (v.transforms.cameras[vi].w, v.transforms.cameras[vi].h);
            let mut union = vec![false; w * h];
            let mut goal = vec![false; w * h];
            for (oname, (mw, mh, mk)) in m {
                if mw != w || mh != h {
                    bail!("masks of view {name} are {mw}x{mh}, the view is {w}x{h}");
                }
                if oname == v.objects.goal {
                    goal = mk;
                } else {
                    for (u, b) in union.iter_mut().zip(&mk) {
                        *u |= b;
                    }
                }
            }
            masks.push(geom::fields::morph(&union, w, h, p.obstacle_dilate_px));
            goal_masks.push(goal);
        }
        let grid = Grid::over_table(&scene.table, p.voxel, p.z_max);
        let t0 = std::time::Instant::now();
        let occ = carve_with_occluder(
            &grid,
            &v.transforms.cameras,
            &masks,
            &goal_masks,
            p.goal_dilate_px,
            p.goal_shell,
        );
        ctx.metric("carve_seconds", t0.elapsed().as_secs_f64());
        let meta = hull_figures(grid, &occ, &bodies);
        tracing::info!(
            "hull {:?}: coverage {:.4}, excess {:.2}× true volume, {} unseen voxels",
            meta.grid.dims,
            meta.coverage,
            meta.excess_ratio,
            meta.unseen_voxels
        );
        write_hull(ctx, &meta, &occ)
    }
}
