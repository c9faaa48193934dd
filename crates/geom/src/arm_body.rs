//! The UR10's body as a whole-arm planner sees it: points along capsules that hold the links'
//! collision meshes and along the gripper (CHOMP's body points), each with its capsule's
//! radius, and the Jacobians that say how they and the TCP move with the joints. Revolute joint
//! j, with axis z_j through o_j, moves a point p it carries at z_j × (p − o_j); the TCP also
//! turns at z_j.
//!
//! The link capsules ([`LINK_CAPSULES`]) are fitted to `ur_description`'s URDF collision meshes
//! (PyPI `example-robot-data`) by `scripts/fit_arm_capsules.py`: each lies in the DH frame that
//! carries its link, and every mesh vertex is inside it. They are not the DH chain's segments:
//! the upper arm runs 17 cm beside the DH axis (the shoulder offset), the forearm 5 cm. The
//! gripper is a capsule of [`GRIPPER_RADIUS`] from the flange to the TCP.

use nalgebra::{Isometry3, Matrix6, Point3, Vector3};

use crate::scene::Scene;
use crate::ur10::{self, Joints};

/// A capsule of a link's collision mesh, in the DH frame that carries it.
#[derive(Debug, Clone, Copy)]
pub struct LinkCapsule {
    /// 0 shoulder, 1 upper arm, 2 forearm, 3 wrist 1, 4 wrist 2, 5 wrist 3.
    pub link: usize,
    /// The DH frame k that carries it (it moves with joints 0..k).
    pub frame: usize,
    /// Its axis ends in that frame (m).
    pub a: [f64; 3],
    pub b: [f64; 3],
    pub radius: f64,
    /// Whether it is held off the table: not the shoulder's, nor the upper arm's housing round
    /// the shoulder axis (both turn about their own axes on the base, at a fixed height).
    pub table: bool,
}

/// The links' capsules, printed by `scripts/fit_arm_capsules.py`: the upper arm and the
/// forearm as their tube and a housing round each joint, the other links one each.
pub const LINK_CAPSULES: [LinkCapsule; 10] = [
    LinkCapsule {
        link: 0,
        frame: 1,
        a: [0.0000, -0.0890, 0.0053],
        b: [0.0000, 0.0881, 0.0053],
        radius: 0.113,
        table: false,
    },
    LinkCapsule {
        link: 1,
        frame: 2,
        a: [0.0000, 0.0000, 0.1162],
        b: [0.0000, 0.0000, 0.2445],
        radius: 0.105,
        table: true,
    },
    LinkCapsule {
        link: 1,
        frame: 2,
        a: [0.6120, 0.0000, 0.0859],
        b: [0.6120, 0.0000, 0.2632],
        radius: 0.119,
        table: false,
    },
    LinkCapsule {
        link: 1,
        frame: 2,
        a: [0.0904, 0.0000, 0.1755],
        b: [0.5220, 0.0000, 0.1755],
        radius: 0.078,
        table: true,
    },
    LinkCapsule {
        link: 2,
        frame: 3,
        a: [0.0000, 0.0000, -0.0089],
        b: [0.0000, 0.0000, 0.1100],
        radius: 0.099,
        table: true,
    },
    LinkCapsule {
        link: 2,
        frame: 3,
        a: [0.5723, 0.0000, -0.0200],
        b: [0.5723, 0.0000, 0.1164],
        radius: 0.099,
        table: true,
    },
    LinkCapsule {
        link: 2,
        frame: 3,
        a: [0.0919, -0.0000, 0.0482],
        b: [0.4805, -0.0000, 0.0482],
        radius: 0.046,
        table: true,
    },
    LinkCapsule {
        link: 3,
        frame: 4,
        a: [-0.0002, -0.0040, -0.0568],
        b: [-0.0002, -0.0040, 0.0620],
        radius: 0.070,
        table: true,
    },
    LinkCapsule {
        link: 4,
        frame: 5,
        a: [0.0000, 0.0037, -0.0573],
        b: [0.0000, 0.0037, 0.0616],
        radius: 0.070,
        table: true,
    },
    LinkCapsule {
        link: 5,
        frame: 6,
        a: [-0.0000, -0.0460, -0.0154],
        b: [-0.0000, 0.0441, -0.0154],
        radius: 0.050,
        table: true,
    },
];

/// One body point: where it is (world), its capsule's radius, which part (an index into
/// [`PART_NAMES`]) and ∂p/∂q_j for each joint (world).
#[derive(Debug, Clone, Copy)]
pub struct BodyPoint {
    pub link: usize,
    pub radius: f64,
    /// Whether the point is held off the table ([`LinkCapsule::table`]).
    pub table: bool,
    pub p: Point3<f64>,
    pub jac: [Vector3<f64>; 6],
}

/// The arm placed at `q`: its DH frames, joint axes and origins (world) and its TCP.
pub struct Posed {
    frames: [Isometry3<f64>; 7],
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
        let frames = std::array::from_fn(|k| base * ur10::to_iso(&frames[k]));
        Posed {
            frames,
            axes,
            origins,
            tcp,
        }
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

    /// Every link capsule ([`LINK_CAPSULES`]) and the gripper's (flange to TCP), placed.
    pub fn capsules(&self) -> impl Iterator<Item = PlacedCapsule> + '_ {
        let tcp = Point3::from(self.tcp.translation.vector);
        LINK_CAPSULES
            .iter()
            .map(|c| {
                let f = &self.frames[c.frame];
                PlacedCapsule {
                    link: c.link,
                    a: f * Point3::from(c.a),
                    b: f * Point3::from(c.b),
                    radius: c.radius,
                    moved_by: c.frame,
                    table: c.table,
                }
            })
            .chain(std::iter::once(PlacedCapsule {
                link: GRIPPER,
                a: self.origins[6],
                b: tcp,
                radius: GRIPPER_RADIUS,
                moved_by: 6,
                table: true,
            }))
    }

    /// Points along each capsule of [`Posed::capsules`], at most `spacing` apart along each
    /// axis, both ends included.
    pub fn body_points(&self, spacing: f64) -> Vec<BodyPoint> {
        let mut out = Vec::new();
        for c in self.capsules() {
            let len = (c.b - c.a).norm();
            if len <= 1e-9 {
                continue;
            }
            // The slack keeps the count fixed as rounding moves a length by an ulp.
            let n = ((len / spacing - 1e-6).ceil() as usize).max(1);
            for k in 0..=n {
                let p = c.a + (c.b - c.a) * (k as f64 / n as f64);
                out.push(BodyPoint {
                    link: c.link,
                    radius: c.radius,
                    table: c.table,
                    p,
                    jac: self.point_jacobian(&p, c.moved_by),
                });
            }
        }
        out
    }
}

/// The gripper's capsule radius (m), flange to TCP: the audit's and the planners' alike.
pub const GRIPPER_RADIUS: f64 = 0.04;

/// The gripper's index among the body's parts (links are 0–5).
pub const GRIPPER: usize = 6;

/// Names of the body's parts by index: the six links, then the gripper.
pub const PART_NAMES: [&str; 7] = [
    "shoulder",
    "upper arm",
    "forearm",
    "wrist 1",
    "wrist 2",
    "wrist 3",
    "gripper",
];

/// A capsule of the body placed in the world.
#[derive(Debug, Clone, Copy)]
pub struct PlacedCapsule {
    /// 0–5 a link, [`GRIPPER`] the gripper.
    pub link: usize,
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius: f64,
    /// The joints that move it: 0..moved_by.
    pub moved_by: usize,
    /// Whether it is held off the table ([`LinkCapsule::table`]).
    pub table: bool,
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
