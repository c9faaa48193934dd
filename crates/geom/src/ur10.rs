//! UR10 (classic CB-series) kinematics: standard DH forward kinematics of every joint origin and
//! the flange, and closed-form inverse kinematics with all (up to 8) solutions.
//!
//! DH (Universal Robots' published table; ros-industrial `ur_kinematics`): d1 0.1273,
//! a2 −0.612, a3 −0.5723, d4 0.163941, d5 0.1157, d6 0.0922 m, α = (π/2, 0, 0, π/2, −π/2, 0), no
//! joint offsets. Frame 0 is the controller's `base` (ROS `base_link` is it rotated 180° about
//! z); the DH flange is URDF `tool0`. Not the UR10e (d1 0.1807).
//!
//! IK derivation (why each line holds): joints 2–4 are parallel, so with z1 = (s1, −c1, 0):
//! z1·p05 = d4 fixes θ1 (two roots); z1·a = c5 fixes θ5 (±); z1·n = s5 c6 and z1·o = −s5 s6 fix
//! θ6; then frame 4's origin in frame 1 is (a2 c2 + a3 c23, a2 s2 + a3 s23, d4): planar 2R for
//! θ2, θ3 (elbow ±), and θ4 from the remaining rotation. Every candidate is checked by FK.

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

pub const D1: f64 = 0.1273;
pub const A2: f64 = -0.612;
pub const A3: f64 = -0.5723;
pub const D4: f64 = 0.163941;
pub const D5: f64 = 0.1157;
pub const D6: f64 = 0.0922;
const A: [f64; 6] = [0.0, A2, A3, 0.0, 0.0, 0.0];
const D: [f64; 6] = [D1, 0.0, 0.0, D4, D5, D6];
const ALPHA: [f64; 6] = [
    std::f64::consts::FRAC_PI_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// Joint limits (rad): ±2π on every joint.
pub const JOINT_LIMIT: f64 = 2.0 * std::f64::consts::PI;
/// Velocity limits (rad/s): 120°/s base and shoulder, 180°/s elbow and wrists.
pub const VEL_LIMIT: [f64; 6] = [
    120f64.to_radians(),
    120f64.to_radians(),
    180f64.to_radians(),
    180f64.to_radians(),
    180f64.to_radians(),
    180f64.to_radians(),
];

pub type Joints = [f64; 6];

fn dh(i: usize, theta: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = ALPHA[i].sin_cos();
    Matrix4::new(
        ct,
        -st * ca,
        st * sa,
        A[i] * ct, //
        st,
        ct * ca,
        -ct * sa,
        A[i] * st, //
        0.0,
        sa,
        ca,
        D[i], //
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

/// Frames 0..=6 (base, after each joint; frame 6 is the flange) in the robot base frame.
pub fn fk_frames(q: &Joints) -> [Matrix4<f64>; 7] {
    let mut out = [Matrix4::identity(); 7];
    for i in 0..6 {
        out[i + 1] = out[i] * dh(i, q[i]);
    }
    out
}

/// The flange pose in the robot base frame.
pub fn fk(q: &Joints) -> Isometry3<f64> {
    to_iso(&fk_frames(q)[6])
}

/// Joint origins 0..=6 (base origin first, flange last) in the robot base frame.
pub fn joint_origins(q: &Joints) -> [Vector3<f64>; 7] {
    let f = fk_frames(q);
    std::array::from_fn(|i| Vector3::new(f[i][(0, 3)], f[i][(1, 3)], f[i][(2, 3)]))
}

pub fn to_iso(m: &Matrix4<f64>) -> Isometry3<f64> {
    let r = Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

fn wrap(a: f64) -> f64 {
    let mut x = a % (2.0 * std::f64::consts::PI);
    if x > std::f64::consts::PI {
        x -= 2.0 * std::f64::consts::PI;
    } else if x <= -std::f64::consts::PI {
        x += 2.0 * std::f64::consts::PI;
    }
    x
}

/// Position and rotation error between two poses (m, rad).
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (
        (a.translation.vector - b.translation.vector).norm(),
        a.rotation.angle_to(&b.rotation),
    )
}

/// All IK solutions of a flange pose (base frame), angles wrapped to (−π, π], each verified by
/// FK to 1e-9. At a wrist singularity (s5 ≈ 0) θ6 is free and set to `q6_hint`.
pub fn ik(target: &Isometry3<f64>, q6_hint: f64) -> Vec<Joints> {
    let m = target.to_homogeneous();
    let (n, o, a) = (
        m.fixed_view::<3, 1>(0, 0).into_owned(),
        m.fixed_view::<3, 1>(0, 1).into_owned(),
        m.fixed_view::<3, 1>(0, 2).into_owned(),
    );
    let p = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    let p05 = p - D6 * a;
    let r = (p05.x * p05.x + p05.y * p05.y).sqrt();
    let mut sols: Vec<Joints> = Vec::new();
    if r < D4.abs() - 1e-12 {
        return sols;
    }
    let psi = p05.y.atan2(p05.x);
    let phi = (D4 / r).clamp(-1.0, 1.0).asin();
    for t1 in [psi + phi, psi + std::f64::consts::PI - phi] {
        let (s1, c1) = t1.sin_cos();
        // θ5 by atan2 of both its sine and cosine: acos(c5) loses half the digits near the
        // wrist singularity (c5 ≈ 1 at θ5 = 1e-8 is 1 − 5e-17), and the FK check discards it.
        let c5 = a.x * s1 - a.y * c1;
        let s5a = ((n.x * s1 - n.y * c1).powi(2) + (o.x * s1 - o.y * c1).powi(2)).sqrt();
        let t5a = s5a.atan2(c5);
        for t5 in [t5a, -t5a] {
            let s5 = t5.sin();
            let t6 = if s5.abs() < 1e-10 {
                q6_hint
            } else {
                let zn = n.x * s1 - n.y * c1;
                let zo = o.x * s1 - o.y * c1;
                (-zo / s5).atan2(zn / s5)
            };
            // Frame 4 relative to frame 1.
            let t01 = dh(0, t1);
            let t45 = dh(4, t5);
            let t56 = dh(5, t6);
            let Some(t01i) = t01.try_inverse() else {
                continue;
            };
            let Some(t45i) = t45.try_inverse() else {
                continue;
            };
            let Some(t56i) = t56.try_inverse() else {
                continue;
            };
            let t14 = t01i * m * t56i * t45i;
            let (x, y) = (t14[(0, 3)], t14[(1, 3)]);
            let c3 = (x * x + y * y - A2 * A2 - A3 * A3) / (2.0 * A2 * A3);
            if c3.abs() > 1.0 + 1e-12 {
                continue;
            }
            let t3a = c3.clamp(-1.0, 1.0).acos();
            for t3 in [t3a, -t3a] {
                let s3 = t3.sin();
                let t2 = y.atan2(x) - (A3 * s3).atan2(A2 + A3 * t3.cos());
                let t234 = t14[(1, 0)].atan2(t14[(0, 0)]);
                let t4 = t234 - t2 - t3;
                let q = [wrap(t1), wrap(t2), wrap(t3), wrap(t4), wrap(t5), wrap(t6)];
                let (dp, dr) = pose_error(&fk(&q), target);
                if dp < 1e-9 && dr < 1e-9 && !sols.iter().any(|s| joint_distance(s, &q) < 1e-9) {
                    sols.push(q);
                }
            }
        }
    }
    sols
}

/// The IK branch a configuration lies on: (shoulder, elbow, wrist) as [`ik`] enumerates them —
/// which root of θ1 (ψ + φ or ψ + π − φ, from the wrist centre's bearing ψ and φ = asin(d4/r)),
/// the sign of θ3 and the sign of θ5. Configurations on one branch reach each pose once, so a
/// start and a goal on the same branch are joined without passing a singularity.
pub fn branch(q: &Joints) -> [bool; 3] {
    let m = fk_frames(q)[6];
    let a = Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]);
    let p05 = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]) - D6 * a;
    let r = (p05.x * p05.x + p05.y * p05.y).sqrt().max(D4.abs());
    let psi = p05.y.atan2(p05.x);
    let phi = (D4 / r).clamp(-1.0, 1.0).asin();
    let first =
        wrap(q[0] - (psi + phi)).abs() <= wrap(q[0] - (psi + std::f64::consts::PI - phi)).abs();
    [first, wrap(q[2]) >= 0.0, wrap(q[4]) >= 0.0]
}

/// Largest absolute joint difference, each joint compared modulo 2π.
pub fn joint_distance(a: &Joints, b: &Joints) -> f64 {
    (0..6).map(|i| wrap(a[i] - b[i]).abs()).fold(0.0, f64::max)
}

/// The IK solution nearest `seed`, unwrapped (±2π) to lie closest to the seed within the
/// joint limits: what a Cartesian executor follows.
pub fn ik_nearest(target: &Isometry3<f64>, seed: &Joints) -> Option<Joints> {
    ik(target, seed[5])
        .iter()
        .map(|s| unwrap_near(s, seed))
        .min_by(|x, y| squared_distance(x, seed).total_cmp(&squared_distance(y, seed)))
}

/// A solution unwrapped (±2π per joint) to lie closest to `seed` within the joint limits.
pub fn unwrap_near(s: &Joints, seed: &Joints) -> Joints {
    let mut q = *s;
    for i in 0..6 {
        q[i] = seed[i] + wrap(s[i] - seed[i]);
        if q[i].abs() > JOINT_LIMIT {
            q[i] = s[i];
        }
    }
    q
}

/// Sum of squared joint differences: how [`ik_nearest`] ranks solutions.
pub fn squared_distance(a: &Joints, b: &Joints) -> f64 {
    (0..6).map(|i| (a[i] - b[i]).powi(2)).sum()
}

/// The documented home configuration: facing +x of the base (θ1 = π: at θ1 = 0 this DH reaches
/// toward −x), upper arm up, forearm forward, tool pointing straight down.
pub const HOME: Joints = [
    std::f64::consts::PI,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(state: &mut u64) -> f64 {
        *state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*state >> 11) as f64) / ((1u64 << 53) as f64)
    }

    #[test]
    fn zero_configuration_matches_published_geometry() {
        // At q = 0 the UR10 is stretched out along −x of the base: the flange sits at
        // x = a2 + a3, y = −(d4 + d6), z = d1 − d5.
        let t = fk(&[0.0; 6]);
        let p = t.translation.vector;
        assert!((p.x - (A2 + A3)).abs() < 1e-12, "{p}");
        assert!((p.y - (-(D4 + D6))).abs() < 1e-12, "{p}");
        assert!((p.z - (D1 - D5)).abs() < 1e-12, "{p}");
        let o = joint_origins(&[0.0; 6]);
        assert!((o[1] - Vector3::new(0.0, 0.0, D1)).norm() < 1e-12);
        assert!((o[2] - Vector3::new(A2, 0.0, D1)).norm() < 1e-12);
        assert!((o[3] - Vector3::new(A2 + A3, 0.0, D1)).norm() < 1e-12);
    }

    #[test]
    fn fk_of_ik_is_identity_on_random_poses_and_ik_finds_the_generating_joints() {
        let mut s = 12345u64;
        let mut checked = 0;
        let mut with8 = 0;
        while checked < 10_000 {
            let q: Joints =
                std::array::from_fn(|_| (lcg(&mut s) * 2.0 - 1.0) * std::f64::consts::PI);
            let t = fk(&q);
            let sols = ik(&t, 0.0);
            assert!(!sols.is_empty(), "no IK for a pose made by FK of {q:?}");
            for sol in &sols {
                let (dp, dr) = pose_error(&fk(sol), &t);
                assert!(dp < 1e-9 && dr < 1e-9, "FK(IK) off by {dp} m, {dr} rad");
            }
            // The configuration that made the pose is among the solutions (unless singular).
            if q[4].sin().abs() > 1e-3 {
                assert!(
                    sols.iter().any(|s| joint_distance(s, &q) < 1e-7),
                    "IK misses the generating joints {q:?}: {sols:?}"
                );
            }
            if sols.len() == 8 {
                with8 += 1;
            }
            checked += 1;
        }
        assert!(
            with8 > 5000,
            "most generic poses have 8 solutions; got {with8}"
        );
    }

    #[test]
    fn the_eight_solutions_of_a_pose_lie_on_eight_branches_and_a_configuration_keeps_its_own() {
        let mut s = 99u64;
        let mut checked = 0;
        while checked < 2000 {
            let q: Joints =
                std::array::from_fn(|_| (lcg(&mut s) * 2.0 - 1.0) * std::f64::consts::PI);
            let sols = ik(&fk(&q), 0.0);
            if sols.len() != 8 || q[4].sin().abs() < 1e-2 || q[2].sin().abs() < 1e-2 {
                continue;
            }
            let mut seen: Vec<[bool; 3]> = sols.iter().map(branch).collect();
            seen.sort();
            seen.dedup();
            assert_eq!(
                seen.len(),
                8,
                "{q:?}: {:?}",
                sols.iter().map(branch).collect::<Vec<_>>()
            );
            // Moving a little keeps the branch.
            let near: Joints = std::array::from_fn(|j| q[j] + 1e-4);
            assert_eq!(branch(&q), branch(&near));
            checked += 1;
        }
    }

    #[test]
    fn home_faces_plus_x_with_the_tool_down() {
        let t = fk(&HOME);
        let p = t.translation.vector;
        assert!(p.x > 0.5 && p.z > 0.5, "{p}");
        assert!((t.rotation * Vector3::z() + Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn unreachable_pose_has_no_solution() {
        let far = Isometry3::translation(3.0, 0.0, 0.5);
        assert!(ik(&far, 0.0).is_empty());
    }

    #[test]
    fn nearest_solution_is_the_seed_itself_when_seeded_exactly() {
        let q = [0.3, -1.2, 1.4, -1.7, -1.5, 0.4];
        let got = ik_nearest(&fk(&q), &q).unwrap();
        assert!(joint_distance(&got, &q) < 1e-9);
    }

    #[test]
    fn ik_keeps_the_generating_configuration_next_to_the_wrist_singularity() {
        for e in 3..=10 {
            let q5 = 10f64.powi(-e);
            let q = [0.4, -1.1, 1.3, -0.9, q5, 0.7];
            let sols = ik(&fk(&q), q[5]);
            for s in &sols {
                let (dp, dr) = pose_error(&fk(s), &fk(&q));
                assert!(
                    dp < 1e-9 && dr < 1e-9,
                    "q5 = 1e-{e}: FK(IK) off by {dp}, {dr}"
                );
            }
            // Beyond 1e-9 the wrist is singular to the check's precision: θ4 and θ6 trade off
            // and the hint fixes θ6, so the pose, not the joint vector, is what must come back.
            if e <= 9 {
                assert!(
                    sols.iter().any(|s| joint_distance(s, &q) < 1e-6),
                    "q5 = 1e-{e}: the generating configuration is missing from {} solutions",
                    sols.len()
                );
                assert_eq!(sols.len(), 8, "q5 = 1e-{e}");
            } else {
                assert!(!sols.is_empty(), "q5 = 1e-{e}");
            }
        }
    }
}
