//! `hull.npy` and `hull.json`: an occupancy grid (hull's, or recon's for the geometry-source
//! ablation) and its figures against the ground truth.

use anyhow::{bail, Context, Result};
use flow::StageCtx;
use geom::scene::{Body, Role};
use geom::voxel::Grid;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HullJson {
    pub grid: Grid,
    /// Fraction of ground-truth obstacle voxels the hull marks occupied (≈ 1: conservative).
    pub coverage: f64,
    /// Occupied-but-not-obstacle volume over true obstacle volume, among voxels some view sees.
    pub excess_ratio: f64,
    pub true_obstacle_voxels: usize,
    pub occupied_seen_voxels: usize,
    pub unseen_voxels: usize,
}

/// Writes `hull.npy` (u8: 0 free, 1 occupied, 2 unseen) and `hull.json`: the occupancy format
/// navfn reads, written by hull and by recon (the geometry-source ablation).
pub fn write_hull(ctx: &StageCtx, meta: &HullJson, occ: &[u8]) -> Result<()> {
    ctx.write(super::HULL, &geom::io::encode_npy_u8(&meta.grid.dims, occ)?)?;
    ctx.write_json(super::HULL_JSON, meta)
}

/// The occupancy's figures against the ground-truth obstacles.
pub fn hull_figures(grid: Grid, occ: &[u8], bodies: &[Body]) -> HullJson {
    let obstacles_gt: Vec<_> = bodies.iter().filter(|b| b.role == Role::Obstacle).collect();
    let (mut truth, mut covered, mut excess, mut occ_seen, mut unseen) =
        (0usize, 0usize, 0usize, 0usize, 0usize);
    for n in 0..grid.len() {
        let [i, j, k] = grid.ijk(n);
        let c = grid.centre(i, j, k);
        let is_obs = obstacles_gt.iter().any(|b| b.contains(&c));
        if is_obs {
            truth += 1;
            covered += usize::from(occ[n] != 0);
        }
        match occ[n] {
            1 => {
                occ_seen += 1;
                excess += usize::from(!is_obs);
            }
            2 => unseen += 1,
            _ => {}
        }
    }
    let coverage = covered as f64 / truth.max(1) as f64;
    let excess_ratio = excess as f64 / truth.max(1) as f64;
    HullJson {
        grid,
        coverage,
        excess_ratio,
        true_obstacle_voxels: truth,
        occupied_seen_voxels: occ_seen,
        unseen_voxels: unseen,
    }
}

pub fn read_hull(input: &flow::InputFiles) -> Result<(HullJson, Vec<u8>)> {
    let meta: HullJson =
        serde_json::from_str(&input.read_string(super::HULL_JSON)?).context(super::HULL_JSON)?;
    let (shape, occ) = geom::io::decode_npy_u8(&input.read(super::HULL)?, super::HULL, 3)?;
    if shape != meta.grid.dims {
        bail!(
            "hull.npy has shape {shape:?}, hull.json says {:?}",
            meta.grid.dims
        );
    }
    Ok((meta, occ))
}
