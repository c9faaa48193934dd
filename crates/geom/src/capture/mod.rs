//! Capture folders as phones and nerfstudio's `ns-process-data` leave them, read into pinhole
//! views with one instance image each (what `render` writes for a synthetic scene).
//!
//! A capture holds `transforms.json` (nerfstudio: `frames[].file_path` with or without extension
//! and in any sub-folder, `transform_matrix`, intrinsics `fl_x fl_y cx cy w h` at the top level or
//! per frame, `camera_model` `PINHOLE` or `OPENCV` with `k1 k2 p1 p2`), the images (PNG or JPEG;
//! `images_N/` beside `images/` for a downscale of N), `objects.json` (`{"goal": NAME, "objects":
//! [NAME, …]}`) and the masks: per-object PNGs `masks/<stem>_<object>.png` (`masks_N/` when
//! downscaled), or COCO instance annotations in `annotations.json` whose categories are named as
//! the objects. `docs/capture.md` has a worked example.

pub mod coco;
pub mod distortion;

use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use serde_json::Value;

use crate::camera::{c2w_matrix, parse_transforms, Camera};
use crate::io::{decode_image, Image};
use coco::Coco;
use distortion::{undistort_image, Intrinsics, OpenCv, Sampling};

/// The files of a capture folder: relative paths, and a reader for them.
pub struct Folder<'a> {
    pub files: Vec<String>,
    pub read: &'a dyn Fn(&str) -> Result<Vec<u8>>,
}

impl Folder<'_> {
    fn has(&self, rel: &str) -> bool {
        self.files.iter().any(|f| f == rel)
    }
    fn text(&self, rel: &str) -> Result<String> {
        String::from_utf8((self.read)(rel)?).with_context(|| format!("{rel} is not UTF-8"))
    }
}

/// The camera models a capture may name; others are refused by name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lens {
    Pinhole,
    OpenCv(OpenCv),
}

/// The scene's objects, with the value each takes in the instance images.
#[derive(Debug, Clone, PartialEq)]
pub struct Objects {
    pub goal: String,
    /// (name, instance id), ids from 1.
    pub objects: Vec<(String, u8)>,
}

/// Where the masks come from.
#[derive(Debug, Clone)]
pub enum Masks {
    /// `<folder>/<stem>_<object>.png`.
    PerObject {
        folder: String,
    },
    Coco(Box<Coco>),
}

#[derive(Debug, Clone)]
pub struct Frame {
    /// The view's name in what the import writes (the image's file stem).
    pub stem: String,
    /// The image file in the capture.
    pub image: String,
    /// The pinhole camera of the image as read (downscaled intrinsics).
    pub camera: Camera,
    pub lens: Lens,
}

#[derive(Debug, Clone)]
pub struct Capture {
    pub frames: Vec<Frame>,
    pub objects: Objects,
    pub masks: Masks,
    pub downscale: u32,
    pub near_far: Option<(f64, f64)>,
    /// Whether `transforms.json` can be passed on as it is (pinhole, full size, paths as the
    /// import writes them).
    pub verbatim: bool,
}

/// One view as the import writes it: an RGB image and an instance image (0 = background).
pub struct View {
    pub rgb: Image,
    pub instance: Vec<u8>,
    /// Pixels of each object (by position in [`Objects::objects`]).
    pub pixels: Vec<usize>,
    /// The image's pixels are the file's as decoded (RGB, not undistorted): a PNG may then be
    /// passed on byte for byte.
    pub unchanged: bool,
}

pub const TRANSFORMS: &str = "transforms.json";
pub const OBJECTS: &str = "objects.json";
pub const COCO: &str = "annotations.json";

fn lens_of(v: &Value, frame: &Value, ctx: &str) -> Result<Lens> {
    let get = |k: &str| frame.get(k).or_else(|| v.get(k));
    let model = match get("camera_model") {
        None => "PINHOLE",
        Some(m) => m
            .as_str()
            .with_context(|| format!("{ctx}: `camera_model` is not a string"))?,
    };
    let coefficient = |k: &str| -> Result<f64> {
        match get(k) {
            None => Ok(0.0),
            Some(x) => x
                .as_f64()
                .filter(|x| x.is_finite())
                .with_context(|| format!("{ctx}: `{k}` is not a finite number")),
        }
    };
    match model {
        "PINHOLE" | "SIMPLE_PINHOLE" => Ok(Lens::Pinhole),
        "OPENCV" => {
            for k in ["k3", "k4"] {
                if coefficient(k)? != 0.0 {
                    bail!("{ctx}: `{k}` is not part of the OPENCV model (k1 k2 p1 p2); FULL_OPENCV is not supported");
                }
            }
            let d = OpenCv {
                k1: coefficient("k1")?,
                k2: coefficient("k2")?,
                p1: coefficient("p1")?,
                p2: coefficient("p2")?,
            };
            Ok(if d.k1 == 0.0 && d.k2 == 0.0 && d.p1 == 0.0 && d.p2 == 0.0 {
                Lens::Pinhole
            } else {
                Lens::OpenCv(d)
            })
        }
        other => bail!(
            "{ctx}: camera_model `{other}` is not supported (supported: PINHOLE, OPENCV with k1 k2 p1 p2; undistort other models first, e.g. with COLMAP's image_undistorter)"
        ),
    }
}

/// The image a frame's `file_path` names, in the capture or its `images_N` copy.
fn image_path(folder: &Folder, path: &str, downscale: u32, ctx: &str) -> Result<String> {
    let p = path.trim_start_matches("./");
    let p = if downscale == 1 {
        p.to_string()
    } else {
        let Some((first, rest)) = p.split_once('/') else {
            bail!("{ctx}: `{path}` is in no folder, so it has no downscaled copy (`images_{downscale}/…`)");
        };
        format!("{first}_{downscale}/{rest}")
    };
    crate::camera::resolve_frame_path(&p, folder.files.iter().map(String::as_str))
        .map(str::to_string)
        .with_context(|| format!("{ctx}: image `{p}` is not in the capture (PNG or JPEG, with or without its extension)"))
}

impl Objects {
    /// `objects.json`: `{"goal": NAME, "objects": [NAME, …]}`, or render's form with roles and ids.
    pub fn parse(text: &str) -> Result<Objects> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Entry {
            Name(String),
            // render's form; its `role` follows from `goal`.
            Full { name: String, id: u8 },
        }
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct File {
            goal: String,
            objects: Vec<Entry>,
        }
        let f: File = serde_json::from_str(text).map_err(|e| {
            anyhow!("{OBJECTS}: expected {{\"goal\": NAME, \"objects\": [NAME, …]}}: {e}")
        })?;
        if f.objects.len() > 254 {
            bail!("{OBJECTS}: at most 254 objects");
        }
        let objects: Vec<(String, u8)> = f
            .objects
            .into_iter()
            .enumerate()
            .map(|(i, e)| match e {
                Entry::Name(n) => (n, i as u8 + 1),
                Entry::Full { name, id } => (name, id),
            })
            .collect();
        if !objects.iter().any(|(n, _)| *n == f.goal) {
            bail!("{OBJECTS}: the goal `{}` is not among `objects`", f.goal);
        }
        for (i, (n, id)) in objects.iter().enumerate() {
            if *id == 0 || objects[..i].iter().any(|(m, j)| m == n || j == id) {
                bail!("{OBJECTS}: object `{n}`: names and ids must be unique and ids above 0");
            }
        }
        Ok(Objects {
            goal: f.goal,
            objects,
        })
    }
}

impl Masks {
    /// The capture's masks: COCO annotations where it has them, else per-object PNGs in
    /// `masks/` (`masks_N/` at downscale N).
    fn of(folder: &Folder, downscale: u32) -> Result<Masks> {
        if folder.has(COCO) {
            return Ok(Masks::Coco(Box::new(Coco::parse(
                &folder.text(COCO)?,
                COCO,
            )?)));
        }
        let name = if downscale == 1 {
            "masks".to_string()
        } else {
            format!("masks_{downscale}")
        };
        if !folder
            .files
            .iter()
            .any(|f| f.starts_with(&format!("{name}/")))
        {
            bail!("the capture has no masks: neither {COCO} (COCO) nor {name}/<view>_<object>.png");
        }
        Ok(Masks::PerObject { folder: name })
    }
}

impl Capture {
    /// Reads the capture's description (not its pixels): every frame's image resolved, its
    /// camera and lens, the objects and where their masks are. A missing image is an error
    /// (all of them named at once).
    pub fn open(folder: &Folder, downscale: u32) -> Result<Capture> {
        let (c, missing) = Capture::open_partial(folder, downscale)?;
        if !missing.is_empty() {
            bail!(
                "{} of {} images missing:\n  {}",
                missing.len(),
                missing.len() + c.frames.len(),
                missing.join("\n  ")
            );
        }
        Ok(c)
    }

    /// Like [`Capture::open`], with the frames whose image is missing left out and named
    /// (one message each), so that a check can go on to the views that are there.
    pub fn open_partial(folder: &Folder, downscale: u32) -> Result<(Capture, Vec<String>)> {
        if ![1, 2, 4, 8].contains(&downscale) {
            bail!("downscale {downscale}: use 1, 2, 4 or 8 (nerfstudio's images_N folders)");
        }
        if !folder.has(TRANSFORMS) {
            bail!("the capture has no {TRANSFORMS}");
        }
        let text = folder.text(TRANSFORMS)?;
        let t = parse_transforms(&text, TRANSFORMS)?;
        let v: Value = serde_json::from_str(&text)?;
        let objects = Objects::parse(
            &folder
                .text(OBJECTS)
                .context("the capture has no objects.json")?,
        )?;
        let masks = Masks::of(folder, downscale)?;
        let mut frames = Vec::new();
        // Every missing image is named at once (a folder copied in part misses many).
        let mut missing = Vec::new();
        let mut verbatim = downscale == 1;
        for (i, (cam, path)) in t.cameras.iter().zip(&t.file_paths).enumerate() {
            let ctx = format!("{TRANSFORMS}: frames[{i}]");
            let lens = lens_of(&v, &v["frames"][i], &ctx)?;
            let image = match image_path(folder, path, downscale, &ctx) {
                Ok(image) => image,
                Err(e) => {
                    missing.push(format!("{e:#}"));
                    continue;
                }
            };
            let stem = coco::file_stem(&image).to_string();
            if let Some(j) = frames.iter().position(|f: &Frame| f.stem == stem) {
                bail!("{ctx}: image `{image}` has the name `{stem}` of frames[{j}]'s: view names must be unique");
            }
            let d = downscale as f64;
            let camera = Camera {
                fx: cam.fx / d,
                fy: cam.fy / d,
                cx: cam.cx / d,
                cy: cam.cy / d,
                ..cam.clone()
            };
            verbatim &=
                lens == Lens::Pinhole && *path == format!("images/{stem}.png") && image == *path;
            frames.push(Frame {
                stem,
                image,
                camera,
                lens,
            });
        }
        if frames.is_empty() {
            bail!(
                "none of the {} images is there:\n  {}",
                missing.len(),
                missing.join("\n  ")
            );
        }
        let c = Capture {
            frames,
            objects,
            masks,
            downscale,
            near_far: t.near_far,
            verbatim,
        };
        Ok((c, missing))
    }

    /// Reads frame `i`: its image decoded and undistorted, its masks combined into one instance
    /// image (overlaps are an error) and undistorted the same way.
    pub fn view(&self, folder: &Folder, i: usize) -> Result<View> {
        let f = &self.frames[i];
        let img = decode_image(&(folder.read)(&f.image)?, &f.image)?;
        let (w, h) = (img.w, img.h);
        let d = self.downscale as usize;
        let (cw, ch) = (f.camera.w, f.camera.h);
        let fits = |n: usize, full: usize| n == full / d || n == full.div_ceil(d);
        if !fits(w, cw) || !fits(h, ch) {
            bail!(
                "{}: image is {w}x{h}, {TRANSFORMS} says {cw}x{ch}{}",
                f.image,
                if d > 1 {
                    format!(" (downscaled by {d})")
                } else {
                    String::new()
                }
            );
        }
        let mut instance = vec![0u8; w * h];
        let mut pixels = vec![0usize; self.objects.objects.len()];
        for (k, (name, id)) in self.objects.objects.iter().enumerate() {
            let Some((mask, what)) = self.mask(folder, f, name, w, h)? else {
                continue;
            };
            for (p, &m) in mask.iter().enumerate() {
                if m {
                    if instance[p] != 0 {
                        bail!(
                            "{what}: pixel (x {}, y {}) is also in the mask of object id {}: masks must not overlap",
                            p % w,
                            p / w,
                            instance[p]
                        );
                    }
                    instance[p] = *id;
                    pixels[k] += 1;
                }
            }
        }
        let mut unchanged = img.channels == 3 && f.lens == Lens::Pinhole;
        let mut rgb = if img.channels == 3 {
            img
        } else {
            Image {
                data: img.data.iter().flat_map(|&g| [g, g, g]).collect(),
                channels: 3,
                ..img
            }
        };
        if let Lens::OpenCv(lens) = f.lens {
            let k = self.intrinsics(i);
            if !lens.invertible_over(&k, w, h) {
                bail!(
                    "{}: the OPENCV distortion is too strong to undistort over the image",
                    f.image
                );
            }
            rgb = undistort_image(&rgb, &k, &lens, Sampling::Bilinear);
            unchanged = false;
            let labels = Image {
                w,
                h,
                channels: 1,
                data: instance,
            };
            instance = undistort_image(&labels, &k, &lens, Sampling::Nearest).data;
        }
        Ok(View {
            rgb,
            instance,
            pixels,
            unchanged,
        })
    }

    /// Frame `i`'s pinhole intrinsics at the image's own size.
    fn intrinsics(&self, i: usize) -> Intrinsics {
        let c = &self.frames[i].camera;
        Intrinsics {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
        }
    }

    /// Object `name`'s mask on frame `f` (None: this view has no mask of it, so it is not seen
    /// there), with the file it came from for messages.
    fn mask(
        &self,
        folder: &Folder,
        f: &Frame,
        name: &str,
        w: usize,
        h: usize,
    ) -> Result<Option<(Vec<bool>, String)>> {
        match &self.masks {
            Masks::PerObject { folder: dir } => {
                let rel = format!("{dir}/{}_{name}.png", f.stem);
                if !folder.has(&rel) {
                    bail!("{rel}: missing (every view needs a mask per object; an empty one where it is not seen)");
                }
                let m = decode_image(&(folder.read)(&rel)?, &rel)?;
                if m.w != w || m.h != h {
                    bail!("{rel}: mask is {}x{}, the view is {w}x{h}", m.w, m.h);
                }
                let bits = m.data.chunks(m.channels).map(|px| px[0] > 127).collect();
                Ok(Some((bits, rel)))
            }
            Masks::Coco(c) => {
                let Some(image) = c.image(&f.stem) else {
                    bail!("{COCO}: no image named `{}` (by file stem)", f.stem);
                };
                if (image.width, image.height) != (w, h) {
                    bail!(
                        "{COCO}: image `{}` is {}x{}, the view is {w}x{h}",
                        image.file_name,
                        image.width,
                        image.height
                    );
                }
                let Some(category) = c.category(name) else {
                    let names: Vec<&str> = c.categories.iter().map(|k| k.name.as_str()).collect();
                    bail!(
                        "{COCO}: no category named `{name}` (categories must be named as the objects; they are: {})",
                        names.join(", ")
                    );
                };
                let what = format!("{COCO} ({}, {name})", image.file_name);
                Ok(c.mask(image, category, COCO)?.map(|m| (m, what)))
            }
        }
    }

    /// Every problem of the capture, reading every view (what `npf capture check` lists).
    pub fn problems(&self, folder: &Folder) -> Vec<String> {
        (0..self.frames.len())
            .filter_map(|i| self.view(folder, i).err().map(|e| format!("{e:#}")))
            .collect()
    }

    /// The `transforms.json` the import writes: pinhole per-frame intrinsics (downscaled) and
    /// the images under `images/STEM.png`.
    pub fn pinhole_transforms(&self, sizes: &[(usize, usize)]) -> Value {
        let frames: Vec<Value> = self
            .frames
            .iter()
            .zip(sizes)
            .map(|(f, &(w, h))| {
                let c = &f.camera;
                serde_json::json!({
                    "file_path": format!("images/{}.png", f.stem),
                    "transform_matrix": c2w_matrix(c),
                    "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": w, "h": h,
                })
            })
            .collect();
        let mut out = serde_json::json!({ "camera_model": "PINHOLE", "frames": frames });
        if let Some((n, f)) = self.near_far {
            out["near"] = n.into();
            out["far"] = f.into();
        }
        out
    }
}
