//! The visual hull: silhouette carving of a grid by every view's masks, occlusion-aware for the
//! goal, and the hull's surface voxels.

use rayon::prelude::*;

use super::{squared_edt_3d, Grid};
use crate::camera::Camera;

/// Silhouette carving: a voxel is free when some view that sees its centre projects it outside
/// every obstacle mask; a voxel no view sees stays occupied (conservative). `masks[v]` is the
/// union of obstacle masks of view v (row-major w × h). Returns 1 = occupied, 0 = free, and
/// 2 = occupied and seen by no view.
pub fn carve(grid: &Grid, cams: &[Camera], masks: &[Vec<bool>]) -> Vec<u8> {
    per_voxel(grid, |i, j, k| {
        let p = grid.centre(i, j, k);
        let mut seen = false;
        for (c, m) in cams.iter().zip(masks) {
            if let Some((px, _)) = c.pixel(&p) {
                seen = true;
                if !m[px] {
                    return 0;
                }
            }
        }
        if seen {
            1
        } else {
            2
        }
    })
}

/// `f(i, j, k)` for every voxel, in parallel over x slabs (each voxel's value is its own, so the
/// thread count changes nothing).
fn per_voxel(grid: &Grid, f: impl Fn(usize, usize, usize) -> u8 + Sync) -> Vec<u8> {
    let [_, ny, nz] = grid.dims;
    let mut out = vec![0u8; grid.len()];
    out.par_chunks_mut(ny * nz)
        .enumerate()
        .for_each(|(i, slab)| {
            for j in 0..ny {
                for k in 0..nz {
                    slab[j * nz + k] = f(i, j, k);
                }
            }
        });
    out
}

/// Occlusion-aware carving for an object that is not an obstacle but hides obstacles behind it
/// (the goal). `obstacle[v]` is the union of obstacle masks, `goal[v]` the goal mask (empty when
/// undetected). First the goal's own hull is carved; its depth per pixel (a z-buffer of its
/// voxels) tells, for a voxel that projects onto the goal, whether it lies in front of the goal
/// (the view saw through to the goal: free evidence) or behind it (hidden: no evidence). Goal
/// hull voxels are free, and so is a voxel that no view shows on an obstacle's pixels (every
/// view that sees it sees the goal in front of it). Returns 0 free, 1 occupied, 2 occupied and
/// seen by no view.
///
/// The goal's hull is carved from its masks dilated by `goal_dilate_px`: a thin goal's interior
/// voxels would otherwise be carved by grazing views and, hidden behind its front surface,
/// reappear as obstacles around x*. Voxels within `goal_shell` (m) of the goal hull are freed
/// too: views cannot tell them from the goal's silhouette, and a real obstacle that close to
/// the goal would leave no room for the gripper anyway.
pub fn carve_with_occluder(
    grid: &Grid,
    cams: &[Camera],
    obstacle: &[Vec<bool>],
    goal: &[Vec<bool>],
    goal_dilate_px: i32,
    goal_shell: f64,
) -> Vec<u8> {
    let with_goal: Vec<usize> = (0..cams.len())
        .filter(|&v| goal[v].iter().any(|b| *b))
        .collect();
    let goal: Vec<Vec<bool>> = (0..cams.len())
        .map(|v| crate::fields::morph(&goal[v], cams[v].w, cams[v].h, goal_dilate_px))
        .collect();
    let goal_hull = goal_hull(grid, cams, obstacle, &goal, &with_goal);
    let depth = goal_depths(grid, cams, &goal_hull);
    let mut occ = per_voxel(grid, |i, j, k| {
        if goal_hull[grid.idx(i, j, k)] == 1 {
            return 0;
        }
        let p = grid.centre(i, j, k);
        let (mut seen, mut evidence) = (false, false);
        for (vi, c) in cams.iter().enumerate() {
            let Some((px, z)) = c.pixel(&p) else {
                continue;
            };
            seen = true;
            evidence |= obstacle[vi][px];
            let visible = !obstacle[vi][px] && (!goal[vi][px] || (z as f32) < depth[vi][px]);
            if visible {
                return 0;
            }
        }
        // Seen, never free, and on no view's obstacle pixels: every view that sees it sees the
        // goal in front of it — the goal's own hidden volume (its underside, its back), not an
        // obstacle.
        if seen && !evidence {
            0
        } else if seen {
            1
        } else {
            2
        }
    });
    let near_goal = squared_edt_3d(
        &goal_hull.iter().map(|&g| g == 1).collect::<Vec<_>>(),
        grid.dims,
    );
    let shell2 = ((goal_shell / grid.voxel).powi(2)) as f32;
    for (o, d) in occ.iter_mut().zip(&near_goal) {
        if *o == 1 && *d <= shell2 {
            *o = 0;
        }
    }
    occ
}

/// The goal's hull: an obstacle in front of the goal hides part of its silhouette, so a view
/// (of those `with_goal`, which show the goal) carves only through pixels that are neither goal
/// nor obstacle; of what remains, a voxel is the goal's (1) when most views that see it show
/// the goal (an obstacle's voxels show the obstacle in most views).
fn goal_hull(
    grid: &Grid,
    cams: &[Camera],
    obstacle: &[Vec<bool>],
    goal: &[Vec<bool>],
    with_goal: &[usize],
) -> Vec<u8> {
    let gcams: Vec<Camera> = with_goal.iter().map(|&v| cams[v].clone()).collect();
    let gmasks: Vec<Vec<bool>> = with_goal
        .iter()
        .map(|&v| {
            goal[v]
                .iter()
                .zip(&obstacle[v])
                .map(|(g, o)| *g || *o)
                .collect()
        })
        .collect();
    let mut goal_hull = carve(grid, &gcams, &gmasks);
    goal_hull.par_iter_mut().enumerate().for_each(|(n, g)| {
        if *g != 1 {
            return;
        }
        let [i, j, k] = grid.ijk(n);
        let p = grid.centre(i, j, k);
        let (mut seen, mut on) = (0usize, 0usize);
        for &v in with_goal {
            if let Some((px, _)) = cams[v].pixel(&p) {
                seen += 1;
                on += usize::from(goal[v][px]);
            }
        }
        if on * 2 < seen {
            *g = 0;
        }
    });
    goal_hull
}

/// Per view: the nearest goal-hull depth at each pixel (splatted over the voxel's footprint).
fn goal_depths(grid: &Grid, cams: &[Camera], goal_hull: &[u8]) -> Vec<Vec<f32>> {
    cams.par_iter()
        .map(|c| {
            let mut zb = vec![f32::INFINITY; c.w * c.h];
            for n in 0..grid.len() {
                if goal_hull[n] != 1 {
                    continue;
                }
                let [i, j, k] = grid.ijk(n);
                if let Some((u, v, z)) = c.project(&grid.centre(i, j, k)) {
                    let r = (0.5 * grid.voxel * 1.7321 * c.fx / z).ceil() as i64;
                    for dv in -r..=r {
                        for du in -r..=r {
                            let (x, y) = (u as i64 + du, v as i64 + dv);
                            if x >= 0 && y >= 0 && (x as usize) < c.w && (y as usize) < c.h {
                                let p = &mut zb[y as usize * c.w + x as usize];
                                *p = p.min((z - grid.voxel) as f32);
                            }
                        }
                    }
                }
            }
            zb
        })
        .collect()
}

/// What lies beyond the grid's faces, for [`boundary_voxels`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outside {
    /// Free: an occupied voxel on the grid's face is on the surface (a reconstruction's).
    Free,
    /// Occupied: only a free voxel inside the grid makes a surface (the inflated hull as seen
    /// from the free space a planner moves in).
    Occupied,
}

/// Indices of the occupied voxels with a free 6-neighbour: the surface of an occupancy grid.
pub fn boundary_voxels(grid: &Grid, occ: &[bool], outside: Outside) -> Vec<[usize; 3]> {
    let [nx, ny, nz] = grid.dims;
    let mut out = Vec::new();
    for n in 0..grid.len() {
        if !occ[n] {
            continue;
        }
        let [i, j, k] = grid.ijk(n);
        let boundary = [
            (-1i64, 0i64, 0i64),
            (1, 0, 0),
            (0, -1, 0),
            (0, 1, 0),
            (0, 0, -1),
            (0, 0, 1),
        ]
        .iter()
        .any(|&(a, b, c)| {
            let (x, y, z) = (i as i64 + a, j as i64 + b, k as i64 + c);
            let beyond =
                x < 0 || y < 0 || z < 0 || x >= nx as i64 || y >= ny as i64 || z >= nz as i64;
            if beyond {
                outside == Outside::Free
            } else {
                !occ[grid.idx(x as usize, y as usize, z as usize)]
            }
        });
        if boundary {
            out.push([i, j, k]);
        }
    }
    out
}
