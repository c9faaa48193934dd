//! A field's files: `model.safetensors` and `model.json` (train and distill), and the clearance
//! head distill writes beside them (`clearance.json`, `clearance.safetensors`).

use anyhow::{Context, Result};
use field::clearance::{ClearanceConfig, ClearanceReport, HeadOutput};
use field::model::{GraspBuffer, Model, ModelConfig};
use flow::{InputFiles, StageCtx};
use serde::{Deserialize, Serialize};

#[derive(Serialize, Deserialize)]
pub struct ModelJson {
    pub config: ModelConfig,
    pub grasp: GraspBuffer,
    pub tensors: Vec<(String, [usize; 2])>,
}

/// Writes `model.safetensors` and `model.json` (the layout train and distill share).
pub fn write_model(ctx: &StageCtx, model: &Model) -> Result<()> {
    ctx.write(super::MODEL_WEIGHTS, &model.to_safetensors()?)?;
    let tensors = model
        .ps
        .names
        .iter()
        .zip(&model.ps.mats)
        .map(|(n, m)| (n.clone(), [m.r, m.c]))
        .collect();
    ctx.write_json(
        super::MODEL_JSON,
        &ModelJson {
            config: model.cfg.clone(),
            grasp: model.grasp.clone(),
            tensors,
        },
    )
}

/// Rebuilds a trained model from a train (or distill) node's outputs.
pub fn load_model(input: &InputFiles) -> Result<Model> {
    let mj: ModelJson =
        serde_json::from_str(&input.read_string(super::MODEL_JSON)?).context(super::MODEL_JSON)?;
    let mut m = Model::new(mj.config, mj.grasp, 0)?;
    m.load_safetensors(
        &input.read(super::MODEL_WEIGHTS)?,
        &format!("{}: model.safetensors", input.node_name),
    )?;
    Ok(m)
}
/// clearance.json: what plan_npf needs to rebuild the head, and its figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClearanceJson {
    #[serde(serialize_with = "written_config")]
    pub config: ClearanceConfig,
    pub centre: [f32; 3],
    pub report: ClearanceReport,
}

/// A head's config as clearance.json holds it: the fields a head had before its output and
/// focus options existed, then those four only where one of them is not at its default, so
/// that the files of heads without them keep their bytes (read back, a missing one is its
/// default).
fn written_config<S: serde::Serializer>(c: &ClearanceConfig, s: S) -> Result<S::Ok, S::Error> {
    #[derive(Serialize)]
    struct Written<'a> {
        enabled: bool,
        d_max: f32,
        width: usize,
        depth: usize,
        levels: usize,
        scale: f32,
        steps: usize,
        batch: usize,
        lr: f32,
        band_fraction: f32,
        seed: u64,
        val_points: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        output: Option<&'a HeadOutput>,
        #[serde(skip_serializing_if = "Option::is_none")]
        truncate_m: Option<f32>,
        #[serde(skip_serializing_if = "Option::is_none")]
        focus_fraction: Option<f32>,
        #[serde(skip_serializing_if = "Option::is_none")]
        focus_sigma_m: Option<f32>,
    }
    let any = c.output != HeadOutput::Potential
        || c.truncate_m != 0.1
        || c.focus_fraction != 0.0
        || c.focus_sigma_m != 0.03;
    Written {
        enabled: c.enabled,
        d_max: c.d_max,
        width: c.width,
        depth: c.depth,
        levels: c.levels,
        scale: c.scale,
        steps: c.steps,
        batch: c.batch,
        lr: c.lr,
        band_fraction: c.band_fraction,
        seed: c.seed,
        val_points: c.val_points,
        output: any.then_some(&c.output),
        truncate_m: any.then_some(c.truncate_m),
        focus_fraction: any.then_some(c.focus_fraction),
        focus_sigma_m: any.then_some(c.focus_sigma_m),
    }
    .serialize(s)
}

/// The clearance head a distill node wrote beside its model.
pub fn load_clearance(input: &flow::InputFiles) -> Result<field::clearance::Clearance> {
    let why = "plan_npf: `repulsive` and `guard` need the clearance head, and the model input";
    let has = "(distill writes it when clearance.enabled)";
    load_head(
        input,
        (super::CLEARANCE_JSON, super::CLEARANCE_WEIGHTS),
        (why, has),
    )
}

/// The body head a distill node wrote beside its model (with `body_head`).
pub fn load_body_head(input: &flow::InputFiles) -> Result<field::clearance::Clearance> {
    let why = "plan_npf: `body` needs the body head, and the model input";
    let has = "(distill writes it when body_head is set)";
    load_head(
        input,
        (super::BODY_HEAD_JSON, super::BODY_HEAD_WEIGHTS),
        (why, has),
    )
}

fn load_head(
    input: &flow::InputFiles,
    (json, weights): (&str, &str),
    (why, has): (&str, &str),
) -> Result<field::clearance::Clearance> {
    let meta: ClearanceJson = serde_json::from_str(
        &input
            .read_string(json)
            .with_context(|| format!("{why} `{}` has none {has}", input.node_name))?,
    )
    .with_context(|| format!("{}: {json}", input.node_name))?;
    field::clearance::from_safetensors(
        &meta.config,
        meta.centre,
        &input.read(weights)?,
        &format!("{}: {weights}", input.node_name),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(config: ClearanceConfig) -> String {
        let meta = ClearanceJson {
            config,
            centre: [0.5, 0.0, 0.1],
            report: ClearanceReport::default(),
        };
        serde_json::to_string(&meta).unwrap()
    }

    #[test]
    fn a_heads_json_without_the_output_and_focus_options_is_written_as_before_they_existed_and_reads_back(
    ) {
        // The bytes distill wrote for the default head before `output` and the focus existed.
        let before = r#"{"config":{"enabled":true,"d_max":0.1,"width":64,"depth":3,"levels":6,"scale":1.0,"steps":800,"batch":1024,"lr":0.001,"band_fraction":0.5,"seed":0,"val_points":4096},"centre":[0.5,0.0,0.1],"report":{"d_max":0.0,"curve":[],"rmse_before":0.0,"rmse_after":0.0,"distance_mae_in_band":0.0,"near_recall":0.0,"far_specificity":0.0}}"#;
        assert_eq!(json(ClearanceConfig::default()), before);
        let back: ClearanceJson = serde_json::from_str(before).unwrap();
        assert_eq!(back.config, ClearanceConfig::default());
        // One option off its default: all four are written, and read back as they were.
        let focused = ClearanceConfig {
            output: HeadOutput::Distance,
            focus_fraction: 0.1,
            ..ClearanceConfig::default()
        };
        let text = json(focused.clone());
        assert!(
            text.contains(r#""val_points":4096,"output":"Distance","truncate_m":0.1,"focus_fraction":0.1,"focus_sigma_m":0.03}"#),
            "{text}"
        );
        let back: ClearanceJson = serde_json::from_str(&text).unwrap();
        assert_eq!(back.config, focused);
    }
}
