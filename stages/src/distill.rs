//! distill: the navigation function D distilled into the image-trained field (point-sampled,
//! no rendering). Outputs the refined `model.safetensors` and `model.json` (same layout as
//! train) and `distill.json` (loss curves per round; the fraction of free poses where −∇φ
//! agrees with −∇D, before and after). With `clearance.enabled` (the default) it also trains the
//! repulsive head ρ̂ on the navfn's blocked voxels: `clearance.safetensors` (`rho.L.weight`,
//! `rho.L.bias`) and `clearance.json` (config, centre, and how well it predicts clearance).

use anyhow::Result;
use field::body::{BlockedDistance, BodyConfig};
use field::clearance::{ClearanceConfig, GoOn, HeadOutput};
use field::distill::{distill, DistillConfig, Hinge, SteepProgress};
use field::navfield::{Extension, NavField};
use field::orient::OrientConfig;
use field::rollout::RolloutConfig;
use field::train::LgMode;
use flow::{file, optional, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::artifacts::{load_model, write_model, ClearanceJson};
use crate::common::field_at;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistillParams {
    pub distill: DistillConfig,
    pub clearance: ClearanceConfig,
    /// The body head (beyond the paper; none: not trained): a clearance head whose obstacle
    /// distance is a point of the gripper's capsule's, its clearance as `distill.body` defines
    /// it (the hull's distance less the capsule's radius, or the table's), ρ falling from 1 at
    /// a touch to 0 at `d_max`. plan_npf's `body` sums it at points along the capsule.
    pub body_head: Option<ClearanceConfig>,
}

impl Default for DistillParams {
    fn default() -> Self {
        DistillParams {
            distill: DistillConfig::default(),
            clearance: ClearanceConfig::default(),
            // The capsule's clearance itself, truncated at 3 cm, its draws a tenth about the
            // capsule at the grasp (study `remedies`).
            body_head: Some(ClearanceConfig {
                d_max: 0.03,
                levels: 8,
                width: 128,
                steps: 6000,
                output: HeadOutput::Distance,
                focus_fraction: 0.1,
                ..ClearanceConfig::default()
            }),
        }
    }
}

pub struct Distill;

impl TypedStage for Distill {
    type Params = DistillParams;
    const NAME: &'static str = "distill";
    // 4: the goal basin term (train.weights.basin) and the palm-and-tips points; 5: D extended
    // into the blocked voxels, and a share of each batch drawn from the band there; 6: the
    // stationarity term. (D′ extended from the nearest free voxel instead, tried as 7, stalled
    // inside `wall` and lost orange8's clearance: see docs/method.md §5.)
    const VERSION: u32 = 6;
    const INPUTS: &'static [&'static str] = &["model", "navfn"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::MODEL_WEIGHTS),
        file(crate::artifacts::MODEL_JSON),
        file(crate::artifacts::DISTILL_REPORT),
        optional(crate::artifacts::CLEARANCE_WEIGHTS),
        optional(crate::artifacts::CLEARANCE_JSON),
        optional(crate::artifacts::BODY_HEAD_WEIGHTS),
        optional(crate::artifacts::BODY_HEAD_JSON),
    ];

    // Each value is what the stage computed before the field existed, fixed for good: tied
    // to a default, a changed default would give new computations the old nodes' keys.
    fn key_omits(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            field_at("distill.near_fraction", 0.0f32),
            field_at("distill.extension", Extension::MinCost),
            field_at("distill.rollout", RolloutConfig::off()),
            field_at("distill.rollout.bent_fraction", 0.0f32),
            field_at("distill.rollout.bent_ratio", 1.25f32),
            field_at("distill.rollout.keep_rounds", 1usize),
            field_at("distill.rollout.keep_best", false),
            field_at("distill.rollout.turned_deg", None::<f32>),
            field_at("distill.rollout.body_touch_beyond_m", None::<f32>),
            field_at("distill.rollout.clip", field::plan::StepClip::Each),
            field_at("distill.orient", OrientConfig::off()),
            field_at("distill.body", BodyConfig::off()),
            field_at("body_head", None::<ClearanceConfig>),
            field_at("body_head.output", HeadOutput::Potential),
            field_at("body_head.truncate_m", 0.1f32),
            field_at("body_head.focus_fraction", 0.0f32),
            field_at("body_head.focus_sigma_m", 0.03f32),
            field_at("clearance.output", HeadOutput::Potential),
            field_at("clearance.truncate_m", 0.1f32),
            field_at("clearance.focus_fraction", 0.0f32),
            field_at("clearance.focus_sigma_m", 0.03f32),
            field_at("distill.w_turn", 0.0f32),
            field_at("distill.twin_targets", false),
            field_at("distill.lr_final", None::<f32>),
            field_at("distill.progress_slope", None::<SteepProgress>),
            field_at("distill.progress_slope.hinge", Hinge::Absolute),
            field_at("distill.average", None::<f32>),
            field_at("distill.w_still", 0.0f32),
            field_at("distill.still_beyond_m", 0.2f32),
            field_at("distill.still_poses", 128usize),
        ]
    }

    // Training's settings the stage never reads, which keys made with a whole `TrainConfig` as
    // `goal` hold at these values (training's defaults, the colour and gradient weights off):
    // fixed for good, as the omitted values above are.
    fn key_retired(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            field_at("distill.goal.steps", 1500usize),
            field_at("distill.goal.rays", 256usize),
            field_at("distill.goal.accum", 1usize),
            field_at("distill.goal.samples", 32usize),
            field_at("distill.goal.topk", 4usize),
            field_at("distill.goal.lr", 5e-4f32),
            field_at("distill.goal.clip", 1.0f32),
            field_at("distill.goal.seed", 0u64),
            field_at("distill.goal.beta_aniso", 1.0f32),
            field_at("distill.goal.lg_mode", LgMode::Direction),
            field_at("distill.goal.lg_eps_pred", 1e-3f32),
            field_at("distill.goal.lg_eps_target", 1.0f32),
            field_at("distill.goal.holdout_every", 8usize),
            field_at("distill.goal.log_every", 50usize),
            field_at("distill.goal.val_poses", 1024usize),
            field_at("distill.goal.weights.c", 0.0f32),
            field_at("distill.goal.weights.g", 0.0f32),
            field_at("distill.goal.weights.mv", 1.0f32),
        ]
    }

    fn validate(&self, p: &DistillParams) -> Result<()> {
        p.distill.validate()?;
        if let Some(b) = &p.body_head {
            b.validate()?;
        }
        p.clearance.validate()
    }

    fn run(&self, p: &DistillParams, ctx: &mut StageCtx) -> Result<()> {
        let mut model = load_model(ctx.input("model")?)?;
        let nav_in = ctx.input("navfn")?;
        let (meta, d) = crate::artifacts::read_navfn(nav_in)?;
        let nav = NavField::new(
            meta.grid.clone(),
            &d,
            p.distill.extension_slope,
            p.distill.extension,
        )?;
        // The clearance head's obstacles: navfn's blocked voxels (status 0 in free.npy).
        let blocked = if p.clearance.enabled {
            let status = crate::artifacts::read_navfn_status(nav_in, &meta.grid)?;
            Some(status.iter().map(|&s| s == 0).collect::<Vec<bool>>())
        } else {
            None
        };
        // The heads depend on the navigation field and the grasp, not on the distilled ψ: they
        // are fitted beside the distillation, whose steps keep only 1.3 of 2 cores busy (the
        // body head alone took 22 of a node's 50 s), and once per run for the distill nodes
        // that share what they read. Each fit is the same for any thread count, so neither
        // changes a bit.
        let grasp = model.grasp.clone();
        let key = heads_key(p, &meta.grid, &d, blocked.as_deref(), &grasp)?;
        let c = &*ctx;
        let go_on = || c.check_cancelled();
        let (report, heads, secs) = std::thread::scope(|s| {
            let heads = s.spawn(|| {
                crate::once_per_run::once(key, || {
                    fit_heads(p, &nav, blocked.as_deref(), &grasp, &go_on)
                })
            });
            let t0 = std::time::Instant::now();
            let report = distill(&mut model, &nav, &p.distill, &mut |s, n| {
                c.progress(s as u64, n as u64, "distill")
            });
            let secs = t0.elapsed().as_secs_f64();
            let heads = heads.join().map_err(|_| {
                anyhow::anyhow!("distill: fitting the body and clearance heads panicked")
            });
            (report, heads, secs)
        });
        let (report, (heads, made)) = (report?, heads??);
        if made == crate::once_per_run::Made::Earlier {
            tracing::info!("body and clearance heads: the fit of an earlier node of this run that read the same navigation field, grasp and configs");
        }
        ctx.metric("distill_seconds", secs);
        tracing::info!(
            "distilled in {secs:.1} s: agreement of −∇φ with −∇D {:.3} -> {:.3} (mean cos {:.3} -> {:.3}); where D bends ({} points) {:.3} -> {:.3}; within 10 cm of the inflated hull ({} points) mean cos {:.3} -> {:.3}, cos > 0.9 {:.3} -> {:.3}",
            report.agreement_before, report.agreement_after, report.mean_cos_before, report.mean_cos_after, report.bent_points, report.agreement_bent_before, report.agreement_bent_after,
            report.near_points, report.mean_cos_near_before, report.mean_cos_near_after, report.frac_cos09_near_before, report.frac_cos09_near_after
        );
        if let Some(r) = report.rollouts.last() {
            tracing::info!(
                "the field's own descents after the last round ({} from random free poses): reached {:.2}, stalled {:.2}, entered a blocked voxel {:.2}, steps with D′ rising {:.3}",
                r.starts, r.reached, r.stalled, r.entered_blocked, r.d_rising_steps
            );
        }
        write_model(ctx, &model)?;
        ctx.write_json(crate::artifacts::DISTILL_REPORT, &report)?;
        let Heads { body, clearance } = heads;
        if let (Some(cfg), Some(fit)) = (&p.body_head, body) {
            let files = (
                crate::artifacts::BODY_HEAD_WEIGHTS,
                crate::artifacts::BODY_HEAD_JSON,
            );
            write_head(ctx, "body head", files, cfg, grasp.x, fit)?;
        }
        if let Some(fit) = clearance {
            let files = (
                crate::artifacts::CLEARANCE_WEIGHTS,
                crate::artifacts::CLEARANCE_JSON,
            );
            write_head(ctx, "clearance head", files, &p.clearance, grasp.x, fit)?;
        }
        Ok(())
    }
}

/// What [`fit_heads`] reads, hashed: the navigation field as the node builds it (navfn's grid
/// and D, the extension's params), the blocked voxels, the grasp, and the heads' and the body's
/// configs.
fn heads_key(
    p: &DistillParams,
    grid: &geom::voxel::Grid,
    d: &[f32],
    blocked: Option<&[bool]>,
    grasp: &field::model::GraspBuffer,
) -> Result<crate::once_per_run::Key> {
    let mut h = blake3::Hasher::new();
    h.update(b"distill heads\0");
    let configs = (
        grid,
        p.distill.extension_slope,
        p.distill.extension,
        &p.distill.body,
        &p.body_head,
        &p.clearance,
        grasp,
    );
    h.update(&serde_json::to_vec(&configs)?);
    for piece in d.chunks(1 << 12) {
        let bytes: Vec<u8> = piece.iter().flat_map(|v| v.to_le_bytes()).collect();
        h.update(&bytes);
    }
    match blocked {
        Some(b) => h.update(&b.iter().map(|&v| v as u8).collect::<Vec<u8>>()),
        None => h.update(b"no clearance head"),
    };
    Ok(*h.finalize().as_bytes())
}

/// A fitted head and its figures.
type Fit = (
    field::clearance::Clearance,
    field::clearance::ClearanceReport,
);

/// The heads a distill node writes beside the field, each where its params ask for it.
#[derive(Clone)]
struct Heads {
    body: Option<Fit>,
    clearance: Option<Fit>,
}

/// The body head ([`DistillParams::body_head`]), trained on the capsule's clearance at every
/// voxel of the navigation field's grid, and the clearance head on navfn's blocked voxels
/// (`blocked`, where `clearance.enabled`).
fn fit_heads(
    p: &DistillParams,
    nav: &NavField,
    blocked: Option<&[bool]>,
    grasp: &field::model::GraspBuffer,
    go_on: GoOn,
) -> Result<Heads> {
    let body = match &p.body_head {
        Some(cfg) => Some(fit_body_head(cfg, nav, &p.distill.body, grasp, go_on)?),
        None => None,
    };
    let clearance = match blocked {
        Some(blocked) => Some(field::clearance::fit(
            &p.clearance,
            &nav.grid,
            blocked,
            grasp.x,
            go_on,
        )?),
        None => None,
    };
    Ok(Heads { body, clearance })
}

/// The body head fitted to the capsule's clearance at every voxel of the grid.
fn fit_body_head(
    cfg: &ClearanceConfig,
    nav: &NavField,
    body: &BodyConfig,
    grasp: &field::model::GraspBuffer,
    go_on: GoOn,
) -> Result<Fit> {
    let target = BlockedDistance::new(nav).capsule_clearance(nav, body);
    let focus = body.axis_points(&grasp.x, &grasp.rot, 16);
    field::clearance::fit_to(cfg, &nav.grid, &target, grasp.x, &focus, go_on)
}

/// A fitted clearance head's weights and its config, centre and figures (`files`: the
/// safetensors and the json).
fn write_head(
    ctx: &mut StageCtx,
    what: &str,
    (weights, json): (&str, &str),
    cfg: &ClearanceConfig,
    centre: [f32; 3],
    (head, rep): Fit,
) -> Result<()> {
    tracing::info!(
        "{what}: RMSE {:.3} -> {:.3}; within {:.0} cm: distance error {:.1} cm, near recall {:.3}, far specificity {:.3}",
        rep.rmse_before, rep.rmse_after, cfg.d_max * 100.0, rep.distance_mae_in_band * 100.0, rep.near_recall, rep.far_specificity
    );
    ctx.write(weights, &field::clearance::to_safetensors(&head)?)?;
    ctx.write_json(
        json,
        &ClearanceJson {
            config: cfg.clone(),
            centre,
            report: rep,
        },
    )
}
