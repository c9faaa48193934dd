//! Ground-truth audit of executed (or planned) trajectories (docs/audit.md): exact distances from the
//! TCP path to the obstacles (goal and table excluded), the collide / graze / clear band, and
//! link collisions by FK replay with a capsule per link between consecutive joint origins plus a
//! gripper capsule along the tool axis.

use nalgebra::{Isometry3, Point3};
use parry3d_f64::query;
use parry3d_f64::shape::Capsule;
use serde::{Deserialize, Serialize};

use crate::scene::{Body, Role, Scene};
use crate::ur10::{self, Joints};

/// Capsule radii (m) of the links between joint origins 0–1, 1–2, …, 5–6 (shoulder to flange),
/// and of the gripper from the flange to the TCP. Roughly the UR10's housings.
pub const LINK_RADII: [f64; 6] = [0.08, 0.06, 0.05, 0.045, 0.045, 0.045];
pub const GRIPPER_RADIUS: f64 = 0.04;

/// Smallest signed distance from the TCP path (segments sampled at ≤ 5 mm) to an obstacle, and
/// whether any sample is inside one.
pub fn path_clearance(bodies: &[Body], path: &[Point3<f64>]) -> (f64, bool) {
    let obstacles: Vec<&Body> = bodies.iter().filter(|b| b.role == Role::Obstacle).collect();
    let mut best = f64::INFINITY;
    let mut pts: Vec<Point3<f64>> = Vec::new();
    for w in path.windows(2) {
        let n = (((w[1] - w[0]).norm() / 0.005).ceil() as usize).max(1);
        for k in 0..n {
            pts.push(w[0] + (w[1] - w[0]) * (k as f64 / n as f64));
        }
    }
    if let Some(l) = path.last() {
        pts.push(*l);
    }
    for p in &pts {
        for b in &obstacles {
            best = best.min(b.distance_to_point(p));
        }
    }
    (best, best < 0.0)
}

/// The band of a clearance: collide (< 4.5 cm), graze (4.5–7 cm), clear (≥ 7 cm).
pub fn band(clearance: f64) -> Band {
    if clearance < 0.045 {
        Band::Collide
    } else if clearance < 0.07 {
        Band::Graze
    } else {
        Band::Clear
    }
}

fn capsule_hits(a: Point3<f64>, b: Point3<f64>, r: f64, o: &Body) -> bool {
    // parry tests surfaces against surfaces: a capsule wholly inside a mesh touches none of its
    // triangles, so a mesh also counts as hit when the capsule's axis ends inside it.
    query::intersection_test(
        &Isometry3::identity(),
        &Capsule::new(a, b, r),
        &o.shape_pose,
        o.shape.as_ref(),
    )
    .unwrap_or(false)
        || (o.shape.as_trimesh().is_some() && (o.contains(&a) || o.contains(&b)))
}

/// Names of the capsules [`config_contact`] tests, shoulder to TCP.
pub const LINK_NAMES: [&str; 7] = [
    "link 1 (base-shoulder)",
    "link 2 (shoulder)",
    "link 3 (upper arm)",
    "link 4 (forearm)",
    "link 5 (wrist 1)",
    "link 6 (wrist 2-flange)",
    "gripper",
];

/// The first link capsule (or the gripper capsule) of configuration `q` that intersects an
/// obstacle, and that obstacle's name.
pub fn config_contact(
    scene: &Scene,
    bodies: &[Body],
    q: &Joints,
) -> Option<(&'static str, String)> {
    let base = scene.robot_base();
    let o = ur10::joint_origins(q);
    let w: Vec<Point3<f64>> = o.iter().map(|p| base * Point3::from(*p)).collect();
    let tcp = Point3::from(crate::arm::tcp_of(scene, q).translation.vector);
    let capsules = (0..6)
        .map(|i| (w[i], w[i + 1], LINK_RADII[i]))
        .chain(std::iter::once((w[6], tcp, GRIPPER_RADIUS)));
    for (i, (a, b, r)) in capsules.enumerate() {
        if (b - a).norm() <= 1e-9 {
            continue;
        }
        for o in bodies.iter().filter(|b| b.role == Role::Obstacle) {
            if capsule_hits(a, b, r, o) {
                return Some((LINK_NAMES[i], o.name.clone()));
            }
        }
    }
    None
}

/// Whether any link capsule or the gripper capsule of configuration `q` intersects an obstacle.
pub fn config_collides(scene: &Scene, bodies: &[Body], q: &Joints) -> bool {
    config_contact(scene, bodies, q).is_some()
}

/// The paper's reach tolerances: within 3 cm of x* and 15° of q*.
pub const REACH_M: f64 = 0.03;
pub const REACH_DEG: f64 = 15.0;

/// What a trial must reach to succeed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reach {
    /// The grasp pose: [`REACH_M`] and [`REACH_DEG`].
    #[default]
    Pose,
    /// The grasp position alone ([`REACH_M`]): the plans of a position-only field, which cannot
    /// turn the gripper (the paper's loss ablation), so the start's tilt is not held against it.
    Position,
}

impl Reach {
    pub fn is_pose(&self) -> bool {
        *self == Reach::Pose
    }
    /// Whether a final distance (m) and orientation error (degrees) meet this.
    pub fn met(self, dist: f64, oe_deg: f64) -> bool {
        dist <= REACH_M && (self == Reach::Position || oe_deg <= REACH_DEG)
    }
}

/// The clearance band of a trial, [`band`]'s thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Band {
    Collide,
    Graze,
    Clear,
}

/// One trial against ground truth. Precedence: a trial with no trajectory (refused by the
/// executor, or a planner's `no-path`) is neither executed nor successful and has no geometry
/// figures (None); a trial that reached is never a stall, whatever the planner's status said
/// (stall = the planner stopped short).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrialAudit {
    pub start_id: usize,
    pub blocked: bool,
    /// Whether there is a trajectory to audit (executed, or planned in the planning protocol).
    pub executed: bool,
    /// Why there is none.
    pub refused: Option<String>,
    /// The planner stopped short of the goal (and did not reach it).
    pub stall: bool,
    /// The paper's SR: reached within [`REACH_M`] and [`REACH_DEG`], collisions aside.
    pub success: bool,
    /// Reached and collision-free against ground truth: the TCP path, and (executed) every link
    /// at every joint state. Our headline metric.
    pub success_cf: bool,
    pub final_distance_m: Option<f64>,
    pub orientation_error_deg: Option<f64>,
    /// The final orientation error as a rotation vector in the goal's tool frame (degrees about
    /// tool x, y, z: the axis of R(q*)ᵀR(q) times its angle), so that an axis the field cannot
    /// see shows as one large component.
    pub orientation_error_axes_deg: Option<[f64; 3]>,
    /// The TCP path stays outside every obstacle (None without a trajectory).
    pub cf_gt: Option<bool>,
    pub clearance_m: Option<f64>,
    pub band: Option<Band>,
    /// Fraction of joint states with a link in collision (None without joints: planning-only).
    pub link_collision: Option<f64>,
    pub trajectory_m: Option<f64>,
    pub execution_s: Option<f64>,
    /// A heuristic beyond the method made this trajectory (an escape from a stall, a retried
    /// start branch, a fallback planner): set by the caller from the plan's own record.
    #[serde(default)]
    pub rescued: bool,
    /// The planner's first descent stalled short of the goal (by this audit's reach), before any
    /// escape: set by the caller.
    #[serde(default)]
    pub stalled_first: bool,
}

/// Audits one TCP path (and its joint states when executed). `refused` (or an empty path) means
/// there is no trajectory; `stalled` is the planner's own status; `reach` what success needs.
#[allow(clippy::too_many_arguments)]
pub fn audit_trial(
    scene: &Scene,
    bodies: &[Body],
    start_id: usize,
    blocked: bool,
    stalled: bool,
    tcp: &[([f64; 3], [f64; 4])],
    joints: Option<&[Joints]>,
    goal: &Isometry3<f64>,
    reach: Reach,
    refused: Option<String>,
    execution_s: Option<f64>,
) -> TrialAudit {
    let refused = match (refused, tcp.is_empty()) {
        (None, true) => Some("empty trajectory".to_string()),
        (r, _) => r,
    };
    let Some(last) = tcp.last().filter(|_| refused.is_none()) else {
        return TrialAudit {
            start_id,
            blocked,
            executed: false,
            refused,
            stall: stalled,
            success: false,
            success_cf: false,
            final_distance_m: None,
            orientation_error_deg: None,
            orientation_error_axes_deg: None,
            cf_gt: None,
            clearance_m: None,
            band: None,
            link_collision: None,
            trajectory_m: None,
            execution_s: None,
            rescued: false,
            stalled_first: false,
        };
    };
    let pts: Vec<Point3<f64>> = tcp
        .iter()
        .map(|p| Point3::new(p.0[0], p.0[1], p.0[2]))
        .collect();
    let (clearance, inside) = path_clearance(bodies, &pts);
    let fp = Point3::new(last.0[0], last.0[1], last.0[2]);
    let dist = (fp.coords - goal.translation.vector).norm();
    let q_final = crate::arm::quat_from_wxyz(last.1);
    let oe = q_final.angle_to(&goal.rotation).to_degrees();
    let axes = (goal.rotation.inverse() * q_final).scaled_axis() * (180.0 / std::f64::consts::PI);
    let link = joints.map(|js| {
        js.iter()
            .filter(|q| config_collides(scene, bodies, q))
            .count() as f64
            / js.len().max(1) as f64
    });
    let reached = reach.met(dist, oe);
    let clearance = clearance.is_finite().then_some(clearance);
    TrialAudit {
        start_id,
        blocked,
        executed: true,
        refused: None,
        stall: stalled && !reached,
        success: reached,
        success_cf: reached && !inside && link.is_none_or(|l| l == 0.0),
        final_distance_m: Some(dist),
        orientation_error_deg: Some(oe),
        orientation_error_axes_deg: Some([axes.x, axes.y, axes.z]),
        cf_gt: Some(!inside),
        clearance_m: clearance,
        band: clearance.map(band),
        link_collision: link,
        trajectory_m: Some(pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum()),
        execution_s,
        rescued: false,
        stalled_first: false,
    }
}
