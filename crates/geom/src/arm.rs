//! The UR10 placed in a scene: its TCP pose from joints, the flange pose a TCP pose needs, IK
//! nearest home, and the `[w, x, y, z]` quaternion layout of every artifact. Depends on the scene
//! and the arm only, so both the grasp and the audit can use it.

use nalgebra::{Isometry3, UnitQuaternion};

use crate::scene::Scene;
use crate::ur10;

pub fn quat_from_wxyz(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// The flange pose (in the robot base frame) that puts the TCP at `tcp` (world).
pub fn flange_in_base(scene: &Scene, tcp: &Isometry3<f64>) -> Isometry3<f64> {
    scene.robot_base().inverse() * tcp * Isometry3::translation(0.0, 0.0, -scene.gripper.tcp_offset)
}

/// The TCP pose (world) of a joint configuration.
pub fn tcp_of(scene: &Scene, q: &ur10::Joints) -> Isometry3<f64> {
    scene.robot_base() * ur10::fk(q) * Isometry3::translation(0.0, 0.0, scene.gripper.tcp_offset)
}

/// The IK solution for a TCP pose nearest the home configuration, if any.
pub fn reachable(scene: &Scene, tcp: &Isometry3<f64>) -> Option<ur10::Joints> {
    ur10::ik_nearest(&flange_in_base(scene, tcp), &ur10::HOME)
}
