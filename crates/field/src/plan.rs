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
    /// Momentum: the share of the last step carried into the next.
    pub momentum: f64,
    /// Largest position step (m) before shrinking.
    pub max_step: f64,
    /// Largest rotation step (degrees) before shrinking.
    pub max_rot_step_deg: f64,
    /// Step multiplier within 0.2 m of x*.
    pub shrink_02: f64,
    /// Step multiplier within 0.1 m of x*.
    pub shrink_01: f64,
    /// Success: within `eps_pos` (m) of x* and `eps_rot_deg` of q*.
    pub eps_pos: f64,
    /// Success: within this angle (degrees) of q* (and `eps_pos` of x*).
    pub eps_rot_deg: f64,
    /// c (m/rad) of the progress measure d_SE3 = ‖x − x*‖ + c·d_q.
    pub c: f64,
    /// Steps before a descent ends as `max_iterations`.
    pub max_iters: usize,
    /// Stall: best d_SE3 improved by less than `stall_progress` (m), or by less than half once it
    /// is below 2·`stall_progress` (so that the last millimetres and degrees, converging
    /// geometrically, are not cut off), over `stall_window` steps.
    pub stall_window: usize,
    /// The least progress of d_SE3 (m) over `stall_window` steps that is not a stall.
    pub stall_progress: f64,
    /// Waypoint decimation: the largest position deviation (m) a dropped pose may have.
    pub waypoint_tol: f64,
    /// Waypoint decimation: the largest orientation deviation (degrees) a dropped pose may have.
    pub waypoint_rot_tol_deg: f64,
    /// Turn only within this distance (m) of x* (beyond the paper, off when absent): far from
    /// the goal the gripper's orientation decides nothing (D treats it as a sphere), and there
    /// ψ's curvature beside obstacles torques it round (wall's stalled plans ended 80–98° from
    /// q*).
    pub turn_within_m: Option<f64>,
    /// How a step longer than `max_step` or `max_rot_step_deg` is shortened ([`StepClip`]).
    pub clip: StepClip,
}

/// How the damped step is clipped to `max_step` (m) and `max_rot_step_deg`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum StepClip {
    /// The translation and the rotation each to its own bound: where the field is steeper than
    /// the position rate allows (s₀ ≈ 10 per metre against a bound reached at 1), the
    /// translation is cut and the rotation is not, so the step turns the gripper far more per
    /// metre than −∇φ does (at ‖∇_r φ‖ = 0.07, with momentum, 2° a centimetre against 0.12°),
    /// and descents far from x* tumble to its half turn (bridge, fence: study `clip`).
    Each,
    /// Both by one factor, the largest that keeps each within its bound: the step stays along
    /// the damped −∇φ. The paper says only "clipped".
    #[default]
    Together,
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
            turn_within_m: None,
            clip: StepClip::Together,
        }
    }
}

impl PlanConfig {
    /// Ranges serde cannot check: every field, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        use geom::checks::{at_least, non_negative, positive, require};
        let check = |ok: bool, name: &str, rule: &str, v: f64| {
            require(ok, &format!("planner.{name}"), rule, v)
        };
        for (name, v) in [
            ("lr", self.lr),
            ("rot_lr", self.rot_lr),
            ("max_step", self.max_step),
            ("max_rot_step_deg", self.max_rot_step_deg),
            ("eps_pos", self.eps_pos),
            ("waypoint_tol", self.waypoint_tol),
            ("waypoint_rot_tol_deg", self.waypoint_rot_tol_deg),
        ] {
            positive(&format!("planner.{name}"), v)?;
        }
        for (name, v) in [("ema", self.ema), ("momentum", self.momentum)] {
            check((0.0..1.0).contains(&v), name, "in [0, 1)", v)?;
        }
        for (name, v) in [("shrink_02", self.shrink_02), ("shrink_01", self.shrink_01)] {
            check(v > 0.0 && v <= 1.0, name, "in (0, 1]", v)?;
        }
        // Infinite is allowed: success by position alone (a position-only field).
        let r = self.eps_rot_deg;
        check(r > 0.0, "eps_rot_deg", "positive", r)?;
        for (name, v) in [("c", self.c), ("stall_progress", self.stall_progress)] {
            non_negative(&format!("planner.{name}"), v)?;
        }
        for (name, v) in [
            ("max_iters", self.max_iters),
            ("stall_window", self.stall_window),
        ] {
            at_least(&format!("planner.{name}"), v, 1)?;
        }
        if let Some(r) = self.turn_within_m {
            positive("planner.turn_within_m", r)?;
        }
        Ok(())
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
    /// A sampling planner did not search: its start is not clear of the geometry.
    StartNotClear,
    /// A sampling planner did not search: no goal configuration is clear of the geometry.
    NoClearGoal,
    /// The start pose has no configuration within the joint limits to plan from.
    NoStartConfiguration,
}

impl Status {
    /// Why a plan with this status gives no trajectory to execute or audit (None: it has one).
    pub fn refusal(self) -> Option<&'static str> {
        match self {
            Status::Reached | Status::Stall | Status::MaxIterations => None,
            Status::NoPath => Some("no path: the planner found none within its budget"),
            Status::StartNotClear => {
                Some("no path: the start is not clear of the planner's geometry (nothing searched)")
            }
            Status::NoClearGoal => Some(
                "no path: no goal configuration is clear of the planner's geometry (nothing searched)",
            ),
            Status::NoStartConfiguration => {
                Some("no path: the start pose has no configuration within the joint limits")
            }
        }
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
    /// What the planner's heuristics beyond plain descent did (absent: nothing).
    #[serde(default, skip_serializing_if = "Rescues::is_empty")]
    pub rescues: Rescues,
}

/// What acted on a descent beyond the paper's plain damped descent, so that a result the field
/// reached alone and one a heuristic saved are told apart.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Rescues {
    /// Escapes from stalls, in order ([`EscapeConfig`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub escapes: Vec<EscapeTaken>,
    /// Steps whose turn the gate held back (`PlanConfig::turn_within_m`).
    #[serde(skip_serializing_if = "is_zero")]
    pub gated_steps: usize,
    /// Steps whose ∇ₓφ the clearance guard changed ([`GuardConfig`]).
    #[serde(skip_serializing_if = "is_zero")]
    pub guarded_steps: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Rescues {
    pub fn is_empty(&self) -> bool {
        *self == Rescues::default()
    }
}

/// One escape: what it was, where, and the φ it left, crossed and reached.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EscapeTaken {
    pub kind: EscapeKind,
    /// Descent steps before it (over every descent so far).
    pub after_iterations: usize,
    /// Where the descent stalled, and its distance (m) and angle (°) to the goal there.
    pub at: Pose,
    pub to_goal_m: f64,
    pub to_goal_deg: f64,
    pub phi_from: f64,
    pub phi_to: f64,
    /// The largest φ along the jump less `phi_from` (≤ `EscapeConfig::max_rise`).
    pub rise: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EscapeKind {
    /// A straight jump of this length (m).
    Jump { m: f64 },
    /// A turn about a tool axis by this angle (degrees).
    Turn { deg: f64 },
}

impl PlanResult {
    /// No path from `start` after `iterations`: a path of the start alone, its errors to `goal`.
    pub fn no_path(start: &Pose, goal: &Pose, iterations: usize) -> PlanResult {
        PlanResult::without_path(Status::NoPath, start, goal, iterations)
    }

    /// A plan without a path, for why (`status`, one with a refusal): the start alone, its errors
    /// to `goal`.
    pub fn without_path(
        status: Status,
        start: &Pose,
        goal: &Pose,
        iterations: usize,
    ) -> PlanResult {
        debug_assert!(status.refusal().is_some(), "{status:?} has a trajectory");
        PlanResult {
            status,
            iterations,
            final_distance: (Vector3::from(start.0) - Vector3::from(goal.0)).norm(),
            final_angle_deg: q_of(&start.1).angle_to(&q_of(&goal.1)).to_degrees(),
            path: vec![*start],
            waypoints: vec![*start],
            rescues: Rescues::default(),
        }
    }

    /// Where the first descent stalled, as (distance m, angle °) to the goal: at the first
    /// escape, or at the end when none was taken; None when it did not stall.
    pub fn first_stall(&self) -> Option<(f64, f64)> {
        match self.rescues.escapes.first() {
            Some(e) => Some((e.to_goal_m, e.to_goal_deg)),
            None => (self.status == Status::Stall)
                .then_some((self.final_distance, self.final_angle_deg)),
        }
    }
}

pub(crate) fn q_of(p: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(p[0], p[1], p[2], p[3]))
}
fn wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// The potential's gradients at a pose: (∇_x φ, ∇_r φ).
pub type GradFn<'a> = dyn Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) + 'a;

/// The damped step at the TCP: the EMA of the gradient, momentum, the turn gate, and the
/// clipped step that shrinks within 0.2 m and 0.1 m of x*; the same for the gripper planner
/// and the whole-arm one.
#[derive(Debug, Default)]
pub(crate) struct TaskStep {
    steps: usize,
    /// Steps whose turn the gate held back.
    pub(crate) gated: usize,
    gx_s: Vector3<f64>,
    gr_s: Vector3<f64>,
    vx: Vector3<f64>,
    vr: Vector3<f64>,
}

impl TaskStep {
    /// The next translation (m) and rotation vector (rad, world frame) for the gradients
    /// (∇_x φ, ∇_r φ) at a pose `to_goal` metres from x*.
    pub(crate) fn next(
        &mut self,
        cfg: &PlanConfig,
        gx: [f64; 3],
        gr: [f64; 3],
        to_goal: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (gx, gr) = (Vector3::from(gx), Vector3::from(gr));
        if self.steps == 0 {
            self.gx_s = gx;
            self.gr_s = gr;
        } else {
            self.gx_s = self.gx_s * cfg.ema + gx * (1.0 - cfg.ema);
            self.gr_s = self.gr_s * cfg.ema + gr * (1.0 - cfg.ema);
        }
        self.steps += 1;
        let shrink = if to_goal < 0.1 {
            cfg.shrink_01
        } else if to_goal < 0.2 {
            cfg.shrink_02
        } else {
            1.0
        };
        self.vx = self.vx * cfg.momentum - self.gx_s * cfg.lr;
        self.vr = if cfg.turn_within_m.is_some_and(|r| to_goal > r) {
            self.gated += 1;
            Vector3::zeros()
        } else {
            self.vr * cfg.momentum - self.gr_s * cfg.rot_lr
        };
        let (mx, mr) = (
            cfg.max_step * shrink,
            cfg.max_rot_step_deg.to_radians() * shrink,
        );
        let (fx, fr) = (
            (mx / self.vx.norm()).min(1.0),
            (mr / self.vr.norm()).min(1.0),
        );
        let (fx, fr) = match cfg.clip {
            StepClip::Each => (fx, fr),
            StepClip::Together => (fx.min(fr), fx.min(fr)),
        };
        self.vx *= fx;
        self.vr *= fr;
        (self.vx, self.vr)
    }
}

/// The stall rule: the best d_SE3 so far improved by less than `stall_progress` (or half, once
/// below twice that) over `stall_window` steps.
pub(crate) struct StallRule {
    best: f64,
    best_at: usize,
}

impl StallRule {
    pub(crate) fn new(at_start: f64) -> StallRule {
        StallRule {
            best: at_start,
            best_at: 0,
        }
    }

    /// Whether d_SE3 `d` after step `it` ends the descent as a stall.
    pub(crate) fn stalled(&mut self, cfg: &PlanConfig, d: f64, it: usize) -> bool {
        if d < self.best - cfg.stall_progress.min(self.best / 2.0) {
            self.best = d;
            self.best_at = it;
            false
        } else {
            it - self.best_at > cfg.stall_window
        }
    }
}

/// Descends from `start` to `goal`; `grad(x, R)` returns (∇_x φ, ∇_r φ).
pub fn descend(grad: &GradFn, start: &Pose, goal: &Pose, cfg: &PlanConfig) -> PlanResult {
    let xg = Vector3::from(goal.0);
    let qg = q_of(&goal.1);
    let mut x = Vector3::from(start.0);
    let mut q = q_of(&start.1);
    let mut step = TaskStep::default();
    let mut path = vec![(start.0, wxyz(&q))];
    let dse3 =
        |x: &Vector3<f64>, q: &UnitQuaternion<f64>| (x - xg).norm() + cfg.c * q.angle_to(&qg);
    let reached = |x: &Vector3<f64>, q: &UnitQuaternion<f64>| {
        (x - xg).norm() < cfg.eps_pos && q.angle_to(&qg) < cfg.eps_rot_deg.to_radians()
    };
    let mut stall = StallRule::new(dse3(&x, &q));
    let mut status = Status::MaxIterations;
    let mut it = 0;
    while it < cfg.max_iters {
        if reached(&x, &q) {
            status = Status::Reached;
            break;
        }
        let (gx, gr) = grad(&[x.x, x.y, x.z], &q);
        let (vx, vr) = step.next(cfg, gx, gr, (x - xg).norm());
        x += vx;
        q = UnitQuaternion::new_normalize(*(UnitQuaternion::from_scaled_axis(vr) * q).quaternion());
        path.push(([x.x, x.y, x.z], wxyz(&q)));
        it += 1;
        if stall.stalled(cfg, dse3(&x, &q), it) {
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
        rescues: Rescues {
            gated_steps: step.gated,
            ..Rescues::default()
        },
    }
}

/// The clearance guard (beyond the paper; off unless `plan_npf.guard` is set): where the
/// field's clearance head ρ̂ (a learned function of the TCP position, 1 at the inflated hull)
/// reads above `above`, and the gripper is at least `outside_m` from x*, the part of ∇ₓφ by
/// which descent would climb ρ̂ is removed, so that the step slides along the margin instead
/// of cutting into it. A distilled φ smooths a thin ridge of D′ away and leads through a box
/// (narrow's starts beyond a box went through it at 7 cm above the table, the same starts for
/// every distillation seed); ρ̂ is fitted to the blocked voxels alone and keeps the box. Near
/// x*, which may lie in the margin (narrow's grasp is 1.5 cm from it), the guard is off.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GuardConfig {
    /// ρ̂ above which a step may not climb it.
    pub above: f64,
    /// The guard is off within this distance (m) of x*.
    pub outside_m: f64,
}

impl GuardConfig {
    /// Ranges serde cannot check.
    pub fn validate(&self) -> anyhow::Result<()> {
        if !(self.above > 0.0
            && self.above < 1.0
            && self.outside_m.is_finite()
            && self.outside_m >= 0.0)
        {
            anyhow::bail!(
                "guard: above must be in (0, 1) and outside_m finite and non-negative, got {} and {}",
                self.above,
                self.outside_m
            );
        }
        Ok(())
    }

    /// `gx` (∇ₓφ) guarded at a position where ρ̂ is `rho` with gradient `grad_rho`, `to_goal`
    /// (m) from x*.
    pub fn apply(&self, gx: [f64; 3], rho: f64, grad_rho: [f64; 3], to_goal: f64) -> [f64; 3] {
        let n2: f64 = grad_rho.iter().map(|v| v * v).sum();
        if rho <= self.above || to_goal < self.outside_m || n2 < 1e-12 {
            return gx;
        }
        // Descent moves along −gx: it climbs ρ̂ when gx · ∇ρ̂ < 0.
        let dot: f64 = (0..3).map(|j| gx[j] * grad_rho[j]).sum();
        if dot >= 0.0 {
            return gx;
        }
        [0, 1, 2].map(|j| gx[j] - dot / n2 * grad_rho[j])
    }
}

/// Escapes from a stall (beyond the paper): a field distilled from D is only a fit of it, and
/// where it has a spurious minimum (above a narrow shaft, behind a thin wall) plain descent
/// orbits it until the stall rule stops it. On a stall the planner tries, in a fixed order,
/// straight jumps of each length in `radii` along the 26 lattice directions and turns of each
/// angle in `turns_deg` about each tool axis, both signs; it takes the candidate with the
/// lowest φ that is below every φ the plan has stopped at so far (so it cannot cycle) and
/// along whose jump φ never rises more than `max_rise` above the stall's φ at any
/// `check_step` (so it crosses no ridge of φ: where D′ rises into an obstacle, the field
/// does too), then descends again. The field alone decides, as for descent; `tries` 0 is the
/// paper's plain descent.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EscapeConfig {
    /// Escapes a plan may take (0: the paper's plain descent, no escape).
    pub tries: usize,
    /// Lengths (m) of the straight jumps tried along the 26 lattice directions.
    pub radii: Vec<f64>,
    /// Angles (degrees) of the turns tried about each tool axis, both signs.
    pub turns_deg: Vec<f64>,
    /// The most φ may rise above the stall's φ along a jump.
    pub max_rise: f64,
    /// Spacing (m) at which φ is checked along a jump.
    pub check_step: f64,
}
impl Default for EscapeConfig {
    fn default() -> Self {
        EscapeConfig {
            tries: 3,
            radii: vec![0.05, 0.1, 0.15, 0.2, 0.3],
            turns_deg: vec![5.0, 10.0, 20.0],
            max_rise: 0.01,
            check_step: 0.01,
        }
    }
}
impl EscapeConfig {
    /// Ranges serde cannot check.
    pub fn validate(&self) -> anyhow::Result<()> {
        let positive = |v: &f64| v.is_finite() && *v > 0.0;
        if !(self.radii.iter().all(positive) && self.turns_deg.iter().all(positive)) {
            anyhow::bail!(
                "escape: radii and turns_deg must be finite and positive, got {:?} and {:?}",
                self.radii,
                self.turns_deg
            );
        }
        if !(positive(&self.check_step) && self.max_rise.is_finite() && self.max_rise >= 0.0) {
            anyhow::bail!(
                "escape: check_step must be finite and positive and max_rise finite and non-negative (check_step {}, max_rise {})",
                self.check_step,
                self.max_rise
            );
        }
        Ok(())
    }
}

/// φ at a pose.
pub type ValueFn<'a> = dyn Fn(&[f64; 3], &UnitQuaternion<f64>) -> f64 + 'a;

/// [`descend`], and on each stall an escape ([`EscapeConfig`]) and a new descent from where it
/// lands, up to `esc.tries` times; the path is every descent and jump in order.
pub fn descend_with_escapes(
    grad: &GradFn,
    value: &ValueFn,
    start: &Pose,
    goal: &Pose,
    cfg: &PlanConfig,
    esc: &EscapeConfig,
) -> PlanResult {
    let mut result = descend(grad, start, goal, cfg);
    if esc.tries == 0 || result.status != Status::Stall {
        return result;
    }
    let mut lowest = f64::INFINITY;
    for _ in 0..esc.tries {
        if result.status != Status::Stall {
            break;
        }
        let end = *result.path.last().expect("a path has its start");
        let at_end = value(&end.0, &q_of(&end.1));
        lowest = lowest.min(at_end);
        let Some((jump, mut taken)) = escape(value, &end, at_end, lowest, esc) else {
            break;
        };
        taken.after_iterations = result.iterations;
        taken.to_goal_m = result.final_distance;
        taken.to_goal_deg = result.final_angle_deg;
        result.rescues.escapes.push(taken);
        let next = descend(grad, jump.last().expect("a jump has an end"), goal, cfg);
        result
            .path
            .extend(jump.iter().chain(&next.path[1..]).copied());
        result.iterations += next.iterations;
        result.status = next.status;
        result.final_distance = next.final_distance;
        result.final_angle_deg = next.final_angle_deg;
        result.rescues.gated_steps += next.rescues.gated_steps;
    }
    result.waypoints = decimate(
        &result.path,
        cfg.waypoint_tol,
        cfg.waypoint_rot_tol_deg.to_radians(),
    );
    result
}

/// The escape from `from` (where φ is `at_from`) to a φ below `below`: the dense poses of the
/// chosen jump (without `from`) and what it was (the iterations and the errors to the goal left to
/// the caller), or None.
fn escape(
    value: &ValueFn,
    from: &Pose,
    at_from: f64,
    below: f64,
    esc: &EscapeConfig,
) -> Option<(Vec<Pose>, EscapeTaken)> {
    let x0 = Vector3::from(from.0);
    let q0 = q_of(&from.1);
    let directions = lattice_directions();
    let mut candidates: Vec<(Vector3<f64>, UnitQuaternion<f64>, EscapeKind)> = Vec::new();
    for &r in &esc.radii {
        for d in &directions {
            candidates.push((x0 + d * r, q0, EscapeKind::Jump { m: r }));
        }
    }
    for &deg in &esc.turns_deg {
        for axis in [Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis()] {
            for sign in [1.0, -1.0] {
                let turn = UnitQuaternion::from_axis_angle(&axis, sign * deg.to_radians());
                candidates.push((x0, q0 * turn, EscapeKind::Turn { deg }));
            }
        }
    }
    let mut scored: Vec<(f64, usize)> = candidates
        .iter()
        .enumerate()
        .map(|(i, (x, q, _))| (value(&[x.x, x.y, x.z], q), i))
        .filter(|(v, _)| *v < below)
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    scored.into_iter().find_map(|(phi_to, i)| {
        let (x1, q1, kind) = candidates[i];
        let n = (((x1 - x0).norm() / esc.check_step).ceil() as usize)
            .max((q0.angle_to(&q1) / 2f64.to_radians()).ceil() as usize)
            .max(1);
        let jump: Vec<Pose> = (1..=n)
            .map(|k| {
                let t = k as f64 / n as f64;
                let x = x0.lerp(&x1, t);
                let q = q0.try_slerp(&q1, t, 1e-9).unwrap_or(q1);
                ([x.x, x.y, x.z], wxyz(&q))
            })
            .collect();
        let mut highest = f64::NEG_INFINITY;
        for p in &jump {
            highest = highest.max(value(&p.0, &q_of(&p.1)));
            if highest > at_from + esc.max_rise {
                return None;
            }
        }
        let taken = EscapeTaken {
            kind,
            after_iterations: 0,
            at: *from,
            to_goal_m: f64::NAN,
            to_goal_deg: f64::NAN,
            phi_from: at_from,
            phi_to,
            rise: highest - at_from,
        };
        Some((jump, taken))
    })
}

/// The 26 unit directions to a voxel's neighbours, in a fixed order.
fn lattice_directions() -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(26);
    for i in -1i32..=1 {
        for j in -1i32..=1 {
            for k in -1i32..=1 {
                if (i, j, k) != (0, 0, 0) {
                    out.push(Vector3::new(i as f64, j as f64, k as f64).normalize());
                }
            }
        }
    }
    out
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
