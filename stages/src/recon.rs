//! recon: the reconstruct-then-plan baseline's geometry. The trained density is evaluated on a
//! voxel grid over the table and thresholded; by default (`crop: hull`, a departure from the
//! paper's NeRF-only reconstruction) only voxels inside the obstacle masks' visual hull that at
//! least `min_views` cameras see are kept — our small fields' density alone is too weak and too
//! noisy to plan on (empty on some scenes, a floating layer on others; `crop: none` is the plain
//! density, for comparison). The boundary voxels of the occupied set become
//! surface samples (`surface_points.npy`, as gt_geometry's). Points that fall on the table top
//! (z below `table_clearance`) and points the goal masks claim (in at least half the views that
//! see them) are dropped: the planner must not treat the target as an obstacle. `recon.json`
//! reports, against the ground truth, the Chamfer distance and the fraction of the true obstacle
//! surface within 2 cm of a reconstructed sample. `hull.npy`/`hull.json` hold the same occupied
//! set (goal and table dropped) in hull's format, so navfn can take the reconstruction as its
//! geometry source.

use anyhow::{bail, Result};
use autodiff::{Mat, Tape};
use flow::{file, Output, StageCtx, TypedStage};
use geom::rrt::{sample_surfaces, Checker};
use geom::voxel::Grid;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::artifacts::load_model;
use crate::artifacts::{read_masks, Views};
use crate::common::{load_scene, write_npy_f32};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReconParams {
    /// The grid's voxel edge (m).
    pub voxel: f64,
    /// The grid's top (m above the table).
    pub z_max: f64,
    /// Density threshold σ (1/m). Low: our small fields' density is weak (on `wall` no voxel
    /// exceeds 5, and at 1 the thin legs of `bridge` vanish); the hull crop removes what a low
    /// threshold lets through. At 0.3 the density prunes almost nothing inside the hull.
    pub threshold: f32,
    /// Samples lower than this (m above the table top) are the table's, and dropped.
    pub table_clearance: f64,
    /// Keep only dense voxels inside the obstacles' visual hull (the `hull` input) that some
    /// view sees: the instance masks veto density where a view saw background (floaters, a
    /// spurious layer), and nothing is made of voxels no camera saw.
    pub crop: Crop,
    /// With the hull crop: fewest views that must see a voxel for it to be reconstructed. A
    /// visual hull cannot carve what one or two views see (they see it in front of an obstacle),
    /// and the density there is unconstrained.
    pub min_views: usize,
}
impl Default for ReconParams {
    fn default() -> Self {
        ReconParams {
            voxel: 0.01,
            z_max: 0.45,
            threshold: 0.3,
            table_clearance: 0.015,
            crop: Crop::Hull,
            min_views: 8,
        }
    }
}

/// What bounds the density's occupied set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Crop {
    /// The density alone (the plain reconstruct-then-plan baseline).
    None,
    /// The density within the obstacle masks' visual hull.
    Hull,
}

pub struct Recon;

impl TypedStage for Recon {
    type Params = ReconParams;
    const NAME: &'static str = "recon";
    const VERSION: u32 = 7;
    const INPUTS: &'static [&'static str] = &["model", "views", "masks", "hull", "scene"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::HULL),
        file(crate::artifacts::HULL_JSON),
        file(crate::artifacts::SURFACE_POINTS),
        file(crate::artifacts::RECON),
    ];

    fn validate(&self, p: &ReconParams) -> Result<()> {
        use geom::checks::{at_least, non_negative, positive, require, within};
        within("recon.voxel", p.voxel, 0.002, 0.1)?;
        require(p.z_max > p.voxel, "recon.z_max", "above voxel", p.z_max)?;
        positive("recon.threshold", p.threshold as f64)?;
        non_negative("recon.table_clearance", p.table_clearance)?;
        at_least("recon.min_views", p.min_views, 1)
    }

    fn run(&self, p: &ReconParams, ctx: &mut StageCtx) -> Result<()> {
        let model = load_model(ctx.input("model")?)?;
        let (scene, bodies) = load_scene(ctx)?;
        let v = Views::read(ctx.input("views")?)?;
        let grid = Grid::over_table(&scene.table, p.voxel, p.z_max);
        let mut occ = dense_voxels(&model, &grid, p.threshold, ctx)?;
        if p.crop == Crop::Hull {
            let (hull, hocc) = crate::artifacts::read_hull(ctx.input("hull")?)?;
            crop_to_hull(
                &mut occ,
                &grid,
                &hull.grid,
                &hocc,
                &v.transforms.cameras,
                p.min_views,
            )?;
        }
        let occupancy = obstacle_occupancy(&occ, &grid, &v, p.table_clearance, ctx)?;
        let surface: Vec<[f64; 3]> =
            geom::voxel::boundary_voxels(&grid, &occ, geom::voxel::Outside::Free)
                .into_iter()
                .filter(|&[i, j, k]| occupancy[grid.idx(i, j, k)] == 1)
                .map(|[i, j, k]| {
                    let c = grid.centre(i, j, k);
                    [c.x, c.y, c.z]
                })
                .collect();
        if surface.is_empty() {
            let dense = occ.iter().filter(|o| **o).count();
            let kept = occupancy.iter().filter(|o| **o == 1).count();
            bail!(
                "recon: the reconstruction is empty: {dense} of {} voxels have density above {} (1/m), {kept} of them off the table top and the goal; RRT* on empty geometry would plan straight through every obstacle (train longer, or lower recon.threshold)",
                grid.len(),
                p.threshold
            );
        }
        let hull_meta = crate::artifacts::hull_figures(grid.clone(), &occupancy, &bodies);
        crate::artifacts::write_hull(ctx, &hull_meta, &occupancy)?;
        let (chamfer, within) = figures_against_truth(&scene, &bodies, &surface);
        // The acceptance figures (Chamfer ≤ 2 cm, ≥ 80 % of the true surface within 2 cm): a
        // reconstruction that misses them is used, but loudly.
        let usable = chamfer <= 0.02 && within >= 0.8;
        if usable {
            tracing::info!("recon: {} surface samples, Chamfer {chamfer:.4} m, {:.3} of the true surface within 2 cm", surface.len(), within);
        } else {
            tracing::warn!("recon: {} surface samples, Chamfer {chamfer:.4} m, {:.3} of the true surface within 2 cm: below the 2 cm / 80 % mark, RRT* plans on poor geometry", surface.len(), within);
        }
        let flat: Vec<f32> = surface.iter().flatten().map(|&x| x as f32).collect();
        write_npy_f32(
            ctx,
            crate::artifacts::SURFACE_POINTS,
            &[surface.len(), 3],
            &flat,
        )?;
        crate::artifacts::write_recon(
            ctx,
            &crate::artifacts::ReconJson {
                chamfer_m: chamfer,
                grid: crate::artifacts::ReconGrid {
                    dims: grid.dims,
                    origin: grid.origin,
                    voxel: grid.voxel,
                },
                meets_2cm_80pct: usable,
                samples: surface.len(),
                threshold: p.threshold as f64,
                true_surface_within_2cm: within,
            },
        )
    }
}

/// The voxels whose trained density σ exceeds `threshold`, evaluated in chunks.
fn dense_voxels(
    model: &field::model::Model,
    grid: &Grid,
    threshold: f32,
    ctx: &StageCtx,
) -> Result<Vec<bool>> {
    let mut occ = vec![false; grid.len()];
    let chunk = 16384;
    for start in (0..grid.len()).step_by(chunk) {
        let end = (start + chunk).min(grid.len());
        let pts: Vec<f32> = (start..end)
            .flat_map(|n| {
                let [i, j, k] = grid.ijk(n);
                let c = grid.centre(i, j, k);
                [c.x as f32, c.y as f32, c.z as f32]
            })
            .collect();
        let m = end - start;
        let dirs = Mat::from_vec(
            m,
            3,
            std::iter::repeat_n([0.0f32, 0.0, -1.0], m)
                .flatten()
                .collect(),
        );
        let mut tape = Tape::new();
        let vars = model.ps.bind(&mut tape);
        let (sigma, _) = model.density_colour(&mut tape, &vars, &Mat::from_vec(m, 3, pts), &dirs);
        for (o, s) in occ[start..end].iter_mut().zip(&tape.val(sigma).d) {
            *o = *s > threshold;
        }
        ctx.progress(end as u64, grid.len() as u64, "density grid")?;
    }
    Ok(occ)
}

/// Keeps only the dense voxels inside the obstacles' hull (`hull_occ` on `hull_grid`, which
/// must be `grid`) that at least `min_views` of `cams` see.
fn crop_to_hull(
    occ: &mut [bool],
    grid: &Grid,
    hull_grid: &Grid,
    hull_occ: &[u8],
    cams: &[geom::camera::Camera],
    min_views: usize,
) -> Result<()> {
    if hull_grid.dims != grid.dims || hull_grid.voxel != grid.voxel {
        bail!(
            "recon: the hull's grid {:?} at {} m differs from recon's {:?} at {} m: give hull and recon the same voxel and z_max",
            hull_grid.dims, hull_grid.voxel, grid.dims, grid.voxel
        );
    }
    occ.iter_mut()
        .zip(hull_occ)
        .enumerate()
        .for_each(|(n, (o, h))| {
            if *o && *h == 1 {
                let [i, j, k] = grid.ijk(n);
                let c = grid.centre(i, j, k);
                *o = cams.iter().filter(|cam| cam.pixel(&c).is_some()).count() >= min_views;
            } else {
                *o = false;
            }
        });
    Ok(())
}

/// The reconstruction's surface samples against the ground truth's: the Chamfer distance (m)
/// and the share of the true surface within 2 cm of a sample.
fn figures_against_truth(
    scene: &geom::scene::Scene,
    bodies: &[geom::scene::Body],
    surface: &[[f64; 3]],
) -> (f64, f64) {
    let gt = sample_surfaces(scene, bodies, 20_000.0, 0);
    let recon_tree = Checker::new(surface, 0.0, f64::NEG_INFINITY);
    let gt_tree = Checker::new(&gt, 0.0, f64::NEG_INFINITY);
    let d_gt: Vec<f64> = gt
        .iter()
        .map(|q| recon_tree.clearance(&Point3::from(*q)))
        .collect();
    let d_rc: Vec<f64> = surface
        .iter()
        .map(|q| gt_tree.clearance(&Point3::from(*q)))
        .collect();
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let chamfer = (mean(&d_gt) + mean(&d_rc)) / 2.0;
    let within = d_gt.iter().filter(|d| **d <= 0.02).count() as f64 / d_gt.len().max(1) as f64;
    (chamfer, within)
}

/// The obstacles as an occupancy grid in hull's format: the dense voxels `occ` less the table
/// top (below `table_clearance`) and the voxels most views see on the goal's mask.
fn obstacle_occupancy(
    occ: &[bool],
    grid: &Grid,
    v: &Views,
    table_clearance: f64,
    ctx: &StageCtx,
) -> Result<Vec<u8>> {
    // Goal masks per view, to drop the target's own samples.
    let goal: Vec<_> = v.objects.goal_info().cloned().into_iter().collect();
    let mut goal_masks = Vec::new();
    for name in &v.names {
        let m = read_masks(ctx.input("masks")?, name, &goal)?;
        goal_masks.push(m.into_values().next().map(|x| x.2).unwrap_or_default());
    }
    // A voxel most views see on the goal's mask is the goal's (or hidden behind it).
    let on_goal = |c: &Point3<f64>| {
        let (mut seen, mut on) = (0usize, 0usize);
        for (cam, gm) in v.transforms.cameras.iter().zip(&goal_masks) {
            if let Some((px, _)) = cam.pixel(c) {
                if !gm.is_empty() {
                    seen += 1;
                    on += usize::from(gm[px]);
                }
            }
        }
        seen > 0 && on * 2 >= seen
    };
    // The obstacles as an occupancy grid in hull's format (goal and table top dropped): the
    // reconstruction as navfn's geometry source (the navfn ablation). Its boundary voxels
    // are the surface samples.
    let occupancy: Vec<u8> = (0..grid.len())
        .map(|n| {
            let [i, j, k] = grid.ijk(n);
            let c = grid.centre(i, j, k);
            u8::from(occ[n] && c.z >= table_clearance && !on_goal(&c))
        })
        .collect();
    Ok(occupancy)
}
