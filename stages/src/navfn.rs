//! navfn: the navigation function D — the hull inflated by the gripper radius (exact 3D
//! distance), the table made a floor, and the least cost to x* through the free voxels (the
//! geodesic distance with a clearance cost near the inflated hull; param `clearance`)
//! (Dijkstra on the 26-neighbourhood, or fast marching: param `method`). `navfn.npy` (f32
//! [nx, ny, nz], −1 where blocked or unreachable), `free.npy` (u8: 0 blocked, 1 free and reachable, 2 free but unreachable) and
//! `navfn.json` (grid and figures).

use anyhow::{bail, Result};
use flow::{file, Output, StageCtx, TypedStage};
use geom::scene::Role;
use geom::voxel::{dijkstra, dijkstra_with_cost, fast_marching, squared_edt_3d};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::artifacts::NavfnJson;
use crate::common::{load_scene, write_npy_f32};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavfnParams {
    /// Inflation of the hull (m): the gripper radius (7 cm) and a 1.5 cm margin. The distilled
    /// field's paths dip into the inflated band by a centimetre or two where D hugs it; at 7 cm
    /// they kept 6.0 cm from ground truth on book, at 8.5 cm 6.5 cm (10 cm: 7.0 cm, but it leaves
    /// `narrow`'s goal, 9 cm from both boxes, unreachable).
    pub inflation: f64,
    /// Clearance kept above the table top (m). Not the gripper radius: top-down grasps of low
    /// objects (the orange's centre is 4 cm high) must stay reachable.
    pub floor: f64,
    /// How D is marched through the free voxels.
    pub method: March,
    /// Beyond the paper: a clearance cost, so that D's least-cost paths keep away from the
    /// inflated hull where there is room (a cost map's inflation layer). The geodesic D hugs
    /// the inflated hull, and the distilled field, a smoothed D, cuts into it: planning-only
    /// clearance to ground truth 5.4 cm (book) and 6.0 cm (orange8) without, 7.2 and 12.8 cm
    /// with margin 10 cm and weight 5 (10 starts each; weight 3: 6.3 / 11.0 cm, weight 10:
    /// 8.6 / 12.7 cm but more stalls on `narrow`, `clutter` and `bridge`). `null`: the
    /// geodesic distance, as in the paper.
    pub clearance: Option<ClearanceCost>,
    /// Beyond the paper: a grasp inside the inflation margin. Where x* itself is closer to the
    /// hull than `inflation` but not closer than the gripper's own radius (the scene's
    /// `gripper.radius`, the hard limit), the margin within `within_m` of x* is passable at the
    /// clearance cost carried on into it, so that a goal between obstacles closer together
    /// than twice the inflation is planned; elsewhere, and for every goal outside the margin,
    /// the inflation stays the hard limit. `null`: such a goal is refused.
    pub goal_margin: Option<GoalMargin>,
}

/// How far from x* the inflation margin gives way to the gripper's own radius.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalMargin {
    /// The distance (m) from x* within which the margin is passable.
    pub within_m: f64,
}

/// The cost per metre of a free voxel e metres beyond the inflation:
/// 1 + weight·(max(0, margin − e)/margin)² (e < 0 inside the margin near x*, [`GoalMargin`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClearanceCost {
    /// The margin (m) beyond the inflation over which the cost falls to 1.
    pub margin: f64,
    /// The extra cost per metre at the inflation's edge.
    pub weight: f64,
}

impl ClearanceCost {
    fn at(&self, beyond_inflation: f64) -> f32 {
        let r = ((self.margin - beyond_inflation) / self.margin).max(0.0);
        (1.0 + self.weight * r * r) as f32
    }
}

/// The navigation function's solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum March {
    /// Dijkstra on the 26-neighbourhood.
    Dijkstra,
    /// First-order fast marching (6-neighbourhood, more isotropic).
    Fmm,
}
impl Default for NavfnParams {
    fn default() -> Self {
        NavfnParams {
            inflation: 0.085,
            floor: 0.03,
            method: March::Dijkstra,
            clearance: Some(ClearanceCost {
                margin: 0.1,
                weight: 5.0,
            }),
            goal_margin: Some(GoalMargin { within_m: 0.25 }),
        }
    }
}

pub struct Navfn;

impl TypedStage for Navfn {
    type Params = NavfnParams;
    const NAME: &'static str = "navfn";
    // 3: a grasp inside the inflation margin (`goal_margin`).
    const VERSION: u32 = 3;
    const INPUTS: &'static [&'static str] = &["hull", "grasp", "scene"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::NAVFN),
        file(crate::artifacts::NAVFN_STATUS),
        file(crate::artifacts::NAVFN_JSON),
    ];

    fn validate(&self, p: &NavfnParams) -> Result<()> {
        if !(p.inflation >= 0.0 && p.floor >= 0.0 && p.inflation.is_finite() && p.floor.is_finite())
        {
            bail!(
                "navfn: inflation and floor must be finite and non-negative (inflation {}, floor {})",
                p.inflation,
                p.floor
            );
        }
        if let Some(c) = &p.clearance {
            if !(c.margin.is_finite() && c.margin > 0.0 && c.weight.is_finite() && c.weight >= 0.0)
            {
                bail!(
                    "navfn: clearance.margin must be finite and positive and clearance.weight finite and non-negative (margin {}, weight {})",
                    c.margin,
                    c.weight
                );
            }
            if p.method == March::Fmm {
                bail!("navfn: clearance applies to method `dijkstra` only (fast marching here solves |∇D| = 1): set `\"navfn.clearance\": null` beside `\"navfn.method\": \"fmm\"`");
            }
        }
        if let Some(g) = &p.goal_margin {
            if !(g.within_m.is_finite() && g.within_m > 0.0) {
                bail!(
                    "navfn: goal_margin.within_m must be finite and positive (got {})",
                    g.within_m
                );
            }
        }
        Ok(())
    }

    fn run(&self, p: &NavfnParams, ctx: &mut StageCtx) -> Result<()> {
        let (hull, occ) = crate::artifacts::read_hull(ctx.input("hull")?)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let (scene, bodies) = load_scene(ctx)?;
        let grid = hull.grid;
        let t0 = std::time::Instant::now();
        let d2 = squared_edt_3d(&occ.iter().map(|&o| o != 0).collect::<Vec<_>>(), grid.dims);
        let r_vox = p.inflation / grid.voxel;
        let above_floor = |n: usize| {
            let [i, j, k] = grid.ijk(n);
            grid.centre(i, j, k).z >= p.floor
        };
        let mut free: Vec<bool> = (0..grid.len())
            .map(|n| (d2[n] as f64).sqrt() > r_vox && above_floor(n))
            .collect();
        let x = Point3::new(grasp.position[0], grasp.position[1], grasp.position[2]);
        let Some(goal) = grid.locate(&x) else {
            bail!("navfn: the grasp position {x} is outside the hull grid")
        };
        let g = grid.idx(goal[0], goal[1], goal[2]);
        let gripper_vox = scene.gripper.radius.min(p.inflation) / grid.voxel;
        let mut relaxed = None;
        if !free[g] && above_floor(g) && (d2[g] as f64).sqrt() > gripper_vox {
            if let Some(m) = &p.goal_margin {
                relaxed = Some(open_margin_near(
                    &mut free,
                    &d2,
                    &grid,
                    &x,
                    m.within_m,
                    gripper_vox,
                    &above_floor,
                ));
            }
        }
        if !free[g] {
            let what = what_covers(&grid, &occ, &bodies, goal, r_vox);
            return Err(goal_refusal(p, &x, &what, scene.gripper.radius));
        }
        if let Some(n) = relaxed {
            tracing::info!(
                "navfn: x* lies in the inflation margin: {n} margin voxels near it made passable down to the gripper's radius {:.3} m",
                scene.gripper.radius
            );
        }
        let dist = solve(p, &free, &d2, &grid, goal);
        ctx.metric("navfn_seconds", t0.elapsed().as_secs_f64());
        let reach = dist.iter().filter(|d| d.is_finite()).count();
        let max = dist
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .fold(0f32, f32::max);
        let (marked, status) = marked_and_status(&free, &dist);
        tracing::info!(
            "navfn: {} free voxels, {reach} reachable, max D {max:.3} m",
            free.iter().filter(|f| **f).count()
        );
        write_npy_f32(ctx, crate::artifacts::NAVFN, &grid.dims, &marked)?;
        ctx.write(
            crate::artifacts::NAVFN_STATUS,
            &geom::io::encode_npy_u8(&grid.dims, &status)?,
        )?;
        ctx.write_json(
            crate::artifacts::NAVFN_JSON,
            &NavfnJson {
                free_voxels: free.iter().filter(|f| **f).count(),
                reachable_voxels: reach,
                max_distance: max,
                margin_voxels_opened: relaxed,
                goal_voxel: goal,
                grid,
            },
        )
    }
}

/// D from the goal voxel over the free voxels, by the chosen solver and cost.
fn solve(
    p: &NavfnParams,
    free: &[bool],
    d2: &[f32],
    grid: &geom::voxel::Grid,
    goal: [usize; 3],
) -> Vec<f32> {
    match (p.method, &p.clearance) {
        (March::Dijkstra, None) => dijkstra(free, grid, goal),
        (March::Fmm, _) => fast_marching(free, grid, goal),
        (March::Dijkstra, Some(c)) => {
            let cost: Vec<f32> = d2
                .iter()
                .map(|&v| c.at((v as f64).sqrt() * grid.voxel - p.inflation))
                .collect();
            dijkstra_with_cost(free, &cost, grid, goal)
        }
    }
}

/// Why x* is not free: below the floor, or blocked within the inflation by `what`.
fn goal_refusal(
    p: &NavfnParams,
    x: &Point3<f64>,
    what: &str,
    gripper_radius: f64,
) -> anyhow::Error {
    if x.z < p.floor {
        return anyhow::anyhow!(
            "navfn: x* is {:.3} m above the table, below the floor clearance {:.3} m",
            x.z,
            p.floor
        );
    }
    let margin = match p.goal_margin {
        Some(_) => format!(
            "; x* is within the gripper's own radius {gripper_radius:.3} m of the hull, so the margin near it cannot give way"
        ),
        None => String::new(),
    };
    anyhow::anyhow!(
        "navfn: x* is not free: {what} (inflation {:.3} m{margin})",
        p.inflation
    )
}

/// `navfn.npy`'s D (−1 where blocked or unreachable) and `free.npy`'s status of each voxel
/// (0 blocked, 1 free and reachable, 2 free but unreachable).
fn marked_and_status(free: &[bool], dist: &[f32]) -> (Vec<f32>, Vec<u8>) {
    let marked = dist
        .iter()
        .map(|&d| if d.is_finite() { d } else { -1.0 })
        .collect();
    let status = free
        .iter()
        .zip(dist)
        .map(|(&f, d)| match (f, d.is_finite()) {
            (false, _) => 0,
            (true, true) => 1,
            (true, false) => 2,
        })
        .collect();
    (marked, status)
}

/// Opens the inflation margin within `within_m` of `x`: voxels above the floor farther than
/// `gripper_vox` from the hull become free. Returns how many were opened.
fn open_margin_near(
    free: &mut [bool],
    d2: &[f32],
    grid: &geom::voxel::Grid,
    x: &Point3<f64>,
    within_m: f64,
    gripper_vox: f64,
    above_floor: &dyn Fn(usize) -> bool,
) -> usize {
    let mut opened = 0;
    for n in 0..grid.len() {
        let [i, j, k] = grid.ijk(n);
        if free[n] || (grid.centre(i, j, k) - x).norm() > within_m {
            continue;
        }
        if (d2[n] as f64).sqrt() > gripper_vox && above_floor(n) {
            free[n] = true;
            opened += 1;
        }
    }
    opened
}

/// What blocks x*: among the blocked voxels within the inflation of x*, the nearest on each
/// ground-truth obstacle, in the goal's own volume, and where no object is (an artefact of the
/// geometry source: hull excess, or voxels no view sees), nearest first.
fn what_covers(
    grid: &geom::voxel::Grid,
    occ: &[u8],
    bodies: &[geom::scene::Body],
    goal: [usize; 3],
    r_vox: f64,
) -> String {
    let r = r_vox.ceil() as i64 + 1;
    // cause -> (distance in voxels, voxel index)
    let mut nearest: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
    for di in -r..=r {
        for dj in -r..=r {
            for dk in -r..=r {
                let d = ((di * di + dj * dj + dk * dk) as f64).sqrt();
                let ijk = [
                    goal[0] as i64 + di,
                    goal[1] as i64 + dj,
                    goal[2] as i64 + dk,
                ];
                if d > r_vox || (0..3).any(|a| ijk[a] < 0 || ijk[a] >= grid.dims[a] as i64) {
                    continue;
                }
                let [i, j, k] = ijk.map(|x| x as usize);
                let n = grid.idx(i, j, k);
                if occ[n] == 0 {
                    continue;
                }
                let c = grid.centre(i, j, k);
                let (gd, name, role) = bodies
                    .iter()
                    .map(|b| (b.distance_to_point(&c), b.name.as_str(), b.role))
                    .min_by(|a, b| a.0.total_cmp(&b.0))
                    .unwrap_or((f64::INFINITY, "?", Role::Obstacle));
                let cause = match role {
                    _ if gd > grid.voxel => {
                        if occ[n] == 2 {
                            "voxels no view sees (no object there)".to_string()
                        } else {
                            "hull excess (no object there)".to_string()
                        }
                    }
                    Role::Obstacle => format!("obstacle `{name}`"),
                    Role::Goal => {
                        format!("the goal `{name}`'s own volume (a geometry-source artefact)")
                    }
                };
                let e = nearest.entry(cause).or_insert((d, n));
                if d < e.0 {
                    *e = (d, n);
                }
            }
        }
    }
    if nearest.is_empty() {
        return "no blocked voxel lies within the inflation (the floor?)".into();
    }
    let mut causes: Vec<(f64, usize, String)> =
        nearest.into_iter().map(|(c, (d, n))| (d, n, c)).collect();
    causes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let parts: Vec<String> = causes
        .iter()
        .map(|(d, n, cause)| {
            let [i, j, k] = grid.ijk(*n);
            let c = grid.centre(i, j, k);
            format!(
                "{cause} at {:.3} m (voxel [{:.3}, {:.3}, {:.3}])",
                d * grid.voxel,
                c.x,
                c.y,
                c.z
            )
        })
        .collect();
    format!("blocked within the inflation by {}", parts.join("; "))
}
