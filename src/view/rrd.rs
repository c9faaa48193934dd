//! Writes a [`Recording`] as a Rerun `.rrd` file with the Rerun SDK. The world is z-up, metres;
//! the arm's states go on two timelines, `step` (joint-state index) and `time` (seconds into
//! the trial); everything else is static.

use std::path::Path;

use anyhow::{Context, Result};
// The SDK's two crates, not the `rerun` umbrella crate: that one also brings a catalog client
// with OAuth and TLS (aws-lc, a C build), 83 crates that writing a file does not use.
use re_sdk::{AsComponents, EntityPath, EntityPathPart, RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    Image, LineStrips3D, Mesh3D, Pinhole, Points3D, SegmentationImage, Transform3D, ViewCoordinates,
};
use re_sdk_types::components::{self, Color};
use re_sdk_types::datatypes::{ChannelDatatype, ImageFormat, Quaternion};

use super::{Item, Recording, Rgba};

pub fn write(rec: &Recording, name: &str, out: &Path) -> Result<()> {
    let stream = RecordingStreamBuilder::new(format!("npf {name}"))
        .save(out)
        .with_context(|| format!("creating {}", out.display()))?;
    stream.log_static(
        "/",
        &ViewCoordinates::new(components::ViewCoordinates::RIGHT_HAND_Z_UP),
    )?;
    for e in &rec.entities {
        let path = EntityPath::new(
            e.path
                .iter()
                .map(|s| EntityPathPart::from(s.as_str()))
                .collect(),
        );
        match e.at {
            Some(t) => {
                stream.set_time_sequence("step", t.step);
                stream.set_duration_secs("time", t.secs);
                log(&stream, &path, &e.item, false)?;
            }
            None => log(&stream, &path, &e.item, true)?,
        }
    }
    stream.reset_time();
    stream
        .flush_blocking()
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

fn colour(c: Rgba) -> Color {
    Color::from_unmultiplied_rgba(c[0], c[1], c[2], c[3])
}

fn log(s: &RecordingStream, path: &EntityPath, item: &Item, fixed: bool) -> Result<()> {
    let put = |a: &dyn AsComponents| -> Result<()> {
        if fixed {
            s.log_static(path.clone(), a)?
        } else {
            s.log(path.clone(), a)?
        }
        Ok(())
    };
    match item {
        Item::Mesh {
            vertices,
            triangles,
            colour: c,
        } => put(&Mesh3D::new(vertices.iter().copied())
            .with_triangle_indices(triangles.iter().copied())
            .with_albedo_factor(*colour(*c))),
        Item::Points {
            points,
            colours,
            radius,
        } => put(&Points3D::new(points.iter().copied())
            .with_colors(colours.iter().map(|c| colour(*c)))
            .with_radii([*radius])),
        Item::Strips {
            strips,
            labels,
            colour: c,
            radius,
        } => {
            let mut a = LineStrips3D::new(strips.iter().map(|s| s.iter().copied()))
                .with_colors([colour(*c)])
                .with_radii([*radius]);
            if !labels.is_empty() {
                a = a.with_labels(labels.iter().map(String::as_str));
            }
            put(&a)
        }
        Item::Camera {
            translation,
            rotation_xyzw,
            focal,
            principal,
            size,
        } => {
            put(&Transform3D::from_translation_rotation(
                *translation,
                Quaternion::from_xyzw(*rotation_xyzw),
            ))?;
            // The intrinsic matrix, column-major.
            let [fx, fy] = *focal;
            let [cx, cy] = *principal;
            put(
                &Pinhole::new([[fx, 0.0, 0.0], [0.0, fy, 0.0], [cx, cy, 1.0]])
                    .with_resolution([size[0] as f32, size[1] as f32])
                    // nerfstudio's (OpenGL) camera axes: x right, y up, looking along −z.
                    .with_camera_xyz(components::ViewCoordinates::RUB),
            )
        }
        Item::Rgb { size, data } => put(&Image::from_rgb24(data.clone(), *size)),
        Item::Segmentation { size, data } => put(&SegmentationImage::new(
            data.clone(),
            ImageFormat::segmentation(*size, ChannelDatatype::U8),
        )),
    }
}
