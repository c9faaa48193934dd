//! Training loss curves per term (mean per logged block of steps) on a log axis.

use std::path::Path;

use anyhow::Result;
use flow::results::Results;
use petgraph::graph::NodeIndex;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::plot::{self, rgb, Draw, FONT, PALETTE};
use super::Fig;
use crate::report::Collected;

struct Losses {
    title: String,
    steps: usize,
    /// Term name and its mean per block; only positive values are drawn (a log axis).
    curves: Vec<(String, Vec<f32>)>,
}

impl Draw for Losses {
    fn size(&self) -> (u32, u32) {
        (1000, 520)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let positive = || {
            self.curves
                .iter()
                .flat_map(|(_, v)| v.iter().map(|x| *x as f64))
                .filter(|x| *x > 0.0 && x.is_finite())
        };
        let lo = positive().fold(f64::INFINITY, f64::min);
        let hi = positive().fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo < hi {
            (lo / 1.5, hi * 1.5)
        } else {
            (1e-3, 1.0)
        };
        let blocks = self
            .curves
            .iter()
            .map(|(_, v)| v.len())
            .max()
            .unwrap_or(1)
            .max(2);
        let per_block = self.steps as f64 / blocks as f64;
        let mut ch = ChartBuilder::on(root)
            .caption(&self.title, (FONT, 18))
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..self.steps as f64, (lo..hi).log_scale())?;
        ch.configure_mesh()
            .x_desc("training step")
            .y_desc("loss (mean per block, log scale)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .draw()?;
        for (i, (name, v)) in self.curves.iter().enumerate() {
            let col = rgb(PALETTE[i % PALETTE.len()]);
            let pts = v
                .iter()
                .enumerate()
                .filter(|(_, x)| **x > 0.0 && x.is_finite())
                .map(|(b, x)| ((b as f64 + 0.5) * per_block, *x as f64));
            ch.draw_series(LineSeries::new(pts, col.stroke_width(2)))?
                .label(format!("L_{name}"))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        }
        ch.configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    }
}

/// One figure per scene: the first training run feeding the scene's npf rows (ablations differ
/// in their bars instead).
pub fn figure(res: &Results, c: &Collected, scene: &str, out: &Path) -> Result<Vec<Fig>> {
    let mut trains: Vec<(String, NodeIndex)> = Vec::new();
    // In the rows' order (the study's variants'), so that a training shared by several rows
    // is named after the first.
    for r in &c.rows {
        if r.scene != scene || !r.method.is_field() {
            continue;
        }
        let key = (r.scene.clone(), r.method, r.protocol, r.variant.clone());
        let Some(nodes) = c.nodes.get(&key) else {
            continue;
        };
        let row = &r.variant;
        if let Some(t) = nodes.first().and_then(|n| res.upstream(*n, &["train"])) {
            if !trains.iter().any(|(_, n)| *n == t) {
                trains.push((row.clone(), t));
            }
        }
    }
    let mut figs = Vec::new();
    for (row, t) in trains.into_iter().take(1) {
        let Some(tf) = res.get(t)? else { continue };
        let rep = stages::artifacts::read_train_report(&tf.files)?;
        let curves: Vec<(String, Vec<f32>)> = rep
            .curves
            .iter()
            .filter(|(_, v)| v.iter().any(|x| *x > 0.0))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let row = if row.is_empty() {
            String::new()
        } else {
            format!(" ({row})")
        };
        let title = format!("Training loss curves, {scene}{row}");
        let fig = Losses {
            title: title.clone(),
            steps: rep.steps,
            curves,
        };
        let file = plot::save(out, &format!("losses_{scene}"), &fig)?;
        figs.push(Fig {
            title,
            file,
            caption: format!(
                "Mean of each loss term per block of logged steps over {} steps, on a log axis (the terms of docs/method.md; those that are 0 throughout are left out). Validation PSNR {:.2} dB (mean-colour floor {:.2} dB), gradient alignment {:.3}.",
                rep.steps, rep.psnr_val, rep.psnr_val_mean_colour, rep.grad_alignment
            ),
        });
    }
    Ok(figs)
}
