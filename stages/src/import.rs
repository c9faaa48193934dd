//! import: a capture folder in render's format, so that real captures (any segmenter's masks)
//! replace `render`. The folder holds `transforms.json`, `images/<view>.png`,
//! `masks/<view>_<object>.png` (one binary mask per object per view) and `objects.json`
//! (`{"goal": NAME, "objects": [NAME, …]}`, or render's own form with roles and ids).
//! [`export_capture`] writes such a folder from a render node, so the round trip is testable.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use flow::{file, files, InputFiles, Output, StageCtx, TypedStage};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::common::{ObjectInfo, ObjectsJson, Views};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ImportParams {}

pub struct Import;

fn parse_objects(text: &str) -> Result<ObjectsJson> {
    if let Ok(o) = serde_json::from_str::<ObjectsJson>(text) {
        return Ok(o);
    }
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Simple {
        goal: String,
        objects: Vec<String>,
    }
    let s: Simple = serde_json::from_str(text)
        .context("objects.json: expected {\"goal\": NAME, \"objects\": [NAME, …]}")?;
    if !s.objects.contains(&s.goal) {
        bail!("objects.json: the goal `{}` is not among `objects`", s.goal);
    }
    if s.objects.len() > 254 {
        bail!("objects.json: at most 254 objects");
    }
    Ok(ObjectsJson {
        objects: s
            .objects
            .iter()
            .enumerate()
            .map(|(i, n)| ObjectInfo {
                name: n.clone(),
                role: if *n == s.goal {
                    "goal".into()
                } else {
                    "obstacle".into()
                },
                id: i as u8 + 1,
            })
            .collect(),
        goal: s.goal,
    })
}

impl TypedStage for Import {
    type Params = ImportParams;
    const NAME: &'static str = "import";
    const VERSION: u32 = 1;
    const INPUTS: &'static [&'static str] = &["capture"];
    const OUTPUTS: &'static [Output] = &[
        file("transforms.json"),
        file("objects.json"),
        files("images/*.png"),
        files("instances/*.png"),
    ];

    fn run(&self, _: &ImportParams, ctx: &mut StageCtx) -> Result<()> {
        let cap = ctx.input("capture")?.clone();
        let text = cap.read_string("transforms.json")?;
        let t = geom::camera::parse_transforms(&text, "capture/transforms.json")?;
        let objects = parse_objects(&cap.read_string("objects.json")?)?;
        let mut json: Value = serde_json::from_str(&text)?;
        let mut rewritten = false;
        for (i, fp) in t.file_paths.iter().enumerate() {
            let Some(found) =
                geom::camera::resolve_frame_path(fp, cap.files.keys().map(String::as_str))
            else {
                bail!("capture/transforms.json: frames[{i}]: image `{fp}` not in the capture");
            };
            let stem = found.rsplit('/').next().unwrap_or(found);
            let stem = stem.split('.').next().unwrap_or(stem).to_string();
            let img = geom::io::decode_png(&cap.read(found)?, found)
                .with_context(|| format!("frames[{i}] (only PNG images are supported)"))?;
            let cam = &t.cameras[i];
            if img.w != cam.w || img.h != cam.h {
                bail!(
                    "{found}: image is {}x{}, transforms.json says {}x{}",
                    img.w,
                    img.h,
                    cam.w,
                    cam.h
                );
            }
            let dest = format!("images/{stem}.png");
            if img.channels == 3 && found == dest {
                ctx.write(&dest, &cap.read(found)?)?;
            } else {
                let rgb: Vec<u8> = if img.channels == 3 {
                    img.data
                } else {
                    img.data.iter().flat_map(|&g| [g, g, g]).collect()
                };
                ctx.write(&dest, &geom::io::encode_png(img.w, img.h, 3, &rgb)?)?;
            }
            if *fp != dest {
                json["frames"][i]["file_path"] = Value::String(dest);
                rewritten = true;
            }
            // Instance image from the per-object masks; overlapping masks are an error.
            let mut inst = vec![0u8; cam.w * cam.h];
            for o in &objects.objects {
                let rel = format!("masks/{stem}_{}.png", o.name);
                let m = geom::io::decode_png(&cap.read(&rel)?, &rel)?;
                if m.w != cam.w || m.h != cam.h {
                    bail!(
                        "{rel}: mask is {}x{}, the view is {}x{}",
                        m.w,
                        m.h,
                        cam.w,
                        cam.h
                    );
                }
                for (k, px) in m.data.chunks(m.channels).enumerate() {
                    if px[0] > 127 {
                        if inst[k] != 0 {
                            bail!("{rel}: pixel {k} is also in the mask of object id {}: masks must not overlap", inst[k]);
                        }
                        inst[k] = o.id;
                    }
                }
            }
            ctx.write(
                &format!("instances/{stem}.png"),
                &geom::io::encode_png(cam.w, cam.h, 1, &inst)?,
            )?;
        }
        if rewritten {
            ctx.write_json("transforms.json", &json)?;
        } else {
            ctx.write("transforms.json", text.as_bytes())?;
        }
        ctx.write_json("objects.json", &objects)
    }
}

/// Writes a capture folder (the import format) from a render node's outputs.
pub fn export_capture(views: &InputFiles, dir: &Path) -> Result<()> {
    let v = Views::read(views)?;
    std::fs::create_dir_all(dir.join("images"))?;
    std::fs::create_dir_all(dir.join("masks"))?;
    std::fs::copy(views.path("transforms.json")?, dir.join("transforms.json"))?;
    let simple = serde_json::json!({"goal": v.objects.goal, "objects": v.objects.objects.iter().map(|o| &o.name).collect::<Vec<_>>()});
    std::fs::write(
        dir.join("objects.json"),
        serde_json::to_string_pretty(&simple)?,
    )?;
    let mut by_id = BTreeMap::new();
    for o in &v.objects.objects {
        by_id.insert(o.id, o.name.clone());
    }
    for (i, name) in v.names.iter().enumerate() {
        std::fs::copy(
            views.path(&format!("images/{name}.png"))?,
            dir.join(format!("images/{name}.png")),
        )?;
        let inst = v.instances(i)?;
        for (id, oname) in &by_id {
            let m: Vec<u8> = inst
                .data
                .iter()
                .map(|&x| if x == *id { 255 } else { 0 })
                .collect();
            std::fs::write(
                dir.join(format!("masks/{name}_{oname}.png")),
                geom::io::encode_png(inst.w, inst.h, 1, &m)?,
            )?;
        }
    }
    Ok(())
}
