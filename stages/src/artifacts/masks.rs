//! The masks `masks` writes: per view a binary PNG per object, and `masks.json`, what they are.

use std::collections::BTreeMap;

use anyhow::Result;
use flow::InputFiles;
use serde::{Deserialize, Serialize};

use super::views::ObjectInfo;

/// View `view`'s mask of `object`.
pub fn mask_file(view: &str, object: &str) -> String {
    format!("masks/{view}_{object}.png")
}

/// `masks.json`: the views, the objects (the goal among them), the views whose goal mask was
/// dropped and the morphology applied, and the images' size.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MasksJson {
    pub views: Vec<String>,
    pub objects: Vec<ObjectInfo>,
    pub goal: String,
    pub goal_dropped: Vec<String>,
    pub morph_px: i32,
    pub w: usize,
    pub h: usize,
}

/// `masks.json` of a masks node.
pub fn read_masks_json(input: &InputFiles) -> Result<MasksJson> {
    super::read_json(input, super::MASKS_JSON)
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
        let rel = mask_file(view, &o.name);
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
