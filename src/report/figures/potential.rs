//! A horizontal slice through x* of the distilled field's φ(x, q*) with −∇ₓφ arrows, beside the
//! navigation function D on the same slice, each with its colour bar.

use std::path::Path;

use anyhow::Result;
use flow::results::Results;
use plotters::coord::Shift;
use plotters::prelude::*;
use stages::artifacts::Method;

use super::plot::{self, colour_bar, ramp, Draw, FONT};
use super::Fig;
use crate::report::Collected;

/// Colour levels of the heat maps: runs of equal level in a row are drawn as one rectangle,
/// which keeps the SVG small (the colour bar shows the same steps).
const LEVELS: usize = 12;

/// One heat map on the slice: values per cell (row-major, y rows), None where undefined.
struct Heat {
    values: Vec<Option<f64>>,
    lo: f64,
    hi: f64,
    title: String,
    bar: String,
}

struct Potential {
    nx: usize,
    ny: usize,
    /// Cell size (m) and the slice's lower corner (m).
    voxel: f64,
    origin: [f64; 2],
    phi: Heat,
    d: Heat,
    /// Arrow tails and unit −∇ₓφ directions (m).
    arrows: Vec<([f64; 2], [f64; 2])>,
    arrow_len: f64,
    goal: Option<[f64; 2]>,
}

impl Potential {
    fn heat<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        heat: &Heat,
        arrows: bool,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (map, bar) = area.split_horizontally(area.dim_in_pixel().0 - 95);
        let (x0, y0) = (self.origin[0], self.origin[1]);
        let (x1, y1) = (
            x0 + self.voxel * self.nx as f64,
            y0 + self.voxel * self.ny as f64,
        );
        let mut ch = ChartBuilder::on(&map)
            .caption(&heat.title, (FONT, 17))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(x0..x1, y0..y1)?;
        ch.configure_mesh()
            .disable_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .x_label_formatter(&plot::metres)
            .y_label_formatter(&plot::metres)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .draw()?;
        let v = self.voxel;
        let rects = self.level_rects(heat).into_iter().map(|(i, k, j0, j1, l)| {
            let colour = match l {
                Some(l) => ramp(l as f64 / (LEVELS - 1) as f64),
                None => RGBColor(60, 60, 60),
            };
            let a = (x0 + i as f64 * v, y0 + j0 as f64 * v);
            let b = (x0 + k as f64 * v, y0 + j1 as f64 * v);
            Rectangle::new([a, b], colour.filled())
        });
        ch.draw_series(rects)?;
        if arrows {
            let len = self.arrow_len;
            ch.draw_series(self.arrows.iter().map(|(p, d)| {
                let tip = (p[0] + d[0] * len, p[1] + d[1] * len);
                PathElement::new([(p[0], p[1]), tip], WHITE.stroke_width(1))
            }))?;
            ch.draw_series(self.arrows.iter().map(|(p, d)| {
                Circle::new((p[0] + d[0] * len, p[1] + d[1] * len), 2, WHITE.filled())
            }))?;
        }
        if let Some(g) = self.goal {
            let red = RGBColor(220, 30, 30);
            ch.draw_series([Cross::new((g[0], g[1]), 7, red.stroke_width(3))])?;
        }
        colour_bar(&bar, heat.lo, heat.hi, LEVELS, &heat.bar)
    }
}

impl Potential {
    /// The heat map as rectangles of one colour level, (i0, i1, j0, j1, level) in voxels (level
    /// `None`: no value): runs of one level along a row, merged with the same run in the rows
    /// above.
    fn level_rects(&self, heat: &Heat) -> Vec<(usize, usize, usize, usize, Option<i64>)> {
        // The level whose band of the colour bar holds v.
        let level = |v: f64| {
            let t = (v - heat.lo) / (heat.hi - heat.lo).max(1e-12);
            ((t * LEVELS as f64).floor() as i64).clamp(0, LEVELS as i64 - 1)
        };
        let mut rects: Vec<(usize, usize, usize, usize, Option<i64>)> = Vec::new();
        let mut open: Vec<usize> = Vec::new();
        for j in 0..self.ny {
            let mut now = Vec::new();
            let mut i = 0;
            while i < self.nx {
                let here = heat.values[j * self.nx + i].map(level);
                let mut k = i + 1;
                while k < self.nx && heat.values[j * self.nx + k].map(level) == here {
                    k += 1;
                }
                let above = open.iter().copied().find(|&r| {
                    let (ri, rk, _, _, rl) = rects[r];
                    (ri, rk, rl) == (i, k, here)
                });
                match above {
                    Some(r) => {
                        rects[r].3 = j + 1;
                        now.push(r);
                    }
                    None => {
                        rects.push((i, k, j, j + 1, here));
                        now.push(rects.len() - 1);
                    }
                }
                i = k;
            }
            open = now;
        }
        rects
    }
}

impl Draw for Potential {
    fn size(&self) -> (u32, u32) {
        (1300, 560)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (left, right) = root.split_horizontally(650);
        self.heat(&left, &self.phi, true)?;
        self.heat(&right, &self.d, false)
    }
}

pub fn figure(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Option<Fig>> {
    let Some(audit) = c
        .nodes
        .iter()
        .find(|(k, _)| k.0 == scene && k.1 == Method::NpfNav)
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
    let (Some(mf), Some(nf)) = (res.get(model_n)?, res.get(nav_n)?) else {
        return Ok(None);
    };
    let model = stages::artifacts::load_model(&mf.files)?;
    let (nav, d) = stages::artifacts::read_navfn(&nf.files)?;
    let grid = &nav.grid;
    let dims = grid.dims;
    let k = nav.goal_voxel[2];
    let z = grid.centre(0, 0, k).z;
    let r = model.grasp.rot;
    let eval = field::eval::PsiEval::new(&model);
    let (nx, ny) = (dims[0], dims[1]);
    let (phi, grad, dist) = slice_at(&eval, &r, grid, &d, k);
    let (plo, phi_hi) = plot::percentile_span(phi.iter().flatten().copied()).unwrap_or((0.0, 1.0));
    let dmax = nav.max_distance.max(1e-6) as f64;
    let step = (nx.max(ny) / 16).max(1);
    let arrows = descent_arrows(&grad, grid, k, step);
    let g = model.grasp.x;
    let o = grid.origin;
    let fig = Potential {
        nx,
        ny,
        voxel: grid.voxel,
        origin: [o[0], o[1]],
        phi: Heat {
            values: phi,
            lo: plo,
            hi: phi_hi,
            title: format!("φ(x, q*) of the nav field, z = {z:.3} m"),
            bar: "φ (2nd–98th percentile)".into(),
        },
        d: Heat {
            values: dist,
            lo: 0.0,
            hi: dmax,
            title: format!("D, navigation function (least cost to x*), z = {z:.3} m"),
            bar: "D (m)".into(),
        },
        arrows,
        arrow_len: step as f64 * grid.voxel * 0.8,
        goal: Some([g[0] as f64, g[1] as f64]),
    };
    let file = plot::save(out, &format!("potential_{scene}"), &fig)?;
    Ok(Some(Fig {
        title: format!("Learned potential and navigation function, {scene}"),
        file,
        caption: format!(
            "Horizontal slice at z = {z:.3} m through x* (red cross), axes in metres. Left: φ(x, q*) of the distilled nav field, coloured from its 2nd to its 98th percentile ({plo:.3} … {phi_hi:.3}) in {LEVELS} steps, with −∇ₓφ as white arrows (tip dot). Right: D, the navigation function: the least cost to x* through the inflated hull's free voxels, metres of path weighted by navfn's clearance cost (0 … {dmax:.2}); dark grey: not free or unreachable.",
        ),
    }))
}

/// φ(x, q*), ∇ₓφ and D on layer `k` of the grid, row by row (`None` where φ is not finite or D
/// is not free).
#[allow(clippy::type_complexity)]
fn slice_at(
    eval: &field::eval::PsiEval,
    r: &[[f32; 3]; 3],
    grid: &geom::voxel::Grid,
    d: &[f32],
    k: usize,
) -> (Vec<Option<f64>>, Vec<[f32; 3]>, Vec<Option<f64>>) {
    let (nx, ny) = (grid.dims[0], grid.dims[1]);
    let mut phi = vec![None; nx * ny];
    let mut grad = vec![[0f32; 3]; nx * ny];
    let mut dist = vec![None; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let p = grid.centre(i, j, k);
            let (v, g, _) = eval.se3(&[p.x as f32, p.y as f32, p.z as f32], r);
            phi[j * nx + i] = v.is_finite().then_some(v as f64);
            grad[j * nx + i] = g;
            let dv = d[grid.idx(i, j, k)];
            dist[j * nx + i] = (dv >= 0.0).then_some(dv as f64);
        }
    }
    (phi, grad, dist)
}

/// −∇ₓφ's direction in the slice's plane every `step` voxels, where the gradient is not zero.
fn descent_arrows(
    grad: &[[f32; 3]],
    grid: &geom::voxel::Grid,
    k: usize,
    step: usize,
) -> Vec<([f64; 2], [f64; 2])> {
    let (nx, ny) = (grid.dims[0], grid.dims[1]);
    let mut arrows = Vec::new();
    for j in (step / 2..ny).step_by(step) {
        for i in (step / 2..nx).step_by(step) {
            let g = grad[j * nx + i];
            let n = (g[0] * g[0] + g[1] * g[1]).sqrt();
            if n < 1e-9 {
                continue;
            }
            let p = grid.centre(i, j, k);
            arrows.push(([p.x, p.y], [-(g[0] / n) as f64, -(g[1] / n) as f64]));
        }
    }
    arrows
}
