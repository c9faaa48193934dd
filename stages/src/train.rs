//! train: the SE(3) neural potential field from the posed images (colour), the 2D fields (L_g),
//! the goal masks (L_mv, position-only) and the grasp buffer. Outputs `model.safetensors`
//! (tensors `density.L.weight|bias`, `colour.L.*`, `psi.L.*`; weights are in × out, f32),
//! `model.json` (config and grasp buffer, enough to rebuild the model) and `train.json` (loss
//! curves per term, validation PSNR and gradient alignment). Timings go to the node record.

use anyhow::{bail, Context, Result};
use field::model::{GraspBuffer, GripperPoints, Model, ModelConfig};
use field::train::{train, Dataset, TrainConfig, View};
use flow::{file, InputFiles, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};

use crate::artifacts::write_model;
use crate::artifacts::{read_masks, Views};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TrainParams {
    pub model: ModelConfig,
    pub train: TrainConfig,
}

pub struct Train;

/// The model's grasp buffer: x*, q* and the gripper points `points` makes of the grasp's tips.
pub fn grasp_buffer(g: &geom::grasp::Grasp, points: GripperPoints) -> GraspBuffer {
    let r = geom::grasp::quat_from_wxyz(g.quat_wxyz).to_rotation_matrix();
    let [o_c, o_l, o_r] = points.offsets(g.o_l.map(|v| v as f32), g.o_r.map(|v| v as f32));
    GraspBuffer {
        x: g.position.map(|v| v as f32),
        rot: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32)),
        o_c,
        o_l,
        o_r,
    }
}

/// The dataset from render (or import), fields2d and masks outputs.
pub fn dataset(
    views_in: &InputFiles,
    fields_in: &InputFiles,
    masks_in: &InputFiles,
) -> Result<Dataset> {
    let v = Views::read(views_in)?;
    let (near, far) = v
        .transforms
        .near_far
        .context("transforms.json has no near/far: training needs ray bounds")?;
    let mut views = Vec::new();
    let goal = v
        .objects
        .goal_info()
        .cloned()
        .context("objects.json names no goal object")?;
    for (i, name) in v.names.iter().enumerate() {
        let cam = v.transforms.cameras[i].clone();
        let img = v.rgb(i)?;
        if img.w != cam.w || img.h != cam.h || img.channels != 3 {
            bail!(
                "{} is {}x{}x{}, the camera says {}x{}x3",
                crate::artifacts::image_file(name),
                img.w,
                img.h,
                img.channels,
                cam.w,
                cam.h
            );
        }
        let rgb: Vec<f32> = img.data.iter().map(|&b| b as f32 / 255.0).collect();
        let rel = crate::artifacts::field_file(name);
        let (shape, f) = geom::io::decode_npy_f32(&fields_in.read(&rel)?, &rel, 3)?;
        if shape != [cam.h, cam.w, 3] {
            bail!("{rel}: shape {shape:?}, expected [{}, {}, 3]", cam.h, cam.w);
        }
        if let Some(k) = f.iter().position(|x| !x.is_finite()) {
            bail!("{rel}: non-finite value at flat index {k}");
        }
        let grad: Vec<f32> = f.chunks(3).flat_map(|c| [c[1], c[2]]).collect();
        let masks = read_masks(masks_in, name, std::slice::from_ref(&goal))?;
        let (w, _, m) = &masks[&goal.name];
        let (mut su, mut sv, mut n) = (0f64, 0f64, 0usize);
        for (k, &b) in m.iter().enumerate() {
            if b {
                su += (k % w) as f64 + 0.5;
                sv += (k / w) as f64 + 0.5;
                n += 1;
            }
        }
        let goal_centroid = (n > 0).then(|| ((su / n as f64) as f32, (sv / n as f64) as f32));
        views.push(View {
            cam,
            rgb,
            grad,
            goal_centroid,
        });
    }
    Ok(Dataset {
        views,
        near: near as f32,
        far: far as f32,
    })
}

impl TypedStage for Train {
    type Params = TrainParams;
    const NAME: &'static str = "train";
    // 3: the centre gripper point at the palm (model.points); 4: the palm 0.6 w back, ψ and the
    // radiance networks clipped apart; 5: the stationarity term.
    const VERSION: u32 = 5;
    const INPUTS: &'static [&'static str] = &["views", "fields", "masks", "grasp"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::MODEL_WEIGHTS),
        file(crate::artifacts::MODEL_JSON),
        file(crate::artifacts::TRAIN_REPORT),
    ];

    fn validate(&self, p: &TrainParams) -> Result<()> {
        p.model.validate().context("model")?;
        p.train.validate("train")
    }

    fn run(&self, p: &TrainParams, ctx: &mut StageCtx) -> Result<()> {
        let data = dataset(
            ctx.input("views")?,
            ctx.input("fields")?,
            ctx.input("masks")?,
        )?;
        let grasp = crate::artifacts::read_grasp(ctx.input("grasp")?)?;
        let mut cfg = p.model.clone();
        cfg.centre = grasp.position.map(|v| v as f32);
        let buffer = grasp_buffer(&grasp, cfg.points);
        // The paper's collinear set, asked for by name (any other is refused by Model::new).
        if let (false, GripperPoints::TcpAndTips, Some(axis)) =
            (cfg.position_only, cfg.points, buffer.blind_axis())
        {
            tracing::warn!(
                "model.points = tcp_and_tips (the paper's): {}",
                field::model::collinear_message(&buffer, axis)
            );
        }
        let mut model = Model::new(cfg, buffer, p.train.seed)?;
        tracing::info!(
            "model: {} parameters; {} views",
            model.ps.count(),
            data.views.len()
        );
        let t0 = std::time::Instant::now();
        let cancel_check = |ctx: &StageCtx, s: usize, n: usize, loss: f32| {
            ctx.progress(s as u64, n as u64, &format!("loss {loss:.4}"))
        };
        let report = {
            let ctx_ref = &*ctx;
            train(&mut model, &data, &p.train, &mut |s, n, l| {
                cancel_check(ctx_ref, s, n, l)
            })?
        };
        let secs = t0.elapsed().as_secs_f64();
        tracing::info!(
            "trained {} steps in {secs:.1} s: PSNR val {:.2} dB (train {:.2}; mean-colour floor {:.2}), gradient alignment {:.3} (position {:.3})",
            report.steps, report.psnr_val, report.psnr_train, report.psnr_val_mean_colour, report.grad_alignment, report.grad_alignment_position
        );
        ctx.metric("train_seconds", secs);
        ctx.metric("ms_per_step", secs * 1e3 / report.steps.max(1) as f64);
        write_model(ctx, &model)?;
        ctx.write_json(crate::artifacts::TRAIN_REPORT, &report)
    }
}
