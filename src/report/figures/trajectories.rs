//! Executed TCP paths of every method, for one blocked and one unblocked start, over the
//! ground-truth obstacle surface: a top view (x, y) and a side view (x, z), in metres.

use stages::artifacts::Protocol;
use std::path::Path;

use anyhow::Result;
use flow::results::Results;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::plot::{self, method_colour, Draw, Glyph, FONT};
use super::{scene_of, Fig};
use crate::report::Collected;
use stages::artifacts::Method;

/// One executed trial: method, start id, blocked, TCP positions.
type Path3 = (Method, usize, bool, Vec<[f64; 3]>);

struct Trajectories {
    scene: String,
    obstacles: Vec<[f64; 3]>,
    paths: Vec<Path3>,
    /// Legend text per method shown, in the paper's order.
    methods: Vec<(Method, String)>,
    goal: Option<[f64; 3]>,
    lo: [f64; 3],
    hi: [f64; 3],
}

const PANEL: (u32, u32) = (620, 560);
const LEGEND: u32 = 330;
/// The plotting area of a panel, without its caption and label areas (for equal aspect).
const PLOT: (f64, f64) = (540.0, 455.0);

/// Ranges round `lo..hi` (axes a, b) widened so that one metre is as long on both axes.
fn equal_aspect(lo: [f64; 2], hi: [f64; 2]) -> ([f64; 2], [f64; 2]) {
    let span = [(hi[0] - lo[0]).max(1e-6), (hi[1] - lo[1]).max(1e-6)];
    let per_m = (PLOT.0 / span[0]).min(PLOT.1 / span[1]);
    let want = [PLOT.0 / per_m, PLOT.1 / per_m];
    let widen = |k: usize| {
        let mid = (lo[k] + hi[k]) / 2.0;
        (mid - want[k] / 2.0, mid + want[k] / 2.0)
    };
    let (a, b) = (widen(0), widen(1));
    ([a.0, b.0], [a.1, b.1])
}

impl Trajectories {
    fn panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        axes: [usize; 2],
        title: &str,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let [a, b] = axes;
        let (lo, hi) = equal_aspect([self.lo[a], self.lo[b]], [self.hi[a], self.hi[b]]);
        let names = ["x (m)", "y (m)", "z (m)"];
        let mut ch = ChartBuilder::on(area)
            .caption(title, (FONT, 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1])?;
        ch.configure_mesh()
            .x_desc(names[a])
            .y_desc(names[b])
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .x_label_formatter(&plot::metres)
            .y_label_formatter(&plot::metres)
            .light_line_style(WHITE.mix(0.0))
            .draw()?;
        ch.draw_series(
            self.obstacles
                .iter()
                .map(|p| Circle::new((p[a], p[b]), 1, GREY.filled())),
        )?;
        if b == 2 {
            ch.draw_series(LineSeries::new([(lo[0], 0.0), (hi[0], 0.0)], BLACK))?;
        }
        for (m, _) in &self.methods {
            let col = method_colour(*m);
            for (_, _, _, path) in self.paths.iter().filter(|p| &p.0 == m) {
                ch.draw_series(LineSeries::new(
                    path.iter().map(|p| (p[a], p[b])),
                    col.stroke_width(2),
                ))?;
            }
        }
        for blocked in [true, false] {
            let starts: Vec<(f64, f64)> = self
                .paths
                .iter()
                .filter(|p| p.2 == blocked)
                .filter_map(|p| p.3.first().map(|s| (s[a], s[b])))
                .collect();
            if starts.is_empty() {
                continue;
            }
            let r = if blocked { 6 } else { 4 };
            ch.draw_series(starts.iter().map(|&s| Circle::new(s, r, BLACK.filled())))?;
        }
        if let Some(g) = self.goal {
            ch.draw_series([Cross::new((g[a], g[b]), 7, RED.stroke_width(3))])?;
        }
        Ok(())
    }

    fn key_entries(&self) -> Vec<(Glyph, String)> {
        let mut k: Vec<(Glyph, String)> = self
            .methods
            .iter()
            .map(|(m, label)| (Glyph::Line(method_colour(*m)), label.clone()))
            .collect();
        k.push((Glyph::Dot(GREY, 2), "ground-truth obstacle surface".into()));
        k.push((Glyph::Line(BLACK), "table top (side view)".into()));
        k.push((Glyph::Dot(BLACK, 6), "blocked start".into()));
        k.push((Glyph::Dot(BLACK, 4), "unblocked start".into()));
        k.push((Glyph::Cross(RED), "grasp position x*".into()));
        k
    }
}

const GREY: RGBColor = RGBColor(160, 160, 160);

impl Draw for Trajectories {
    fn size(&self) -> (u32, u32) {
        (2 * PANEL.0 + LEGEND, PANEL.1)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (left, rest) = root.split_horizontally(PANEL.0);
        let (middle, key) = rest.split_horizontally(PANEL.0);
        let s = &self.scene;
        self.panel(&left, [0, 1], &format!("{s}: top view"))?;
        self.panel(&middle, [0, 2], &format!("{s}: side view"))?;
        plot::key(&key, &self.key_entries())
    }
}

/// Every executed trial of the scene's rows, and one of their audit nodes (None: no executed
/// row).
fn executed_paths(
    res: &Results,
    c: &Collected,
    scene: &str,
) -> Result<(Vec<Path3>, Option<petgraph::graph::NodeIndex>)> {
    let mut paths: Vec<Path3> = Vec::new();
    let mut audit_any = None;
    for ((s, method, protocol, _), nodes) in &c.nodes {
        if s != scene || *protocol != Protocol::Executed {
            continue;
        }
        let Some(&audit) = nodes.first() else {
            continue;
        };
        audit_any = Some(audit);
        let Some(exec) = res.get_opt(res.input(audit, "trajectories"))? else {
            continue;
        };
        let ex = stages::artifacts::read_executed(&exec.files)?;
        for t in &ex.trials {
            paths.push((
                *method,
                t.start_id,
                t.blocked,
                t.executed.tcp.iter().map(|p| p.0).collect(),
            ));
        }
    }
    Ok((paths, audit_any))
}

/// The box round every point, padded by 5 cm, down to 2 cm below the table at least.
fn bounds<'a>(points: impl Iterator<Item = &'a [f64; 3]>) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    let pad = 0.05;
    let mut lo = lo.map(|v| v - pad);
    let hi = hi.map(|v| v + pad);
    lo[2] = lo[2].min(-0.02);
    (lo, hi)
}

pub fn figure(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Option<Fig>> {
    let (mut paths, audit) = executed_paths(res, c, scene)?;
    let Some(audit) = audit else {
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
    // Sparse enough that the SVG stays small; dense enough to show every obstacle's outline.
    let obstacles = geom::rrt::sample_surfaces(&sc, &bodies, 2000.0, 0);
    let goal = res
        .get_opt(res.upstream(audit, &["grasp"]))?
        .map(|g| stages::artifacts::read_grasp(&g.files))
        .transpose()?
        .map(|g| g.position);
    paths.retain(|p| pick.contains(&(p.1, p.2)));
    let (lo, hi) = bounds(
        obstacles
            .iter()
            .chain(paths.iter().flat_map(|p| p.3.iter())),
    );
    let methods: Vec<(Method, String)> = [
        Method::NpfNav,
        Method::NpfArm,
        Method::NpfImg,
        Method::RrtRecon,
        Method::RrtGt,
    ]
    .into_iter()
    .filter(|m| paths.iter().any(|p| p.0 == *m))
    .map(|m| {
        // The headline figure beside each method: its executed SR_CF on this scene.
        let figures = c
            .rows
            .iter()
            .find(|r| r.scene == scene && r.method == m && r.protocol == Protocol::Executed)
            .map(|r| format!(" (SR_CF {:.0} %)", r.sr_cf * 100.0))
            .unwrap_or_default();
        (m, format!("{}{figures}", m.title()))
    })
    .collect();
    let starts: Vec<String> = pick
        .iter()
        .map(|(id, b)| format!("start {id} ({})", if *b { "blocked" } else { "unblocked" }))
        .collect();
    let fig = Trajectories {
        scene: scene.to_string(),
        obstacles,
        paths,
        methods,
        goal,
        lo,
        hi,
    };
    let file = plot::save(out, &format!("trajectories_{scene}"), &fig)?;
    Ok(Some(Fig {
        title: format!("Executed TCP trajectories, {scene}"),
        file,
        caption: format!(
            "Left: top view, right: side view, both in metres with equal scale on the two axes. Grey: ground-truth obstacle surface samples (goal object excluded); red cross: the grasp position x*; black dots: {}. Paths are FK of the executed joints; the legend gives each method's executed SR_CF on this scene (reached and collision-free, links included).",
            starts.join(" and "),
        ),
    }))
}
