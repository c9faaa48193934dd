//! distill: the navigation function D distilled into the image-trained field (point-sampled,
//! no rendering). Outputs the refined `model.safetensors` and `model.json` (same layout as
//! train) and `distill.json` (loss curves per round; the fraction of free poses where −∇φ
//! agrees with −∇D, before and after).

use anyhow::Result;
use field::distill::{distill, DistillConfig, NavField};
use flow::{StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::train::{load_model, write_model};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct DistillParams {
    pub distill: DistillConfig,
}

pub struct Distill;

impl TypedStage for Distill {
    type Params = DistillParams;
    const NAME: &'static str = "distill";
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["model", "navfn"];

    fn run(&self, p: &DistillParams, ctx: &mut StageCtx) -> Result<()> {
        let mut model = load_model(ctx.input("model")?)?;
        let nav_in = ctx.input("navfn")?;
        let meta: crate::navfn::NavfnJson =
            serde_json::from_str(&nav_in.read_string("navfn.json")?)?;
        let (_, d) = geom::io::decode_npy_f32(&nav_in.read("navfn.npy")?, "navfn.npy", 3)?;
        let nav = NavField::new(meta.grid, &d)?;
        let t0 = std::time::Instant::now();
        let report = {
            let c = &*ctx;
            distill(&mut model, &nav, &p.distill, &mut |s, n| {
                c.progress(s as u64, n as u64, "distill")
            })?
        };
        let secs = t0.elapsed().as_secs_f64();
        ctx.metric("distill_seconds", secs);
        tracing::info!(
            "distilled in {secs:.1} s: agreement of −∇φ with −∇D {:.3} -> {:.3} (mean cos {:.3} -> {:.3}); where D bends ({} points) {:.3} -> {:.3}",
            report.agreement_before, report.agreement_after, report.mean_cos_before, report.mean_cos_after, report.bent_points, report.agreement_bent_before, report.agreement_bent_after
        );
        write_model(ctx, &model)?;
        ctx.write_json("distill.json", &report)
    }
}
