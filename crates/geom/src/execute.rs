//! A kinematic stand-in for MoveIt's Cartesian execution: interpolate the plan's waypoints at
//! ≤ 1 cm and ≤ 2°, solve each pose by IK seeded with the previous joints (nearest solution),
//! refuse on an unreachable pose, a joint limit or a joint jump above the threshold, then
//! time-parameterise the joint path under the UR10's velocity and acceleration limits. A
//! whole-arm plan comes with its joints: those are followed as they are ([`execute_joints`]),
//! under the same limits and refusals.

use nalgebra::{Isometry3, Translation3};
use serde::{Deserialize, Serialize};

use crate::arm::{flange_in_base, quat_from_wxyz, tcp_of};
use crate::scene::Scene;
use crate::ur10::{self, Joints, JOINT_LIMIT, VEL_LIMIT};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ExecConfig {
    /// Interpolation step (m) of the TCP between waypoints.
    pub max_step: f64,
    /// Interpolation step (degrees) of the orientation between waypoints.
    pub max_rot_step_deg: f64,
    /// Largest joint change between consecutive states (rad) — MoveIt's jump threshold.
    pub jump_threshold: f64,
    /// Acceleration limit (rad/s²), every joint.
    pub acc_limit: f64,
}
impl Default for ExecConfig {
    fn default() -> Self {
        ExecConfig {
            max_step: 0.01,
            max_rot_step_deg: 2.0,
            jump_threshold: 0.35,
            acc_limit: 3.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Executed {
    /// None when executed; the reason otherwise.
    pub refused: Option<String>,
    pub joints: Vec<Joints>,
    /// Time stamp of each joint state (s).
    pub times: Vec<f64>,
    /// TCP poses by FK of the recorded joints: position and [w, x, y, z].
    pub tcp: Vec<([f64; 3], [f64; 4])>,
    pub execution_time: f64,
}

impl Executed {
    /// A refused execution: why, and the joint states reached before it.
    pub fn refusal(why: String, joints: Vec<Joints>) -> Executed {
        Executed {
            refused: Some(why),
            joints,
            times: vec![],
            tcp: vec![],
            execution_time: 0.0,
        }
    }
}

fn pose(p: &([f64; 3], [f64; 4])) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p.0[0], p.0[1], p.0[2]),
        quat_from_wxyz(p.1),
    )
}

/// Poses along the waypoints, at most `max_step` and `max_rot` apart.
pub fn interpolate(
    waypoints: &[([f64; 3], [f64; 4])],
    max_step: f64,
    max_rot: f64,
) -> Vec<Isometry3<f64>> {
    let mut out = Vec::new();
    for w in waypoints.windows(2) {
        let (a, b) = (pose(&w[0]), pose(&w[1]));
        let d = (b.translation.vector - a.translation.vector).norm();
        let ang = a.rotation.angle_to(&b.rotation);
        let n = ((d / max_step).ceil().max((ang / max_rot).ceil()) as usize).max(1);
        for k in 0..n {
            let t = k as f64 / n as f64;
            let p = a.translation.vector.lerp(&b.translation.vector, t);
            let q = a
                .rotation
                .try_slerp(&b.rotation, t, 1e-9)
                .unwrap_or(a.rotation);
            out.push(Isometry3::from_parts(Translation3::from(p), q));
        }
    }
    if let Some(last) = waypoints.last() {
        out.push(pose(last));
    }
    out
}

/// Executes waypoints from the joint state `q0`.
pub fn execute(
    scene: &Scene,
    q0: &Joints,
    waypoints: &[([f64; 3], [f64; 4])],
    cfg: &ExecConfig,
) -> Executed {
    let poses = interpolate(waypoints, cfg.max_step, cfg.max_rot_step_deg.to_radians());
    let mut joints = vec![*q0];
    let refuse = Executed::refusal;
    for (i, p) in poses.iter().enumerate().skip(1) {
        let prev = *joints.last().expect("seeded");
        let Some(q) = ur10::ik_nearest(&flange_in_base(scene, p), &prev) else {
            return refuse(
                format!("pose {i} of {} is unreachable", poses.len()),
                joints,
            );
        };
        if let Some(j) = (0..6).find(|&j| q[j].abs() > JOINT_LIMIT) {
            return refuse(
                format!(
                    "pose {i}: joint {} beyond its limit ({:.3} rad)",
                    j + 1,
                    q[j]
                ),
                joints,
            );
        }
        let jump = (0..6).map(|j| (q[j] - prev[j]).abs()).fold(0.0, f64::max);
        if jump > cfg.jump_threshold {
            return refuse(format!("pose {i}: joint jump of {jump:.3} rad exceeds the threshold {:.3} (a singularity or a branch switch)", cfg.jump_threshold), joints);
        }
        joints.push(q);
    }
    finish(scene, joints, cfg)
}

/// Largest joint change between the states [`execute_joints`] records (rad), so that the
/// audit sees the links as densely as the TCP.
pub const JOINT_STATE_STEP: f64 = 0.01;

/// Executes a planned joint path: each segment is cut so that no joint moves more than
/// [`JOINT_STATE_STEP`] and the TCP no more than `max_step` and `max_rot_step_deg` between
/// recorded states; refused at a joint beyond its limit or a segment whose joint change
/// exceeds the jump threshold (a plan that switches branch).
pub fn execute_joints(scene: &Scene, path: &[Joints], cfg: &ExecConfig) -> Executed {
    let refuse = Executed::refusal;
    let Some(first) = path.first() else {
        return refuse("the plan has no joint states".into(), vec![]);
    };
    let mut joints = vec![*first];
    for (i, q) in path.iter().enumerate() {
        if let Some(j) = (0..6).find(|&j| !(q[j].abs() <= JOINT_LIMIT)) {
            return refuse(
                format!(
                    "state {i}: joint {} beyond its limit ({:.3} rad)",
                    j + 1,
                    q[j]
                ),
                joints,
            );
        }
        if i == 0 {
            continue;
        }
        let prev = path[i - 1];
        let jump = (0..6).map(|j| (q[j] - prev[j]).abs()).fold(0.0, f64::max);
        if jump > cfg.jump_threshold {
            return refuse(format!("state {i}: joint jump of {jump:.3} rad exceeds the threshold {:.3} (a singularity or a branch switch)", cfg.jump_threshold), joints);
        }
        let (dp, dr) = ur10::pose_error(&tcp_of(scene, &prev), &tcp_of(scene, q));
        let n = (jump / JOINT_STATE_STEP)
            .max(dp / cfg.max_step)
            .max(dr / cfg.max_rot_step_deg.to_radians())
            .ceil()
            .max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            joints.push(std::array::from_fn(|j| prev[j] + (q[j] - prev[j]) * t));
        }
    }
    finish(scene, joints, cfg)
}

/// The time stamps and TCP poses of an accepted joint path.
fn finish(scene: &Scene, joints: Vec<Joints>, cfg: &ExecConfig) -> Executed {
    let times = time_parameterise(&joints, &VEL_LIMIT, cfg.acc_limit);
    let tcp = joints
        .iter()
        .map(|q| {
            let t = tcp_of(scene, q);
            let v = t.translation.vector;
            let r = t.rotation;
            ([v.x, v.y, v.z], [r.w, r.i, r.j, r.k])
        })
        .collect();
    Executed {
        refused: None,
        execution_time: *times.last().unwrap_or(&0.0),
        joints,
        times,
        tcp,
    }
}

/// Time stamps for a joint path, starting and ending at rest: each segment's duration is the
/// smallest that respects every joint's velocity limit; then durations are stretched until the
/// accelerations between segments (and from/to rest) respect `acc`.
pub fn time_parameterise(joints: &[Joints], vel: &[f64; 6], acc: f64) -> Vec<f64> {
    let n = joints.len();
    if n < 2 {
        return vec![0.0; n];
    }
    let dq: Vec<[f64; 6]> = joints
        .windows(2)
        .map(|w| std::array::from_fn(|j| w[1][j] - w[0][j]))
        .collect();
    let mut dt: Vec<f64> = dq
        .iter()
        .map(|d| (0..6).map(|j| d[j].abs() / vel[j]).fold(1e-3, f64::max))
        .collect();
    for _ in 0..10_000 {
        let mut changed = false;
        for i in 0..=dt.len() {
            // Velocity before and after boundary i (rest outside the path).
            let v_before: [f64; 6] = if i == 0 {
                [0.0; 6]
            } else {
                std::array::from_fn(|j| dq[i - 1][j] / dt[i - 1])
            };
            let v_after: [f64; 6] = if i == dt.len() {
                [0.0; 6]
            } else {
                std::array::from_fn(|j| dq[i][j] / dt[i])
            };
            let span = (if i == 0 { 0.0 } else { dt[i - 1] }
                + if i == dt.len() { 0.0 } else { dt[i] })
                / 2.0;
            let need = (0..6)
                .map(|j| (v_after[j] - v_before[j]).abs())
                .fold(0.0, f64::max);
            if need > acc * span * (1.0 + 1e-9) {
                let f = (need / (acc * span)).sqrt().min(2.0) * 1.0001;
                if i > 0 {
                    dt[i - 1] *= f;
                }
                if i < dt.len() {
                    dt[i] *= f;
                }
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut t = vec![0.0];
    for d in dt {
        t.push(t.last().expect("non-empty") + d);
    }
    t
}

/// The largest joint velocity and acceleration (as `time_parameterise` defines them) of a
/// timed path: for tests and reports.
pub fn peak_rates(joints: &[Joints], times: &[f64]) -> ([f64; 6], f64) {
    let mut vmax = [0f64; 6];
    let mut amax = 0f64;
    let n = joints.len();
    let v: Vec<[f64; 6]> = (0..n - 1)
        .map(|i| {
            std::array::from_fn(|j| (joints[i + 1][j] - joints[i][j]) / (times[i + 1] - times[i]))
        })
        .collect();
    for vi in &v {
        for j in 0..6 {
            vmax[j] = vmax[j].max(vi[j].abs());
        }
    }
    for i in 0..=v.len() {
        let before = if i == 0 { [0.0; 6] } else { v[i - 1] };
        let after = if i == v.len() { [0.0; 6] } else { v[i] };
        let span = (if i == 0 { 0.0 } else { times[i] - times[i - 1] }
            + if i == v.len() {
                0.0
            } else {
                times[i + 1] - times[i]
            })
            / 2.0;
        for j in 0..6 {
            amax = amax.max((after[j] - before[j]).abs() / span);
        }
    }
    (vmax, amax)
}
