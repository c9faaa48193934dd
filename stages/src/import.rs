//! import: a capture folder (a phone's or `ns-process-data`'s: PNG or JPEG, nerfstudio
//! transforms with PINHOLE or OPENCV intrinsics, per-object mask PNGs or COCO annotations; see
//! `geom::capture` and docs/capture.md) as render's pinhole views, so that real captures replace
//! `render`. [`export_capture`] writes a capture from a render node, so the round trip is
//! testable.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Result};
use flow::{file, files, InputFiles, Output, StageCtx, TypedStage};
use geom::capture::{Capture, Folder};
use geom::scene::Role;
use serde::{Deserialize, Serialize};

use crate::artifacts::{ObjectInfo, ObjectsJson, Views};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImportParams {
    /// Read nerfstudio's downscaled copies (`images_N/`, `masks_N/`) with the intrinsics divided
    /// by N: 1, 2, 4 or 8.
    pub downscale: u32,
}

impl Default for ImportParams {
    fn default() -> Self {
        ImportParams { downscale: 1 }
    }
}

pub struct Import;

/// The capture node's files as a [`Folder`].
pub fn folder_of<'a>(cap: &'a InputFiles, read: &'a dyn Fn(&str) -> Result<Vec<u8>>) -> Folder<'a> {
    Folder {
        files: cap.files.keys().cloned().collect(),
        read,
    }
}

pub fn objects_json(c: &Capture) -> ObjectsJson {
    let o = &c.objects;
    ObjectsJson {
        goal: o.goal.clone(),
        objects: o
            .objects
            .iter()
            .map(|(name, id)| ObjectInfo {
                name: name.clone(),
                role: if *name == o.goal {
                    Role::Goal
                } else {
                    Role::Obstacle
                },
                id: *id,
            })
            .collect(),
    }
}

impl TypedStage for Import {
    type Params = ImportParams;
    const NAME: &'static str = "import";
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["capture"];
    const OUTPUTS: &'static [Output] = &[
        file(crate::artifacts::TRANSFORMS),
        file(crate::artifacts::OBJECTS),
        files(crate::artifacts::IMAGES),
        files(crate::artifacts::INSTANCES),
    ];

    fn validate(&self, p: &ImportParams) -> Result<()> {
        if ![1, 2, 4, 8].contains(&p.downscale) {
            bail!("`downscale` {}: use 1, 2, 4 or 8", p.downscale);
        }
        Ok(())
    }

    fn run(&self, p: &ImportParams, ctx: &mut StageCtx) -> Result<()> {
        let cap = ctx.input("capture")?.clone();
        let read = |rel: &str| cap.read(rel);
        let folder = folder_of(&cap, &read);
        let c = Capture::open(&folder, p.downscale)?;
        let mut sizes = Vec::new();
        for (i, f) in c.frames.iter().enumerate() {
            ctx.progress(i as u64, c.frames.len() as u64, "views")?;
            let view = c.view(&folder, i)?;
            let (w, h) = (view.rgb.w, view.rgb.h);
            let dest = crate::artifacts::image_file(&f.stem);
            // An RGB pinhole PNG already where the import puts it is passed on byte for byte
            // (read again only then: `view` decoded it).
            let original = (view.unchanged && f.image == dest)
                .then(|| cap.read(&f.image))
                .transpose()?
                .filter(|b| b.starts_with(b"\x89PNG"));
            match original {
                Some(bytes) => ctx.write(&dest, &bytes)?,
                None => ctx.write(&dest, &geom::io::encode_png(w, h, 3, &view.rgb.data)?)?,
            }
            ctx.write(
                &crate::artifacts::instance_file(&f.stem),
                &geom::io::encode_png(w, h, 1, &view.instance)?,
            )?;
            sizes.push((w, h));
        }
        if c.verbatim {
            ctx.write(
                crate::artifacts::TRANSFORMS,
                &cap.read(crate::artifacts::TRANSFORMS)?,
            )?;
        } else {
            ctx.write_json(crate::artifacts::TRANSFORMS, &c.pinhole_transforms(&sizes))?;
        }
        ctx.write_json(crate::artifacts::OBJECTS, &objects_json(&c))
    }
}

/// Writes a capture folder (the import format) from a render node's outputs.
pub fn export_capture(views: &InputFiles, dir: &Path) -> Result<()> {
    let v = Views::read(views)?;
    std::fs::create_dir_all(dir.join("images"))?;
    std::fs::create_dir_all(dir.join("masks"))?;
    std::fs::copy(
        views.path(crate::artifacts::TRANSFORMS)?,
        dir.join(crate::artifacts::TRANSFORMS),
    )?;
    let simple = serde_json::json!({"goal": v.objects.goal, "objects": v.objects.objects.iter().map(|o| &o.name).collect::<Vec<_>>()});
    std::fs::write(
        dir.join(crate::artifacts::OBJECTS),
        serde_json::to_string_pretty(&simple)?,
    )?;
    let mut by_id = BTreeMap::new();
    for o in &v.objects.objects {
        by_id.insert(o.id, o.name.clone());
    }
    for (i, name) in v.names.iter().enumerate() {
        std::fs::copy(
            views.path(&crate::artifacts::image_file(name))?,
            dir.join(crate::artifacts::image_file(name)),
        )?;
        let inst = v.instances(i)?;
        for (id, oname) in &by_id {
            let m: Vec<u8> = inst
                .data
                .iter()
                .map(|&x| if x == *id { 255 } else { 0 })
                .collect();
            std::fs::write(
                dir.join(crate::artifacts::mask_file(name, oname)),
                geom::io::encode_png(inst.w, inst.h, 1, &m)?,
            )?;
        }
    }
    Ok(())
}
