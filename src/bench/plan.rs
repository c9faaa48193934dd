//! `npf bench plan`: per-query planning time of plan_npf (the demo's distilled field, with the
//! demo node's planner params), of the whole-arm planner plan_arm (the same field, the demo
//! node's params, the hull's signed distance), of its joint-space RRT-Connect baselines
//! (plan_rrt_arm on the reconstruction and ground truth), and of RRT* on the reconstructed and the ground-truth geometry, on `book`'s starts, one core. The
//! inputs come from the default store (run `npf run demo` first); RRT* also reports iterations
//! per second and how far its path cost at the default budget is from its cost at 4× the budget,
//! over the five seeds per start the studies plan with.

use anyhow::{Context, Result};
use flow::results::Results;

use super::Figure;

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// The demo's plan and artifacts, as the bench reads them.
struct Demo<'a> {
    plan: &'a flow::Plan,
    res: Results<'a>,
}

impl Demo<'_> {
    fn node(&self, name: &str) -> Result<petgraph::graph::NodeIndex> {
        self.plan
            .find(name)
            .with_context(|| format!("no node `{name}` in pipeline.ron"))
    }

    /// The files of `node`'s input `slot`.
    fn input(&self, node: petgraph::graph::NodeIndex, slot: &str) -> Result<flow::InputFiles> {
        self.res
            .get_verified(self.res.input(node, slot).context(slot.to_string())?)
            .map(|f| f.files)
            .context("bench plan reads the demo's artifacts: run `npf run demo` first")
    }

    /// The node's own params (its turn gate and clearance guard), as the study plans.
    fn params<T: serde::de::DeserializeOwned>(
        &self,
        node: petgraph::graph::NodeIndex,
    ) -> Result<T> {
        let n = self.plan.node(node);
        serde_json::from_value(n.params.clone()).with_context(|| format!("{}: params", n.name))
    }
}

/// The milliseconds of `query` on every start, `reps` times over.
fn timed<R>(
    reps: usize,
    starts: &[geom::grasp::Start],
    mut query: impl FnMut(&geom::grasp::Start) -> R,
) -> Vec<f64> {
    let mut ms = Vec::new();
    for _ in 0..reps {
        for s in starts {
            let t0 = std::time::Instant::now();
            std::hint::black_box(query(s));
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms
}

fn push_quantiles(figs: &mut Vec<Figure>, case: &str, ms: &mut [f64]) {
    figs.push(Figure::new(case, "median_ms", quantile(ms, 0.5), "ms"));
    figs.push(Figure::new(case, "p90_ms", quantile(ms, 0.9), "ms"));
}

pub fn plan(registry: &flow::Registry) -> Result<Vec<Figure>> {
    let common = flow::cli::Common {
        pipeline: "pipeline.ron".into(),
        lock: None,
        json: false,
    };
    let ctx = flow::cli::load(&common, registry)?;
    let store = flow::Store::open(&flow::cli::store_dir(&None, &common))?;
    let lock = flow::lock::LockFile::read(&ctx.lock_path)?;
    let res = Results::open(&ctx.plan, &store, &lock, "demo")?;
    let demo = Demo {
        plan: &ctx.plan,
        res,
    };
    let plan_npf = demo.node("plan_npf_nav[scene=book]")?;
    let model_files = demo.input(plan_npf, "model")?;
    let model = stages::artifacts::load_model(&model_files)?;
    let starts = stages::artifacts::read_starts(&demo.input(plan_npf, "starts")?)?;
    let grasp = stages::artifacts::read_grasp(&demo.input(plan_npf, "grasp")?)?;
    let eval = field::eval::PsiEval::new(&model);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut figs = Vec::new();
    pool.install(|| -> Result<()> {
        let goal = (grasp.position, grasp.quat_wxyz);
        // plan_npf: every start, 5 repetitions.
        let params: stages::planning::PlanNpfParams = demo.params(plan_npf)?;
        let head = stages::planning::planner_head(&model_files, &params)?.map(|h| h.eval());
        let mut ms = timed(5, &starts, |s| {
            stages::planning::plan_one(&eval, (head.as_ref(), None), &params, s, &goal)
        });
        push_quantiles(&mut figs, "npf", &mut ms);
        bench_arm(&demo, &model_files, &eval, &starts, &goal, &mut figs)?;
        bench_rrt_arm(&demo, &starts, &goal, &mut figs)?;
        for (case, step) in [
            ("rrt_recon", "plan_rrt_recon[scene=book]"),
            ("rrt_gt", "plan_rrt_gt[scene=book]"),
        ] {
            bench_rrt(&demo, case, step, &starts, grasp.position, &mut figs)?;
        }
        Ok(())
    })?;
    Ok(figs)
}

/// plan_arm: the same starts, 5 repetitions, its signed distance built once (as the stage
/// builds it once for every start).
fn bench_arm(
    demo: &Demo,
    model_files: &flow::InputFiles,
    eval: &field::eval::PsiEval,
    starts: &[geom::grasp::Start],
    goal: &([f64; 3], [f64; 4]),
    figs: &mut Vec<Figure>,
) -> Result<()> {
    let arm_node = demo.node("plan_arm_nav[scene=book]")?;
    let arm_params: stages::plan_arm::PlanArmParams = demo.params(arm_node)?;
    let sdf = stages::plan_arm::hull_distance(&demo.input(arm_node, "hull")?)?;
    let (scene, _) = stages::artifacts::scene_from(&demo.input(arm_node, "scene")?)?;
    let arm_head =
        stages::planning::planner_head(model_files, &arm_params.field)?.map(|h| h.eval());
    let mut ms = timed(5, starts, |s| {
        stages::plan_arm::plan_one(&scene, eval, arm_head.as_ref(), &arm_params, &sdf, s, goal)
    });
    push_quantiles(figs, "npf_arm", &mut ms);
    Ok(())
}

/// The joint-space RRT-Connect baselines on the same starts, once each (as the stage).
fn bench_rrt_arm(
    demo: &Demo,
    starts: &[geom::grasp::Start],
    goal: &([f64; 3], [f64; 4]),
    figs: &mut Vec<Figure>,
) -> Result<()> {
    let arm_node = demo.node("plan_arm_nav[scene=book]")?;
    let (scene, _) = stages::artifacts::scene_from(&demo.input(arm_node, "scene")?)?;
    for (case, step) in [
        ("rrt_arm_recon", "plan_rrt_arm_recon[scene=book]"),
        ("rrt_arm_gt", "plan_rrt_arm_gt[scene=book]"),
    ] {
        let n = demo.node(step)?;
        let p: stages::rrt_arm::PlanRrtArmParams = demo.params(n)?;
        let pts = stages::artifacts::read_surface_points(&demo.input(n, "geometry")?)?;
        let checker = geom::rrt::Checker::new(&pts, 0.0, f64::NEG_INFINITY);
        let mut ms = timed(1, starts, |s| {
            stages::rrt_arm::plan_one(&scene, &checker, &p, s, goal)
        });
        push_quantiles(figs, case, &mut ms);
    }
    Ok(())
}

/// RRT* on `step`'s geometry: its times, iterations per second, and its path cost at the
/// default budget against 4× the budget.
fn bench_rrt(
    demo: &Demo,
    case: &str,
    step: &str,
    starts: &[geom::grasp::Start],
    goal: [f64; 3],
    figs: &mut Vec<Figure>,
) -> Result<()> {
    let n = demo.node(step)?;
    let pts = stages::artifacts::read_surface_points(&demo.input(n, "geometry")?)?;
    let cfg = geom::rrt::RrtConfig::default();
    let checker = geom::rrt::Checker::new(&pts, cfg.margin, cfg.floor);
    let big = geom::rrt::RrtConfig {
        iterations: cfg.iterations * 4,
        ..cfg.clone()
    };
    let mut ms = Vec::new();
    let (mut cost1, mut cost4, mut both) = (0.0, 0.0, 0usize);
    // The five seeds per start the studies use (plan_rrt's seed · 1,000,003 + start id).
    for (seed, s) in (0..5u64).flat_map(|k| starts.iter().map(move |s| (k, s))) {
        let rng_seed = seed.wrapping_mul(1_000_003).wrapping_add(s.id as u64);
        let t0 = std::time::Instant::now();
        let r1 = geom::rrt::rrt_star(&checker, s.position, goal, &cfg, rng_seed);
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let r4 = geom::rrt::rrt_star(&checker, s.position, goal, &big, rng_seed);
        if r1.path.is_some() && r4.path.is_some() {
            cost1 += r1.cost;
            cost4 += r4.cost;
            both += 1;
        }
    }
    let total_s: f64 = ms.iter().sum::<f64>() / 1e3;
    push_quantiles(figs, case, &mut ms);
    let iters_per_s = (cfg.iterations * ms.len()) as f64 / total_s.max(1e-9);
    figs.push(Figure::new(case, "iters_per_s", iters_per_s, "1/s"));
    figs.push(Figure::new(
        case,
        "budget_iterations",
        cfg.iterations as f64,
        "count",
    ));
    let gap = 100.0 * (cost1 - cost4) / cost4.max(1e-12);
    figs.push(Figure::new(case, "cost_gap_to_4x_pct", gap, "%"));
    figs.push(Figure::new(
        case,
        "queries_solved_both",
        both as f64,
        "count",
    ));
    Ok(())
}
