//! `npf bench NAME [--json]`: benchmarks that print figures and never assert.
//!
//! With `--json` each figure is one line `{"bench","case","metric","value","unit"}`; without, the
//! same figures as a table. Run them from a release build.

mod figure;
mod peak;
mod plan;
mod reliability;

use std::time::Instant;

pub use figure::{print, Figure};

use anyhow::{bail, Result};
use clap::Args;
use serde::{Deserialize, Serialize};

#[derive(Args)]
pub struct BenchArgs {
    /// Which benchmark.
    #[arg(value_enum)]
    pub name: Bench,
    /// One JSON object per figure and line.
    #[arg(long)]
    pub json: bool,
    /// crash-soak: SIGKILLs to deliver.
    #[arg(long, default_value_t = 100)]
    pub kills: usize,
    /// corruption: faults to inject.
    #[arg(long, default_value_t = 50)]
    pub faults: usize,
    /// tamper: single-byte edits to make.
    #[arg(long, default_value_t = 200)]
    pub edits: usize,
    /// Seed of the random kill times and victims.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// train-step: run only the cases whose name starts with this (e.g. `W=256`, `tape,`).
    #[arg(long)]
    pub case: Option<String>,
}

/// The benchmarks `npf bench` runs.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bench {
    /// The runner's own overhead: 1,000 no-op nodes in 10 layers.
    Noop,
    /// Signed EDT throughput on one thread, random masks of several sizes.
    Edt,
    /// Render throughput (views/s) on the bundled scenes.
    Render,
    /// One Adam step of ψ's gradient losses on 16,384 points, by width (`--case W=128`).
    TrainStep,
    /// ψ and ∇ψ for the planner's small batches.
    FieldEval,
    /// Dijkstra on a 120 × 100 × 80 grid and the 3D distance transform.
    Navfn,
    /// Planning queries on a computed study's fields (median ms per query).
    Plan,
    /// SIGKILLs at random moments of a run; the store must verify after each.
    CrashSoak,
    /// Injected blob and record faults: detected, recomputed, never used.
    Corruption,
    /// Several runners on one store: each node computed once.
    Concurrency,
    /// Single-byte edits of artifacts: report, view, plan refuse them; a run recomputes them.
    Tamper,
}

pub fn run(b: BenchArgs) -> Result<i32> {
    let figures = match b.name {
        Bench::Noop => noop()?,
        Bench::Edt => edt(),
        Bench::Render => render()?,
        Bench::TrainStep => train_step(b.case.as_deref()),
        Bench::FieldEval => field_eval(),
        Bench::Navfn => navfn(),
        Bench::Plan => plan::plan(&stages::registry())?,
        Bench::CrashSoak => reliability::crash_soak(b.kills, b.seed)?,
        Bench::Corruption => reliability::corruption(b.faults, b.seed)?,
        Bench::Concurrency => reliability::concurrency()?,
        Bench::Tamper => reliability::tamper(b.edits, b.seed)?,
    };
    let name = clap::ValueEnum::to_possible_value(&b.name).expect("no skipped variants");
    print(name.get_name(), &figures, b.json);
    Ok(0)
}

/// A benchmark-only stage: writes its index and the hashes of its two inputs.
struct Noop;

#[derive(Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct NoopParams {
    i: u32,
}

impl flow::TypedStage for Noop {
    type Params = NoopParams;
    const NAME: &'static str = "noop";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["a", "b"];
    const OUTPUTS: &'static [flow::Output] = &[flow::file("out.txt")];
    fn run(&self, p: &NoopParams, ctx: &mut flow::StageCtx) -> Result<()> {
        let a = ctx.input("a")?.files.len();
        let b = ctx.input("b")?.files.len();
        ctx.write("out.txt", format!("{} {a} {b}\n", p.i).as_bytes())
    }
}

/// A pipeline of `layers` layers of `width` noop nodes, each reading two of the layer before
/// (the first layer the source `seed`), its study the last layer.
fn layered_pipeline(layers: usize, width: usize) -> String {
    let mut text = String::from(
        "(\n  default: \"bench\",\n  sources: { \"seed\": \"seed.txt\" },\n  steps: {\n",
    );
    for l in 0..layers {
        for w in 0..width {
            let (a, b) = if l == 0 {
                ("seed".to_string(), "seed".to_string())
            } else {
                (
                    format!("n{}_{}", l - 1, w),
                    format!("n{}_{}", l - 1, (w + 1) % width),
                )
            };
            text.push_str(&format!(
                "    \"n{l}_{w}\": (stage: \"noop\", inputs: {{ \"a\": \"{a}\", \"b\": \"{b}\" }}, params: {{ \"i\": {} }}),\n",
                l * width + w
            ));
        }
    }
    text.push_str("  },\n  studies: { \"bench\": (targets: [");
    for w in 0..width {
        text.push_str(&format!("\"n{}_{w}\", ", layers - 1));
    }
    text.push_str("]) },\n)\n");
    text
}

/// The time (ms) `npf status` takes on the pipeline: load, plan, resolve every node's state.
fn status_ms(
    pipeline: &std::path::Path,
    registry: &flow::Registry,
    store: &flow::Store,
) -> Result<f64> {
    let t = Instant::now();
    let spec = flow::Spec::load(pipeline)?;
    let plan = flow::Plan::build(&spec, registry)?;
    let nodes = plan.nodes_of(&["bench".to_string()])?;
    let lock_path = pipeline.with_file_name("pipeline.lock");
    let lock = flow::lock::LockFile::read(&lock_path)?;
    let states = flow::inspect::resolve(&plan, &nodes, store, &lock);
    std::hint::black_box(states.len());
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// 1,000 nodes in 10 layers of 100; each node reads two nodes of the layer before.
fn noop() -> Result<Vec<Figure>> {
    let dir = std::env::temp_dir().join(format!("npf-bench-noop-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join("seed.txt"), "seed\n")?;
    let (layers, width) = (10, 100);
    let pipeline = dir.join("pipeline.ron");
    std::fs::write(&pipeline, layered_pipeline(layers, width))?;
    let mut registry = flow::Registry::new();
    registry.add(Noop);
    let store = flow::Store::open(&dir.join("artifacts"))?;
    let run_all = || -> Result<(f64, usize)> {
        let t = Instant::now();
        let spec = flow::Spec::load(&pipeline)?;
        let plan = flow::Plan::build(&spec, &registry)?;
        let nodes = plan.nodes_of(&["bench".to_string()])?;
        let report = flow::exec::execute(&plan, &nodes, &store, &flow::exec::RunOptions::default());
        if !report.ok() {
            bail!("bench run failed: {}", report.summary());
        }
        let mut lock = flow::lock::LockFile::read(&dir.join("pipeline.lock"))?;
        lock.update(&plan, &report);
        lock.write(&dir.join("pipeline.lock"))?;
        Ok((
            t.elapsed().as_secs_f64() * 1e3,
            report.count(flow::exec::Status::Ran),
        ))
    };
    let (first, ran) = run_all()?;
    let nodes = ran; // includes the source
    let mut cached = f64::INFINITY;
    for _ in 0..5 {
        let (ms, ran) = run_all()?;
        if ran != 0 {
            bail!("cached re-run ran {ran} nodes");
        }
        cached = cached.min(ms);
    }
    let mut status = f64::INFINITY;
    for _ in 0..5 {
        status = status.min(status_ms(&pipeline, &registry, &store)?);
    }
    for (_, p) in flow::store::walk_files(&dir).unwrap_or_default() {
        let _ = flow::store::make_writable(&p);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let case = format!("nodes={}", layers * width);
    let _ = nodes;
    Ok(vec![
        Figure::new(case.clone(), "first_run_ms", first, "ms"),
        Figure::new(case.clone(), "cached_rerun_ms", cached, "ms"),
        Figure::new(case, "status_ms", status, "ms"),
    ])
}

/// Signed EDT throughput on one thread: random blob masks of several sizes.
fn edt() -> Vec<Figure> {
    let mut out = Vec::new();
    for &(w, h) in &[(96usize, 96usize), (512, 512), (1024, 1024)] {
        let mut rng = geom::rng::Rng::new(7);
        let mut mask = vec![false; w * h];
        for _ in 0..12 {
            let (cx, cy, r) = (
                rng.range(0.0, w as f64),
                rng.range(0.0, h as f64),
                rng.range(0.03, 0.15) * w as f64,
            );
            for y in 0..h {
                for x in 0..w {
                    if (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2) < r * r {
                        mask[y * w + x] = true;
                    }
                }
            }
        }
        let mut o = vec![0f32; w * h];
        let mut t = vec![0f32; w * h];
        let mut s = geom::edt::Scratch::new(w.max(h));
        let reps = (20_000_000 / (w * h)).max(3);
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t0 = Instant::now();
            for _ in 0..reps {
                geom::edt::signed_edt_with(
                    std::hint::black_box(&mask),
                    w,
                    h,
                    &mut o,
                    &mut t,
                    &mut s,
                );
            }
            best = best.min(t0.elapsed().as_secs_f64() / reps as f64);
        }
        out.push(Figure::new(
            format!("{w}x{h}"),
            "mpix_per_s",
            (w * h) as f64 / best / 1e6,
            "Mpixel/s",
        ));
    }
    out
}

/// Render throughput (views/s) on the bundled scenes at their default resolution, all cores.
fn render() -> Result<Vec<Figure>> {
    let mut out = Vec::new();
    for name in ["book", "orange8"] {
        let text = std::fs::read_to_string(format!("scenes/{name}.ron"))?;
        let none = |p: &str| -> Result<String> {
            Ok(std::fs::read_to_string(format!("scenes/meshes/{p}"))?)
        };
        let scene = geom::scene::Scene::parse(&text, name, &none)?;
        let bodies = scene.bodies(&none)?;
        let table = scene.table_body();
        let cams = scene.cameras()?;
        let t0 = Instant::now();
        for c in &cams {
            std::hint::black_box(geom::render::render_view(&scene, &bodies, &table, c));
        }
        let s = t0.elapsed().as_secs_f64();
        out.push(Figure::new(
            format!("{name},{}x{}", cams[0].w, cams[0].h),
            "views_per_s",
            cams.len() as f64 / s,
            "views/s",
        ));
    }
    Ok(out)
}

fn psi_mlp(width: usize) -> (autodiff::nn::ParamSet, autodiff::nn::Mlp) {
    let mut ps = autodiff::nn::ParamSet::default();
    let sizes = [autodiff::nn::encoding_dim(6), width, width, width, width, 1];
    let mlp = autodiff::nn::Mlp::new(&mut ps, "psi", &sizes, 1);
    (ps, mlp)
}

fn random_points(n: usize, seed: u64) -> autodiff::Mat {
    let mut r = geom::rng::Rng::new(seed);
    autodiff::Mat::from_vec(
        n,
        3,
        (0..n * 3).map(|_| r.range(-1.0, 1.0) as f32).collect(),
    )
}

/// ψ = enc(L=6) -> 4 × W softplus -> 1; loss mean‖∇ψ − t‖² + mean(1 − cos(∇ψ, t₂)) + mean(ψ²);
/// one Adam step on a batch of 16,384 points. Cases `W=…` use the fused op training uses
/// (`Tape::mlp_grad`); cases `tape,W=…` the generic tangent path, for reference.
///
/// Each fused case also gives its rate by the analytic FLOP count ([`peak::fused_step_flops`])
/// and that rate's share of this CPU's f32 FMA peak ([`peak::Peak`], on the threads the step
/// runs on), which the first figures name.
fn train_step(only: Option<&str>) -> Vec<Figure> {
    let b = 16384;
    let mut out = Vec::new();
    let threads = rayon::current_num_threads();
    let before = peak::Peak::measure(threads);
    let mut rates = Vec::new();
    for (fused, w) in [
        (true, 64usize),
        (true, 128),
        (true, 256),
        (true, 512),
        (false, 64),
        (false, 128),
        (false, 256),
    ] {
        // The precision is named so that a bf16 path's cases would sit beside these.
        let case = format!("{}W={w},B={b},f32", if fused { "" } else { "tape," });
        if only.is_some_and(|o| !case.starts_with(o)) {
            continue;
        }
        let ms = step_ms(fused, w, b);
        out.push(Figure::new(case.clone(), "ms_per_step", ms, "ms"));
        out.push(Figure::new(
            case.clone(),
            "points_per_s",
            b as f64 / (ms / 1e3),
            "points/s",
        ));
        if fused {
            let sizes = [autodiff::nn::encoding_dim(6), w, w, w, w, 1];
            let gflops = peak::fused_step_flops(&sizes, b) / (ms / 1e3) / 1e9;
            out.push(Figure::new(case.clone(), "gflop_per_s", gflops, "GFLOP/s"));
            rates.push((case, gflops));
        }
    }
    let after = peak::Peak::measure(threads);
    let mut figures = peak_figures(&before, &after, &rates);
    figures.extend(out);
    figures
}

/// The mean time (ms) of one Adam step at width `w` on `b` points, after one step untimed;
/// `fused`: the fused op training uses, else the generic tangent path.
fn step_ms(fused: bool, w: usize, b: usize) -> f64 {
    use autodiff::{Mat, Tape};
    let (mut ps, mlp) = psi_mlp(w);
    let p = random_points(b, 3);
    let t1 = random_points(b, 4);
    let t2 = random_points(b, 5);
    let (enc, denc) = autodiff::nn::encode(&p, 6);
    let mut opt = autodiff::optim::Adam::new(5e-4, &ps.mats);
    let mut step = |ps: &mut autodiff::nn::ParamSet| {
        let mut t = Tape::new();
        let vars = ps.bind(&mut t);
        let x = t.leaf(enc.clone());
        let dx: Vec<_> = denc.iter().map(|d| t.leaf(d.clone())).collect();
        let (psi, g) = if fused {
            mlp.value_and_tangents(&mut t, &vars, x, &dx)
        } else {
            mlp.forward_with_tangents(&mut t, &vars, x, &dx)
        };
        let loss = step_loss(&mut t, psi, &g, &t1, &t2);
        let gr = t.backward_to(loss, &vars);
        let grads: Vec<Mat> = vars.iter().map(|v| gr.get(*v).unwrap().clone()).collect();
        opt.step(&mut ps.mats, &grads);
    };
    step(&mut ps);
    let reps = match w {
        512.. => 2,
        256.. => 3,
        _ => 5,
    };
    let t0 = Instant::now();
    for _ in 0..reps {
        step(&mut ps);
    }
    t0.elapsed().as_secs_f64() * 1e3 / reps as f64
}

/// The CPU's figures and each case's share of its peak (`rates`: case, GFLOP/s). The peak is
/// timed before the cases and again after them and the larger kept: another process on a core
/// while the FMA loop runs makes it look slower (once, on a shared machine, half as fast, and
/// every share twice what it was).
fn peak_figures(before: &peak::Peak, after: &peak::Peak, rates: &[(String, f64)]) -> Vec<Figure> {
    let peak = if after.gflops() > before.gflops() {
        after
    } else {
        before
    };
    let mut figures = cpu_figures(peak);
    figures.push(Figure::new(
        cpu_case(peak),
        "peak_before_after_ratio",
        before.gflops() / after.gflops(),
        "×",
    ));
    for (case, gflops) in rates {
        figures.push(Figure::new(
            case.clone(),
            "of_peak",
            100.0 * gflops / peak.gflops(),
            "%",
        ));
    }
    figures
}

/// The CPU's case name: its model, vector unit and cores.
fn cpu_case(peak: &peak::Peak) -> String {
    format!(
        "cpu,{},{},{}",
        peak.model.replace(',', " "),
        peak.unit,
        peak.cores
    )
}

/// The CPU's figures: its f32 FMA peak and what it is made of, named by model, unit and cores.
fn cpu_figures(peak: &peak::Peak) -> Vec<Figure> {
    let cpu = cpu_case(peak);
    vec![
        Figure::new(cpu.clone(), "peak", peak.gflops(), "GFLOP/s"),
        Figure::new(cpu.clone(), "fma_loop", peak.fma_loop_gflops, "GFLOP/s"),
        Figure::new(cpu.clone(), "lanes", peak.lanes as f64, "f32"),
        Figure::new(cpu.clone(), "fma_units", peak.fma_units as f64, "per core"),
        Figure::new(cpu.clone(), "clock", peak.mhz, "MHz"),
        Figure::new(cpu, "clock_reported", peak.reported_mhz, "MHz"),
    ]
}

/// The step's loss: mean‖∇ψ − t₁‖² + mean(1 − cos(∇ψ, t₂)) + mean(ψ²), for ψ and its gradient
/// `g` (one column per coordinate) on the tape.
fn step_loss(
    t: &mut autodiff::Tape,
    psi: autodiff::Var,
    g: &[autodiff::Var],
    t1: &autodiff::Mat,
    t2: &autodiff::Mat,
) -> autodiff::Var {
    use autodiff::Mat;
    let col = |t: &mut autodiff::Tape, m: &Mat, j: usize| {
        t.leaf(Mat::from_vec(m.r, 1, m.d.chunks(3).map(|c| c[j]).collect()))
    };
    // Sums over the three coordinates, the first term standing alone.
    let sum = |t: &mut autodiff::Tape, acc: Option<autodiff::Var>, x| match acc {
        None => x,
        Some(s) => t.add(s, x),
    };
    let (mut l2, mut dot, mut gn, mut tn) = (None, None, None, None);
    for j in 0..3 {
        let a = col(t, t1, j);
        let d = t.sub(g[j], a);
        let d2 = t.mul(d, d);
        l2 = Some(sum(t, l2, d2));
        let b2 = col(t, t2, j);
        let gb = t.mul(g[j], b2);
        dot = Some(sum(t, dot, gb));
        let gg = t.mul(g[j], g[j]);
        gn = Some(sum(t, gn, gg));
        let bb = t.mul(b2, b2);
        tn = Some(sum(t, tn, bb));
    }
    let l2 = t.mean(l2.unwrap());
    let gn = t.add_scalar(gn.unwrap(), 1e-12);
    let gn = t.sqrt(gn);
    let tn = t.sqrt(tn.unwrap());
    let den = t.mul(gn, tn);
    let cosv = t.div(dot.unwrap(), den);
    let one = t.scale(cosv, -1.0);
    let one = t.add_scalar(one, 1.0);
    let lc = t.mean(one);
    let p2 = t.mul(psi, psi);
    let lp = t.mean(p2);
    let s = t.add(l2, lc);
    t.add(s, lp)
}

/// ψ and ∇ψ for small batches (the planner's queries), W = 128.
fn field_eval() -> Vec<Figure> {
    use autodiff::Tape;
    let (ps, mlp) = psi_mlp(128);
    let mut out = Vec::new();
    for b in [3usize, 192, 3072] {
        let p = random_points(b, 9);
        let reps = (200_000 / b).clamp(20, 5000);
        let t0 = Instant::now();
        for _ in 0..reps {
            let (enc, denc) = autodiff::nn::encode(&p, 6);
            let mut t = Tape::new();
            let vars = ps.bind(&mut t);
            let x = t.leaf(enc);
            let dx: Vec<_> = denc.into_iter().map(|d| t.leaf(d)).collect();
            let (psi, g) = mlp.value_and_tangents(&mut t, &vars, x, &dx);
            std::hint::black_box((t.val(psi).d[0], t.val(g[0]).d[0]));
        }
        let us = t0.elapsed().as_secs_f64() * 1e6 / reps as f64;
        out.push(Figure::new(format!("W=128,B={b}"), "us_per_call", us, "us"));
    }
    // The planner's path: the fused evaluator of the SE(3) potential (3 points per call).
    let cfg = field::model::ModelConfig {
        psi_width: 128,
        ..Default::default()
    };
    let grasp = field::model::GraspBuffer {
        x: [0.7, 0.0, 0.2],
        rot: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        o_c: [0.0, 0.0, -0.045],
        o_l: [0.0, 0.045, 0.0],
        o_r: [0.0, -0.045, 0.0],
    };
    let m = field::model::Model::new(cfg, grasp.clone(), 1).expect("model");
    let ev = field::eval::PsiEval::new(&m);
    let reps = 20_000;
    let t0 = Instant::now();
    for i in 0..reps {
        let x = [0.5 + (i % 100) as f32 * 0.002, 0.1, 0.3];
        std::hint::black_box(ev.se3(&x, &grasp.rot));
    }
    let us = t0.elapsed().as_secs_f64() * 1e6 / reps as f64;
    out.push(Figure::new("fused,W=128,B=3", "us_per_call", us, "us"));
    out
}

/// Dijkstra (26-neighbourhood) on a 120 × 100 × 80 grid with box obstacles, one thread; and the
/// exact 3D distance transform used for inflation.
fn navfn() -> Vec<Figure> {
    let grid = geom::voxel::Grid {
        origin: [0.0; 3],
        voxel: 0.01,
        dims: [120, 100, 80],
    };
    let mut rng = geom::rng::Rng::new(5);
    let mut occ = vec![false; grid.len()];
    for _ in 0..12 {
        let c = [
            rng.range(0.0, 120.0) as usize,
            rng.range(0.0, 100.0) as usize,
            rng.range(0.0, 40.0) as usize,
        ];
        let h = [
            rng.range(3.0, 12.0) as usize,
            rng.range(3.0, 12.0) as usize,
            rng.range(5.0, 30.0) as usize,
        ];
        for i in c[0].saturating_sub(h[0])..(c[0] + h[0]).min(120) {
            for j in c[1].saturating_sub(h[1])..(c[1] + h[1]).min(100) {
                for k in 0..(c[2] + h[2]).min(80) {
                    occ[grid.idx(i, j, k)] = true;
                }
            }
        }
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let (t_edt, t_dij, t_fmm) = pool.install(|| {
        let t0 = Instant::now();
        let d2 = geom::voxel::squared_edt_3d(&occ, grid.dims);
        let t_edt = t0.elapsed().as_secs_f64();
        let free: Vec<bool> = d2.iter().map(|&d| d > 49.0).collect();
        let start = (0..grid.len())
            .find(|&n| free[n] && grid.ijk(n)[2] > 60)
            .expect("a free voxel");
        let best_of_3 = |f: &dyn Fn() -> Vec<f32>| {
            (0..3)
                .map(|_| {
                    let t1 = Instant::now();
                    std::hint::black_box(f());
                    t1.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min)
        };
        let s = grid.ijk(start);
        let t_dij = best_of_3(&|| geom::voxel::dijkstra(&free, &grid, s));
        let t_fmm = best_of_3(&|| geom::voxel::fast_marching(&free, &grid, s));
        (t_edt, t_dij, t_fmm)
    });
    vec![
        Figure::new("grid=120x100x80", "seconds", t_dij, "s"),
        Figure::new("grid=120x100x80,fmm", "seconds", t_fmm, "s"),
        Figure::new("grid=120x100x80,inflation_edt", "seconds", t_edt, "s"),
    ]
}
