//! SR_CF, SR, CF_GT and stall per variant row of an ablation (planning-only rows), as grouped
//! bars labelled by variant and method.

use stages::artifacts::Protocol;
use std::path::Path;

use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::plot::{self, rgb, Draw, Glyph, FONT, PALETTE};
use super::Fig;
use crate::report::{Collected, Row};

type Metric = fn(&Row) -> f64;

struct Ablation {
    study: String,
    /// Group labels (variant, method) and each bar's value in [0, 1].
    groups: Vec<(String, Vec<f64>)>,
    metrics: Vec<(String, [u8; 3])>,
}

const GROUP_PX: u32 = 84;
const KEY: u32 = 300;

impl Draw for Ablation {
    fn size(&self) -> (u32, u32) {
        (GROUP_PX * self.groups.len() as u32 + 80 + KEY, 520)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let n = self.groups.len() as f64;
        let bars = self.metrics.len() as f64;
        let (w, _) = root.dim_in_pixel();
        let (root, key) = root.split_horizontally(w - KEY);
        let mut ch = ChartBuilder::on(&root)
            .caption(
                format!("{}: planning-only, per variant", self.study),
                (FONT, 18),
            )
            .margin(12)
            .x_label_area_size(130)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..n, 0.0..100.0)?;
        ch.configure_mesh()
            .disable_x_mesh()
            .disable_x_axis()
            .y_desc("%")
            .y_labels(11)
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .draw()?;
        for (b, (_, col)) in self.metrics.iter().enumerate() {
            let c = rgb(*col);
            let w = 0.8 / bars;
            ch.draw_series(self.groups.iter().enumerate().map(|(g, (_, v))| {
                let x0 = g as f64 + 0.1 + b as f64 * w;
                Rectangle::new([(x0, 0.0), (x0 + w * 0.9, v[b] * 100.0)], c.filled())
            }))?;
        }
        // Group labels, turned 90° and hanging from the axis (plotters' own x labels sit at
        // round numbers, not at group centres).
        let style = TextStyle::from((FONT, 13).into_font())
            .transform(FontTransform::Rotate90)
            .pos(Pos::new(HPos::Left, VPos::Center));
        let area = ch.plotting_area();
        let (_, y_px) = area.map_coordinate(&(0.0, 0.0));
        for (g, (label, _)) in self.groups.iter().enumerate() {
            let (x_px, _) = area.map_coordinate(&(g as f64 + 0.5, 0.0));
            root.draw(&Text::new(label.clone(), (x_px, y_px + 8), style.clone()))?;
        }
        let entries: Vec<(Glyph, String)> = self
            .metrics
            .iter()
            .map(|(name, c)| (Glyph::Bar(rgb(*c)), name.clone()))
            .collect();
        plot::key(&key, &entries)?;
        Ok(())
    }
}

pub fn figure(c: &Collected, study: &str, out: &Path) -> Result<Option<Fig>> {
    let rows: Vec<&Row> = c
        .rows
        .iter()
        .filter(|r| r.protocol == Protocol::Planning)
        .collect();
    let mut variants: Vec<&str> = rows.iter().map(|r| r.variant.as_str()).collect();
    variants.dedup();
    if variants.len() < 2 || !study.contains("ablation") {
        return Ok(None);
    }
    // The loss ablation's field is position-only: its success is by position.
    let by_position = study == "loss_ablation";
    let sr: Metric = if by_position {
        |r| r.sr_position
    } else {
        |r| r.sr
    };
    let metrics: [(&str, [u8; 3], Metric); 4] = [
        ("SR_CF (reached, collision-free)", PALETTE[4], |r| r.sr_cf),
        (
            if by_position {
                "SR (by position)"
            } else {
                "SR"
            },
            PALETTE[0],
            sr,
        ),
        ("CF_GT", PALETTE[2], |r| r.cf_gt),
        ("stall", PALETTE[3], |r| r.stall),
    ];
    // The method joins the label only where the rows have several.
    let one_method = rows.iter().all(|r| r.method == rows[0].method);
    let groups = rows
        .iter()
        .map(|r| {
            let label = if one_method {
                r.variant.clone()
            } else {
                format!("{} · {}", r.variant, r.method.title())
            };
            (
                label,
                metrics.iter().map(|m| m.2(r).clamp(0.0, 1.0)).collect(),
            )
        })
        .collect();
    let fig = Ablation {
        study: study.to_string(),
        groups,
        metrics: metrics.iter().map(|m| (m.0.to_string(), m.1)).collect(),
    };
    let file = plot::save(out, &format!("ablation_{study}"), &fig)?;
    Ok(Some(Fig {
        title: format!("Ablation bars, {study}"),
        file,
        caption: format!(
            "Planning-only rows of the study, one group per variant{} (labels under the axis), in %: SR_CF (reached and collision-free: the headline), SR{}, CF_GT and stall.",
            if one_method { format!(", all of method {}", rows[0].method.title()) } else { " and method".to_string() },
            if by_position { " (by position)" } else { "" }
        ),
    }))
}
