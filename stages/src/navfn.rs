//! navfn: the navigation function D — the hull inflated by the gripper radius (exact 3D
//! distance), the table made a floor, and the geodesic distance to x* through the free voxels
//! (Dijkstra on the 26-neighbourhood, or fast marching: param `method`). `navfn.npy` (f32
//! [nx, ny, nz], −1 where blocked or unreachable), `free.npy` (u8: 0 blocked, 1 free and reachable, 2 free but unreachable) and
//! `navfn.json` (grid and figures).

use anyhow::{bail, Result};
use flow::{StageCtx, TypedStage};
use geom::scene::Role;
use geom::voxel::{dijkstra, fast_marching, squared_edt_3d};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::common::{load_scene, write_npy_f32};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavfnParams {
    /// Inflation of the hull (m): the gripper radius.
    pub inflation: f64,
    /// Clearance kept above the table top (m). Not the gripper radius: top-down grasps of low
    /// objects (the orange's centre is 4 cm high) must stay reachable.
    pub floor: f64,
    /// "dijkstra" (26-neighbourhood) or "fmm" (first-order fast marching, more isotropic).
    pub method: String,
}
impl Default for NavfnParams {
    fn default() -> Self {
        NavfnParams {
            inflation: 0.07,
            floor: 0.03,
            method: "dijkstra".into(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NavfnJson {
    pub grid: geom::voxel::Grid,
    pub goal_voxel: [usize; 3],
    pub free_voxels: usize,
    pub reachable_voxels: usize,
    pub max_distance: f32,
}

pub struct Navfn;

impl TypedStage for Navfn {
    type Params = NavfnParams;
    const NAME: &'static str = "navfn";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["hull", "grasp", "scene", "meshes"];

    fn run(&self, p: &NavfnParams, ctx: &mut StageCtx) -> Result<()> {
        let march: fn(&[bool], &geom::voxel::Grid, [usize; 3]) -> Vec<f32> = match p.method.as_str()
        {
            "dijkstra" => dijkstra,
            "fmm" => fast_marching,
            other => bail!("navfn: method `{other}` is not available (methods: dijkstra, fmm)"),
        };
        if !(p.inflation >= 0.0 && p.floor >= 0.0) {
            bail!("navfn: inflation and floor must be non-negative");
        }
        let (hull, occ) = crate::hull::read_hull(ctx.input("hull")?)?;
        let grasp = crate::grasp::read_grasp(ctx.input("grasp")?)?;
        let (_, bodies) = load_scene(ctx)?;
        let grid = hull.grid;
        let t0 = std::time::Instant::now();
        let d2 = squared_edt_3d(&occ.iter().map(|&o| o != 0).collect::<Vec<_>>(), grid.dims);
        let r_vox = p.inflation / grid.voxel;
        let free: Vec<bool> = (0..grid.len())
            .map(|n| {
                let [i, j, k] = grid.ijk(n);
                (d2[n] as f64).sqrt() > r_vox && grid.centre(i, j, k).z >= p.floor
            })
            .collect();
        let x = Point3::new(grasp.position[0], grasp.position[1], grasp.position[2]);
        let Some(goal) = grid.locate(&x) else {
            bail!("navfn: the grasp position {x} is outside the hull grid")
        };
        let g = grid.idx(goal[0], goal[1], goal[2]);
        if !free[g] {
            if x.z < p.floor {
                bail!(
                    "navfn: x* is {:.3} m above the table, below the floor clearance {:.3} m",
                    x.z,
                    p.floor
                );
            }
            let nearest = bodies
                .iter()
                .filter(|b| b.role == Role::Obstacle)
                .map(|b| (b.distance_to_point(&x), b.name.clone()))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let (d, name) = nearest.unwrap_or((f64::NAN, "?".into()));
            bail!("navfn: x* is not free: it lies within {:.3} m of the hull; the nearest obstacle is `{name}` at {d:.3} m (inflation {:.3} m)", (d2[g] as f64).sqrt() * grid.voxel, p.inflation);
        }
        let dist = march(&free, &grid, goal);
        ctx.metric("navfn_seconds", t0.elapsed().as_secs_f64());
        let reach = dist.iter().filter(|d| d.is_finite()).count();
        let max = dist
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .fold(0f32, f32::max);
        let marked: Vec<f32> = dist
            .iter()
            .map(|&d| if d.is_finite() { d } else { -1.0 })
            .collect();
        let status: Vec<u8> = (0..grid.len())
            .map(|n| {
                if !free[n] {
                    0
                } else if dist[n].is_finite() {
                    1
                } else {
                    2
                }
            })
            .collect();
        tracing::info!(
            "navfn: {} free voxels, {reach} reachable, max D {max:.3} m",
            free.iter().filter(|f| **f).count()
        );
        write_npy_f32(ctx, "navfn.npy", &grid.dims, &marked)?;
        ctx.write("free.npy", &geom::io::encode_npy_u8(&grid.dims, &status)?)?;
        ctx.write_json(
            "navfn.json",
            &NavfnJson {
                free_voxels: free.iter().filter(|f| **f).count(),
                reachable_voxels: reach,
                max_distance: max,
                goal_voxel: goal,
                grid,
            },
        )
    }
}
