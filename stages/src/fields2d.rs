//! fields2d: per view, the paper's observed 2D potential φ (goal attractive, obstacles
//! repulsive, from the signed EDT of each mask) and its image gradient, as
//! `fields/<view>.npy` (H×W×3 f32: φ, ∂φ/∂u, ∂φ/∂v).

use anyhow::{Context, Result};
use flow::{file, files, Output, StageCtx, TypedStage};
use geom::fields::{gradient, potential, PotentialConstants};
use serde::{Deserialize, Serialize};

use crate::artifacts::read_masks;
use crate::checks;
use crate::common::write_npy_f32;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Fields2dParams {
    pub constants: PotentialConstants,
}

pub struct Fields2d;

impl TypedStage for Fields2d {
    type Params = Fields2dParams;
    const NAME: &'static str = "fields2d";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["masks"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::FIELDS_JSON),
        files(crate::artifacts::FIELDS),
    ];

    fn validate(&self, p: &Fields2dParams) -> Result<()> {
        let c = &p.constants;
        checks::non_negative("constants.alpha_r", c.alpha_r)?;
        checks::non_negative("constants.beta_g", c.beta_g)?;
        checks::non_negative("constants.beta_o", c.beta_o)?;
        // φ_g = −β_g/(d + ε) at d = 0.
        checks::positive("constants.epsilon", c.epsilon)
    }

    fn run(&self, p: &Fields2dParams, ctx: &mut StageCtx) -> Result<()> {
        let input = ctx.input("masks")?.clone();
        let meta = crate::artifacts::read_masks_json(&input)?;
        let mut stats = Vec::new();
        for (i, view) in meta.views.iter().enumerate() {
            let masks = read_masks(&input, view, &meta.objects)?;
            let (w, h, goal) = masks
                .get(&meta.goal)
                .cloned()
                .context("goal mask missing")?;
            let obstacles: Vec<&[bool]> = masks
                .iter()
                .filter(|(n, _)| **n != meta.goal)
                .map(|(_, (_, _, m))| m.as_slice())
                .collect();
            let phi = potential(&goal, &obstacles, w, h, &p.constants);
            let (gu, gv) = gradient(&phi, w, h);
            let mut data = Vec::with_capacity(w * h * 3);
            for k in 0..w * h {
                data.extend([phi[k] as f32, gu[k] as f32, gv[k] as f32]);
            }
            write_npy_f32(ctx, &crate::artifacts::field_file(view), &[h, w, 3], &data)?;
            let gmax = gu
                .iter()
                .zip(&gv)
                .map(|(a, b)| (a * a + b * b).sqrt())
                .fold(0.0, f64::max);
            stats.push(serde_json::json!({"view": view, "phi_min": phi.iter().cloned().fold(f64::INFINITY, f64::min) as f32,
                "phi_max": phi.iter().cloned().fold(f64::NEG_INFINITY, f64::max) as f32, "grad_max": gmax as f32}));
            ctx.progress(i as u64 + 1, meta.views.len() as u64, "views")?;
        }
        ctx.write_json(
            crate::artifacts::FIELDS_JSON,
            &serde_json::json!({"constants": p.constants, "views": stats}),
        )
    }
}
