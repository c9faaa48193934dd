//! Helpers the stages share: reading the scene and the posed views from their inputs.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use flow::{InputFiles, StageCtx};
use geom::camera::{parse_transforms, Transforms};
use geom::scene::{Body, Role, Scene};
use serde::{Deserialize, Serialize};

/// The scene and its bodies from the `scene` input (a `scene` node: the file and its meshes).
pub fn load_scene(ctx: &StageCtx) -> Result<(Scene, Vec<Body>)> {
    crate::artifacts::scene_from(ctx.input("scene")?)
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ObjectInfo {
    pub name: String,
    /// The object's role, written in lower case (`"goal"`, `"obstacle"`).
    #[serde(with = "lowercase_role")]
    pub role: Role,
    /// Value in the instance images.
    pub id: u8,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectsJson {
    pub goal: String,
    pub objects: Vec<ObjectInfo>,
}

/// `objects.json` writes a [`Role`] in lower case; the scene files spell it as the enum does.
mod lowercase_role {
    use geom::scene::Role;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(role: &Role, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(match role {
            Role::Goal => "goal",
            Role::Obstacle => "obstacle",
        })
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Role, D::Error> {
        match String::deserialize(d)?.as_str() {
            "goal" => Ok(Role::Goal),
            "obstacle" => Ok(Role::Obstacle),
            other => Err(serde::de::Error::custom(format!(
                "unknown role `{other}` (valid: goal, obstacle)"
            ))),
        }
    }
}

impl ObjectsJson {
    /// The goal object's entry, if `objects` lists it.
    pub fn goal_info(&self) -> Option<&ObjectInfo> {
        self.objects.iter().find(|o| o.name == self.goal)
    }
}

/// Posed views: cameras, view names (`000`…), RGB and instance-image paths, objects.
pub struct Views<'a> {
    pub transforms: Transforms,
    pub names: Vec<String>,
    pub objects: ObjectsJson,
    pub input: &'a InputFiles,
}

impl<'a> Views<'a> {
    pub fn read(input: &'a InputFiles) -> Result<Views<'a>> {
        let transforms = parse_transforms(
            &input.read_string(crate::artifacts::TRANSFORMS)?,
            &format!("{}: transforms.json", input.node_name),
        )?;
        let objects: ObjectsJson =
            serde_json::from_str(&input.read_string(crate::artifacts::OBJECTS)?)
                .with_context(|| format!("{}: objects.json", input.node_name))?;
        let names = transforms
            .file_paths
            .iter()
            .map(|p| {
                let stem = p.rsplit('/').next().unwrap_or(p);
                stem.split('.').next().unwrap_or(stem).to_string()
            })
            .collect();
        Ok(Views {
            transforms,
            names,
            objects,
            input,
        })
    }
    pub fn rgb(&self, i: usize) -> Result<geom::io::Image> {
        let rel = format!("images/{}.png", self.names[i]);
        geom::io::decode_png(&self.input.read(&rel)?, &rel)
    }
    pub fn instances(&self, i: usize) -> Result<geom::io::Image> {
        let rel = format!("instances/{}.png", self.names[i]);
        let img = geom::io::decode_png(&self.input.read(&rel)?, &rel)?;
        if img.channels != 1 {
            bail!("{rel}: instance images must be 8-bit gray");
        }
        Ok(img)
    }
}

/// A binary mask: width, height, row-major pixels.
pub type Mask = (usize, usize, Vec<bool>);

/// The binary masks of one view (object name -> mask).
pub fn read_masks(
    input: &InputFiles,
    view: &str,
    objects: &[ObjectInfo],
) -> Result<BTreeMap<String, Mask>> {
    let mut out = BTreeMap::new();
    for o in objects {
        let rel = format!("masks/{view}_{}.png", o.name);
        let img = geom::io::decode_png(&input.read(&rel)?, &rel)?;
        out.insert(
            o.name.clone(),
            (
                img.w,
                img.h,
                img.data.chunks(img.channels).map(|c| c[0] > 127).collect(),
            ),
        );
    }
    Ok(out)
}

/// Writes a float array as `.npy`, refusing non-finite values (a NaN never becomes an artifact).
pub fn write_npy_f32(ctx: &StageCtx, rel: &str, shape: &[usize], data: &[f32]) -> Result<()> {
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        bail!("{rel}: non-finite value at flat index {i}");
    }
    ctx.write(rel, &geom::io::encode_npy_f32(shape, data)?)
}

/// A params field at `value`, for what the key leaves out or puts back
/// ([`flow::TypedStage::key_omits`], [`flow::TypedStage::key_retired`]): the value as the
/// params serialise it (an `f32` 0.2 is not the JSON literal 0.2).
pub fn field_at<T: Serialize>(path: &'static str, value: T) -> (&'static str, serde_json::Value) {
    let v = serde_json::to_value(value).expect("a params value serialises");
    (path, v)
}
