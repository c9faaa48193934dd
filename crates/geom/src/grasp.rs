//! The target grasp (a deterministic stand-in for AnyGrasp) and the start poses.
//!
//! Tool frame: z is the approach direction (from the flange into the object), the fingers close
//! along y, the finger points sit at o_l = (0, +w/2, 0) and o_r = (0, −w/2, 0), x = y × z. The
//! TCP is `tcp_offset` along tool z from the flange.

use anyhow::{bail, Result};
use nalgebra::{
    Isometry3, Matrix3, Point3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::rng::Rng;
use crate::scene::{Body, Role, Scene, Shape};
use crate::ur10;

// The arm's kinematics in the scene live in `arm` (the audit needs them too); re-exported here
// where the grasp's users have always found them.
pub use crate::arm::{flange_in_base, quat_from_wxyz, quat_to_wxyz, reachable, tcp_of};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Grasp {
    /// TCP position x* (m, world).
    pub position: [f64; 3],
    /// Tool orientation q* as [w, x, y, z].
    pub quat_wxyz: [f64; 4],
    /// Finger offsets in the tool frame (m).
    pub o_l: [f64; 3],
    pub o_r: [f64; 3],
    pub width: f64,
    /// The IK solution nearest the home configuration (rad).
    pub joints: [f64; 6],
}

impl Grasp {
    pub fn tcp_pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.position[0], self.position[1], self.position[2]),
            quat_from_wxyz(self.quat_wxyz),
        )
    }
}

/// Why a TCP pose cannot be taken by the arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Unreachable {
    /// No IK solution at all.
    NoIk,
    /// Every IK branch puts a link or the gripper into an obstacle or the table; one branch's
    /// contact (an obstacle's where there is one), for the message.
    Blocked {
        branches: usize,
        link: &'static str,
        object: String,
    },
}

/// The IK solution nearest home among those whose links and gripper are clear of every
/// obstacle and the table (all eight branches are tried, not just the nearest).
pub fn reachable_free(
    scene: &Scene,
    bodies: &[Body],
    tcp: &Isometry3<f64>,
) -> Result<ur10::Joints, Unreachable> {
    let target = flange_in_base(scene, tcp);
    let branches = ur10::ik(&target, ur10::HOME[5]);
    if branches.is_empty() {
        return Err(Unreachable::NoIk);
    }
    let mut contact = None;
    let mut best: Option<(f64, ur10::Joints)> = None;
    for b in &branches {
        let q = ur10::unwrap_near(b, &ur10::HOME);
        match crate::audit::config_contact(scene, bodies, &q) {
            // Name an obstacle rather than the table where some branch touches one: an
            // obstacle can be moved.
            Some(c) => match &contact {
                Some((_, o)) if o != "table" || c.1 == "table" => {}
                _ => contact = Some(c),
            },
            None => {
                let cost = ur10::squared_distance(&q, &ur10::HOME);
                if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                    best = Some((cost, q));
                }
            }
        }
    }
    match (best, contact) {
        (Some((_, q)), _) => Ok(q),
        (None, Some((link, object))) => Err(Unreachable::Blocked {
            branches: branches.len(),
            link,
            object,
        }),
        (None, None) => Err(Unreachable::NoIk),
    }
}

impl Unreachable {
    /// The refusal for goal `goal` grasped at `p`.
    pub fn message(&self, scene: &Scene, p: &Point3<f64>) -> String {
        let goal = &scene.goal().name;
        match self {
            Unreachable::NoIk => {
                let b = scene.robot.position;
                let dist = ((p.x - b[0]).powi(2) + (p.y - b[1]).powi(2) + (p.z - b[2]).powi(2)).sqrt();
                format!("goal `{goal}` is out of UR10 reach: no IK solution for the grasp at [{:.3}, {:.3}, {:.3}] ({dist:.3} m from the base)", p.x, p.y, p.z)
            }
            Unreachable::Blocked { branches, link, object } => format!(
                "goal `{goal}` not graspable: {link} hits object `{object}` (in all {branches} IK branches of the grasp at [{:.3}, {:.3}, {:.3}] some part of the arm hits an obstacle or the table)",
                p.x, p.y, p.z
            ),
        }
    }
}

fn tool_rotation(closing: Vector3<f64>, approach: Vector3<f64>) -> UnitQuaternion<f64> {
    let z = approach.normalize();
    let y = (closing - z * closing.dot(&z)).normalize();
    let x = y.cross(&z);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(
        &[x, y, z],
    )))
}

/// The scene's grasp: explicit, or top-down across the goal's narrowest horizontal extent.
/// Parses and validates a scene, and checks that its grasp has an IK solution whose arm is clear
/// of every obstacle (the error names the file and the `grasp` field).
pub fn parse_reachable(
    text: &str,
    what: &str,
    mesh: &dyn Fn(&str) -> Result<String>,
) -> Result<Scene> {
    let scene = Scene::parse(text, what, mesh)?;
    let bodies = scene.bodies(mesh)?;
    grasp_for(&scene, &bodies).map_err(|err| anyhow::anyhow!("{what}: `grasp`: {err:#}"))?;
    Ok(scene)
}

pub fn grasp_for(scene: &Scene, bodies: &[Body]) -> Result<Grasp> {
    let goal = scene.goal();
    let w = scene.gripper.width;
    let half = [0.0, w / 2.0, 0.0];
    let mk = |pos: Point3<f64>, q: UnitQuaternion<f64>| -> Result<Grasp, Unreachable> {
        let tcp = Isometry3::from_parts(Translation3::from(pos.coords), q);
        reachable_free(scene, bodies, &tcp).map(|j| Grasp {
            position: [pos.x, pos.y, pos.z],
            quat_wxyz: quat_to_wxyz(&q),
            o_l: half,
            o_r: [0.0, -w / 2.0, 0.0],
            width: w,
            joints: j,
        })
    };
    match &scene.grasp {
        crate::scene::GraspSpec::Explicit {
            position,
            quat_wxyz,
        } => {
            let n = quat_wxyz.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !(n > 1e-9) || position.iter().chain(quat_wxyz).any(|x| !x.is_finite()) {
                bail!("explicit grasp needs a finite position and a non-zero quaternion");
            }
            let q = quat_from_wxyz(*quat_wxyz);
            let p = Point3::new(position[0], position[1], position[2]);
            mk(p, q).map_err(|why| anyhow::anyhow!("explicit grasp: {}", why.message(scene, &p)))
        }
        crate::scene::GraspSpec::Auto { depth } => {
            let body = bodies
                .iter()
                .find(|b| b.role == Role::Goal)
                .expect("one goal");
            let (lo, hi) = body.aabb();
            let axis = closing_axis(scene, body)?;
            let top = hi.z;
            let d = depth.clamp(0.0, (hi.z - lo.z) / 2.0);
            let c = Point3::new(goal.position[0], goal.position[1], top - d);
            let down = -Vector3::z();
            let candidates = [tool_rotation(axis, down), tool_rotation(-axis, down)];
            let mut best: Option<(f64, Grasp)> = None;
            let mut why = Unreachable::NoIk;
            for q in candidates {
                match mk(c, q) {
                    Ok(g) => {
                        let cost = ur10::squared_distance(&g.joints, &ur10::HOME);
                        if best.as_ref().is_none_or(|(b, _)| cost < *b) {
                            best = Some((cost, g));
                        }
                    }
                    Err(e @ Unreachable::Blocked { .. }) => why = e,
                    Err(Unreachable::NoIk) => {}
                }
            }
            best.map(|(_, g)| g)
                .ok_or_else(|| anyhow::anyhow!("{} (top-down)", why.message(scene, &c)))
        }
    }
}

/// The horizontal axis the fingers close along on the goal `body`: across its narrowest side
/// (a round goal: across the line from the robot, so that the fingers straddle it). A goal too
/// wide for the gripper is refused, naming it.
fn closing_axis(scene: &Scene, body: &Body) -> Result<Vector3<f64>> {
    let goal = scene.goal();
    let w = scene.gripper.width;
    let (lo, hi) = body.aabb();
    let (ex, ey) = match &goal.shape {
        Shape::Box { size } => (size[0], size[1]),
        Shape::Cylinder { radius, .. } | Shape::Sphere { radius } => (2.0 * radius, 2.0 * radius),
        Shape::Mesh { .. } => (hi.x - lo.x, hi.y - lo.y),
    };
    let narrow = ex.min(ey);
    if narrow >= w {
        bail!(
            "goal `{}` is {:.3} m across at its narrowest: too wide for the {:.3} m gripper",
            goal.name,
            narrow,
            w
        );
    }
    let axis = if ex <= ey { Vector3::x() } else { Vector3::y() };
    Ok(match &goal.shape {
        Shape::Box { .. } => {
            Rotation3::from_axis_angle(&Vector3::z_axis(), goal.yaw_deg.to_radians()) * axis
        }
        Shape::Cylinder { .. } | Shape::Sphere { .. } => {
            let d = Vector3::new(
                goal.position[0] - scene.robot.position[0],
                goal.position[1] - scene.robot.position[1],
                0.0,
            );
            Vector3::new(-d.y, d.x, 0.0).normalize()
        }
        Shape::Mesh { .. } => axis,
    })
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Start {
    pub id: usize,
    pub position: [f64; 3],
    pub quat_wxyz: [f64; 4],
    pub blocked: bool,
    /// Distance from the TCP to the nearest object (m).
    pub clearance: f64,
    pub joints: [f64; 6],
}

/// Smallest distance from the segment a→b to any obstacle (goal excluded), sampled at ≤ 5 mm.
pub fn segment_clearance(bodies: &[Body], a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let n = (((b - a).norm() / 0.005).ceil() as usize).max(1);
    let mut best = f64::INFINITY;
    for i in 0..=n {
        let p = a + (b - a) * (i as f64 / n as f64);
        for body in bodies.iter().filter(|b| b.role == Role::Obstacle) {
            best = best.min(body.distance_to_point(&p));
        }
    }
    best
}

/// Starts drawn, and the candidates turned down because the arm could not hold them.
#[derive(Debug, Clone, PartialEq)]
pub struct Drawn {
    pub starts: Vec<Start>,
    /// Candidates clear for the gripper with an IK solution, every branch of which puts a link
    /// or the gripper into an obstacle or the table.
    pub arm_blocked: usize,
}

/// Start poses: above the table by the gripper radius, at least the gripper radius from every
/// object, held by some IK branch whose links and gripper are clear of every obstacle and the
/// table (the nearest home among those), tagged blocked when the straight segment to x* passes
/// within the gripper radius of an obstacle; the scene's counts of each. Deterministic by the
/// scene's seed.
pub fn starts_for(scene: &Scene, bodies: &[Body], grasp: &Grasp) -> Result<Drawn> {
    let s = &scene.starts;
    let mut sampler = StartSampler::new(scene, bodies, grasp);
    let (mut blocked, mut unblocked) = (Vec::new(), Vec::new());
    while blocked.len() < s.blocked || unblocked.len() < s.unblocked {
        let wanted = |is_blocked: bool| match is_blocked {
            true => blocked.len() < s.blocked,
            false => unblocked.len() < s.unblocked,
        };
        let Some(st) = sampler.next(wanted) else {
            bail!(
                "found {}/{} blocked and {}/{} unblocked starts in {} tries: widen `starts.region_min/max` or ask for fewer",
                blocked.len(),
                s.blocked,
                unblocked.len(),
                s.unblocked,
                StartSampler::MAX_TRIES
            );
        };
        match st.blocked {
            true => blocked.push(st),
            false => unblocked.push(st),
        }
    }
    Ok(Drawn {
        starts: numbered(blocked.into_iter().chain(unblocked).collect()),
        arm_blocked: sampler.arm_blocked,
    })
}

/// `n` start poses drawn uniformly (position over the scene's start region, tilt up to its
/// `max_tilt_deg`) among those [`starts_for`] accepts, whatever their blocked tag: the field
/// probe's starts.
pub fn uniform_starts(scene: &Scene, bodies: &[Body], grasp: &Grasp, n: usize) -> Result<Drawn> {
    let mut sampler = StartSampler::new(scene, bodies, grasp);
    let mut all = Vec::with_capacity(n);
    while all.len() < n {
        let Some(st) = sampler.next(|_| true) else {
            bail!(
                "found {}/{n} starts in {} tries: widen `starts.region_min/max` or ask for fewer",
                all.len(),
                StartSampler::MAX_TRIES
            );
        };
        all.push(st);
    }
    Ok(Drawn {
        starts: numbered(all),
        arm_blocked: sampler.arm_blocked,
    })
}

fn numbered(mut all: Vec<Start>) -> Vec<Start> {
    for (i, st) in all.iter_mut().enumerate() {
        st.id = i;
    }
    all
}

/// Draws candidate starts from the scene's start region and keeps the valid ones.
struct StartSampler<'a> {
    scene: &'a Scene,
    bodies: &'a [Body],
    goal: Point3<f64>,
    q_star: UnitQuaternion<f64>,
    rng: Rng,
    tries: usize,
    arm_blocked: usize,
}

impl<'a> StartSampler<'a> {
    const MAX_TRIES: usize = 200_000;

    fn new(scene: &'a Scene, bodies: &'a [Body], grasp: &Grasp) -> Self {
        StartSampler {
            scene,
            bodies,
            goal: Point3::new(grasp.position[0], grasp.position[1], grasp.position[2]),
            q_star: quat_from_wxyz(grasp.quat_wxyz),
            rng: Rng::new(scene.starts.seed),
            tries: 0,
            arm_blocked: 0,
        }
    }

    /// The next valid start (id 0) whose blocked tag is `wanted`, or None once the tries are
    /// spent. Unwanted candidates skip the IK check but use up their random draws, so the
    /// stream does not depend on what is wanted.
    fn next(&mut self, wanted: impl Fn(bool) -> bool) -> Option<Start> {
        let s = &self.scene.starts;
        let r = self.scene.gripper.radius;
        while self.tries < Self::MAX_TRIES {
            self.tries += 1;
            let rng = &mut self.rng;
            let p = Point3::new(
                rng.range(s.region_min[0], s.region_max[0]),
                rng.range(s.region_min[1], s.region_max[1]),
                rng.range(s.region_min[2], s.region_max[2]),
            );
            let axis = Unit::new_normalize(rng.unit_vector());
            let angle = rng.uniform() * s.max_tilt_deg.to_radians();
            let q = self.q_star * UnitQuaternion::from_axis_angle(&axis, angle);
            if p.z < r {
                continue;
            }
            let clearance = self
                .bodies
                .iter()
                .map(|b| b.distance_to_point(&p))
                .fold(f64::INFINITY, f64::min);
            if clearance < r {
                continue;
            }
            let blocked = segment_clearance(self.bodies, &p, &self.goal) < r;
            if !wanted(blocked) {
                continue;
            }
            let tcp = Isometry3::from_parts(Translation3::from(p.coords), q);
            let joints = match reachable_free(self.scene, self.bodies, &tcp) {
                Ok(q) => q,
                Err(Unreachable::NoIk) => continue,
                Err(Unreachable::Blocked { .. }) => {
                    self.arm_blocked += 1;
                    continue;
                }
            };
            return Some(Start {
                id: 0,
                position: [p.x, p.y, p.z],
                quat_wxyz: quat_to_wxyz(&q),
                blocked,
                clearance,
                joints,
            });
        }
        None
    }
}
