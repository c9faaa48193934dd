//! The report's figures, drawn with `plotters` as SVG and PNG (`plot.rs`): executed TCP
//! trajectories over the ground-truth obstacles (top and side views), a slice of the learned
//! potential with −∇φ arrows beside the navigation function D (with colour bars), training loss
//! curves per term (log axis), and grouped bars for ablations. Axes are in metres (or the
//! figure's unit), legends name the methods in the paper's colours; each figure keeps its
//! caption in the report.

mod ablation;
mod losses;
pub(crate) mod plot;
mod potential;
mod trajectories;

use std::path::Path;

use anyhow::{Context, Result};
use flow::results::Results;
use petgraph::graph::NodeIndex;

use super::Collected;

pub struct Fig {
    pub title: String,
    /// The PNG (the Markdown shows it); an SVG of the same name sits beside it.
    pub file: String,
    pub caption: String,
}

impl Fig {
    pub fn svg(&self) -> String {
        self.file.replace(".png", ".svg")
    }
}

/// The scene (and its bodies) an audit node audited against.
fn scene_of(
    res: &Results,
    audit: NodeIndex,
) -> Result<(geom::scene::Scene, Vec<geom::scene::Body>)> {
    let get = |slot: &str| {
        res.get_opt(res.input(audit, slot))?
            .with_context(|| format!("the `{slot}` input of the audit is not in the store"))
    };
    stages::artifacts::scene_from(&get("scene")?.files)
}

pub fn draw_all(res: &Results, study: &str, c: &Collected, out: &Path) -> Result<Vec<Fig>> {
    let mut figs = Vec::new();
    let mut scenes: Vec<String> = c.nodes.keys().map(|k| k.0.clone()).collect();
    scenes.dedup();
    for scene in &scenes {
        if let Some(f) = trajectories::figure(res, c, scene, out)? {
            figs.push(f);
        }
        if let Some(f) = potential::figure(res, c, scene, out)? {
            figs.push(f);
        }
        figs.extend(losses::figure(res, c, scene, out)?);
    }
    if let Some(f) = ablation::figure(c, study, out)? {
        figs.push(f);
    }
    Ok(figs)
}
