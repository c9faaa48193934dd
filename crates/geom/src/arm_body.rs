//! The UR10's body as a whole-arm planner sees it: points along each moving link's capsule and
//! along the gripper (CHOMP's body points), each with its capsule's radius, and the Jacobians
//! that say how they and the TCP move with the joints. Revolute joint j, with axis z_j through
//! o_j, moves a point p it carries at z_j × (p − o_j); the TCP also turns at z_j.
//!
//! The capsules are the audit's ([`crate::audit::LINK_RADII`], [`crate::audit::GRIPPER_RADIUS`]):
//! what the plan keeps clear is what the audit checks. The base link (base to shoulder) is left
//! out: no joint moves it.

use nalgebra::{Isometry3, Matrix6, Point3, Vector3};

use crate::audit::{GRIPPER_RADIUS, LINK_RADII};
use crate::scene::Scene;
use crate::ur10::{self, Joints};

/// One body point: where it is (world), its capsule's radius, which capsule (an index into
/// [`crate::audit::LINK_NAMES`]) and ∂p/∂q_j for each joint (world).
#[derive(Debug, Clone, Copy)]
pub struct BodyPoint {
    pub link: usize,
    pub radius: f64,
    pub p: Point3<f64>,
    pub jac: [Vector3<f64>; 6],
}

/// The arm placed at `q`: its joint axes and origins (world) and its TCP.
pub struct Posed {
    axes: [Vector3<f64>; 6],
    origins: [Point3<f64>; 7],
    pub tcp: Isometry3<f64>,
}

impl Posed {
    pub fn new(scene: &Scene, q: &Joints) -> Posed {
        let base = scene.robot_base();
        let frames = ur10::fk_frames(q);
        let axes = std::array::from_fn(|j| {
            base.rotation * Vector3::new(frames[j][(0, 2)], frames[j][(1, 2)], frames[j][(2, 2)])
        });
        let origins = std::array::from_fn(|j| {
            base * Point3::new(frames[j][(0, 3)], frames[j][(1, 3)], frames[j][(2, 3)])
        });
        let tcp = base
            * ur10::to_iso(&frames[6])
            * Isometry3::translation(0.0, 0.0, scene.gripper.tcp_offset);
        Posed { axes, origins, tcp }
    }

    /// ∂p/∂q for a point carried by joints 0..`moved_by`.
    fn point_jacobian(&self, p: &Point3<f64>, moved_by: usize) -> [Vector3<f64>; 6] {
        std::array::from_fn(|j| {
            if j < moved_by {
                self.axes[j].cross(&(p - self.origins[j]))
            } else {
                Vector3::zeros()
            }
        })
    }

    /// The TCP's geometric Jacobian (world): rows 0–2 its velocity, rows 3–5 its angular
    /// velocity, per unit joint rate.
    pub fn tcp_jacobian(&self) -> Matrix6<f64> {
        let p = Point3::from(self.tcp.translation.vector);
        let mut j = Matrix6::zeros();
        for c in 0..6 {
            let v = self.axes[c].cross(&(p - self.origins[c]));
            for r in 0..3 {
                j[(r, c)] = v[r];
                j[(r + 3, c)] = self.axes[c][r];
            }
        }
        j
    }

    /// Points along links 1–5 (shoulder to flange) and the gripper (flange to TCP), at most
    /// `spacing` apart along each capsule's axis, both ends included.
    pub fn body_points(&self, spacing: f64) -> Vec<BodyPoint> {
        let tcp = Point3::from(self.tcp.translation.vector);
        let mut out = Vec::new();
        let segments = (1..6)
            .map(|i| (i, self.origins[i], self.origins[i + 1], LINK_RADII[i]))
            .chain(std::iter::once((6, self.origins[6], tcp, GRIPPER_RADIUS)));
        for (link, a, b, radius) in segments {
            let len = (b - a).norm();
            if len <= 1e-9 {
                continue;
            }
            // The slack keeps the count fixed as rounding moves a length by an ulp.
            let n = ((len / spacing - 1e-6).ceil() as usize).max(1);
            // Link i's segment turns with joints 0..=i; the gripper with all six.
            let moved_by = (link + 1).min(6);
            for k in 0..=n {
                let p = a + (b - a) * (k as f64 / n as f64);
                out.push(BodyPoint {
                    link,
                    radius,
                    p,
                    jac: self.point_jacobian(&p, moved_by),
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
        Scene::parse(include_str!("../../../scenes/wall.ron"), "wall", &none).expect("it parses")
    }

    const Q: Joints = [2.6, -1.3, 1.7, -1.9, -1.4, 0.3];

    #[test]
    fn every_body_point_moves_as_its_jacobian_says_by_finite_differences() {
        let s = scene();
        let at = Posed::new(&s, &Q);
        let points = at.body_points(0.05);
        assert!(points.len() > 20, "{}", points.len());
        let h = 1e-6;
        for j in 0..6 {
            let (mut qp, mut qm) = (Q, Q);
            qp[j] += h;
            qm[j] -= h;
            let (pp, pm) = (
                Posed::new(&s, &qp).body_points(0.05),
                Posed::new(&s, &qm).body_points(0.05),
            );
            for (k, b) in points.iter().enumerate() {
                let fd = (pp[k].p - pm[k].p) / (2.0 * h);
                assert!(
                    (fd - b.jac[j]).norm() < 1e-6,
                    "point {k} (link {}), joint {j}: {fd} vs {}",
                    b.link,
                    b.jac[j]
                );
            }
        }
    }

    #[test]
    fn the_tcp_jacobian_matches_finite_differences_of_the_tcp_pose() {
        let s = scene();
        let jac = Posed::new(&s, &Q).tcp_jacobian();
        let h = 1e-6;
        let t0 = Posed::new(&s, &Q).tcp;
        for j in 0..6 {
            let mut qp = Q;
            qp[j] += h;
            let t1 = Posed::new(&s, &qp).tcp;
            let v = (t1.translation.vector - t0.translation.vector) / h;
            let w = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
            for r in 0..3 {
                assert!(
                    (v[r] - jac[(r, j)]).abs() < 1e-5,
                    "joint {j}: v {v} vs column"
                );
                assert!(
                    (w[r] - jac[(r + 3, j)]).abs() < 1e-5,
                    "joint {j}: w {w} vs column"
                );
            }
        }
    }

    #[test]
    fn the_posed_tcp_is_the_arm_modules_tcp_and_the_gripper_ends_at_it() {
        let s = scene();
        let at = Posed::new(&s, &Q);
        let t = crate::arm::tcp_of(&s, &Q);
        assert!((at.tcp.translation.vector - t.translation.vector).norm() < 1e-12);
        let last = *at.body_points(0.05).last().expect("points");
        assert_eq!(last.link, 6);
        assert!((last.p.coords - t.translation.vector).norm() < 1e-12);
    }
}
