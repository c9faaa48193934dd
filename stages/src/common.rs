//! Helpers the stages share: the scene from its input, `.npy` writing, key fields.

use anyhow::{bail, Result};
use flow::StageCtx;
use geom::scene::{Body, Scene};
use serde::Serialize;

/// The scene and its bodies from the `scene` input (a `scene` node: the file and its meshes).
pub fn load_scene(ctx: &StageCtx) -> Result<(Scene, Vec<Body>)> {
    crate::artifacts::scene_from(ctx.input("scene")?)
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
