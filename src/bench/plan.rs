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
    let node = |name: &str| {
        ctx.plan
            .find(name)
            .with_context(|| format!("no node `{name}` in pipeline.ron"))
    };
    let files = |n| {
        res.get_verified(n)
            .map(|f| f.files)
            .context("bench plan reads the demo's artifacts: run `npf run demo` first")
    };
    let plan_npf = node("plan_npf_nav[scene=book]")?;
    let model_files = files(res.input(plan_npf, "model").context("model")?)?;
    let model = stages::artifacts::load_model(&model_files)?;
    // The demo node's own params (its turn gate and clearance guard), as the study plans.
    let params: stages::planning::PlanNpfParams =
        serde_json::from_value(ctx.plan.node(plan_npf).params.clone())
            .context("plan_npf_nav[scene=book]: params")?;
    let head = stages::planning::planner_head(&model_files, &params)?.map(|h| h.eval());
    let starts =
        stages::artifacts::read_starts(&files(res.input(plan_npf, "starts").context("starts")?)?)?;
    let grasp =
        stages::artifacts::read_grasp(&files(res.input(plan_npf, "grasp").context("grasp")?)?)?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut figs = Vec::new();
    pool.install(|| -> Result<()> {
        // plan_npf: every start, 5 repetitions.
        let eval = field::eval::PsiEval::new(&model);
        let goal = (grasp.position, grasp.quat_wxyz);
        let mut ms = Vec::new();
        for _ in 0..5 {
            for s in &starts {
                let t0 = std::time::Instant::now();
                let r = stages::planning::plan_one(&eval, head.as_ref(), &params, s, &goal);
                std::hint::black_box(r);
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        figs.push(Figure::new(
            "npf",
            "median_ms",
            quantile(&mut ms, 0.5),
            "ms",
        ));
        figs.push(Figure::new("npf", "p90_ms", quantile(&mut ms, 0.9), "ms"));
        // plan_arm: the same starts, 5 repetitions, its signed distance built once (as the
        // stage builds it once for every start).
        let arm_node = node("plan_arm_nav[scene=book]")?;
        let arm_params: stages::plan_arm::PlanArmParams =
            serde_json::from_value(ctx.plan.node(arm_node).params.clone())
                .context("plan_arm_nav[scene=book]: params")?;
        let sdf =
            stages::plan_arm::hull_distance(&files(res.input(arm_node, "hull").context("hull")?)?)?;
        let scene_files = files(res.input(arm_node, "scene").context("scene")?)?;
        let (scene, _) = stages::artifacts::scene_from(&scene_files)?;
        let arm_head =
            stages::planning::planner_head(&model_files, &arm_params.field)?.map(|h| h.eval());
        let mut ms = Vec::new();
        for _ in 0..5 {
            for s in &starts {
                let t0 = std::time::Instant::now();
                let r = stages::plan_arm::plan_one(
                    &scene,
                    &eval,
                    arm_head.as_ref(),
                    &arm_params,
                    &sdf,
                    s,
                    &goal,
                );
                std::hint::black_box(r);
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        figs.push(Figure::new(
            "npf_arm",
            "median_ms",
            quantile(&mut ms, 0.5),
            "ms",
        ));
        figs.push(Figure::new(
            "npf_arm",
            "p90_ms",
            quantile(&mut ms, 0.9),
            "ms",
        ));
        // The joint-space RRT-Connect baselines on the same starts, once each (as the stage).
        for (case, step) in [
            ("rrt_arm_recon", "plan_rrt_arm_recon[scene=book]"),
            ("rrt_arm_gt", "plan_rrt_arm_gt[scene=book]"),
        ] {
            let n = node(step)?;
            let p: stages::rrt_arm::PlanRrtArmParams =
                serde_json::from_value(ctx.plan.node(n).params.clone())
                    .with_context(|| format!("{step}: params"))?;
            let pts = stages::artifacts::read_surface_points(&files(
                res.input(n, "geometry").context("geometry")?,
            )?)?;
            let checker = geom::rrt::Checker::new(&pts, 0.0, f64::NEG_INFINITY);
            let mut ms = Vec::new();
            for s in &starts {
                let t0 = std::time::Instant::now();
                let r = stages::rrt_arm::plan_one(&scene, &checker, &p, s, &goal);
                std::hint::black_box(r);
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            figs.push(Figure::new(case, "median_ms", quantile(&mut ms, 0.5), "ms"));
            figs.push(Figure::new(case, "p90_ms", quantile(&mut ms, 0.9), "ms"));
        }
        for (case, step) in [
            ("rrt_recon", "plan_rrt_recon[scene=book]"),
            ("rrt_gt", "plan_rrt_gt[scene=book]"),
        ] {
            let n = node(step)?;
            let (_, flat) = geom::io::decode_npy_f32(
                &files(res.input(n, "geometry").context("geometry")?)?
                    .read("surface_points.npy")?,
                "surface_points.npy",
                2,
            )?;
            let pts: Vec<[f64; 3]> = flat
                .chunks(3)
                .map(|c| [c[0] as f64, c[1] as f64, c[2] as f64])
                .collect();
            let cfg = geom::rrt::RrtConfig::default();
            let checker = geom::rrt::Checker::new(&pts, cfg.margin, cfg.floor);
            let mut ms = Vec::new();
            let (mut cost1, mut cost4, mut both) = (0.0, 0.0, 0usize);
            // The five seeds per start the studies use (plan_rrt's seed · 1,000,003 + start id).
            for (seed, s) in (0..5u64).flat_map(|k| starts.iter().map(move |s| (k, s))) {
                let rng_seed = seed.wrapping_mul(1_000_003).wrapping_add(s.id as u64);
                let t0 = std::time::Instant::now();
                let r1 = geom::rrt::rrt_star(&checker, s.position, grasp.position, &cfg, rng_seed);
                ms.push(t0.elapsed().as_secs_f64() * 1e3);
                let big = geom::rrt::RrtConfig {
                    iterations: cfg.iterations * 4,
                    ..cfg.clone()
                };
                let r4 = geom::rrt::rrt_star(&checker, s.position, grasp.position, &big, rng_seed);
                if r1.path.is_some() && r4.path.is_some() {
                    cost1 += r1.cost;
                    cost4 += r4.cost;
                    both += 1;
                }
            }
            let total_s: f64 = ms.iter().sum::<f64>() / 1e3;
            figs.push(Figure::new(case, "median_ms", quantile(&mut ms, 0.5), "ms"));
            figs.push(Figure::new(case, "p90_ms", quantile(&mut ms, 0.9), "ms"));
            figs.push(Figure::new(
                case,
                "iters_per_s",
                (cfg.iterations * ms.len()) as f64 / total_s.max(1e-9),
                "1/s",
            ));
            figs.push(Figure::new(
                case,
                "budget_iterations",
                cfg.iterations as f64,
                "count",
            ));
            figs.push(Figure::new(
                case,
                "cost_gap_to_4x_pct",
                100.0 * (cost1 - cost4) / cost4.max(1e-12),
                "%",
            ));
            figs.push(Figure::new(
                case,
                "queries_solved_both",
                both as f64,
                "count",
            ));
        }
        Ok(())
    })?;
    Ok(figs)
}
