//! The files stages hand to each other and to the report: their names and typed readers and
//! writers, in one place, so that a producer and its consumers cannot disagree on a name or a
//! schema. Each error names the node and the file. (Formats: `docs/formats.md`.)

use anyhow::{Context, Result};
use flow::{InputFiles, StageCtx};
use geom::voxel::Grid;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

pub mod audit;
mod executed;
pub mod fidelity;
mod hull;
mod masks;
mod method;
mod model;
mod plans;
mod views;

pub use audit::{Aggregate, AuditJson, MeanStd, Protocol};
pub use executed::{ExecutedJson, Trial};
pub use fidelity::{FidelityAggregate, FidelityJson, TrialFidelity};
pub use hull::{hull_figures, read_hull, write_hull, HullJson};
pub use masks::{mask_file, read_masks, read_masks_json, Mask, MasksJson};
pub use method::{Method, Planner};
pub use model::{
    load_body_head, load_clearance, load_model, write_model, ClearanceJson, ModelJson,
};
pub use plans::{rescue_needed, ArmTrace, PlansJson, StartPlan};
pub use views::{image_file, instance_file, ObjectInfo, ObjectsJson, Views};

/// plan_npf and plan_rrt: per start the status, the dense path and the waypoints.
pub const PLANS: &str = "plans.json";
/// execute: per start the joint states and TCP poses, or the refusal.
pub const EXECUTED: &str = "executed.json";
/// audit: per trial and aggregated figures.
pub const AUDIT: &str = "audit.json";
/// fidelity: per plan, how its path runs on D.
pub const FIDELITY: &str = "fidelity.json";
/// recon: the reconstruction's figures against the ground truth.
pub const RECON: &str = "recon.json";
/// navfn: D on the grid (f32, −1 where blocked or unreachable).
pub const NAVFN: &str = "navfn.npy";
/// navfn: the voxel status (u8: 0 blocked, 1 free and reachable, 2 free but unreachable).
pub const NAVFN_STATUS: &str = "free.npy";
/// navfn: the grid, the goal voxel and counts.
pub const NAVFN_JSON: &str = "navfn.json";
/// train: loss curves, validation PSNR and gradient alignment.
pub const TRAIN_REPORT: &str = "train.json";

/// import and render: the cameras (nerfstudio's `transforms.json`).
pub const TRANSFORMS: &str = "transforms.json";
/// import and render: the objects, their roles and instance ids.
pub const OBJECTS: &str = "objects.json";
/// import and render: the RGB views.
pub const IMAGES: &str = "images/*.png";
/// import and render: the instance masks, one id per pixel.
pub const INSTANCES: &str = "instances/*.png";
/// masks: the views' goal and obstacle mask files.
pub const MASKS_JSON: &str = "masks.json";
/// masks: the goal and obstacle masks per view.
pub const MASKS: &str = "masks/*.png";
/// fields2d: the 2D potentials' files and constants.
pub const FIELDS_JSON: &str = "fields.json";
/// fields2d: the 2D potentials per view.
pub const FIELDS: &str = "fields/*.npy";
/// grasp: the grasp pose x*, q*.
pub const GRASP: &str = "grasp.json";
/// starts: the start poses and joints.
pub const STARTS: &str = "starts.json";
/// gt_geometry and recon: surface samples (n × 3, f32).
pub const SURFACE_POINTS: &str = "surface_points.npy";
/// hull and recon: the occupancy grid (u8).
pub const HULL: &str = "hull.npy";
/// hull and recon: the grid and its figures.
pub const HULL_JSON: &str = "hull.json";
/// train and distill: the field's weights.
pub const MODEL_WEIGHTS: &str = "model.safetensors";
/// train and distill: the field's config and grasp.
pub const MODEL_JSON: &str = "model.json";
/// distill: loss curves per round and the agreement figures.
pub const DISTILL_REPORT: &str = "distill.json";
/// distill: the clearance head's weights.
pub const CLEARANCE_WEIGHTS: &str = "clearance.safetensors";
/// distill: the clearance head's config and figures.
pub const CLEARANCE_JSON: &str = "clearance.json";
/// distill with `body_head`: the body head's weights (a clearance head of the capsule's points).
pub const BODY_HEAD_WEIGHTS: &str = "body_head.safetensors";
/// distill with `body_head`: its config and figures (as clearance.json).
pub const BODY_HEAD_JSON: &str = "body_head.json";
/// preview: the views and masks on one sheet.
pub const CONTACT_SHEET: &str = "contact_sheet.png";

/// Where the meshes sit in a scene node's outputs.
pub const MESHES: &str = "meshes/";
/// A scene node's meshes, as its outputs declare them.
pub const MESH_FILES: &str = "meshes/**";

/// View `view`'s 2D potential and its gradient (fields2d's h × w × 3 `.npy`, one of [`FIELDS`]).
pub fn field_file(view: &str) -> String {
    format!("fields/{view}.npy")
}

/// The scene and its bodies from a `scene` node's outputs.
pub fn scene_from(scene: &InputFiles) -> Result<(geom::scene::Scene, Vec<geom::scene::Body>)> {
    let (name, path) = single_file(scene, |rel| !rel.starts_with(MESHES))?;
    let text = std::fs::read_to_string(path).with_context(|| format!("reading scene {name}"))?;
    let resolve = |p: &str| -> Result<String> { scene.read_string(&format!("{MESHES}{p}")) };
    let parsed = geom::scene::Scene::parse(&text, name, &resolve)?;
    let bodies = parsed.bodies(&resolve)?;
    Ok((parsed, bodies))
}

/// The one file of `input` that `keep` selects, with an error naming the node otherwise.
pub fn single_file(
    input: &InputFiles,
    keep: impl Fn(&str) -> bool,
) -> Result<(&str, &std::path::Path)> {
    let mut files = input.files.iter().filter(|(rel, _)| keep(rel));
    match (files.next(), files.next()) {
        (Some((name, path)), None) => Ok((name.as_str(), path.as_path())),
        _ => anyhow::bail!(
            "input `{}` must hold exactly one scene file (it has: {})",
            input.node_name,
            input.files.keys().cloned().collect::<Vec<_>>().join(", ")
        ),
    }
}

/// `rel` of `input`, parsed as JSON of type `T`.
pub fn read_json<T: DeserializeOwned>(input: &InputFiles, rel: &str) -> Result<T> {
    serde_json::from_str(&input.read_string(rel)?)
        .with_context(|| format!("{}: {rel}", input.node_name))
}

pub fn read_plans(input: &InputFiles) -> Result<PlansJson> {
    read_json(input, PLANS)
}
pub fn write_plans(ctx: &StageCtx, plans: &PlansJson) -> Result<()> {
    ctx.write_json(PLANS, plans)
}

pub fn read_executed(input: &InputFiles) -> Result<ExecutedJson> {
    read_json(input, EXECUTED)
}
pub fn write_executed(ctx: &StageCtx, executed: &ExecutedJson) -> Result<()> {
    ctx.write_json(EXECUTED, executed)
}

pub fn read_audit(input: &InputFiles) -> Result<AuditJson> {
    read_json(input, AUDIT)
}
pub fn write_audit(ctx: &StageCtx, audit: &AuditJson) -> Result<()> {
    ctx.write_json(AUDIT, audit)
}

pub fn read_fidelity(input: &InputFiles) -> Result<FidelityJson> {
    read_json(input, FIDELITY)
}
pub fn write_fidelity(ctx: &StageCtx, fidelity: &FidelityJson) -> Result<()> {
    ctx.write_json(FIDELITY, fidelity)
}

pub fn read_train_report(input: &InputFiles) -> Result<field::train::TrainReport> {
    read_json(input, TRAIN_REPORT)
}

/// An f32 of a report as the decimal its file shows (f32s print in their shortest form; the
/// plain widening would add digits the figure never had: 0.8711047 → 0.8711047172546387).
pub fn as_written(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(x as f64)
}

/// The grid of a reconstruction (fields in the order they have always been written).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReconGrid {
    pub dims: [usize; 3],
    pub origin: [f64; 3],
    pub voxel: f64,
}

/// `recon.json`. Fields in alphabetical order: the order the file has always had, so its bytes
/// (and every key below it) are unchanged.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReconJson {
    /// Mean of the two directed nearest-surface distances (m).
    pub chamfer_m: f64,
    pub grid: ReconGrid,
    /// Chamfer ≤ 2 cm and ≥ 80 % of the true surface within 2 cm.
    pub meets_2cm_80pct: bool,
    /// Surface samples of the reconstruction.
    pub samples: usize,
    /// The density threshold (1/m): the params' f32, widened (as the file has always held it).
    pub threshold: f64,
    /// Share of the ground-truth surface samples within 2 cm of the reconstruction.
    pub true_surface_within_2cm: f64,
}

pub fn read_recon(input: &InputFiles) -> Result<ReconJson> {
    read_json(input, RECON)
}
pub fn write_recon(ctx: &StageCtx, recon: &ReconJson) -> Result<()> {
    ctx.write_json(RECON, recon)
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct NavfnJson {
    pub grid: geom::voxel::Grid,
    pub goal_voxel: [usize; 3],
    pub free_voxels: usize,
    pub reachable_voxels: usize,
    pub max_distance: f32,
    /// Voxels of the inflation margin near x* made passable ([`GoalMargin`]); absent when x*
    /// is outside the margin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub margin_voxels_opened: Option<usize>,
}

pub fn read_grasp(input: &flow::InputFiles) -> Result<geom::grasp::Grasp> {
    let g: geom::grasp::Grasp = serde_json::from_str(&input.read_string(GRASP)?)?;
    if g.position
        .iter()
        .chain(&g.quat_wxyz)
        .any(|x| !x.is_finite())
    {
        anyhow::bail!("{}: grasp.json has non-finite values", input.node_name);
    }
    Ok(g)
}

pub fn read_starts(input: &flow::InputFiles) -> Result<Vec<geom::grasp::Start>> {
    Ok(serde_json::from_str(&input.read_string(STARTS)?)?)
}

/// The surface samples of a gt_geometry or recon node (`surface_points.npy`, N×3).
pub fn read_surface_points(input: &flow::InputFiles) -> Result<Vec<[f64; 3]>> {
    let (_, flat) = geom::io::decode_npy_f32(
        &input.read(SURFACE_POINTS)?,
        &format!("{}: surface_points.npy", input.node_name),
        2,
    )?;
    Ok(flat
        .chunks(3)
        .map(|c| [c[0] as f64, c[1] as f64, c[2] as f64])
        .collect())
}

/// The navigation function: its figures (with the grid) and D on the grid, index
/// `grid.idx(i, j, k)`; a D of another shape than the grid's is refused by name.
pub fn read_navfn(input: &InputFiles) -> Result<(NavfnJson, Vec<f32>)> {
    let meta: NavfnJson = read_json(input, NAVFN_JSON)?;
    let (dims, d) = geom::io::decode_npy_f32(
        &input.read(NAVFN)?,
        &format!("{}: {NAVFN}", input.node_name),
        3,
    )?;
    check_dims(input, NAVFN, &dims, &meta.grid)?;
    Ok((meta, d))
}

/// navfn's voxel status on `grid` (`free.npy`: 0 blocked, 1 free and reachable, 2 free but
/// unreachable).
pub fn read_navfn_status(input: &InputFiles, grid: &Grid) -> Result<Vec<u8>> {
    let (dims, status) = geom::io::decode_npy_u8(
        &input.read(NAVFN_STATUS)?,
        &format!("{}: {NAVFN_STATUS}", input.node_name),
        3,
    )?;
    check_dims(input, NAVFN_STATUS, &dims, grid)?;
    Ok(status)
}

fn check_dims(input: &InputFiles, rel: &str, dims: &[usize], grid: &Grid) -> Result<()> {
    if dims != grid.dims {
        anyhow::bail!(
            "{}: {rel} is {dims:?} for a {:?} grid",
            input.node_name,
            grid.dims
        );
    }
    Ok(())
}
