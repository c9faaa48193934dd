//! scene: one scene file and exactly the meshes it names, validated once.
//!
//! The meshes folder is a source shared by every scene. This stage reads (`reads`) only the
//! meshes its scene file names, so only those enter its key: a file in the folder that the
//! scene does not name (another scene's mesh, an unused one) changes nothing. Downstream stages
//! read this node, whose outputs are the scene file and those meshes.
//!
//! Outputs: `NAME.ron` (the scene file, byte for byte, under its own name so that messages keep
//! naming it) and `meshes/PATH` for each `Mesh(path: PATH)` of the scene.

use std::cell::RefCell;
use std::collections::BTreeSet;

use anyhow::{Context, Result};
use flow::{files, InputFiles, Output, StageCtx, TypedStage};
use geom::scene::Scene;
use serde::{Deserialize, Serialize};

use crate::artifacts::{single_file, MESHES};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct SceneParams {}

pub struct SceneStage;

impl TypedStage for SceneStage {
    type Params = SceneParams;
    const NAME: &'static str = "scene";
    // 2: its grasp check is the arm check of `grasp`.
    const VERSION: u32 = 2;
    const INPUTS: &'static [&'static str] = &["file", "meshes"];
    const OUTPUTS: &'static [Output] = &[files("*"), files(crate::artifacts::MESH_FILES)];

    fn reads(
        &self,
        slot: &str,
        inputs: &std::collections::BTreeMap<String, InputFiles>,
    ) -> Option<BTreeSet<String>> {
        if slot != "meshes" {
            return None;
        }
        let (name, path) = single_file(inputs.get("file")?, |_| true).ok()?;
        let text = std::fs::read_to_string(path).ok()?;
        let meshes = inputs.get("meshes")?;
        let named = RefCell::new(BTreeSet::new());
        let resolve = |p: &str| -> Result<String> {
            named.borrow_mut().insert(p.to_string());
            meshes.read_string(p)
        };
        // A scene that does not parse reads the whole folder: `run` names what is wrong.
        Scene::parse(&text, name, &resolve).ok()?;
        Some(named.into_inner())
    }

    fn run(&self, _: &SceneParams, ctx: &mut StageCtx) -> Result<()> {
        let file = ctx.input("file")?;
        let (name, path) = single_file(file, |_| true)?;
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading scene {name}"))?;
        let meshes = ctx.input("meshes")?;
        let named = RefCell::new(BTreeSet::new());
        let resolve = |p: &str| -> Result<String> {
            named.borrow_mut().insert(p.to_string());
            meshes.read_string(p)
        };
        // Parsing validates, and validation builds every body: each named mesh is read here.
        let scene = geom::grasp::parse_reachable(&text, name, &resolve)?;
        ctx.write(name, text.as_bytes())?;
        for p in named.into_inner() {
            ctx.write(&format!("{MESHES}{p}"), &meshes.read(&p)?)?;
        }
        ctx.metric("objects", scene.objects.len());
        Ok(())
    }
}
