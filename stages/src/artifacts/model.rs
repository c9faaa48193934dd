//! A field's files: `model.safetensors` and `model.json` (train and distill), and the clearance
//! head distill writes beside them (`clearance.json`, `clearance.safetensors`).

use anyhow::{Context, Result};
use field::clearance::{ClearanceConfig, ClearanceReport};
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
    pub config: ClearanceConfig,
    pub centre: [f32; 3],
    pub report: ClearanceReport,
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
