//! `npf plan` and `npf field`: questions to a computed node without editing `pipeline.ron`.
//! `plan` plans from any start (on a field, or by RRT* on a plan_rrt node's geometry); `field`
//! evaluates a field at given points or poses and writes `.npy` files numpy reads.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use field::eval::{rot_f32, PsiEval};
use field::plan::PlanResult;
use flow::cli::{Common, StoreArg};
use flow::results::{Finished, Results};
use flow::{Registry, Store};
use geom::grasp::Start;
use geom::rrt_joint::Unsearched;
use nalgebra::{Quaternion, UnitQuaternion};
use serde_json::json;

#[derive(Args)]
pub struct PlanArgs {
    /// A plan_npf, plan_arm or plan_rrt node (plans as it does: its params, model or geometry,
    /// grasp), or
    /// a train or distill node (the default planner, to the grasp the model was trained for).
    pub node: String,
    /// The start pose: X Y Z (m, world) QW QX QY QZ (normalised).
    #[arg(long, num_args = 7, allow_negative_numbers = true, required = true, value_names = ["X", "Y", "Z", "QW", "QX", "QY", "QZ"])]
    pub start: Vec<f64>,
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub store: StoreArg,
}

#[derive(Args)]
pub struct FieldArgs {
    /// A train or distill node (or a plan_npf node: its model).
    pub node: String,
    /// A float32 or float64 `.npy` of N×3 points (ψ and ∇ψ) or N×7 poses X Y Z QW QX QY QZ
    /// (φ, ∇ₓφ and the world-frame rotation-vector gradient ∇ᵣφ).
    #[arg(long)]
    pub points: PathBuf,
    /// Where `phi.npy` (N), `grad.npy` (N×3 or N×6) and, with a clearance head, `rho.npy` (N)
    /// are written.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub common: Common,
    #[command(flatten)]
    pub store: StoreArg,
}

/// The computed node `name` and what it needs, read back (verified) from the store.
struct Query<'a> {
    res: Results<'a>,
    ix: petgraph::graph::NodeIndex,
}

impl Query<'_> {
    fn stage(&self) -> &str {
        &self.res.plan.node(self.ix).stage
    }
    fn name(&self) -> &str {
        &self.res.plan.node(self.ix).name
    }
    fn this(&self) -> Result<Finished> {
        self.res.get_verified(self.ix)
    }
    fn input(&self, slot: &str) -> Result<Finished> {
        let up = self
            .res
            .input(self.ix, slot)
            .with_context(|| format!("`{}` has no input `{slot}`", self.name()))?;
        self.res.get_verified(up)
    }
}

fn with_query<T>(
    common: &Common,
    store: &StoreArg,
    registry: &Registry,
    node: &str,
    f: impl FnOnce(&Query) -> Result<T>,
) -> Result<T> {
    let ctx = flow::cli::load(common, registry)?;
    let store = Store::read_only(&flow::cli::store_dir(&store.store, common));
    let lock = flow::lock::LockFile::read(&ctx.lock_path)?;
    let ix = flow::cli::find_node(&ctx.plan, node)?;
    let res = Results::of_nodes(&ctx.plan, &store, &lock, &[ix]);
    f(&Query { res, ix })
}

fn start_pose(v: &[f64]) -> Result<Start> {
    if v.len() != 7 || v.iter().any(|x| !x.is_finite()) {
        bail!("--start takes 7 finite numbers: X Y Z QW QX QY QZ");
    }
    let q = Quaternion::new(v[3], v[4], v[5], v[6]);
    if q.norm() < 1e-9 {
        bail!("--start: the quaternion (QW QX QY QZ) is zero");
    }
    let q = UnitQuaternion::from_quaternion(q);
    Ok(Start {
        id: 0,
        position: [v[0], v[1], v[2]],
        quat_wxyz: [q.w, q.i, q.j, q.k],
        blocked: false,
        clearance: f64::NAN,
        joints: [f64::NAN; 6],
    })
}

/// The goal pose a model was trained for (its grasp buffer).
fn model_goal(model: &field::model::Model) -> ([f64; 3], [f64; 4]) {
    let g = &model.grasp;
    let m = nalgebra::Matrix3::from_fn(|i, j| g.rot[i][j] as f64);
    let q = UnitQuaternion::from_matrix(&m);
    (g.x.map(|v| v as f64), [q.w, q.i, q.j, q.k])
}

/// Descent from `start` on a train or distill node's own field: a distill node's with the
/// deployed planner, a train node's (no clearance head) with the paper's descent and
/// plan_npf_img's escapes.
fn descent_on_field(
    q: &Query,
    image_field: bool,
    start: &geom::grasp::Start,
) -> Result<field::plan::PlanResult> {
    let this = q.this()?;
    let model = stages::artifacts::load_model(&this.files)?;
    let mut p = stages::planning::PlanNpfParams::default();
    if image_field {
        p.planner.turn_within_m = None;
        p.guard = None;
        p.escape = field::plan::EscapeConfig::default();
    }
    let head = stages::planning::planner_head(&this.files, &p)?.map(|h| h.eval());
    let eval = PsiEval::new(&model);
    let goal = model_goal(&model);
    Ok(stages::planning::plan_one(
        &eval,
        (head.as_ref(), None),
        &p,
        start,
        &goal,
    ))
}

pub fn plan(a: PlanArgs, registry: &Registry) -> Result<i32> {
    let start = start_pose(&a.start)?;
    let (method, result, arm) = with_query(&a.common, &a.store, registry, &a.node, |q| {
        for w in start_warnings(q, &start)? {
            eprintln!("warning: {w}");
        }
        let params = &q.res.plan.node(q.ix).params;
        match q.stage() {
            "plan_npf" => {
                let p: stages::planning::PlanNpfParams = serde_json::from_value(params.clone())?;
                let model_in = q.input("model")?;
                let model = stages::artifacts::load_model(&model_in.files)?;
                let grasp = stages::artifacts::read_grasp(&q.input("grasp")?.files)?;
                let head = stages::planning::planner_head(&model_in.files, &p)?.map(|h| h.eval());
                let body = stages::planning::planner_body_head(&model_in.files, &p)?;
                let body = body.map(|h| h.eval());
                let eval = PsiEval::new(&model);
                let goal = (grasp.position, grasp.quat_wxyz);
                let heads = (head.as_ref(), body.as_ref());
                let r = stages::planning::plan_one(&eval, heads, &p, &start, &goal);
                Ok((p.method.to_string(), r, None))
            }
            "plan_arm" => {
                let p: stages::plan_arm::PlanArmParams = serde_json::from_value(params.clone())?;
                let model_in = q.input("model")?;
                let model = stages::artifacts::load_model(&model_in.files)?;
                let grasp = stages::artifacts::read_grasp(&q.input("grasp")?.files)?;
                let (scene, _) = stages::artifacts::scene_from(&q.input("scene")?.files)?;
                let sdf = stages::plan_arm::hull_distance(&q.input("hull")?.files)?;
                let head =
                    stages::planning::planner_head(&model_in.files, &p.field)?.map(|h| h.eval());
                let eval = PsiEval::new(&model);
                let goal = (grasp.position, grasp.quat_wxyz);
                let r = stages::plan_arm::plan_one(
                    &scene,
                    &eval,
                    head.as_ref(),
                    &p,
                    &sdf,
                    &start,
                    &goal,
                );
                Ok((p.field.method.to_string(), r.plan, r.arm))
            }
            stage @ ("train" | "distill") => {
                let r = descent_on_field(q, stage == "train", &start)?;
                Ok((format!("descent on {}", q.name()), r, None))
            }
            "plan_rrt" => {
                let p: stages::rrt::PlanRrtParams = serde_json::from_value(params.clone())?;
                let pts = stages::artifacts::read_surface_points(&q.input("geometry")?.files)?;
                let grasp = stages::artifacts::read_grasp(&q.input("grasp")?.files)?;
                let checker = geom::rrt::Checker::new(&pts, p.rrt.margin, p.rrt.floor);
                let r = stages::rrt::plan_one(&checker, &start, &grasp, &p.rrt, p.seed);
                Ok((p.method.to_string(), r, None))
            }
            other => bail!(
                "`{}` is a `{other}` node: `npf plan` takes plan_npf, plan_arm, plan_rrt, train or distill nodes",
                q.name()
            ),
        }
    })?;
    print_plan(
        &a.node,
        &method,
        &start,
        &result,
        arm.as_ref(),
        a.common.json,
    );
    // No plan is no success: a script that asks must be able to tell.
    Ok(if result.status == field::plan::Status::Reached {
        0
    } else {
        1
    })
}

/// What is wrong with a start in the node's scene (ground truth, when the node has one
/// upstream): inside an object or the table, or beyond the arm's reach. A warning, not a
/// refusal: the field is defined there and the user may want to see what it does.
fn start_warnings(q: &Query, start: &Start) -> Result<Vec<String>> {
    let Some(scene_ix) = q.res.upstream(q.ix, &["scene"]) else {
        return Ok(Vec::new());
    };
    let files = q.res.get_verified(scene_ix)?.files;
    let (scene, bodies) = stages::artifacts::scene_from(&files)?;
    let p = nalgebra::Point3::from(start.position);
    let inside = |b: &geom::scene::Body| {
        let d = b.distance_to_point(&p);
        (d < 0.0).then(|| {
            format!(
                "the start lies inside `{}` ({:.1} cm deep): it is in collision",
                b.name,
                -d * 100.0
            )
        })
    };
    let mut out: Vec<String> = bodies.iter().filter_map(inside).collect();
    match inside(&scene.table_body()) {
        Some(w) => out.push(w),
        // Below the table top but beside the table.
        None if p.z < 0.0 => out.push(format!(
            "the start is {:.1} cm below the table top (z = 0)",
            -p.z * 100.0
        )),
        None => {}
    }
    let tcp = nalgebra::Isometry3::from_parts(
        p.coords.into(),
        geom::arm::quat_from_wxyz(start.quat_wxyz),
    );
    if geom::arm::reachable(&scene, &tcp).is_none() {
        let base = scene.robot_base().translation.vector;
        out.push(format!(
            "the UR10 cannot reach the start (no IK solution; {:.2} m from its base)",
            (p.coords - base).norm()
        ));
    }
    Ok(out)
}

fn print_plan(
    node: &str,
    method: &str,
    start: &Start,
    r: &PlanResult,
    arm: Option<&stages::artifacts::ArmTrace>,
    json: bool,
) {
    if json {
        let mut v = json!({
            "node": node,
            "method": method,
            "start": {"position": start.position, "quat_wxyz": start.quat_wxyz},
            "plan": r,
        });
        if let Some(arm) = arm {
            v["plan"]["arm"] = json!(arm);
        }
        println!("{v}");
        return;
    }
    println!(
        "{method}: {:?} after {} iterations, {:.4} m and {:.2}° from the goal; {} waypoints (path {} poses)",
        r.status,
        r.iterations,
        r.final_distance,
        r.final_angle_deg,
        r.waypoints.len(),
        r.path.len()
    );
    if let Some(why) = r.status.refusal() {
        println!("  {why}");
    }
    if let Some(arm) = arm {
        println!(
            "  whole arm: {} joint states, start branch rank {} of {} clear at both ends, body clearance ≥ {:.3} m by the hull{}",
            arm.joints.len(),
            arm.branch_rank,
            arm.branches_clear,
            arm.min_clearance_m,
            match &arm.fallback {
                Some(f) if f.found => " (the joint-space fallback's path)",
                Some(f) => match f.unsearched {
                    Some(Unsearched::NoGoalFree) => {
                        " (the joint-space fallback could not search: no goal configuration is free)"
                    }
                    Some(Unsearched::StartNotFree) => {
                        " (the joint-space fallback could not search: the start configuration is not free)"
                    }
                    None => " (the joint-space fallback found none)",
                },
                None => "",
            }
        );
    }
    for (p, q) in &r.waypoints {
        println!(
            "  {:.4} {:.4} {:.4}   {:.4} {:.4} {:.4} {:.4}",
            p[0], p[1], p[2], q[0], q[1], q[2], q[3]
        );
    }
}

/// N×3 points or N×7 poses from a float32 or float64 `.npy`.
fn read_points(path: &std::path::Path) -> Result<(usize, usize, Vec<f64>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let what = path.display().to_string();
    let (shape, data) = match geom::io::decode_npy_f32(&bytes, &what, 2) {
        Ok((s, d)) => (s, d.into_iter().map(f64::from).collect::<Vec<f64>>()),
        Err(_) => geom::io::decode_npy_f64(&bytes, &what, 2)
            .with_context(|| format!("{what}: a float32 or float64 array of N×3 or N×7"))?,
    };
    let (n, k) = (shape[0], shape[1]);
    if k != 3 && k != 7 {
        bail!("{what}: shape {n}×{k}; want N×3 points or N×7 poses (X Y Z QW QX QY QZ)");
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        bail!("{what}: row {} has a non-finite value", i / k);
    }
    Ok((n, k, data))
}

pub fn field(a: FieldArgs, registry: &Registry) -> Result<i32> {
    let (n, k, pts) = read_points(&a.points)?;
    let written = with_query(&a.common, &a.store, registry, &a.node, |q| {
        let files = match q.stage() {
            "train" | "distill" => q.this()?.files,
            "plan_npf" => q.input("model")?.files,
            other => bail!(
                "`{}` is a `{other}` node: `npf field` takes train, distill or plan_npf nodes",
                q.name()
            ),
        };
        let model = stages::artifacts::load_model(&files)?;
        let eval = PsiEval::new(&model);
        let mut phi = Vec::with_capacity(n);
        let mut grad = Vec::with_capacity(n * if k == 3 { 3 } else { 6 });
        let mut xs = Vec::with_capacity(n);
        for row in pts.chunks(k) {
            let x = [row[0] as f32, row[1] as f32, row[2] as f32];
            xs.push(x);
            if k == 3 {
                let (v, g) = eval.psi_grad(&x);
                phi.push(v);
                grad.extend(g);
            } else {
                let q = Quaternion::new(row[3], row[4], row[5], row[6]);
                if q.norm() < 1e-9 {
                    bail!("{}: a pose has a zero quaternion", a.points.display());
                }
                let rot = rot_f32(&UnitQuaternion::from_quaternion(q));
                let (v, gx, gr) = eval.se3(&x, &rot);
                phi.push(v);
                grad.extend(gx);
                grad.extend(gr);
            }
        }
        std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
        let mut written = vec![
            write_npy(&a.out, "phi.npy", &[n], &phi)?,
            write_npy(&a.out, "grad.npy", &[n, grad.len() / n.max(1)], &grad)?,
        ];
        if files.files.contains_key(stages::artifacts::CLEARANCE_JSON) {
            let head = stages::artifacts::load_clearance(&files)?;
            written.push(write_npy(&a.out, "rho.npy", &[n], &head.values(&xs))?);
        }
        Ok(written)
    })?;
    for w in written {
        println!("{}", w.display());
    }
    Ok(0)
}

fn write_npy(dir: &std::path::Path, name: &str, shape: &[usize], data: &[f32]) -> Result<PathBuf> {
    let p = dir.join(name);
    std::fs::write(&p, geom::io::encode_npy_f32(shape, data)?)
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(p)
}
