//! The whole-arm planner (beyond the paper, which plans the gripper alone): damped descent of
//! the field at the TCP, carried out in the UR10's six joints so that every link and the
//! gripper keep clear of what the images show.
//!
//! Each step takes the gripper planner's task step ([`crate::plan::descend`]'s EMA, momentum,
//! clipping, shrink and turn gate) and maps it to joints by damped least squares through the
//! TCP Jacobian. Then every body point ([`geom::arm_body`]) whose clearance d (its distance to
//! the obstacles less its capsule's radius) is below `margin_m` bounds the step: d may fall at
//! most `approach_m` per step, scaled by (d − `hard_m`)/(`margin_m` − `hard_m`) (a velocity
//! damper), and below `hard_m` it must rise by `push` × the shortfall. The step is projected
//! onto those half-spaces in joint space (cyclic projections), so the arm slides round an
//! obstacle instead of entering it; a 6-joint arm has no null space for a 6-DoF pose, so the
//! TCP gives way and the field brings it back. The table top (z = 0, the robot's mounting
//! plane) bounds every point but those of the shoulder and its housing, which sit on the base.
//!
//! The start's IK branch is chosen against the same geometry: the branches clear at the start,
//! nearest home first; when the first does not reach, the next is tried (up to `branches`),
//! and the plan says which one it took (a retry is a rescue, and recorded).

use geom::arm_body::Posed;
use geom::rrt_joint::{rrt_connect, JointRrtConfig, JointRrtResult};
use geom::scene::Scene;
use geom::ur10::{self, Joints};
use nalgebra::{Matrix6, Point3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::plan::{
    decimate, GradFn, PlanConfig, PlanResult, Pose, Rescues, StallRule, Status, TaskStep,
};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ArmConfig {
    /// Body points at most this far apart along each capsule (m).
    pub spacing_m: f64,
    /// Clearance (m) below which a point's approach is damped.
    pub margin_m: f64,
    /// Clearance (m) below which a point is pushed out.
    pub hard_m: f64,
    /// Largest fall of a point's clearance per step at `margin_m` (m).
    pub approach_m: f64,
    /// Rise per step asked of a point below `hard_m`, per metre of shortfall.
    pub push: f64,
    /// Damping λ of the least-squares map from the TCP step to joints.
    pub damping: f64,
    /// Largest change of any joint per step (rad).
    pub max_joint_step: f64,
    /// IK branches of the start tried, at most.
    pub branches: usize,
    /// When no branch's descent reaches: RRT-Connect in joint space on the same geometry from
    /// the first clear start branch to every clear goal solution (a rescue, recorded in the
    /// plan; None: no fallback, the field alone).
    pub fallback: Option<JointRrtConfig>,
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig {
            spacing_m: 0.04,
            margin_m: 0.05,
            // The visual hull holds the obstacles (carved with a pixel's dilation) and the
            // capsules hold the links' meshes: touching the hull is no contact.
            hard_m: 0.0,
            approach_m: 0.005,
            push: 0.5,
            damping: 0.02,
            max_joint_step: 0.03,
            branches: 8,
            fallback: Some(JointRrtConfig::default()),
        }
    }
}

impl ArmConfig {
    /// Ranges serde cannot check.
    pub fn validate(&self) -> anyhow::Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.spacing_m)
            && pos(self.margin_m)
            && self.hard_m.is_finite()
            && self.hard_m >= 0.0
            && self.hard_m < self.margin_m)
        {
            anyhow::bail!(
                "arm: spacing_m and margin_m must be positive and 0 ≤ hard_m < margin_m (spacing_m {}, margin_m {}, hard_m {})",
                self.spacing_m,
                self.margin_m,
                self.hard_m
            );
        }
        if !(pos(self.approach_m)
            && pos(self.push)
            && pos(self.damping)
            && pos(self.max_joint_step))
        {
            anyhow::bail!(
                "arm: approach_m, push, damping and max_joint_step must be finite and positive (got {}, {}, {}, {})",
                self.approach_m,
                self.push,
                self.damping,
                self.max_joint_step
            );
        }
        if self.branches == 0 {
            anyhow::bail!("arm: branches must be at least 1");
        }
        match &self.fallback {
            Some(f) => f.validate(),
            None => Ok(()),
        }
    }
}

/// Signed distance (m) from a point to the obstacles and its gradient.
pub type DistanceFn<'a> = dyn Fn(&Point3<f64>) -> (f64, Vector3<f64>) + 'a;

/// A whole-arm plan: the TCP's path and the joints that carry it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmPlan {
    /// The TCP's plan: `path` the TCP at every joint state; `iterations` the steps of every
    /// descent, those of the branches tried before included.
    pub plan: PlanResult,
    /// Every joint state, the start's branch first.
    pub joints: Vec<Joints>,
    /// Which start branch: its rank among the clear ones, nearest home first (0: the first
    /// choice; more: a retry after the earlier ones failed to reach).
    pub branch_rank: usize,
    /// Branches clear at the start and at the goal (by the plan-time geometry).
    pub branches_clear: usize,
    /// The smallest body clearance along the plan by the plan-time geometry (m).
    pub min_clearance_m: f64,
    /// Every branch tried, in order: how its descent ended.
    pub attempts: Vec<Attempt>,
    /// Whether the joints are the fallback's (no descent reached), and its search.
    pub fallback: Option<Fallback>,
}

/// The fallback's search, when it ran.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Fallback {
    /// Whether it found a path (the plan's joints are then its path).
    pub found: bool,
    /// Why it drew no sample, when it did not (no goal configuration free, or the start's not
    /// free): no budget would have found a path then.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unsearched: Option<geom::rrt_joint::Unsearched>,
    pub iterations: usize,
    pub nodes: usize,
    pub checks: usize,
}

impl Fallback {
    /// The record of a joint-space search (its path, if any, goes elsewhere).
    pub fn of(r: &JointRrtResult) -> Fallback {
        Fallback {
            found: r.path.is_some(),
            unsearched: r.unsearched,
            iterations: r.iterations,
            nodes: r.nodes,
            checks: r.checks,
        }
    }
}

/// How one branch's descent ended.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Attempt {
    pub status: Status,
    pub iterations: usize,
    pub final_distance: f64,
    pub final_angle_deg: f64,
    pub min_clearance_m: f64,
}

/// The smallest clearance of the body at `posed` (m), links and gripper against `dist` and
/// (those held off it) the table top.
pub fn body_clearance(posed: &Posed, dist: &DistanceFn, cfg: &ArmConfig) -> f64 {
    lowest(constraints(posed, dist, cfg))
}

/// The smallest of the clearances.
fn lowest(bounds: impl IntoIterator<Item = (f64, Vector6<f64>)>) -> f64 {
    bounds
        .into_iter()
        .map(|(d, _)| d)
        .fold(f64::INFINITY, f64::min)
}

/// Each body point's clearances and their gradients in joint space: one against the obstacles,
/// one against the table top (those [`geom::arm_body::LinkCapsule::table`] holds off it).
fn constraints<'a>(
    posed: &'a Posed,
    dist: &'a DistanceFn<'a>,
    cfg: &ArmConfig,
) -> impl Iterator<Item = (f64, Vector6<f64>)> + 'a {
    let points = posed.body_points(cfg.spacing_m);
    points.into_iter().flat_map(move |b| {
        let row = |n: &Vector3<f64>| Vector6::from_fn(|j, _| n.dot(&b.jac[j]));
        let (d, n) = dist(&b.p);
        // The shoulder and its housing sit on the base at a fixed height (`table` false).
        let table = b.table.then(|| (b.p.z - b.radius, row(&Vector3::z())));
        std::iter::once((d - b.radius, row(&n))).chain(table)
    })
}

/// How far inside its limit (rad) every joint stays.
const LIMIT_MARGIN: f64 = 0.05;

/// The joint step nearest `dq` under the body's clearances at joints `q` (`bounds`, as
/// [`constraints`] gives them) and the joint limits.
fn bounded_step(
    bounds: &[(f64, Vector6<f64>)],
    q: &Joints,
    cfg: &ArmConfig,
    dq: Vector6<f64>,
) -> Vector6<f64> {
    let limit = ur10::JOINT_LIMIT - LIMIT_MARGIN;
    let limits = (0..6).flat_map(|j| {
        let e = Vector6::from_fn(|r, _| if r == j { 1.0 } else { 0.0 });
        // q_j + dq_j ≤ limit and q_j + dq_j ≥ −limit, as a · dq ≥ b.
        [(-e, q[j] - limit), (e, -limit - q[j])]
    });
    let rows: Vec<(Vector6<f64>, f64)> = bounds
        .iter()
        .copied()
        .filter(|(d, a)| *d < cfg.margin_m && a.norm_squared() > 1e-12)
        .map(|(d, a)| {
            let b = if d < cfg.hard_m {
                cfg.push * (cfg.hard_m - d)
            } else {
                -cfg.approach_m * (d - cfg.hard_m) / (cfg.margin_m - cfg.hard_m)
            };
            (a, b)
        })
        .chain(limits)
        .collect();
    let mut dq = dq;
    for _ in 0..20 {
        let mut moved = false;
        for (a, b) in &rows {
            let s = a.dot(&dq);
            if s < *b - 1e-12 {
                dq += a * ((b - s) / a.norm_squared());
                moved = true;
            }
        }
        if !moved {
            break;
        }
    }
    let big = dq.amax();
    if big > cfg.max_joint_step {
        dq *= cfg.max_joint_step / big;
    }
    dq
}

/// Damped least squares: the joint rates that best give the TCP twist `v`.
fn dls(jac: &Matrix6<f64>, v: &Vector6<f64>, lambda: f64) -> Vector6<f64> {
    let jjt = jac * jac.transpose() + Matrix6::identity() * (lambda * lambda);
    match jjt.cholesky() {
        Some(c) => jac.transpose() * c.solve(v),
        None => Vector6::zeros(),
    }
}

fn pose_of(posed: &Posed) -> Pose {
    let t = posed.tcp.translation.vector;
    let r = posed.tcp.rotation;
    ([t.x, t.y, t.z], [r.w, r.i, r.j, r.k])
}

/// One descent from the joint state `q0` to the TCP pose `goal`.
pub fn descend_arm(
    scene: &Scene,
    grad: &GradFn,
    dist: &DistanceFn,
    q0: &Joints,
    goal: &Pose,
    cfg: &PlanConfig,
    arm: &ArmConfig,
) -> ArmPlan {
    let xg = Vector3::from(goal.0);
    let qg = crate::plan::q_of(&goal.1);
    let dse3 =
        |x: &Vector3<f64>, q: &UnitQuaternion<f64>| (x - xg).norm() + cfg.c * q.angle_to(&qg);
    let reached = |x: &Vector3<f64>, q: &UnitQuaternion<f64>| {
        (x - xg).norm() < cfg.eps_pos && q.angle_to(&qg) < cfg.eps_rot_deg.to_radians()
    };
    let mut q = *q0;
    let mut posed = Posed::new(scene, &q);
    let mut joints = vec![q];
    let mut path = vec![pose_of(&posed)];
    // The body's clearances at the current pose: once a pose, for the step and the record.
    let mut bounds: Vec<(f64, Vector6<f64>)> = constraints(&posed, dist, arm).collect();
    let mut min_clearance = lowest(bounds.iter().copied());
    let mut step = TaskStep::default();
    let mut stall = StallRule::new(dse3(&posed.tcp.translation.vector, &posed.tcp.rotation));
    let mut status = Status::MaxIterations;
    let mut it = 0;
    while it < cfg.max_iters {
        let x = posed.tcp.translation.vector;
        let rot = posed.tcp.rotation;
        if reached(&x, &rot) {
            status = Status::Reached;
            break;
        }
        let (gx, gr) = grad(&[x.x, x.y, x.z], &rot);
        let (vx, vr) = step.next(cfg, gx, gr, (x - xg).norm());
        let twist = Vector6::new(vx.x, vx.y, vx.z, vr.x, vr.y, vr.z);
        let dq = dls(&posed.tcp_jacobian(), &twist, arm.damping);
        let dq = bounded_step(&bounds, &q, arm, dq);
        for j in 0..6 {
            q[j] += dq[j];
        }
        posed = Posed::new(scene, &q);
        joints.push(q);
        path.push(pose_of(&posed));
        bounds = constraints(&posed, dist, arm).collect();
        min_clearance = min_clearance.min(lowest(bounds.iter().copied()));
        it += 1;
        if stall.stalled(
            cfg,
            dse3(&posed.tcp.translation.vector, &posed.tcp.rotation),
            it,
        ) {
            status = Status::Stall;
            break;
        }
    }
    if status == Status::MaxIterations
        && reached(&posed.tcp.translation.vector, &posed.tcp.rotation)
    {
        status = Status::Reached;
    }
    let outcome = Outcome {
        status,
        iterations: it,
        rescues: Rescues {
            gated_steps: step.gated,
            ..Rescues::default()
        },
    };
    arm_plan_of(outcome, joints, path, &posed.tcp, goal, cfg, min_clearance)
}

/// How a joint path came about: its status, iterations and rescues.
struct Outcome {
    status: Status,
    iterations: usize,
    rescues: Rescues,
}

/// The plan of joint path `joints` (TCP poses `path`, the last at `end`) towards `goal`: its
/// final errors, its decimated waypoints and the body's smallest clearance along it.
fn arm_plan_of(
    outcome: Outcome,
    joints: Vec<Joints>,
    path: Vec<Pose>,
    end: &nalgebra::Isometry3<f64>,
    goal: &Pose,
    cfg: &PlanConfig,
    min_clearance: f64,
) -> ArmPlan {
    let xg = Vector3::from(goal.0);
    let qg = crate::plan::q_of(&goal.1);
    ArmPlan {
        plan: PlanResult {
            status: outcome.status,
            iterations: outcome.iterations,
            final_distance: (end.translation.vector - xg).norm(),
            final_angle_deg: end.rotation.angle_to(&qg).to_degrees(),
            waypoints: decimate(
                &path,
                cfg.waypoint_tol,
                cfg.waypoint_rot_tol_deg.to_radians(),
            ),
            path,
            rescues: outcome.rescues,
        },
        joints,
        branch_rank: 0,
        branches_clear: 0,
        min_clearance_m: min_clearance,
        attempts: vec![],
        fallback: None,
    }
}

/// A reached plan of a joint path that ends at the goal (a sampling planner's): the TCP at
/// each state, decimated waypoints, the body's clearance along it.
pub fn plan_of_joints(
    scene: &Scene,
    dist: &DistanceFn,
    joints: Vec<Joints>,
    goal: &Pose,
    cfg: &PlanConfig,
    arm: &ArmConfig,
) -> ArmPlan {
    let posed: Vec<Posed> = joints.iter().map(|q| Posed::new(scene, q)).collect();
    let path: Vec<Pose> = posed.iter().map(pose_of).collect();
    let end = &posed.last().expect("a path has its start").tcp;
    let min_clearance = posed
        .iter()
        .map(|p| body_clearance(p, dist, arm))
        .fold(f64::INFINITY, f64::min);
    let outcome = Outcome {
        status: Status::Reached,
        iterations: 0,
        rescues: Rescues::default(),
    };
    arm_plan_of(outcome, joints, path, end, goal, cfg, min_clearance)
}

/// The IK solutions of a TCP pose within the joint limits (less [`LIMIT_MARGIN`]), each
/// unwrapped nearest `seed`.
pub fn solutions(scene: &Scene, pose: &Pose, seed: &Joints) -> Vec<Joints> {
    let tcp = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::from(Vector3::from(pose.0)),
        crate::plan::q_of(&pose.1),
    );
    let flange = geom::arm::flange_in_base(scene, &tcp);
    ur10::ik(&flange, seed[5])
        .iter()
        .map(|s| ur10::unwrap_near(s, seed))
        .filter(|q| {
            q.iter()
                .all(|v| v.abs() <= ur10::JOINT_LIMIT - LIMIT_MARGIN)
        })
        .collect()
}

/// The start's IK branches to plan from, best first, and how many are clear at both ends. A
/// branch is clear at the start when its body clears `hard_m` by `dist`, and at the goal when
/// the goal's solution on the same branch ([`ur10::branch`]) does: a descent keeps its branch,
/// so a branch whose arm at the goal would lie on an obstacle cannot end there. Order: clear at
/// both ends, then at the start alone, each nearest home first; then the rest, clearest first.
pub fn start_branches(
    scene: &Scene,
    dist: &DistanceFn,
    start: &Pose,
    goal: &Pose,
    arm: &ArmConfig,
) -> (Vec<Joints>, usize) {
    let clearance = |q: &Joints| body_clearance(&Posed::new(scene, q), dist, arm);
    let mut scored: Vec<(Joints, u8, f64)> = solutions(scene, start, &ur10::HOME)
        .into_iter()
        .map(|q| {
            let at_start = clearance(&q);
            let at_goal = solutions(scene, goal, &q)
                .into_iter()
                .find(|g| ur10::branch(g) == ur10::branch(&q))
                .map_or(f64::NEG_INFINITY, |g| clearance(&g));
            let class = match (at_start >= arm.hard_m, at_goal >= arm.hard_m) {
                (true, true) => 0,
                (true, false) => 1,
                _ => 2,
            };
            (q, class, at_start)
        })
        .collect();
    let clear = scored.iter().filter(|s| s.1 == 0).count();
    scored.sort_by(|a, b| {
        a.1.cmp(&b.1).then_with(|| {
            if a.1 < 2 {
                ur10::squared_distance(&a.0, &ur10::HOME)
                    .total_cmp(&ur10::squared_distance(&b.0, &ur10::HOME))
            } else {
                b.2.total_cmp(&a.2)
            }
        })
    });
    (scored.into_iter().map(|s| s.0).collect(), clear)
}

/// Plans from the start pose: [`descend_arm`] from each start branch in [`start_branches`]'s
/// order until one reaches (at most `arm.branches`); none reaching, the fallback's path when
/// it finds one (seeded by `seed`), else the plan that ended nearest the goal (by d_SE3). None
/// when the start has no IK solution within the limits.
pub fn plan_arm(
    scene: &Scene,
    grad: &GradFn,
    dist: &DistanceFn,
    start: &Pose,
    goal: &Pose,
    cfg: &PlanConfig,
    arm: &ArmConfig,
    seed: u64,
) -> Option<ArmPlan> {
    let (branches, clear) = start_branches(scene, dist, start, goal, arm);
    let mut best: Option<ArmPlan> = None;
    let mut total_iterations = 0;
    let mut attempts = Vec::new();
    for (rank, q0) in branches.iter().take(arm.branches).enumerate() {
        let mut plan = descend_arm(scene, grad, dist, q0, goal, cfg, arm);
        plan.branch_rank = rank;
        plan.branches_clear = clear;
        total_iterations += plan.plan.iterations;
        attempts.push(Attempt {
            status: plan.plan.status,
            iterations: plan.plan.iterations,
            final_distance: plan.plan.final_distance,
            final_angle_deg: plan.plan.final_angle_deg,
            min_clearance_m: plan.min_clearance_m,
        });
        // Reached, and clear all the way by the plan-time geometry.
        let done = plan.plan.status == Status::Reached && plan.min_clearance_m >= 0.0;
        let score =
            |p: &ArmPlan| p.plan.final_distance + cfg.c * p.plan.final_angle_deg.to_radians();
        if best
            .as_ref()
            .is_none_or(|b| done || score(&plan) < score(b))
        {
            best = Some(plan);
        }
        if done {
            break;
        }
    }
    let mut plan = best?;
    plan.plan.iterations = total_iterations;
    plan.attempts = attempts;
    let reached = plan.plan.status == Status::Reached && plan.min_clearance_m >= 0.0;
    if let (false, Some(rrt), Some(q0)) = (reached, &arm.fallback, branches.first()) {
        let free = |q: &Joints| body_clearance(&Posed::new(scene, q), dist, arm) >= arm.hard_m;
        let goals = solutions(scene, goal, q0);
        let r = rrt_connect(&free, q0, &goals, rrt, seed);
        plan.fallback = Some(Fallback::of(&r));
        if let Some(joints) = r.path {
            let found = plan_of_joints(scene, dist, joints, goal, cfg, arm);
            plan.plan = PlanResult {
                iterations: plan.plan.iterations,
                ..found.plan
            };
            plan.joints = found.joints;
            plan.min_clearance_m = found.min_clearance_m;
            plan.branch_rank = 0;
        }
    }
    Some(plan)
}
