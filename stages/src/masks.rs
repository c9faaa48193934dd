//! masks: one binary mask per view and object from the instance images, with a noise model
//! standing in for detector error — dilate (k > 0) or erode (k < 0) by exactly |k| px, and drop
//! the goal mask in a given fraction of views, chosen deterministically from the seed.

use anyhow::Result;
use flow::{file, files, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::artifacts::MasksJson;
use crate::artifacts::Views;
use crate::checks;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct MasksParams {
    /// Dilate (positive) or erode (negative) every mask by this many pixels.
    pub morph_px: i32,
    /// Percentage of views whose goal mask is dropped (the detector missed it).
    pub drop_goal_pct: f64,
    /// Seed of which views' goal masks are dropped.
    pub seed: u64,
}

pub struct Masks;

/// Whether view `i`'s goal mask is dropped: a hash of (seed, view) against the percentage.
pub fn drops_goal(seed: u64, view: usize, pct: f64) -> bool {
    let mut r = geom::rng::Rng::new(seed.wrapping_mul(1_000_003).wrapping_add(view as u64));
    r.uniform() * 100.0 < pct
}

impl TypedStage for Masks {
    type Params = MasksParams;
    const NAME: &'static str = "masks";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["views"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::MASKS_JSON),
        files(crate::artifacts::MASKS),
    ];

    fn validate(&self, p: &MasksParams) -> Result<()> {
        checks::within("drop_goal_pct", p.drop_goal_pct, 0.0, 100.0)?;
        checks::morph_px("morph_px", p.morph_px)
    }

    fn run(&self, p: &MasksParams, ctx: &mut StageCtx) -> Result<()> {
        let input = ctx.input("views")?.clone();
        let v = Views::read(&input)?;
        let mut dropped = Vec::new();
        let (mut w0, mut h0) = (0, 0);
        for (i, name) in v.names.iter().enumerate() {
            let inst = v.instances(i)?;
            (w0, h0) = (inst.w, inst.h);
            let drop = drops_goal(p.seed, i, p.drop_goal_pct);
            if drop {
                dropped.push(name.clone());
            }
            for o in &v.objects.objects {
                let raw: Vec<bool> = inst.data.iter().map(|&x| x == o.id).collect();
                let m = if drop && o.name == v.objects.goal {
                    vec![false; raw.len()]
                } else {
                    geom::fields::morph(&raw, inst.w, inst.h, p.morph_px)
                };
                let bytes: Vec<u8> = m.iter().map(|&b| if b { 255 } else { 0 }).collect();
                ctx.write(
                    &crate::artifacts::mask_file(name, &o.name),
                    &geom::io::encode_png(inst.w, inst.h, 1, &bytes)?,
                )?;
            }
            ctx.progress(i as u64 + 1, v.names.len() as u64, "views")?;
        }
        ctx.write_json(
            crate::artifacts::MASKS_JSON,
            &MasksJson {
                views: v.names.clone(),
                objects: v.objects.objects.clone(),
                goal: v.objects.goal.clone(),
                goal_dropped: dropped,
                morph_px: p.morph_px,
                w: w0,
                h: h0,
            },
        )
    }

    fn show(
        &self,
        outputs: &flow::InputFiles,
        dir: &std::path::Path,
    ) -> Result<Vec<std::path::PathBuf>> {
        crate::sheets::mask_sheet(outputs, dir)
    }
}
