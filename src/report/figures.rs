//! The report's PNG figures, drawn with `geom::draw` (no font: axes, ranges and legends are in
//! each figure's caption). Executed TCP trajectories over the ground-truth obstacles (top and
//! side), a slice of the learned potential with −∇φ arrows beside the navigation function D,
//! training loss curves per term, and bars for ablations.

use std::path::Path;

use anyhow::{Context, Result};
use flow::results::Results;
use geom::draw::Canvas;
use petgraph::graph::NodeIndex;

use super::{method_name, Collected};

pub struct Fig {
    pub title: String,
    pub file: String,
    pub caption: String,
}

const BG: [u8; 3] = [255, 255, 255];
const OBSTACLE: [u8; 3] = [150, 150, 150];
const GOAL: [u8; 3] = [220, 30, 30];

/// Method colours (the paper's figures: ours green, image-only orange, RRT* blue/purple).
fn method_colour(m: &str) -> [u8; 3] {
    match m {
        "npf_nav" => [30, 150, 60],
        "npf_img" => [240, 140, 20],
        "rrt_recon" => [40, 90, 220],
        "rrt_gt" => [150, 60, 180],
        _ => [0, 0, 0],
    }
}
const COLOUR_NAMES: [(&str, &str); 4] = [
    ("npf_nav", "green"),
    ("npf_img", "orange"),
    ("rrt_recon", "blue"),
    ("rrt_gt", "purple"),
];

const PALETTE: [([u8; 3], &str); 10] = [
    ([31, 119, 180], "blue"),
    ([255, 127, 14], "orange"),
    ([44, 160, 44], "green"),
    ([214, 39, 40], "red"),
    ([148, 103, 189], "purple"),
    ([140, 86, 75], "brown"),
    ([227, 119, 194], "pink"),
    ([127, 127, 127], "grey"),
    ([188, 189, 34], "olive"),
    ([23, 190, 207], "cyan"),
];

/// A perceptual-ish ramp from dark blue through teal to yellow, t in [0, 1].
fn ramp(t: f64) -> [u8; 3] {
    let stops: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    std::array::from_fn(|c| (stops[i][c] * (1.0 - f) + stops[i + 1][c] * f) as u8)
}

fn save(out: &Path, file: &str, c: &Canvas) -> Result<()> {
    let bytes = geom::io::encode_png(c.w, c.h, 3, &c.rgb)?;
    std::fs::write(out.join(file), bytes).with_context(|| format!("writing {file}"))
}

/// Maps a world rectangle onto a canvas panel with equal aspect.
struct View {
    lo: [f64; 2],
    scale: f64,
    x0: f64,
    y0: f64,
    h: f64,
}
impl View {
    fn fit(lo: [f64; 2], hi: [f64; 2], x0: f64, y0: f64, w: f64, h: f64) -> View {
        let span = [(hi[0] - lo[0]).max(1e-6), (hi[1] - lo[1]).max(1e-6)];
        let scale = (w / span[0]).min(h / span[1]);
        View {
            lo,
            scale,
            x0,
            y0,
            h,
        }
    }
    fn px(&self, a: f64, b: f64) -> (f64, f64) {
        (
            self.x0 + (a - self.lo[0]) * self.scale,
            self.y0 + self.h - (b - self.lo[1]) * self.scale,
        )
    }
}

fn scene_of(
    res: &Results,
    audit: NodeIndex,
) -> Result<(geom::scene::Scene, Vec<geom::scene::Body>)> {
    let get = |slot: &str| {
        res.input(audit, slot)
            .and_then(|n| res.get(n))
            .with_context(|| format!("the `{slot}` input of the audit is not in the store"))
    };
    stages::scene::scene_from(&get("scene")?.files)
}

pub fn draw_all(res: &Results, study: &str, c: &Collected, out: &Path) -> Result<Vec<Fig>> {
    let mut figs = Vec::new();
    let mut scenes: Vec<String> = c.nodes.keys().map(|k| k.0.clone()).collect();
    scenes.dedup();
    for scene in &scenes {
        if let Some(f) = trajectories(res, c, scene, out)? {
            figs.push(f);
        }
        if let Some(f) = potential(res, c, scene, out)? {
            figs.push(f);
        }
        figs.extend(losses(res, c, scene, out)?);
    }
    if let Some(f) = ablation_bars(c, study, out)? {
        figs.push(f);
    }
    Ok(figs)
}

/// Executed TCP paths of every method, for one blocked and one unblocked start.
fn trajectories(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Option<Fig>> {
    let mut paths: Vec<(String, usize, bool, Vec<[f64; 3]>)> = Vec::new();
    let mut audit_any = None;
    for ((s, method, protocol, _), nodes) in &c.nodes {
        if s != scene || protocol != "executed" {
            continue;
        }
        let Some(&audit) = nodes.first() else {
            continue;
        };
        audit_any = Some(audit);
        let Some(exec) = res.input(audit, "trajectories").and_then(|n| res.get(n)) else {
            continue;
        };
        let ex = stages::artifacts::read_executed(&exec.files)?;
        for t in &ex.trials {
            paths.push((
                method.clone(),
                t.start_id,
                t.blocked,
                t.executed.tcp.iter().map(|p| p.0).collect(),
            ));
        }
    }
    let Some(audit) = audit_any else {
        return Ok(None);
    };
    // The first blocked and the first unblocked start (by id) that any method executed.
    let mut ids: Vec<(usize, bool)> = paths
        .iter()
        .filter(|p| p.3.len() > 1)
        .map(|p| (p.1, p.2))
        .collect();
    ids.sort();
    ids.dedup();
    let pick: Vec<(usize, bool)> = [true, false]
        .iter()
        .filter_map(|b| ids.iter().find(|(_, bl)| bl == b).copied())
        .collect();
    let (sc, bodies) = scene_of(res, audit)?;
    let pts = geom::rrt::sample_surfaces(&sc, &bodies, 8000.0, 0);
    let goal = res
        .upstream(audit, &["grasp"])
        .and_then(|n| res.get(n))
        .map(|g| stages::grasp::read_grasp(&g.files))
        .transpose()?;
    let shown: Vec<&(String, usize, bool, Vec<[f64; 3]>)> = paths
        .iter()
        .filter(|p| pick.contains(&(p.1, p.2)))
        .collect();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pts.iter().chain(shown.iter().flat_map(|p| p.3.iter())) {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    let pad = 0.05;
    let (w, h) = (1000usize, 500usize);
    let mut cv = Canvas::new(w, h, BG);
    let top = View::fit(
        [lo[0] - pad, lo[1] - pad],
        [hi[0] + pad, hi[1] + pad],
        10.0,
        10.0,
        480.0,
        480.0,
    );
    let side = View::fit(
        [lo[0] - pad, lo[2] - pad],
        [hi[0] + pad, hi[2] + pad],
        510.0,
        10.0,
        480.0,
        480.0,
    );
    cv.line((500.0, 0.0), (500.0, h as f64), [0, 0, 0]);
    for p in &pts {
        cv.disc(top.px(p[0], p[1]), 0.8, OBSTACLE);
        cv.disc(side.px(p[0], p[2]), 0.8, OBSTACLE);
    }
    // The table top in the side view.
    cv.line(
        side.px(lo[0] - pad, 0.0),
        side.px(hi[0] + pad, 0.0),
        [0, 0, 0],
    );
    for (m, _, blocked, path) in &shown {
        let col = method_colour(m);
        for seg in path.windows(2) {
            cv.line(
                top.px(seg[0][0], seg[0][1]),
                top.px(seg[1][0], seg[1][1]),
                col,
            );
            cv.line(
                side.px(seg[0][0], seg[0][2]),
                side.px(seg[1][0], seg[1][2]),
                col,
            );
        }
        if let Some(s) = path.first() {
            let r = if *blocked { 5.0 } else { 3.0 };
            cv.disc(top.px(s[0], s[1]), r, [0, 0, 0]);
            cv.disc(side.px(s[0], s[2]), r, [0, 0, 0]);
        }
    }
    if let Some(g) = &goal {
        let x = g.position;
        cv.disc(top.px(x[0], x[1]), 5.0, GOAL);
        cv.disc(side.px(x[0], x[2]), 5.0, GOAL);
    }
    let file = format!("trajectories_{scene}.png");
    save(out, &file, &cv)?;
    let legend: Vec<String> = COLOUR_NAMES
        .iter()
        .filter(|(m, _)| shown.iter().any(|p| p.0 == *m))
        .map(|(m, col)| {
            // The headline figure beside each method: its executed SR_CF on this scene.
            let sr_cf = c
                .rows
                .iter()
                .find(|r| r.scene == scene && r.method == *m && r.protocol == "executed")
                .map(|r| {
                    format!(
                        " (executed SR_CF {:.0} %, SR {:.0} %)",
                        r.sr_cf * 100.0,
                        r.sr * 100.0
                    )
                })
                .unwrap_or_default();
            format!("{col}: {}{sr_cf}", method_name(m))
        })
        .collect();
    let starts: Vec<String> = pick
        .iter()
        .map(|(id, b)| {
            format!(
                "start {id} ({})",
                if *b {
                    "blocked, large black dot"
                } else {
                    "unblocked, small black dot"
                }
            )
        })
        .collect();
    Ok(Some(Fig {
        title: format!("Executed TCP trajectories, {scene}"),
        file,
        caption: format!(
            "Left: top view (x right, y up), right: side view (x right, z up; black line: table top), x from {:.2} to {:.2} m. Grey: ground-truth obstacle surface samples (goal object excluded); red: the grasp position x*. {}. Paths by FK of the executed joints: {}.",
            lo[0] - pad,
            hi[0] + pad,
            starts.join(" and "),
            legend.join(", ")
        ),
    }))
}

/// A z-slice through x* of φ(x, q*) (the nav field) with −∇φ arrows, beside D on the same slice.
fn potential(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Option<Fig>> {
    let Some(audit) = c
        .nodes
        .iter()
        .find(|(k, _)| k.0 == scene && k.1 == "npf_nav")
        .and_then(|(_, v)| v.first().copied())
    else {
        return Ok(None);
    };
    let Some(plan) = res.upstream(audit, &["plan_npf"]) else {
        return Ok(None);
    };
    let (Some(model_n), Some(nav_n)) = (res.input(plan, "model"), res.upstream(plan, &["navfn"]))
    else {
        return Ok(None);
    };
    let (Some(mf), Some(nf)) = (res.get(model_n), res.get(nav_n)) else {
        return Ok(None);
    };
    let model = stages::train::load_model(&mf.files)?;
    let nav: stages::navfn::NavfnJson = serde_json::from_str(&nf.files.read_string("navfn.json")?)?;
    let (dims, d) = stages::artifacts::read_navfn(&nf.files)?;
    let grid = &nav.grid;
    let k = nav.goal_voxel[2];
    let z = grid.centre(0, 0, k).z;
    let r = model.grasp.rot;
    let eval = field::eval::PsiEval::new(&model);
    let (nx, ny) = (dims[0], dims[1]);
    let cell = (440.0 / nx.max(ny) as f64).floor().max(1.0);
    let (w, h) = (
        (2.0 * cell * nx as f64 + 30.0) as usize,
        (cell * ny as f64 + 20.0) as usize,
    );
    let mut cv = Canvas::new(w, h, BG);
    let mut phi = vec![0f32; nx * ny];
    let mut grad = vec![[0f32; 3]; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let p = grid.centre(i, j, k);
            let (v, g, _) = eval.se3(&[p.x as f32, p.y as f32, p.z as f32], &r);
            phi[j * nx + i] = v;
            grad[j * nx + i] = g;
        }
    }
    let mut sorted: Vec<f32> = phi.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let (plo, phi_hi) = (
        sorted.get(sorted.len() / 50).copied().unwrap_or(0.0),
        sorted.get(sorted.len() * 49 / 50).copied().unwrap_or(1.0),
    );
    let dmax = nav.max_distance.max(1e-6);
    let paint = |cv: &mut Canvas, x0: f64, i: usize, j: usize, col: [u8; 3]| {
        let px = x0 + i as f64 * cell;
        let py = 10.0 + (ny - 1 - j) as f64 * cell;
        for dy in 0..cell as i64 {
            for dx in 0..cell as i64 {
                cv.put(px as i64 + dx, py as i64 + dy, col);
            }
        }
    };
    let x_right = 20.0 + cell * nx as f64;
    for j in 0..ny {
        for i in 0..nx {
            let v = phi[j * nx + i];
            let t = ((v - plo) / (phi_hi - plo).max(1e-9)) as f64;
            paint(&mut cv, 10.0, i, j, ramp(t));
            let dv = d[(i * dims[1] + j) * dims[2] + k];
            let col = if dv < 0.0 {
                [40, 40, 40]
            } else {
                ramp((dv / dmax) as f64)
            };
            paint(&mut cv, x_right, i, j, col);
        }
    }
    let step = (nx.max(ny) / 16).max(1);
    for j in (step / 2..ny).step_by(step) {
        for i in (step / 2..nx).step_by(step) {
            let g = grad[j * nx + i];
            let n = (g[0] * g[0] + g[1] * g[1]).sqrt();
            if n < 1e-9 {
                continue;
            }
            let c0 = (
                10.0 + (i as f64 + 0.5) * cell,
                10.0 + (ny - 1 - j) as f64 * cell + cell / 2.0,
            );
            let len = step as f64 * cell * 0.8;
            let tip = (
                c0.0 - (g[0] / n) as f64 * len,
                c0.1 + (g[1] / n) as f64 * len,
            );
            cv.line(c0, tip, [255, 255, 255]);
            cv.disc(tip, 1.5, [255, 255, 255]);
        }
    }
    let g = model.grasp.x;
    if let Some([gi, gj, _]) = grid.locate(&nalgebra::Point3::new(
        g[0] as f64,
        g[1] as f64,
        g[2] as f64,
    )) {
        for x0 in [10.0, x_right] {
            let c0 = (
                x0 + (gi as f64 + 0.5) * cell,
                10.0 + (ny - 1 - gj) as f64 * cell + cell / 2.0,
            );
            cv.disc(c0, 4.0, GOAL);
        }
    }
    let file = format!("potential_{scene}.png");
    save(out, &file, &cv)?;
    let o = grid.origin;
    Ok(Some(Fig {
        title: format!("Learned potential and navigation function, {scene}"),
        file,
        caption: format!(
            "Horizontal slice at z = {z:.3} m (through x*, red), x from {:.2} to {:.2} m (right), y from {:.2} to {:.2} m (up). Left: φ(x, q*) of the distilled nav field (ramp dark blue = low to yellow = high, 2nd–98th percentile {plo:.3}…{phi_hi:.3}) with −∇ₓφ as white arrows (tip dot). Right: D, the geodesic distance to x* on the inflated hull (0 … {dmax:.2} m, same ramp; dark grey: not free or unreachable).",
            o[0],
            o[0] + grid.voxel * nx as f64,
            o[1],
            o[1] + grid.voxel * ny as f64
        ),
    }))
}

/// Loss curves per term of each distinct training run feeding the scene's npf rows.
fn losses(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Vec<Fig>> {
    let mut trains: Vec<(String, NodeIndex)> = Vec::new();
    for ((s, m, _, row), nodes) in &c.nodes {
        if s != scene || !m.starts_with("npf") {
            continue;
        }
        if let Some(t) = nodes.first().and_then(|n| res.upstream(*n, &["train"])) {
            if !trains.iter().any(|(_, n)| *n == t) {
                trains.push((row.clone(), t));
            }
        }
    }
    let mut figs = Vec::new();
    // One figure per scene (the first training run); ablations differ in their bars instead.
    for (row, t) in trains.into_iter().take(1) {
        let Some(tf) = res.get(t) else { continue };
        let rep = stages::artifacts::read_train_report(&tf.files)?;
        let curves: Vec<(&String, &Vec<f32>)> = rep
            .curves
            .iter()
            .filter(|(_, v)| v.iter().any(|x| *x > 0.0))
            .collect();
        let logs: Vec<Vec<f64>> = curves
            .iter()
            .map(|(_, v)| v.iter().map(|x| (*x as f64).max(1e-8).log10()).collect())
            .collect();
        let lo = logs.iter().flatten().copied().fold(f64::INFINITY, f64::min);
        let hi = logs
            .iter()
            .flatten()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let (w, h) = (800usize, 400usize);
        let mut cv = Canvas::new(w, h, BG);
        cv.line((20.0, 380.0), (780.0, 380.0), [0, 0, 0]);
        cv.line((20.0, 20.0), (20.0, 380.0), [0, 0, 0]);
        let mut legend = Vec::new();
        for (ci, ((name, _), l)) in curves.iter().zip(&logs).enumerate() {
            let (col, cname) = PALETTE[ci % PALETTE.len()];
            legend.push(format!("{cname}: {name}"));
            let n = l.len().max(2) as f64 - 1.0;
            let pt = |i: usize, v: f64| {
                (
                    20.0 + 760.0 * i as f64 / n,
                    380.0 - 360.0 * (v - lo) / (hi - lo).max(1e-9),
                )
            };
            for i in 1..l.len() {
                cv.line(pt(i - 1, l[i - 1]), pt(i, l[i]), col);
            }
        }
        let file = format!("losses_{scene}.png");
        save(out, &file, &cv)?;
        figs.push(Fig {
            title: format!("Training loss curves, {scene}{}", if row.is_empty() { String::new() } else { format!(" ({row})") }),
            file,
            caption: format!(
                "Mean of each loss term per block of logged steps over {} steps (x), log10 scale from {lo:.2} to {hi:.2} (y). {}. Validation PSNR {:.2} dB (mean-colour floor {:.2} dB), gradient alignment {:.3}.",
                rep.steps,
                legend.join(", "),
                rep.psnr_val,
                rep.psnr_val_mean_colour,
                rep.grad_alignment
            ),
        });
    }
    Ok(figs)
}

/// SR_CF, SR, CF_GT and stall per variant row of an ablation (planning-only rows).
fn ablation_bars(c: &Collected, study: &str, out: &Path) -> Result<Option<Fig>> {
    let rows: Vec<&super::Row> = c.rows.iter().filter(|r| r.protocol == "planning").collect();
    let mut variants: Vec<&str> = rows.iter().map(|r| r.variant.as_str()).collect();
    variants.dedup();
    if variants.len() < 2 || !study.contains("ablation") {
        return Ok(None);
    }
    let (w, h) = (76 * rows.len() + 40, 300usize);
    let mut cv = Canvas::new(w, h, BG);
    cv.line((20.0, 280.0), (w as f64 - 10.0, 280.0), [0, 0, 0]);
    for q in [0.25, 0.5, 0.75, 1.0] {
        let y = 280.0 - 260.0 * q;
        cv.line((20.0, y), (w as f64 - 10.0, y), [225, 225, 225]);
    }
    type Metric = fn(&super::Row) -> f64;
    // The loss ablation's field is position-only: its success is by position.
    let sr: Metric = if study == "loss_ablation" {
        |r| r.sr_position
    } else {
        |r| r.sr
    };
    let bars: [([u8; 3], Metric); 4] = [
        (PALETTE[4].0, |r| r.sr_cf),
        (PALETTE[0].0, sr),
        (PALETTE[2].0, |r| r.cf_gt),
        (PALETTE[3].0, |r| r.stall),
    ];
    for (i, r) in rows.iter().enumerate() {
        for (b, (col, f)) in bars.iter().enumerate() {
            let x0 = 30 + i * 76 + b * 16;
            let top = 280.0 - 260.0 * f(r).clamp(0.0, 1.0);
            for x in x0..x0 + 14 {
                cv.line((x as f64, 280.0), (x as f64, top), *col);
            }
        }
    }
    let file = format!("ablation_{study}.png");
    save(out, &file, &cv)?;
    let order: Vec<String> = rows
        .iter()
        .map(|r| format!("{} ({})", r.variant, method_name(&r.method)))
        .collect();
    Ok(Some(Fig {
        title: format!("Ablation bars, {study}"),
        file,
        caption: format!(
            "Per variant, left to right: {}. Bars: purple SR_CF (reached and collision-free: the headline), blue SR{}, green CF_GT, red stall (fractions; grid lines at 0.25, 0.5, 0.75, 1).",
            order.join("; "),
            if study == "loss_ablation" { " (by position)" } else { "" }
        ),
    }))
}
