//! render: the scene's posed views — RGB and instance PNGs and nerfstudio `transforms.json`.

use anyhow::{bail, Result};
use flow::{file, files, Output, StageCtx, TypedStage};
use geom::scene::{Body, Role, Scene};
use serde::{Deserialize, Serialize};

use crate::artifacts::{ObjectInfo, ObjectsJson};
use crate::checks;
use crate::common::load_scene;

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct RenderParams {
    /// Overrides the scene's view count (the view-count ablation).
    pub views: Option<usize>,
    /// Overrides the scene's image width (px).
    pub width: Option<usize>,
    /// Overrides the scene's image height (px).
    pub height: Option<usize>,
    /// Fewest views that must see the goal (default 8). A view where obstacles hide it is
    /// kept: its goal mask is empty, as a detector's would be.
    pub min_goal_views: Option<usize>,
}

pub struct Render;

impl TypedStage for Render {
    type Params = RenderParams;
    const NAME: &'static str = "render";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["scene"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::TRANSFORMS),
        file(crate::artifacts::OBJECTS),
        files(crate::artifacts::IMAGES),
        files(crate::artifacts::INSTANCES),
    ];

    fn validate(&self, p: &RenderParams) -> Result<()> {
        for (name, v) in [("views", p.views), ("width", p.width), ("height", p.height)] {
            if let Some(v) = v {
                checks::at_least(name, v, 1)?;
            }
        }
        Ok(())
    }

    fn run(&self, p: &RenderParams, ctx: &mut StageCtx) -> Result<()> {
        let (mut scene, bodies) = load_scene(ctx)?;
        if let Some(v) = p.views {
            scene.cameras.count = v;
        }
        if let Some(w) = p.width {
            scene.cameras.width = w;
        }
        if let Some(h) = p.height {
            scene.cameras.height = h;
        }
        if scene.cameras.count == 0 || scene.cameras.width == 0 || scene.cameras.height == 0 {
            bail!("render: views, width and height must be positive");
        }
        if bodies.len() > 254 {
            bail!("render: at most 254 objects fit the 8-bit instance images");
        }
        let cams = scene.cameras()?;
        let t0 = std::time::Instant::now();
        let (paths, hidden) = render_views(ctx, &scene, &bodies, &cams)?;
        let min = p.min_goal_views.unwrap_or(8).min(cams.len());
        let seen = cams.len() - hidden.len();
        if seen < min {
            bail!(
                "render: the goal `{}` is visible in only {seen} of {} views (at least {min} needed to train; hidden in views {}): move the cameras or the obstacles, or lower render.min_goal_views",
                scene.goal().name,
                cams.len(),
                hidden.join(", ")
            );
        }
        if !hidden.is_empty() {
            tracing::warn!(
                "the goal `{}` is hidden in {} of {} views ({}): their goal masks are empty",
                scene.goal().name,
                hidden.len(),
                cams.len(),
                hidden.join(", ")
            );
        }
        let secs = t0.elapsed().as_secs_f64();
        tracing::info!(
            "rendered {} views of {}x{} in {:.3} s ({:.1} views/s)",
            cams.len(),
            cams[0].w,
            cams[0].h,
            secs,
            cams.len() as f64 / secs
        );
        ctx.write_json(
            crate::artifacts::TRANSFORMS,
            &geom::camera::transforms_json(&cams, &paths, scene.cameras.near, scene.cameras.far),
        )?;
        let objects = ObjectsJson {
            goal: scene.goal().name.clone(),
            objects: scene
                .objects
                .iter()
                .enumerate()
                .map(|(i, o)| ObjectInfo {
                    name: o.name.clone(),
                    role: o.role,
                    id: i as u8 + 1,
                })
                .collect(),
        };
        ctx.write_json(crate::artifacts::OBJECTS, &objects)
    }

    fn show(
        &self,
        outputs: &flow::InputFiles,
        dir: &std::path::Path,
    ) -> Result<Vec<std::path::PathBuf>> {
        crate::sheets::contact_sheet_from_views(outputs, None, None, None, dir)
    }
}

/// Renders and writes every view's image and instance image: their paths, and the views in
/// which the goal is hidden.
fn render_views(
    ctx: &mut StageCtx,
    scene: &Scene,
    bodies: &[Body],
    cams: &[geom::camera::Camera],
) -> Result<(Vec<String>, Vec<String>)> {
    let table = scene.table_body();
    let mut paths = Vec::new();
    let mut hidden = Vec::new();
    let goal_id = scene
        .objects
        .iter()
        .position(|o| o.role == Role::Goal)
        .expect("one goal") as u8
        + 1;
    for (i, cam) in cams.iter().enumerate() {
        let view = geom::render::render_view(scene, bodies, &table, cam);
        if !view.instance.contains(&goal_id) {
            hidden.push(format!("{i:03}"));
        }
        let name = format!("{i:03}");
        ctx.write(
            &crate::artifacts::image_file(&name),
            &geom::io::encode_png(cam.w, cam.h, 3, &view.rgb)?,
        )?;
        ctx.write(
            &crate::artifacts::instance_file(&name),
            &geom::io::encode_png(cam.w, cam.h, 1, &view.instance)?,
        )?;
        paths.push(crate::artifacts::image_file(&name));
        ctx.progress(i as u64 + 1, cams.len() as u64, "views")?;
    }
    Ok((paths, hidden))
}
