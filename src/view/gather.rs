//! Each computed node's artifacts as entities. Paths are `/SCENE/STAGE/NODE/...`: the scene
//! first (a study spans several), then the node's own name, so two variants of a step never
//! share an entity.

use std::collections::btree_map::Entry;
use std::collections::BTreeMap;

use anyhow::{Context, Result};
use flow::results::Results;
use flow::InputFiles;
use geom::scene::{Body, Role, Scene};
use geom::ur10::Joints;
use geom::voxel::{boundary_voxels, Grid, Outside};
use nalgebra::{Point3, UnitQuaternion};
use petgraph::graph::NodeIndex;
use stages::artifacts::Views;

use super::{Entity, Instant, Item, Recording, Rgba};
use crate::report::figures::plot::{self, method_rgb, percentile_span};
use stages::artifacts::Method;

/// The voxel slices' spacing (m) for φ and ρ̂ (D's slice is on navfn's own grid).
const SLICE_STEP: f64 = 0.02;
/// At most this many joint states of a trial are logged (evenly spaced, the last kept).
const ARM_STATES: usize = 150;

const GOAL: Rgba = [60, 170, 80, 255];
const OBSTACLE: Rgba = [150, 150, 160, 255];
const TABLE: Rgba = [200, 185, 160, 255];
const HULL: Rgba = [90, 120, 200, 90];
const BLOCKED: Rgba = [200, 90, 60, 60];
const ARM: Rgba = [70, 70, 80, 255];
const SURFACE: Rgba = [40, 90, 220, 255];

pub fn recording(res: &Results, nodes: &[NodeIndex]) -> Result<Recording> {
    let mut rec = Recording {
        entities: Vec::new(),
        missing: Vec::new(),
    };
    let mut scenes: BTreeMap<NodeIndex, (Scene, Vec<Body>)> = BTreeMap::new();
    for &ix in nodes {
        let node = res.plan.node(ix);
        let Some(done) = res.get(ix)? else {
            rec.missing.push(node.name.clone());
            continue;
        };
        let Some(scene_ix) = res.upstream(ix, &["scene"]) else {
            continue; // not a node of a scene (a command step, say)
        };
        let (scene, bodies) = match scenes.entry(scene_ix) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(e) => {
                let Some(s) = res.get(scene_ix)? else {
                    continue;
                };
                e.insert(stages::artifacts::scene_from(&s.files)?)
            }
        };
        let (scene, bodies) = (&*scene, &*bodies);
        let base = vec![scene.name.clone(), node.stage.clone(), node.name.clone()];
        let mut out = Out {
            base,
            entities: &mut rec.entities,
        };
        node_entities(res, ix, scene, bodies, &done.files, &mut out)?;
    }
    Ok(rec)
}

/// The entities of node `ix` of `scene` (its outputs `files`), by its stage.
fn node_entities(
    res: &Results,
    ix: NodeIndex,
    scene: &Scene,
    bodies: &[Body],
    files: &InputFiles,
    out: &mut Out,
) -> Result<()> {
    let node = res.plan.node(ix);
    let what = || format!("`{}`", node.name);
    match node.stage.as_str() {
        "scene" => objects(out, scene, bodies),
        "render" | "import" => views(out, &Views::read(files)?).with_context(what)?,
        "masks" => {
            let Some(vix) = res.input(ix, "views") else {
                return Ok(());
            };
            let Some(v) = res.get(vix)? else {
                return Ok(());
            };
            // Under the views' cameras, so that the viewer draws them in the frusta.
            let views = res.plan.node(vix);
            out.base = vec![scene.name.clone(), views.stage.clone(), views.name.clone()];
            masks(out, &Views::read(&v.files)?, files, &node.name).with_context(what)?
        }
        "grasp" => {
            let g = stages::artifacts::read_grasp(files)?;
            out.push(
                &["x_star"],
                points(vec![g.position], [220, 30, 30, 255], 0.015),
            );
        }
        "hull" => {
            let (meta, occ) = stages::artifacts::read_hull(files)?;
            let pts = voxels(&meta.grid, &occ, |v| v == 1);
            out.push(
                &["occupied"],
                points(pts, HULL, (meta.grid.voxel / 2.0) as f32),
            );
        }
        "navfn" => navfn(out, files).with_context(what)?,
        "recon" | "gt_geometry" => {
            let pts = stages::artifacts::read_surface_points(files)?;
            out.push(&["surface"], points(pts, SURFACE, 0.003));
        }
        "train" | "distill" => field_slices(out, scene, files).with_context(what)?,
        "plan_npf" | "plan_rrt" | "plan_arm" | "plan_rrt_arm" => plans(out, scene, files)?,
        "execute" => executed(out, scene, files)?,
        _ => {}
    }
    Ok(())
}

/// A plans node's paths, and a whole-arm plan's arm state by state (the timeline `step`).
fn plans(out: &mut Out, scene: &Scene, files: &InputFiles) -> Result<()> {
    let p = stages::artifacts::read_plans(files)?;
    let strips = p
        .plans
        .iter()
        .map(|s| s.plan.path.iter().map(|q| q.0).collect());
    let labels = p.plans.iter().map(|s| start_label(s.start_id, s.blocked));
    out.push(&["paths"], lines(strips, labels, p.method, 0.004));
    for s in &p.plans {
        if let Some(arm) = s.arm.as_ref().filter(|a| !a.joints.is_empty()) {
            let name = format!("start_{}", s.start_id);
            arm_states(out, scene, &name, &arm.joints, None);
        }
    }
    Ok(())
}

/// Where one node's entities go.
struct Out<'a> {
    base: Vec<String>,
    entities: &'a mut Vec<Entity>,
}

impl Out<'_> {
    fn push(&mut self, rel: &[&str], item: Item) {
        self.push_at(rel, item, None)
    }
    fn push_at(&mut self, rel: &[&str], item: Item, at: Option<Instant>) {
        let mut path = self.base.clone();
        path.extend(rel.iter().map(|s| s.to_string()));
        self.entities.push(Entity { path, item, at });
    }
}

fn f32x3(p: [f64; 3]) -> [f32; 3] {
    p.map(|v| v as f32)
}

fn points(p: Vec<[f64; 3]>, colour: Rgba, radius: f32) -> Item {
    let n = p.len();
    Item::Points {
        points: p.into_iter().map(f32x3).collect(),
        colours: vec![colour; n],
        radius,
    }
}

fn lines(
    strips: impl Iterator<Item = Vec<[f64; 3]>>,
    labels: impl Iterator<Item = String>,
    method: Method,
    radius: f32,
) -> Item {
    let [r, g, b] = method_rgb(method);
    Item::Strips {
        strips: strips.map(|s| s.into_iter().map(f32x3).collect()).collect(),
        labels: labels.collect(),
        colour: [r, g, b, 255],
        radius,
    }
}

fn start_label(id: usize, blocked: bool) -> String {
    format!("start {id}{}", if blocked { " (blocked)" } else { "" })
}

/// The ground-truth objects (goal green, obstacles grey) and the table, as triangle meshes.
fn objects(out: &mut Out, scene: &Scene, bodies: &[Body]) {
    for b in bodies {
        let colour = if b.role == Role::Goal { GOAL } else { OBSTACLE };
        if let Some(m) = mesh_of(b, colour) {
            out.push(&["objects", &b.name], m);
        }
    }
    if let Some(m) = mesh_of(&scene.table_body(), TABLE) {
        out.push(&["table"], m);
    }
}

fn mesh_of(b: &Body, colour: Rgba) -> Option<Item> {
    let s = &b.shape;
    let (v, t) = if let Some(c) = s.as_cuboid() {
        c.to_trimesh()
    } else if let Some(c) = s.as_cylinder() {
        c.to_trimesh(32)
    } else if let Some(c) = s.as_ball() {
        c.to_trimesh(24, 12)
    } else if let Some(m) = s.as_trimesh() {
        (m.vertices().to_vec(), m.indices().to_vec())
    } else {
        return None;
    };
    Some(Item::Mesh {
        vertices: v
            .iter()
            .map(|p| f32x3((b.shape_pose * p).coords.into()))
            .collect(),
        triangles: t,
        colour,
    })
}

/// Each view: its camera (pose and intrinsics), its image and its instance ids.
fn views(out: &mut Out, v: &Views) -> Result<()> {
    for (i, cam) in v.transforms.cameras.iter().enumerate() {
        let name = &v.names[i];
        let t = cam.c2w.translation.vector;
        let size = [cam.w as u32, cam.h as u32];
        out.push(
            &["cameras", name],
            Item::Camera {
                translation: f32x3(t.into()),
                rotation_xyzw: quat_xyzw(&cam.c2w.rotation),
                focal: [cam.fx as f32, cam.fy as f32],
                principal: [cam.cx as f32, cam.cy as f32],
                size,
            },
        );
        let img = v.rgb(i)?;
        let data = match img.channels {
            3 => img.data.clone(),
            c => img
                .data
                .chunks(c)
                .flat_map(|p| [p[0], p[1 % c], p[2 % c]])
                .collect(),
        };
        out.push(&["cameras", name, "image"], Item::Rgb { size, data });
        if let Ok(inst) = v.instances(i) {
            out.push(
                &["cameras", name, "instances"],
                Item::Segmentation {
                    size,
                    data: inst.data,
                },
            );
        }
    }
    Ok(())
}

/// The masks of each view as one segmentation image at `cameras/VIEW/masks/NODE` (object k of
/// objects.json is class k + 1).
fn masks(out: &mut Out, v: &Views, files: &flow::InputFiles, node: &str) -> Result<()> {
    for name in &v.names {
        let m = stages::artifacts::read_masks(files, name, &v.objects.objects)?;
        let Some((w, h, _)) = m.values().next() else {
            continue;
        };
        let (w, h) = (*w, *h);
        let mut data = vec![0u8; w * h];
        for (k, o) in v.objects.objects.iter().enumerate() {
            if let Some((_, _, px)) = m.get(&o.name) {
                for (d, &on) in data.iter_mut().zip(px) {
                    if on {
                        *d = (k + 1) as u8;
                    }
                }
            }
        }
        out.push(
            &["cameras", name, "masks", node],
            Item::Segmentation {
                size: [w as u32, h as u32],
                data,
            },
        );
    }
    Ok(())
}

fn voxels(grid: &Grid, v: &[u8], keep: impl Fn(u8) -> bool) -> Vec<[f64; 3]> {
    (0..grid.len())
        .filter(|&n| keep(v[n]))
        .map(|n| {
            let [i, j, k] = grid.ijk(n);
            grid.centre(i, j, k).coords.into()
        })
        .collect()
}

/// The blocked voxels (status 0) with a free 6-neighbour inside the grid: the inflated hull's
/// surface, which is what a viewer can show (the blocked set itself is mostly unseen interior).
fn blocked_surface(grid: &Grid, status: &[u8]) -> Vec<[f64; 3]> {
    let blocked: Vec<bool> = status.iter().map(|&s| s == 0).collect();
    boundary_voxels(grid, &blocked, Outside::Occupied)
        .into_iter()
        .map(|[i, j, k]| grid.centre(i, j, k).coords.into())
        .collect()
}

/// The reports' colour ramp for the field slices (viridis' stops), t in [0, 1].
fn ramp(t: f64) -> Rgba {
    let c = plot::ramp(t);
    [c.0, c.1, c.2, 255]
}

/// navfn's blocked voxels (the inflated hull) and D on the horizontal slice through x*.
fn navfn(out: &mut Out, files: &flow::InputFiles) -> Result<()> {
    let (nav, d) = stages::artifacts::read_navfn(files)?;
    let grid = &nav.grid;
    let status = stages::artifacts::read_navfn_status(files, grid)?;
    out.push(
        &["blocked_surface"],
        points(
            blocked_surface(grid, &status),
            BLOCKED,
            (grid.voxel / 2.0) as f32,
        ),
    );
    let dims = grid.dims;
    let k = nav.goal_voxel[2];
    let dmax = nav.max_distance.max(1e-6) as f64;
    let (mut pts, mut colours) = (Vec::new(), Vec::new());
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            let v = d[grid.idx(i, j, k)];
            if v >= 0.0 {
                pts.push(f32x3(grid.centre(i, j, k).coords.into()));
                colours.push(ramp(v as f64 / dmax));
            }
        }
    }
    out.push(
        &["d_slice"],
        Item::Points {
            points: pts,
            colours,
            radius: (grid.voxel / 2.0) as f32,
        },
    );
    Ok(())
}

/// φ(x, q*) (and, with a clearance head, ρ̂) on a horizontal slice over the table through x*.
fn field_slices(out: &mut Out, scene: &Scene, files: &flow::InputFiles) -> Result<()> {
    let model = stages::artifacts::load_model(files)?;
    let eval = field::eval::PsiEval::new(&model);
    let t = &scene.table;
    let z = model.grasp.x[2] as f64;
    let n = |len: f64| (len / SLICE_STEP).floor() as usize;
    let (nx, ny) = (n(t.size[0]), n(t.size[1]));
    let lo = [t.center[0] - t.size[0] / 2.0, t.center[1] - t.size[1] / 2.0];
    let xs: Vec<[f32; 3]> = (0..nx * ny)
        .map(|c| {
            let (i, j) = (c % nx, c / nx);
            let x = lo[0] + (i as f64 + 0.5) * SLICE_STEP;
            let y = lo[1] + (j as f64 + 0.5) * SLICE_STEP;
            [x as f32, y as f32, z as f32]
        })
        .collect();
    let phi: Vec<f64> = xs
        .iter()
        .map(|x| eval.se3(x, &model.grasp.rot).0 as f64)
        .collect();
    out.push(&["phi_slice"], heat(&xs, &phi));
    if files.files.contains_key(stages::artifacts::CLEARANCE_JSON) {
        let head = stages::artifacts::load_clearance(files)?;
        let rho: Vec<f64> = head.values(&xs).into_iter().map(f64::from).collect();
        out.push(&["rho_slice"], heat(&xs, &rho));
    }
    Ok(())
}

/// Points coloured from the values' 2nd to 98th percentile.
fn heat(xs: &[[f32; 3]], v: &[f64]) -> Item {
    let (lo, hi) = percentile_span(v.iter().copied()).unwrap_or((0.0, 0.0));
    let hi = hi.max(lo + 1e-9);
    Item::Points {
        points: xs.to_vec(),
        colours: v.iter().map(|&x| ramp((x - lo) / (hi - lo))).collect(),
        radius: (SLICE_STEP / 2.0) as f32,
    }
}

/// Executed TCP paths, and the arm over time: per trial, the chain base → joint origins → TCP
/// (forward kinematics of the recorded joints) at each logged joint state.
fn executed(out: &mut Out, scene: &Scene, files: &flow::InputFiles) -> Result<()> {
    let ex = stages::artifacts::read_executed(files)?;
    let run: Vec<_> = ex
        .trials
        .iter()
        .filter(|t| t.executed.tcp.len() > 1)
        .collect();
    let strips = run
        .iter()
        .map(|t| t.executed.tcp.iter().map(|p| p.0).collect());
    let labels = run.iter().map(|t| start_label(t.start_id, t.blocked));
    out.push(&["tcp"], lines(strips, labels, ex.method, 0.004));
    for t in run {
        let name = format!("start_{}", t.start_id);
        arm_states(
            out,
            scene,
            &name,
            &t.executed.joints,
            Some(&t.executed.times),
        );
    }
    Ok(())
}

/// The arm at (at most [`ARM_STATES`] of) `joints`: the chain base → joint origins → TCP by
/// forward kinematics, at its step (and time stamp, when timed).
fn arm_states(out: &mut Out, scene: &Scene, name: &str, joints: &[Joints], times: Option<&[f64]>) {
    let base = scene.robot_base();
    let n = joints.len();
    let stride = n.div_ceil(ARM_STATES).max(1);
    for s in (0..n)
        .step_by(stride)
        .chain((!(n - 1).is_multiple_of(stride)).then_some(n - 1))
    {
        let q = &joints[s];
        let mut chain: Vec<[f64; 3]> = geom::ur10::joint_origins(q)
            .iter()
            .map(|o| (base * Point3::from(*o)).coords.into())
            .collect();
        chain.push(geom::arm::tcp_of(scene, q).translation.vector.into());
        let at = Instant {
            step: s as i64,
            secs: times.and_then(|t| t.get(s)).copied().unwrap_or(0.0),
        };
        out.push_at(
            &["arm", name],
            Item::Strips {
                strips: vec![chain.into_iter().map(f32x3).collect()],
                labels: Vec::new(),
                colour: ARM,
                radius: 0.03,
            },
            Some(at),
        );
    }
}

fn quat_xyzw(q: &UnitQuaternion<f64>) -> [f32; 4] {
    [q.i as f32, q.j as f32, q.k as f32, q.w as f32]
}
