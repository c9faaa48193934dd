//! Ground-truth audit of executed (or planned) trajectories (docs/audit.md): exact distances from the
//! TCP path to the obstacles (goal excluded), the collide / graze / clear band, the TCP in the
//! table, and the body's contacts by FK replay: the link capsules fitted to the UR10's URDF
//! collision meshes ([`crate::arm_body::LINK_CAPSULES`]) and the gripper's capsule along the tool
//! axis, each against every obstacle and (those held off it) the table, links and gripper apart.

use nalgebra::{Isometry3, Point3};
use parry3d_f64::query;
use parry3d_f64::shape::Capsule;
use serde::{Deserialize, Serialize};

use crate::arm_body::{PlacedCapsule, Posed, GRIPPER, GRIPPER_RADIUS, PART_NAMES};
use crate::scene::{Body, Role, Scene};
use crate::ur10::Joints;

/// The TCP path sampled at ≤ 5 mm, both ends included.
fn dense(path: &[Point3<f64>]) -> Vec<Point3<f64>> {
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
    pts
}

/// Smallest signed distance from the TCP path (segments sampled at ≤ 5 mm) to an obstacle, and
/// whether any sample is inside one.
pub fn path_clearance(bodies: &[Body], path: &[Point3<f64>]) -> (f64, bool) {
    clearance_of_samples(bodies, &dense(path))
}

fn clearance_of_samples(bodies: &[Body], samples: &[Point3<f64>]) -> (f64, bool) {
    let obstacles: Vec<&Body> = bodies.iter().filter(|b| b.role == Role::Obstacle).collect();
    let mut best = f64::INFINITY;
    for p in samples {
        for b in &obstacles {
            best = best.min(b.distance_to_point(p));
        }
    }
    (best, best < 0.0)
}

/// Whether the TCP path (sampled at ≤ 5 mm) enters the table.
pub fn path_enters_table(scene: &Scene, path: &[Point3<f64>]) -> bool {
    samples_enter_table(scene, &dense(path))
}

fn samples_enter_table(scene: &Scene, samples: &[Point3<f64>]) -> bool {
    let table = scene.table_body();
    samples.iter().any(|p| table.distance_to_point(p) < 0.0)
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

/// What the audit checks a body against: the scene's obstacles and its table.
pub struct Surroundings<'a> {
    obstacles: Vec<&'a Body>,
    table: Body,
}

impl<'a> Surroundings<'a> {
    pub fn new(scene: &Scene, bodies: &'a [Body]) -> Self {
        Surroundings {
            obstacles: bodies.iter().filter(|b| b.role == Role::Obstacle).collect(),
            table: scene.table_body(),
        }
    }

    /// The object a placed capsule touches (an obstacle's name, or "table" for a capsule held
    /// off the table), if any.
    pub fn touched_by(&self, c: &PlacedCapsule) -> Option<String> {
        if (c.b - c.a).norm() <= 1e-9 {
            return None;
        }
        self.obstacles
            .iter()
            .find(|o| capsule_hits(c.a, c.b, c.radius, o))
            .map(|o| o.name.clone())
            .or_else(|| {
                (c.table && capsule_hits(c.a, c.b, c.radius, &self.table))
                    .then(|| self.table.name.clone())
            })
    }
}

/// Which parts of the body touch something at one joint state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StateContact {
    /// A link (shoulder to wrist 3) touches an obstacle or the table.
    pub link: bool,
    /// The gripper touches an obstacle or the table.
    pub gripper: bool,
}

impl StateContact {
    pub fn any(&self) -> bool {
        self.link || self.gripper
    }
}

/// The contacts of configuration `q`: links and gripper apart.
pub fn state_contact(scene: &Scene, around: &Surroundings, q: &Joints) -> StateContact {
    let mut out = StateContact::default();
    for c in Posed::new(scene, q).capsules() {
        let is_gripper = c.link == GRIPPER;
        if (is_gripper && out.gripper) || (!is_gripper && out.link) {
            continue;
        }
        if around.touched_by(&c).is_some() {
            match is_gripper {
                true => out.gripper = true,
                false => out.link = true,
            }
        }
    }
    out
}

/// The gripper's capsule at TCP pose `tcp` (flange to TCP): a plan without joints.
pub fn gripper_at(scene: &Scene, tcp: &Isometry3<f64>) -> PlacedCapsule {
    PlacedCapsule {
        link: GRIPPER,
        a: tcp * Point3::new(0.0, 0.0, -scene.gripper.tcp_offset),
        b: Point3::from(tcp.translation.vector),
        radius: GRIPPER_RADIUS,
        moved_by: 6,
        table: true,
    }
}

/// The first part of configuration `q`'s body (links shoulder to wrist 3, then the gripper)
/// that touches an obstacle or the table, and what it touches.
pub fn config_contact(
    scene: &Scene,
    bodies: &[Body],
    q: &Joints,
) -> Option<(&'static str, String)> {
    let around = Surroundings::new(scene, bodies);
    Posed::new(scene, q)
        .capsules()
        .find_map(|c| around.touched_by(&c).map(|o| (PART_NAMES[c.link], o)))
}

/// Whether any part of configuration `q`'s body touches an obstacle or the table.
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
    /// The TCP path stays outside every obstacle and the table (None without a trajectory).
    pub cf_gt: Option<bool>,
    pub clearance_m: Option<f64>,
    pub band: Option<Band>,
    /// Fraction of joint states with a link (shoulder to wrist 3) touching an obstacle or the
    /// table (None without joints: a gripper-only plan).
    pub link_collision: Option<f64>,
    /// Fraction of states (joint states, or a plan's poses where it has no joints) with the
    /// gripper touching an obstacle or the table.
    #[serde(default)]
    pub gripper_collision: Option<f64>,
    /// The states (indices into the joint states, or the plan's poses) where a link or the
    /// gripper touches, as half-open ranges [from, to).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub contact_states: Vec<[usize; 2]>,
    pub trajectory_m: Option<f64>,
    pub execution_s: Option<f64>,
    /// A heuristic beyond the method made this trajectory (an escape from a stall, a retried
    /// start branch, a fallback planner): set by the caller from the plan's own record.
    #[serde(default)]
    pub rescued: bool,
    /// The trajectory is the rescue's: the field alone, judged at the pose its first rescue
    /// left from, did not reach (set by the caller; false where nothing rescued it; absent
    /// where not judged, and then any rescue counts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rescue_needed: Option<bool>,
    /// The planner's first descent stalled short of the goal (by this audit's reach), before any
    /// escape: set by the caller.
    #[serde(default)]
    pub stalled_first: bool,
}

/// One trial as the audit receives it.
#[derive(Debug, Clone, Default)]
pub struct Trial<'a> {
    pub start_id: usize,
    pub blocked: bool,
    /// The planner's own status: it stopped short.
    pub stalled: bool,
    /// TCP poses (position, quaternion w x y z); empty without a trajectory.
    pub tcp: &'a [([f64; 3], [f64; 4])],
    /// The joint states (executed, or a whole-arm plan's); None for a gripper-only plan.
    pub joints: Option<&'a [Joints]>,
    /// Why there is no trajectory.
    pub refused: Option<String>,
    pub execution_s: Option<f64>,
}

/// Contact per state, as fractions and ranges.
struct Contacts {
    link: Option<f64>,
    gripper: f64,
    ranges: Vec<[usize; 2]>,
}

fn contacts(scene: &Scene, bodies: &[Body], t: &Trial) -> Contacts {
    let around = Surroundings::new(scene, bodies);
    let states: Vec<StateContact> = match t.joints {
        Some(js) => js
            .iter()
            .map(|q| state_contact(scene, &around, q))
            .collect(),
        None => t
            .tcp
            .iter()
            .map(|(p, q)| {
                let pose = Isometry3::from_parts(
                    nalgebra::Translation3::new(p[0], p[1], p[2]),
                    crate::arm::quat_from_wxyz(*q),
                );
                StateContact {
                    link: false,
                    gripper: around.touched_by(&gripper_at(scene, &pose)).is_some(),
                }
            })
            .collect(),
    };
    let n = states.len().max(1) as f64;
    let share =
        |f: &dyn Fn(&StateContact) -> bool| states.iter().filter(|s| f(s)).count() as f64 / n;
    let mut ranges: Vec<[usize; 2]> = Vec::new();
    for (i, s) in states.iter().enumerate() {
        match ranges.last_mut() {
            Some(r) if s.any() && r[1] == i => r[1] = i + 1,
            _ if s.any() => ranges.push([i, i + 1]),
            _ => {}
        }
    }
    Contacts {
        link: t.joints.map(|_| share(&|s| s.link)),
        gripper: share(&|s| s.gripper),
        ranges,
    }
}

/// Audits one trial against ground truth: the TCP path, the gripper along it and, with joint
/// states, every link at every state. `reach` is what success needs.
pub fn audit_trial(
    scene: &Scene,
    bodies: &[Body],
    goal: &Isometry3<f64>,
    reach: Reach,
    t: &Trial,
) -> TrialAudit {
    let refused = match (&t.refused, t.tcp.is_empty()) {
        (None, true) => Some("empty trajectory".to_string()),
        (r, _) => r.clone(),
    };
    let (start_id, blocked) = (t.start_id, t.blocked);
    let Some(last) = t.tcp.last().filter(|_| refused.is_none()) else {
        return TrialAudit {
            start_id,
            blocked,
            executed: false,
            refused,
            stall: t.stalled,
            success: false,
            success_cf: false,
            final_distance_m: None,
            orientation_error_deg: None,
            orientation_error_axes_deg: None,
            cf_gt: None,
            clearance_m: None,
            band: None,
            link_collision: None,
            gripper_collision: None,
            contact_states: Vec::new(),
            trajectory_m: None,
            execution_s: None,
            rescued: false,
            rescue_needed: None,
            stalled_first: false,
        };
    };
    let pts: Vec<Point3<f64>> = t
        .tcp
        .iter()
        .map(|p| Point3::new(p.0[0], p.0[1], p.0[2]))
        .collect();
    // The path sampled once for both checks.
    let samples = dense(&pts);
    let (clearance, inside) = clearance_of_samples(bodies, &samples);
    let inside = inside || samples_enter_table(scene, &samples);
    let fp = Point3::new(last.0[0], last.0[1], last.0[2]);
    let dist = (fp.coords - goal.translation.vector).norm();
    let q_final = crate::arm::quat_from_wxyz(last.1);
    let oe = q_final.angle_to(&goal.rotation).to_degrees();
    let axes = (goal.rotation.inverse() * q_final).scaled_axis() * (180.0 / std::f64::consts::PI);
    let touch = contacts(scene, bodies, t);
    let reached = reach.met(dist, oe);
    let clearance = clearance.is_finite().then_some(clearance);
    TrialAudit {
        start_id,
        blocked,
        executed: true,
        refused: None,
        stall: t.stalled && !reached,
        success: reached,
        success_cf: reached && !inside && touch.ranges.is_empty(),
        final_distance_m: Some(dist),
        orientation_error_deg: Some(oe),
        orientation_error_axes_deg: Some([axes.x, axes.y, axes.z]),
        cf_gt: Some(!inside),
        clearance_m: clearance,
        band: clearance.map(band),
        link_collision: touch.link,
        gripper_collision: Some(touch.gripper),
        contact_states: touch.ranges,
        trajectory_m: Some(pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum()),
        execution_s: t.execution_s,
        rescued: false,
        rescue_needed: None,
        stalled_first: false,
    }
}
