//! `npf ur10 fk|ik`: the UR10 kinematics for people and scripts (JSON out). Radians and metres;
//! poses are the flange (DH frame 6, URDF `tool0`) in the robot base frame (DH frame 0).

use anyhow::{bail, Result};
use clap::Subcommand;
use geom::ur10;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde_json::json;

#[derive(Subcommand)]
pub enum Ur10Cmd {
    /// Forward kinematics: J1..J6 (rad) -> flange pose and every joint origin.
    Fk {
        /// The six joint angles (rad), base to wrist 3.
        #[arg(allow_negative_numbers = true, num_args = 6, required = true, value_names = ["J1", "J2", "J3", "J4", "J5", "J6"])]
        joints: Vec<f64>,
    },
    /// Inverse kinematics: X Y Z QW QX QY QZ -> all solutions (up to 8).
    Ik {
        /// The flange pose in the base frame: position (m) and unit quaternion.
        #[arg(allow_negative_numbers = true, num_args = 7, required = true, value_names = ["X", "Y", "Z", "QW", "QX", "QY", "QZ"])]
        pose: Vec<f64>,
    },
}

fn pose_json(t: &Isometry3<f64>) -> serde_json::Value {
    let p = t.translation.vector;
    let q = t.rotation;
    json!({"position": [p.x, p.y, p.z], "quat_wxyz": [q.w, q.i, q.j, q.k]})
}

pub fn run(cmd: Ur10Cmd) -> Result<i32> {
    match cmd {
        Ur10Cmd::Fk { joints } => {
            let q: ur10::Joints = joints.as_slice().try_into()?;
            if q.iter().any(|x| !x.is_finite()) {
                bail!("joint angles must be finite");
            }
            let origins: Vec<[f64; 3]> = ur10::joint_origins(&q)
                .iter()
                .map(|o| [o.x, o.y, o.z])
                .collect();
            println!(
                "{}",
                serde_json::to_string_pretty(
                    &json!({"flange": pose_json(&ur10::fk(&q)), "joint_origins": origins})
                )?
            );
        }
        Ur10Cmd::Ik { pose } => {
            if pose.iter().any(|x| !x.is_finite()) {
                bail!("pose must be finite");
            }
            let qn = Quaternion::new(pose[3], pose[4], pose[5], pose[6]);
            if qn.norm() < 1e-9 {
                bail!("quaternion must be non-zero");
            }
            let t = Isometry3::from_parts(
                Translation3::new(pose[0], pose[1], pose[2]),
                UnitQuaternion::from_quaternion(qn),
            );
            let sols = ur10::ik(&t, 0.0);
            let origins: Vec<Vec<[f64; 3]>> = sols
                .iter()
                .map(|q| {
                    ur10::joint_origins(q)
                        .iter()
                        .map(|o| [o.x, o.y, o.z])
                        .collect()
                })
                .collect();
            println!(
                "{}",
                serde_json::to_string_pretty(
                    &json!({"flange": pose_json(&t), "solutions": sols, "joint_origins": origins})
                )?
            );
            if sols.is_empty() {
                eprintln!("no IK solution: the pose is out of reach");
                return Ok(1);
            }
        }
    }
    Ok(0)
}
