//! `npf view STUDY|NODE`: a 3D recording of what a study (or one node and everything it needs)
//! computed, for the Rerun viewer. This module decides *what* is shown — each computed node's
//! artifacts turned into plain entities (meshes, points, line strips, cameras, images) under
//! readable paths — and `rrd` writes them with the Rerun SDK (the `view` feature: the SDK is
//! ~350 crates, so the default build leaves it out; `--list` works without it).

mod gather;
#[cfg(feature = "view")]
mod rrd;

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use flow::cli::{Common, StoreArg};
use flow::results::Results;
use flow::{Registry, Store};

#[derive(Args)]
pub struct ViewArgs {
    /// A study (all of its nodes) or one node (it and everything upstream of it).
    pub target: String,
    /// The recording to write (default: TARGET.rrd in the current folder; needs the `view`
    /// feature: `cargo build --release --features view`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the entities the recording holds (path, kind, size), one per line; nothing is
    /// written unless `--out` is given too.
    #[arg(long)]
    pub list: bool,
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub store: StoreArg,
}

/// What a recording holds: entities in the order they are logged.
pub struct Recording {
    pub entities: Vec<Entity>,
    /// Nodes of the target that are not computed (their artifacts are missing from it).
    pub missing: Vec<String>,
}

/// One thing logged at one entity path; `at` places it on the recording's timelines.
pub struct Entity {
    pub path: Vec<String>,
    pub item: Item,
    pub at: Option<Instant>,
}

/// A point on the timelines: the joint-state index and the time since the trial began.
// Without the `view` feature only `--list` reads these (their sizes), not every field.
#[cfg_attr(not(feature = "view"), allow(dead_code))]
#[derive(Clone, Copy)]
pub struct Instant {
    pub step: i64,
    pub secs: f64,
}

pub type Rgba = [u8; 4];

#[cfg_attr(not(feature = "view"), allow(dead_code))]
pub enum Item {
    Mesh {
        vertices: Vec<[f32; 3]>,
        triangles: Vec<[u32; 3]>,
        colour: Rgba,
    },
    Points {
        points: Vec<[f32; 3]>,
        colours: Vec<Rgba>,
        radius: f32,
    },
    Strips {
        strips: Vec<Vec<[f32; 3]>>,
        labels: Vec<String>,
        colour: Rgba,
        radius: f32,
    },
    /// A pinhole camera: camera-to-world (translation, rotation x y z w), OpenGL axes.
    Camera {
        translation: [f32; 3],
        rotation_xyzw: [f32; 4],
        focal: [f32; 2],
        principal: [f32; 2],
        size: [u32; 2],
    },
    Rgb {
        size: [u32; 2],
        data: Vec<u8>,
    },
    /// One class id per pixel (0 background).
    Segmentation {
        size: [u32; 2],
        data: Vec<u8>,
    },
}

impl Item {
    pub fn kind(&self) -> &'static str {
        match self {
            Item::Mesh { .. } => "Mesh3D",
            Item::Points { .. } => "Points3D",
            Item::Strips { .. } => "LineStrips3D",
            Item::Camera { .. } => "Pinhole",
            Item::Rgb { .. } => "Image",
            Item::Segmentation { .. } => "SegmentationImage",
        }
    }
    /// Its size in the `--list` line: vertices, points, strips or pixels.
    pub fn count(&self) -> usize {
        match self {
            Item::Mesh { vertices, .. } => vertices.len(),
            Item::Points { points, .. } => points.len(),
            Item::Strips { strips, .. } => strips.len(),
            Item::Camera { .. } => 1,
            Item::Rgb { size, .. } | Item::Segmentation { size, .. } => {
                (size[0] * size[1]) as usize
            }
        }
    }
}

pub fn run(a: ViewArgs, registry: &Registry) -> Result<i32> {
    let ctx = flow::cli::load(&a.common, registry)?;
    let store = Store::read_only(&flow::cli::store_dir(&a.store.store, &a.common));
    let lock = flow::lock::LockFile::read(&ctx.lock_path)?;
    let roots = match ctx.plan.study_nodes(&a.target) {
        Ok(n) => n.to_vec(),
        Err(_) => vec![flow::cli::find_node(&ctx.plan, &a.target)
            .map_err(|e| e.context(format!("`{}` is neither a study nor a node", a.target)))?],
    };
    let res = Results::of_nodes(&ctx.plan, &store, &lock, &roots);
    let rec = gather::recording(&res, &ctx.plan.closure(&roots))?;
    if rec.entities.is_empty() {
        anyhow::bail!(
            "nothing of `{}` is computed in this store (run `npf run {}` first, or pass its --store)",
            a.target,
            a.target
        );
    }
    if !rec.missing.is_empty() {
        eprintln!(
            "warning: {} node(s) of `{}` are not computed and are left out (run it first): {}",
            rec.missing.len(),
            a.target,
            rec.missing.join(", ")
        );
    }
    if a.list {
        for e in &rec.entities {
            let at =
                e.at.map(|t| format!(" @step {}", t.step))
                    .unwrap_or_default();
            println!(
                "/{}\t{}\t{}{at}",
                e.path.join("/"),
                e.item.kind(),
                e.item.count()
            );
        }
        if a.out.is_none() {
            return Ok(0);
        }
    }
    let out = a
        .out
        .unwrap_or_else(|| PathBuf::from(format!("{}.rrd", a.target)));
    write(&rec, &a.target, &out)?;
    eprintln!(
        "wrote {} ({} entities; open it with `rerun {}`)",
        out.display(),
        rec.entities.len(),
        out.display()
    );
    Ok(0)
}

#[cfg(feature = "view")]
fn write(rec: &Recording, name: &str, out: &std::path::Path) -> Result<()> {
    rrd::write(rec, name, out)
}

#[cfg(not(feature = "view"))]
fn write(_: &Recording, _: &str, out: &std::path::Path) -> Result<()> {
    anyhow::bail!(
        "cannot write {}: this npf was built without the `view` feature (the Rerun SDK); build it with `cargo build --release --features view` (or use `--list`)",
        out.display()
    )
}
