//! `npf capture check DIR`: what a capture folder holds and every problem in it, before any
//! training — the views, their size and intrinsics, the lens, the objects and how many views
//! show each, read exactly as the `import` stage reads them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Subcommand;
use geom::capture::{Capture, Folder, Lens, Masks};

#[derive(Subcommand)]
pub enum CaptureCmd {
    /// Lists what the capture holds and every problem (exit 1 if there is one).
    Check {
        /// The capture folder (transforms.json, images, objects.json, masks or annotations.json).
        dir: PathBuf,
        /// Read nerfstudio's downscaled copies (images_N/, masks_N/): 1, 2, 4 or 8.
        #[arg(long, default_value_t = 1)]
        downscale: u32,
    },
}

/// Every file below `dir`, relative, `/`-separated.
fn list(dir: &Path) -> Result<Vec<String>> {
    let files = flow::store::walk_files(dir)
        .with_context(|| format!("reading the capture folder {}", dir.display()))?;
    Ok(files.into_iter().map(|(rel, _)| rel).collect())
}

pub fn run(cmd: CaptureCmd) -> Result<i32> {
    let CaptureCmd::Check { dir, downscale } = cmd;
    let read = |rel: &str| -> Result<Vec<u8>> {
        std::fs::read(dir.join(rel)).with_context(|| format!("reading {rel}"))
    };
    let folder = Folder {
        files: list(&dir)?,
        read: &read,
    };
    let (c, missing) = match Capture::open_partial(&folder, downscale) {
        Ok(c) => c,
        Err(e) => {
            println!("{}: cannot be read as a capture: {e:#}", dir.display());
            return Ok(1);
        }
    };
    println!("capture {}", dir.display());
    print_summary(&c, downscale);
    // Each distinct problem once, with the views it occurs in; a missing image is one of them,
    // and the views that are there are checked all the same.
    let mut problems: Vec<(String, Vec<&str>)> =
        missing.into_iter().map(|m| (m, Vec::new())).collect();
    let missing_images = problems.len();
    let seen = objects_seen(&c, &folder, &mut problems);
    let read = c.frames.len() - problems.iter().map(|(_, v)| v.len()).sum::<usize>();
    if missing_images > 0 {
        println!(
            "  {missing_images} of the {} views have no image (listed below)",
            c.frames.len() + missing_images
        );
    }
    println!("  objects (goal `{}`):", c.objects.goal);
    for ((name, id), n) in c.objects.objects.iter().zip(&seen) {
        println!("    {name} (id {id}): in the masks of {n} of the {read} views read");
        if *n == 0 && read == c.frames.len() {
            problems.push((format!("object `{name}` is in no view's masks"), Vec::new()));
        }
    }
    if problems.is_empty() {
        println!("no problems");
        Ok(0)
    } else {
        println!("{} problem(s):", problems.len());
        for (p, views) in &problems {
            match views.len() {
                0 | 1 => println!("  - {p}"),
                n => println!("  - {p} (in {n} views: {} …)", views[0]),
            }
        }
        Ok(1)
    }
}

/// The capture's views, intrinsics, lens, image names and masks, as read.
fn print_summary(c: &Capture, downscale: u32) {
    let f0 = &c.frames[0].camera;
    let same = c.frames.iter().all(|f| {
        let k = &f.camera;
        (k.w, k.h, k.fx, k.fy, k.cx, k.cy) == (f0.w, f0.h, f0.fx, f0.fy, f0.cx, f0.cy)
    });
    println!("  views: {}", c.frames.len());
    if same {
        println!(
            "  size {}x{} (as transforms.json says), intrinsics fl_x {:.2} fl_y {:.2} cx {:.2} cy {:.2} px{}",
            f0.w,
            f0.h,
            f0.fx,
            f0.fy,
            f0.cx,
            f0.cy,
            if downscale > 1 { format!(" (divided by the downscale {downscale})") } else { String::new() }
        );
    } else {
        println!("  intrinsics per frame (they differ), e.g. frames[0]: {}x{} fl_x {:.2} fl_y {:.2} cx {:.2} cy {:.2}", f0.w, f0.h, f0.fx, f0.fy, f0.cx, f0.cy);
    }
    let lenses: Vec<String> = c
        .frames
        .iter()
        .map(|f| match f.lens {
            Lens::Pinhole => "PINHOLE".to_string(),
            Lens::OpenCv(d) => format!(
                "OPENCV k1 {} k2 {} p1 {} p2 {} (undistorted on import)",
                d.k1, d.k2, d.p1, d.p2
            ),
        })
        .collect();
    let mut distinct = lenses.clone();
    distinct.dedup();
    println!("  lens: {}", distinct.join("; "));
    let first = &c.frames[0];
    println!("  images: {} … (view names: {} …)", first.image, first.stem);
    println!(
        "  masks: {}",
        match &c.masks {
            Masks::PerObject { folder } => format!("per-object PNGs in {folder}/"),
            Masks::Coco(k) => format!(
                "COCO annotations.json ({} images, {} annotations)",
                k.images.len(),
                k.annotations.len()
            ),
        }
    );
}

/// Per object, the number of views whose masks show it; a view that cannot be read adds its
/// problem (once per distinct message, with the views it occurs in).
fn objects_seen<'c>(
    c: &'c Capture,
    folder: &Folder,
    problems: &mut Vec<(String, Vec<&'c str>)>,
) -> Vec<usize> {
    let mut seen = vec![0usize; c.objects.objects.len()];
    for (i, f) in c.frames.iter().enumerate() {
        match c.view(folder, i) {
            Ok(v) => {
                for (k, n) in v.pixels.iter().enumerate() {
                    seen[k] += usize::from(*n > 0);
                }
            }
            Err(e) => {
                let msg = format!("{e:#}");
                match problems.iter_mut().find(|(m, _)| *m == msg) {
                    Some((_, views)) => views.push(&f.stem),
                    None => problems.push((msg, vec![&f.stem])),
                }
            }
        }
    }
    seen
}
