//! gt_geometry and plan_rrt: the RRT* baseline. gt_geometry samples the ground-truth obstacle
//! surfaces uniformly by area (`surface_points.npy`, N×3 f32: the upper-bound baseline's
//! geometry); plan_rrt plans TCP positions on any such point set with `geom::rrt` (orientation
//! slerped start → goal along the path) and writes `plans.json` in plan_npf's schema, with
//! `no-path` as a status.

use anyhow::{bail, Result};
use field::plan::{PlanResult, Status};
use flow::{file, Output, StageCtx, TypedStage};
use geom::grasp::quat_from_wxyz;
use geom::rrt::{rrt_star, sample_surfaces, Checker, RrtConfig};
use serde::{Deserialize, Serialize};

use crate::artifacts::read_surface_points;
use crate::artifacts::{Method, Planner, PlansJson, StartPlan};
use crate::checks;
use crate::common::{load_scene, write_npy_f32};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GtGeometryParams {
    /// Samples per m² of obstacle surface.
    pub density: f64,
    /// Seed of the surface samples.
    pub seed: u64,
}
impl Default for GtGeometryParams {
    fn default() -> Self {
        GtGeometryParams {
            density: 20_000.0,
            seed: 0,
        }
    }
}

pub struct GtGeometry;

impl TypedStage for GtGeometry {
    type Params = GtGeometryParams;
    const NAME: &'static str = "gt_geometry";
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["scene"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::SURFACE_POINTS)];

    fn validate(&self, p: &GtGeometryParams) -> Result<()> {
        checks::positive("density", p.density)?;
        // Beyond 10⁷ per m² the samples of a table-top scene no longer fit memory.
        if p.density > 1e7 {
            bail!("density must be at most 1e7 samples/m², got {}", p.density);
        }
        Ok(())
    }

    fn run(&self, p: &GtGeometryParams, ctx: &mut StageCtx) -> Result<()> {
        let (scene, bodies) = load_scene(ctx)?;
        let pts = sample_surfaces(&scene, &bodies, p.density, p.seed);
        tracing::info!("{} surface samples", pts.len());
        let flat: Vec<f32> = pts.iter().flatten().map(|&v| v as f32).collect();
        write_npy_f32(
            ctx,
            crate::artifacts::SURFACE_POINTS,
            &[pts.len(), 3],
            &flat,
        )
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanRrtParams {
    /// The search (RRT*).
    pub rrt: RrtConfig,
    /// Seed of the search's samples.
    pub seed: u64,
    /// The method in plans.json and the reports: `rrt_gt` or `rrt_recon`.
    pub method: Method,
}
impl Default for PlanRrtParams {
    fn default() -> Self {
        PlanRrtParams {
            rrt: RrtConfig::default(),
            seed: 0,
            method: Method::RrtGt,
        }
    }
}

pub struct PlanRrt;

impl TypedStage for PlanRrt {
    type Params = PlanRrtParams;
    const NAME: &'static str = "plan_rrt";
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["geometry", "starts", "grasp"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::PLANS)];

    fn validate(&self, p: &PlanRrtParams) -> Result<()> {
        p.method.check_planner(Planner::Rrt, Self::NAME)?;
        p.rrt.validate()
    }

    fn run(&self, p: &PlanRrtParams, ctx: &mut StageCtx) -> Result<()> {
        let pts = read_surface_points(ctx.input("geometry")?)?;
        if pts.is_empty() {
            anyhow::bail!(
                "plan_rrt: the geometry `{}` has no surface samples: planning on it would pass through everything",
                ctx.input("geometry")?.node_name
            );
        }
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let checker = Checker::new(&pts, p.rrt.margin, p.rrt.floor);
        let mut plans = Vec::new();
        let mut ms = Vec::new();
        for s in &starts {
            let t0 = std::time::Instant::now();
            let plan = plan_one(&checker, s, &grasp, &p.rrt, p.seed);
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
            plans.push(StartPlan {
                start_id: s.id,
                blocked: s.blocked,
                plan,
                arm: None,
            });
        }
        let total_s: f64 = ms.iter().sum::<f64>() / 1e3;
        ctx.metric("plan_ms", ms);
        ctx.metric(
            "iters_per_s",
            (p.rrt.iterations * starts.len()) as f64 / total_s.max(1e-9),
        );
        crate::artifacts::write_plans(
            ctx,
            &PlansJson {
                method: p.method,
                reach: geom::audit::Reach::Pose,
                plans,
            },
        )
    }
}

/// One RRT* query from a start to the grasp on `checker`'s geometry, orientation slerped from
/// the start's to q* by arc length; `seed` and the start's id pick the random stream.
pub fn plan_one(
    checker: &Checker,
    s: &geom::grasp::Start,
    grasp: &geom::grasp::Grasp,
    cfg: &RrtConfig,
    seed: u64,
) -> PlanResult {
    let q_goal = quat_from_wxyz(grasp.quat_wxyz);
    let r = rrt_star(
        checker,
        s.position,
        grasp.position,
        cfg,
        seed.wrapping_mul(1_000_003).wrapping_add(s.id as u64),
    );
    let q_start = quat_from_wxyz(s.quat_wxyz);
    let (status, path) = match &r.path {
        None => (Status::NoPath, vec![(s.position, s.quat_wxyz)]),
        Some(path) => {
            let total: f64 = path
                .windows(2)
                .map(|w| {
                    ((w[1][0] - w[0][0]).powi(2)
                        + (w[1][1] - w[0][1]).powi(2)
                        + (w[1][2] - w[0][2]).powi(2))
                    .sqrt()
                })
                .sum();
            let mut acc = 0.0;
            let mut poses = Vec::new();
            for (i, pt) in path.iter().enumerate() {
                if i > 0 {
                    let a = path[i - 1];
                    acc +=
                        ((pt[0] - a[0]).powi(2) + (pt[1] - a[1]).powi(2) + (pt[2] - a[2]).powi(2))
                            .sqrt();
                }
                let t = if total > 0.0 { acc / total } else { 1.0 };
                let q = q_start.try_slerp(&q_goal, t, 1e-9).unwrap_or(q_goal);
                poses.push((*pt, [q.w, q.i, q.j, q.k]));
            }
            (Status::Reached, poses)
        }
    };
    let last = path.last().copied().expect("non-empty");
    let fd = ((last.0[0] - grasp.position[0]).powi(2)
        + (last.0[1] - grasp.position[1]).powi(2)
        + (last.0[2] - grasp.position[2]).powi(2))
    .sqrt();
    let fa = quat_from_wxyz(last.1).angle_to(&q_goal).to_degrees();
    tracing::info!(
        "start {}: {status:?}, {} nodes, cost {:.3}",
        s.id,
        r.nodes,
        r.cost
    );
    PlanResult {
        status,
        iterations: cfg.iterations,
        final_distance: fd,
        final_angle_deg: fa,
        waypoints: path.clone(),
        path,
        rescues: Default::default(),
    }
}
