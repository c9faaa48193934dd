//! preview: a contact sheet for people — views with the mask outlines, the grasp (x* and the
//! finger points) and the starts (blocked red, unblocked blue, with their straight segment to
//! x*) drawn in. Also what `npf show` draws for render and masks nodes.

use anyhow::Result;
use flow::{file, Output, StageCtx, TypedStage};

use crate::checks;
use crate::sheets::{sheet, PreviewParams};

pub struct Preview;

impl TypedStage for Preview {
    type Params = PreviewParams;
    const NAME: &'static str = "preview";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["views", "masks", "grasp", "starts"];
    const OUTPUTS: &'static [Output] = &[file(crate::artifacts::CONTACT_SHEET)];

    fn validate(&self, p: &PreviewParams) -> Result<()> {
        checks::at_least("views", p.views, 1)?;
        checks::at_least("scale", p.scale, 1)?;
        // A tile of a 160 px view at scale 16 is already 2,560 px wide.
        if p.scale > 16 {
            anyhow::bail!("scale must be at most 16, got {}", p.scale);
        }
        Ok(())
    }

    fn run(&self, p: &PreviewParams, ctx: &mut StageCtx) -> Result<()> {
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let starts = crate::artifacts::read_starts(ctx.input("starts")?)?;
        let png = sheet(
            ctx.input("views")?,
            Some(ctx.input("masks")?),
            Some(&grasp),
            Some(&starts),
            p,
        )?;
        ctx.write(crate::artifacts::CONTACT_SHEET, &png)
    }
}
