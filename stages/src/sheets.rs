//! Contact sheets for people: views with the mask outlines, the grasp and the starts drawn in
//! (the preview stage's), and what `npf show` draws for render and masks nodes.

use std::path::{Path, PathBuf};

use anyhow::Result;
use flow::InputFiles;
use geom::camera::Camera;
use geom::draw::Canvas;
use geom::grasp::{quat_from_wxyz, Grasp, Start};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::artifacts::{read_masks, Views};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PreviewParams {
    /// How many views the sheet shows (evenly chosen).
    pub views: usize,
    /// Pixel scale of each tile.
    pub scale: usize,
}
impl Default for PreviewParams {
    fn default() -> Self {
        PreviewParams {
            views: 12,
            scale: 3,
        }
    }
}

pub fn contact_sheet_from_views(
    views: &InputFiles,
    masks: Option<&InputFiles>,
    grasp: Option<&Grasp>,
    starts: Option<&[Start]>,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    let png = sheet(
        views,
        masks,
        grasp,
        starts.map(|s| s.to_vec()).as_deref(),
        &PreviewParams::default(),
    )?;
    let out = dir.join(crate::artifacts::CONTACT_SHEET);
    std::fs::write(&out, png)?;
    Ok(vec![out])
}

pub fn sheet(
    views: &InputFiles,
    masks: Option<&InputFiles>,
    grasp: Option<&Grasp>,
    starts: Option<&[Start]>,
    p: &PreviewParams,
) -> Result<Vec<u8>> {
    let v = Views::read(views)?;
    let n = v.names.len();
    let pick: Vec<usize> = (0..p.views.min(n).max(1))
        .map(|k| k * n / p.views.min(n).max(1))
        .collect();
    let (w, h) = (v.transforms.cameras[0].w, v.transforms.cameras[0].h);
    let s = p.scale.max(1);
    let cols = 4.min(pick.len());
    let rows = pick.len().div_ceil(cols);
    let mut canvas = Canvas::new(cols * (w * s + 4) + 4, rows * (h * s + 4) + 4, [30, 30, 30]);
    for (t, &i) in pick.iter().enumerate() {
        let (x0, y0) = (4 + (t % cols) * (w * s + 4), 4 + (t / cols) * (h * s + 4));
        let img = v.rgb(i)?;
        let mut big = vec![0u8; w * s * h * s * 3];
        for y in 0..h * s {
            for x in 0..w * s {
                let src = ((y / s) * w + x / s) * 3;
                big[(y * w * s + x) * 3..][..3].copy_from_slice(&img.data[src..src + 3]);
            }
        }
        canvas.blit(x0, y0, w * s, h * s, &big);
        let labels = outline_labels(&v, masks, i)?;
        let at = Tile { x0, y0, w, h, s };
        for (is_goal, m) in &labels {
            let colour = if *is_goal {
                [255, 230, 0]
            } else {
                [255, 255, 255]
            };
            draw_outline(&mut canvas, &at, m, colour);
        }
        if let Some(g) = grasp {
            draw_grasp(&mut canvas, &at, &v.transforms.cameras[i], g, starts);
        }
    }
    geom::io::encode_png(canvas.w, canvas.h, 3, &canvas.rgb)
}

/// Where a view sits on the sheet: its corner, its size in pixels and the scale it is drawn at.
struct Tile {
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
    s: usize,
}

/// Per object, whether it is the goal and its mask in view `i`: from the masks when given, else
/// from the instance image.
fn outline_labels(
    v: &Views,
    masks: Option<&InputFiles>,
    i: usize,
) -> Result<Vec<(bool, Vec<bool>)>> {
    Ok(match masks {
        Some(m) => read_masks(m, &v.names[i], &v.objects.objects)?
            .into_iter()
            .map(|(name, (_, _, mk))| (name == v.objects.goal, mk))
            .collect(),
        None => {
            let inst = v.instances(i)?;
            v.objects
                .objects
                .iter()
                .map(|o| {
                    (
                        o.name == v.objects.goal,
                        inst.data.iter().map(|&x| x == o.id).collect(),
                    )
                })
                .collect()
        }
    })
}

/// The mask's edge pixels (inside, with a neighbour outside or on the image's border).
fn draw_outline(canvas: &mut Canvas, at: &Tile, m: &[bool], colour: [u8; 3]) {
    let (w, h, s) = (at.w, at.h, at.s);
    for y in 0..h {
        for x in 0..w {
            let inside = m[y * w + x];
            let edge = inside
                && (x == 0
                    || y == 0
                    || x == w - 1
                    || y == h - 1
                    || !m[y * w + x - 1]
                    || !m[y * w + x + 1]
                    || !m[(y - 1) * w + x]
                    || !m[(y + 1) * w + x]);
            if edge {
                for dy in 0..s {
                    for dx in 0..s {
                        canvas.put(
                            (at.x0 + x * s + dx) as i64,
                            (at.y0 + y * s + dy) as i64,
                            colour,
                        );
                    }
                }
            }
        }
    }
}

/// x* (magenta), the fingertips (green) and a line from each start (red blocked, blue not).
fn draw_grasp(canvas: &mut Canvas, at: &Tile, cam: &Camera, g: &Grasp, starts: Option<&[Start]>) {
    let to_px = |q: &Point3<f64>| {
        cam.project(q).map(|(u, vv, _)| {
            (
                at.x0 as f64 + u * at.s as f64,
                at.y0 as f64 + vv * at.s as f64,
            )
        })
    };
    let x = Point3::new(g.position[0], g.position[1], g.position[2]);
    let r = quat_from_wxyz(g.quat_wxyz);
    if let Some(st) = starts {
        for start in st {
            let a = Point3::new(start.position[0], start.position[1], start.position[2]);
            let c = if start.blocked {
                [230, 40, 40]
            } else {
                [60, 120, 255]
            };
            if let (Some(pa), Some(pb)) = (to_px(&a), to_px(&x)) {
                canvas.line(pa, pb, c);
                canvas.disc(pa, 2.5, c);
            }
        }
    }
    for (o, c) in [(g.o_l, [0, 220, 0]), (g.o_r, [0, 220, 0])] {
        let q = x + r * Vector3::new(o[0], o[1], o[2]);
        if let Some(pp) = to_px(&q) {
            canvas.disc(pp, 2.0, c);
        }
    }
    if let Some(pp) = to_px(&x) {
        canvas.disc(pp, 3.0, [255, 0, 255]);
    }
}

/// `npf show` on a masks node: every object's mask in a colour of its own, all views.
pub fn mask_sheet(outputs: &InputFiles, dir: &Path) -> Result<Vec<PathBuf>> {
    let meta = crate::artifacts::read_masks_json(outputs)?;
    let (w, h, s) = (meta.w, meta.h, 2usize);
    let cols = 8.min(meta.views.len().max(1));
    let rows = meta.views.len().div_ceil(cols);
    let mut canvas = Canvas::new(cols * (w * s + 2) + 2, rows * (h * s + 2) + 2, [20, 20, 20]);
    let palette = [
        [90, 160, 255],
        [80, 220, 120],
        [240, 120, 80],
        [200, 120, 240],
        [240, 200, 90],
        [120, 230, 230],
        [250, 140, 190],
        [170, 170, 170],
    ];
    for (t, view) in meta.views.iter().enumerate() {
        let (x0, y0) = (2 + (t % cols) * (w * s + 2), 2 + (t / cols) * (h * s + 2));
        for (k, (name, (_, _, m))) in read_masks(outputs, view, &meta.objects)?.iter().enumerate() {
            let c = if *name == meta.goal {
                [255, 230, 0]
            } else {
                palette[k % palette.len()]
            };
            for y in 0..h * s {
                for x in 0..w * s {
                    if m[(y / s) * w + x / s] {
                        canvas.put((x0 + x) as i64, (y0 + y) as i64, c);
                    }
                }
            }
        }
    }
    let out = dir.join("mask_sheet.png");
    std::fs::write(
        &out,
        geom::io::encode_png(canvas.w, canvas.h, 3, &canvas.rgb)?,
    )?;
    Ok(vec![out])
}
