//! The posed views `render` and `import` write: the cameras (`transforms.json`), the objects
//! (`objects.json`), an RGB image and an instance image per view.

use anyhow::{bail, Result};
use flow::InputFiles;
use geom::camera::{parse_transforms, Transforms};
use geom::scene::Role;
use serde::{Deserialize, Serialize};

/// View `view`'s RGB image.
pub fn image_file(view: &str) -> String {
    format!("images/{view}.png")
}

/// View `view`'s instance image (one object id per pixel).
pub fn instance_file(view: &str) -> String {
    format!("instances/{view}.png")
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
            &input.read_string(super::TRANSFORMS)?,
            &format!("{}: transforms.json", input.node_name),
        )?;
        let objects: ObjectsJson = super::read_json(input, super::OBJECTS)?;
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
        let rel = image_file(&self.names[i]);
        geom::io::decode_png(&self.input.read(&rel)?, &rel)
    }
    pub fn instances(&self, i: usize) -> Result<geom::io::Image> {
        let rel = instance_file(&self.names[i]);
        let img = geom::io::decode_png(&self.input.read(&rel)?, &rel)?;
        if img.channels != 1 {
            bail!("{rel}: instance images must be 8-bit gray");
        }
        Ok(img)
    }
}
