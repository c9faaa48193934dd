//! Planning by damped gradient descent on an SE(3) potential (paper Sec. IV-G, docs/method.md §6):
//! EMA-smoothed gradient, momentum, a clipped step that shrinks within 0.2 m and 0.1 m of x*,
//! the quaternion renormalised every step; stops when ‖x − x*‖ < ε_x and the angle to q* is
//! below ε_q (both, so that a near position cannot buy a 10° orientation error, as the paper's
//! d_SE3 < ε did with c = 0.1 m/rad), or reports a stall (d_SE3 = ‖x − x*‖ + c·d_q made no
//! progress over a window) or the iteration cap. The dense path is decimated into
//! waypoints whose linear interpolation stays within a tolerance of it.

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PlanConfig {
    /// Position step per unit gradient (m).
    pub lr: f64,
    /// Rotation step per unit rotation-vector gradient (rad).
    pub rot_lr: f64,
    /// EMA factor of the smoothed gradient.
    pub ema: f64,
    pub momentum: f64,
    /// Largest step (m, degrees) before shrinking.
    pub max_step: f64,
    pub max_rot_step_deg: f64,
    /// Step multipliers within 0.2 m and within 0.1 m of x*.
    pub shrink_02: f64,
    pub shrink_01: f64,
    /// Success: within `eps_pos` (m) of x* and `eps_rot_deg` of q*.
    pub eps_pos: f64,
    pub eps_rot_deg: f64,
    /// c (m/rad) of the progress measure d_SE3 = ‖x − x*‖ + c·d_q.
    pub c: f64,
    pub max_iters: usize,
    /// Stall: best d_SE3 improved by less than `stall_progress` (m), or by less than half once it
    /// is below 2·`stall_progress` (so that the last millimetres and degrees, converging
    /// geometrically, are not cut off), over `stall_window` steps.
    pub stall_window: usize,
    pub stall_progress: f64,
    /// Waypoint decimation tolerances (m, degrees).
    pub waypoint_tol: f64,
    pub waypoint_rot_tol_deg: f64,
}
impl Default for PlanConfig {
    fn default() -> Self {
        PlanConfig {
            lr: 0.01,
            rot_lr: 0.3,
            ema: 0.5,
            momentum: 0.6,
            max_step: 0.01,
            max_rot_step_deg: 2.0,
            shrink_02: 0.6,
            shrink_01: 0.35,
            eps_pos: 0.005,
            eps_rot_deg: 2.0,
            c: 0.1,
            max_iters: 3000,
            stall_window: 200,
            stall_progress: 0.002,
            waypoint_tol: 0.005,
            waypoint_rot_tol_deg: 2.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    Reached,
    Stall,
    MaxIterations,
    /// A sampling planner found no path within its budget.
    NoPath,
}

impl Status {
    /// Why a plan with this status gives no trajectory to execute or audit (None: it has one).
    pub fn refusal(self) -> Option<&'static str> {
        (self == Status::NoPath).then_some("no path: the planner found none within its budget")
    }
}

/// A pose: position and quaternion [w, x, y, z].
pub type Pose = ([f64; 3], [f64; 4]);

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanResult {
    pub status: Status,
    pub iterations: usize,
    pub final_distance: f64,
    pub final_angle_deg: f64,
    pub path: Vec<Pose>,
    pub waypoints: Vec<Pose>,
}

fn q_of(p: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(p[0], p[1], p[2], p[3]))
}
fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// The potential's gradients at a pose: (∇_x φ, ∇_r φ).
pub type GradFn<'a> = dyn Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) + 'a;

/// Descends from `start` to `goal`; `grad(x, R)` returns (∇_x φ, ∇_r φ).
pub fn descend(grad: &GradFn, start: &Pose, goal: &Pose, cfg: &PlanConfig) -> PlanResult {
    let xg = Vector3::from(goal.0);
    let qg = q_of(&goal.1);
    let mut x = Vector3::from(start.0);
    let mut q = q_of(&start.1);
    let (mut gx_s, mut gr_s) = (Vector3::zeros(), Vector3::zeros());
    let (mut vx, mut vr) = (Vector3::zeros(), Vector3::zeros());
    let mut path = vec![(start.0, wxyz(&q))];
    let dse3 =
        |x: &Vector3<f64>, q: &UnitQuaternion<f64>| (x - xg).norm() + cfg.c * q.angle_to(&qg);
    let reached = |x: &Vector3<f64>, q: &UnitQuaternion<f64>| {
        (x - xg).norm() < cfg.eps_pos && q.angle_to(&qg) < cfg.eps_rot_deg.to_radians()
    };
    let mut best = dse3(&x, &q);
    let mut best_at = 0usize;
    let mut status = Status::MaxIterations;
    let mut it = 0;
    while it < cfg.max_iters {
        if reached(&x, &q) {
            status = Status::Reached;
            break;
        }
        let (gx, gr) = grad(&[x.x, x.y, x.z], &q);
        let (gx, gr) = (Vector3::from(gx), Vector3::from(gr));
        if it == 0 {
            gx_s = gx;
            gr_s = gr;
        } else {
            gx_s = gx_s * cfg.ema + gx * (1.0 - cfg.ema);
            gr_s = gr_s * cfg.ema + gr * (1.0 - cfg.ema);
        }
        let dist = (x - xg).norm();
        let shrink = if dist < 0.1 {
            cfg.shrink_01
        } else if dist < 0.2 {
            cfg.shrink_02
        } else {
            1.0
        };
        vx = vx * cfg.momentum - gx_s * cfg.lr;
        vr = vr * cfg.momentum - gr_s * cfg.rot_lr;
        let (mx, mr) = (
            cfg.max_step * shrink,
            cfg.max_rot_step_deg.to_radians() * shrink,
        );
        if vx.norm() > mx {
            vx *= mx / vx.norm();
        }
        if vr.norm() > mr {
            vr *= mr / vr.norm();
        }
        x += vx;
        q = UnitQuaternion::new_normalize(*(UnitQuaternion::from_scaled_axis(vr) * q).quaternion());
        path.push(([x.x, x.y, x.z], wxyz(&q)));
        it += 1;
        let d = dse3(&x, &q);
        if d < best - cfg.stall_progress.min(best / 2.0) {
            best = d;
            best_at = it;
        } else if it - best_at > cfg.stall_window {
            status = Status::Stall;
            break;
        }
    }
    if status == Status::MaxIterations && reached(&x, &q) {
        status = Status::Reached;
    }
    let waypoints = decimate(
        &path,
        cfg.waypoint_tol,
        cfg.waypoint_rot_tol_deg.to_radians(),
    );
    PlanResult {
        status,
        iterations: it,
        final_distance: (x - xg).norm(),
        final_angle_deg: q.angle_to(&qg).to_degrees(),
        path,
        waypoints,
    }
}

/// Greedy decimation: the kept poses' linear interpolation (slerp for orientation) stays within
/// `tol` m and `rot_tol` rad of every dropped pose.
pub fn decimate(path: &[Pose], tol: f64, rot_tol: f64) -> Vec<Pose> {
    if path.len() <= 2 {
        return path.to_vec();
    }
    let ok = |i: usize, j: usize| -> bool {
        let (a, b) = (Vector3::from(path[i].0), Vector3::from(path[j].0));
        let (qa, qb) = (q_of(&path[i].1), q_of(&path[j].1));
        let ab = b - a;
        let l2 = ab.norm_squared();
        (i + 1..j).all(|k| {
            let p = Vector3::from(path[k].0);
            let t = if l2 > 0.0 {
                ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let near = (a + ab * t - p).norm() <= tol;
            let qi = qa.try_slerp(&qb, t, 1e-9).unwrap_or(qa);
            near && qi.angle_to(&q_of(&path[k].1)) <= rot_tol
        })
    };
    let mut out = vec![path[0]];
    let mut i = 0;
    while i < path.len() - 1 {
        let mut j = i + 1;
        while j + 1 < path.len() && ok(i, j + 1) {
            j += 1;
        }
        out.push(path[j]);
        i = j;
    }
    out
}

/// The rotation vector r with q = exp(r) q* (world frame), for the analytic bowl in tests.
pub fn rotation_vector_to(q: &UnitQuaternion<f64>, q_star: &UnitQuaternion<f64>) -> Vector3<f64> {
    let rel = q * q_star.inverse();
    rel.scaled_axis()
}

pub fn unit(v: Vector3<f64>) -> Unit<Vector3<f64>> {
    Unit::new_normalize(v)
}
