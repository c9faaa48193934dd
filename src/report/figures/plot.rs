//! Drawing with `plotters`: every figure is drawn once per backend, as SVG (for papers and
//! zooming) and as PNG (for the Markdown report), with the bundled DejaVu Sans subset for the
//! PNG's text (`assets/fonts`, its licence beside it) so a fresh machine needs no system fonts.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use stages::artifacts::Method;

pub const FONT: &str = "sans-serif";

static FONT_BYTES: &[u8] = include_bytes!("../../../assets/fonts/DejaVuSans-subset.ttf");

fn register_font() -> Result<()> {
    // Registered once; the outcome is kept, so a font that failed to load fails every figure.
    static LOADED: OnceLock<bool> = OnceLock::new();
    if *LOADED
        .get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok())
    {
        Ok(())
    } else {
        Err(anyhow!(
            "the bundled font assets/fonts/DejaVuSans-subset.ttf does not load"
        ))
    }
}

/// A figure that can draw itself on any plotters backend.
pub trait Draw {
    /// Width and height in pixels (the SVG's user units).
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

/// Writes `STEM.svg` and `STEM.png` into `out`; returns the PNG's file name.
pub fn save(out: &Path, stem: &str, fig: &impl Draw) -> Result<String> {
    register_font()?;
    let (w, h) = fig.size();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        fig.draw(&root)
            .with_context(|| format!("drawing {stem}.svg"))?;
        root.present()?;
    }
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        fig.draw(&root)
            .with_context(|| format!("drawing {stem}.png"))?;
        root.present()?;
    }
    let svg_file = format!("{stem}.svg");
    std::fs::write(out.join(&svg_file), compact(&svg))
        .with_context(|| format!("writing {svg_file}"))?;
    let png_file = format!("{stem}.png");
    let png = geom::io::encode_png(w as usize, h as usize, 3, &rgb)?;
    std::fs::write(out.join(&png_file), png).with_context(|| format!("writing {png_file}"))?;
    Ok(png_file)
}

/// plotters spells out SVG's defaults on every element (`opacity="1"`, `stroke="none"` on
/// filled shapes); without them a heat map's file is about half as large and draws the same.
fn compact(svg: &str) -> String {
    svg.replace(" opacity=\"1\"", "")
        .replace(" stroke=\"none\" stroke-width=\"1\"", "")
        .replace(" stroke=\"none\"", "")
}

pub fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// The method colours of the paper's figures: ours green, image-only orange, RRT* blue/purple.
pub fn method_colour(m: Method) -> RGBColor {
    rgb(method_rgb(m))
}

/// The 2nd and 98th percentiles of the finite values (None when there are none): the colour
/// range of a field slice, so that a few extreme values do not wash it out.
pub fn percentile_span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let mut sorted: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let at = |q: usize| sorted.get(sorted.len() * q / 100).copied();
    Some((at(2)?, at(98)?))
}

/// The method's colour as bytes (also the 3D recordings' colour of its paths).
pub fn method_rgb(m: Method) -> [u8; 3] {
    match m {
        Method::NpfNav => [30, 150, 60],
        Method::NpfArm => [0, 150, 160],
        Method::RrtArmRecon => [100, 140, 240],
        Method::RrtArmGt => [200, 110, 220],
        Method::NpfImg => [240, 140, 20],
        Method::RrtRecon => [40, 90, 220],
        Method::RrtGt => [150, 60, 180],
    }
}

/// Ten distinct colours for curves that have no meaning of their own (loss terms).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// A perceptual-ish ramp from dark blue through teal to yellow (viridis' stops), t in [0, 1].
pub fn ramp(t: f64) -> RGBColor {
    let stops: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let c: [u8; 3] = std::array::from_fn(|k| (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8);
    rgb(c)
}

/// An axis label in metres (or any unit at centimetre steps): two decimals, and no "-0.00".
pub fn metres(v: &f64) -> String {
    let v = if v.abs() < 5e-10 { 0.0 } else { *v };
    format!("{v:.2}")
}

/// A vertical colour bar of [`ramp`] in `levels` steps from `lo` (bottom) to `hi` (top), with a
/// labelled axis.
pub fn colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    lo: f64,
    hi: f64,
    levels: usize,
    label: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let hi = if hi > lo { hi } else { lo + 1e-9 };
    // Enough digits to tell the six ticks apart.
    let digits = (2.0 - (hi - lo).log10().floor()).clamp(0.0, 6.0) as usize;
    let mut bar = ChartBuilder::on(area)
        .margin_top(30)
        .margin_bottom(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..1.0, lo..hi)?;
    bar.configure_mesh()
        .disable_x_mesh()
        .disable_y_mesh()
        .disable_x_axis()
        .y_desc(label)
        .y_labels(6)
        .y_label_formatter(&|v| {
            let v = if v.abs() < 5e-10 { 0.0 } else { *v };
            format!("{v:.digits$}")
        })
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .draw()?;
    let n = levels.max(2);
    bar.draw_series((0..n).map(|i| {
        let a = lo + (hi - lo) * i as f64 / n as f64;
        let b = lo + (hi - lo) * (i + 1) as f64 / n as f64;
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            ramp(i as f64 / (n - 1) as f64).filled(),
        )
    }))?;
    Ok(())
}

/// The glyph of one key entry.
pub enum Glyph {
    Line(RGBColor),
    Dot(RGBColor, i32),
    Cross(RGBColor),
    Bar(RGBColor),
}

/// A figure's key, drawn in an area of its own so that it hides no data.
pub fn key<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(Glyph, String)],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    area.draw(&Text::new("key", (10, 30), (FONT, 15).into_font()))?;
    for (n, (glyph, label)) in entries.iter().enumerate() {
        let y = 60 + 24 * n as i32;
        match glyph {
            Glyph::Line(c) => {
                area.draw(&PathElement::new([(10, y), (32, y)], c.stroke_width(3)))?
            }
            Glyph::Dot(c, r) => area.draw(&Circle::new((21, y), *r, c.filled()))?,
            Glyph::Cross(c) => area.draw(&Cross::new((21, y), 6, c.stroke_width(3)))?,
            Glyph::Bar(c) => area.draw(&Rectangle::new([(14, y - 7), (28, y + 7)], c.filled()))?,
        }
        area.draw(&Text::new(
            label.clone(),
            (40, y - 7),
            (FONT, 13).into_font(),
        ))?;
    }
    Ok(())
}
