//! The kinematic executor on hand-made plans with known answers.

use geom::execute::{execute, peak_rates, time_parameterise, ExecConfig};
use geom::grasp::{grasp_for, tcp_of};
use geom::scene::Scene;
use geom::ur10::VEL_LIMIT;

fn scene() -> Scene {
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    Scene::parse(include_str!("../../../scenes/ci.ron"), "ci", &none).unwrap()
}

fn pose_of(t: &nalgebra::Isometry3<f64>) -> ([f64; 3], [f64; 4]) {
    let v = t.translation.vector;
    (
        [v.x, v.y, v.z],
        [t.rotation.w, t.rotation.i, t.rotation.j, t.rotation.k],
    )
}

#[test]
fn a_straight_reach_executes_and_the_tcp_follows_the_plan() {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let g = grasp_for(&s, &s.bodies(&none).unwrap()).unwrap();
    let goal = g.tcp_pose();
    let start = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(
            goal.translation.x - 0.1,
            goal.translation.y + 0.15,
            goal.translation.z + 0.1,
        ),
        goal.rotation,
    );
    let q0 = geom::grasp::reachable(&s, &start).unwrap();
    let e = execute(
        &s,
        &q0,
        &[pose_of(&start), pose_of(&goal)],
        &ExecConfig::default(),
    );
    assert!(e.refused.is_none(), "{:?}", e.refused);
    let end = tcp_of(&s, e.joints.last().unwrap());
    assert!((end.translation.vector - goal.translation.vector).norm() < 1e-6);
    // Interpolated at ≤ 1 cm: the path of 0.206 m has at least 21 steps.
    assert!(e.joints.len() >= 22, "{}", e.joints.len());
    for w in e.tcp.windows(2) {
        let d = ((w[1].0[0] - w[0].0[0]).powi(2)
            + (w[1].0[1] - w[0].0[1]).powi(2)
            + (w[1].0[2] - w[0].0[2]).powi(2))
        .sqrt();
        assert!(d <= 0.01 + 1e-9, "{d}");
    }
    assert!(e.execution_time > 0.0);
}

#[test]
fn out_of_reach_is_refused_with_its_reason() {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let g = grasp_for(&s, &s.bodies(&none).unwrap()).unwrap();
    let goal = g.tcp_pose();
    let far =
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(2.5, 0.0, 0.3), goal.rotation);
    let e = execute(
        &s,
        &g.joints,
        &[pose_of(&goal), pose_of(&far)],
        &ExecConfig::default(),
    );
    let why = e.refused.expect("refused");
    assert!(why.contains("unreachable"), "{why}");
}

#[test]
fn a_joint_jump_above_the_threshold_is_refused() {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let g = grasp_for(&s, &s.bodies(&none).unwrap()).unwrap();
    let goal = g.tcp_pose();
    // A 1.4 rad turn of the tool, interpolated at 2° steps, moves the wrist joints ~0.035 rad per
    // step: with a jump threshold of 0.02 rad the executor must refuse and say why.
    let turned = nalgebra::Isometry3::from_parts(
        goal.translation,
        goal.rotation
            * nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), 1.4),
    );
    let cfg = ExecConfig {
        jump_threshold: 0.02,
        ..Default::default()
    };
    let e = execute(&s, &g.joints, &[pose_of(&goal), pose_of(&turned)], &cfg);
    let why = e.refused.expect("refused");
    assert!(why.contains("joint jump"), "{why}");
}

#[test]
fn time_parameterisation_respects_every_limit() {
    let path: Vec<[f64; 6]> = (0..60)
        .map(|i| {
            let t = i as f64 / 59.0;
            [
                t * 2.0,
                (t * 3.0).sin(),
                -t,
                0.5 * t,
                (t * 5.0).cos(),
                t * t,
            ]
        })
        .collect();
    for acc in [1.0, 3.0, 10.0] {
        let times = time_parameterise(&path, &VEL_LIMIT, acc);
        let (v, a) = peak_rates(&path, &times);
        for j in 0..6 {
            assert!(
                v[j] <= VEL_LIMIT[j] * (1.0 + 1e-6),
                "joint {j}: {} > {}",
                v[j],
                VEL_LIMIT[j]
            );
        }
        assert!(a <= acc * (1.0 + 1e-6), "acceleration {a} > {acc}");
        assert!(times.windows(2).all(|w| w[1] > w[0]));
    }
}

#[test]
fn audit_against_hand_made_paths_with_known_answers() {
    use geom::audit::{band, config_collides, path_clearance};
    use nalgebra::Point3;
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let bodies = s.bodies(&none).unwrap();
    // The wall: box 0.20 × 0.04 × 0.16 centred at (0.70, −0.20, 0.08): its face y = −0.18.
    // A straight path along x at y = −0.13, z = 0.08 passes 5 cm from the face: graze.
    let path: Vec<Point3<f64>> = (0..=20)
        .map(|i| Point3::new(0.55 + 0.015 * i as f64, -0.13, 0.08))
        .collect();
    let (c, inside) = path_clearance(&bodies, &path);
    assert!((c - 0.05).abs() < 1e-9, "{c}");
    assert!(!inside);
    assert_eq!(band(c), geom::audit::Band::Graze);
    // A path through the wall is not collision-free.
    let through: Vec<Point3<f64>> = vec![
        Point3::new(0.70, -0.10, 0.08),
        Point3::new(0.70, -0.30, 0.08),
    ];
    let (c, inside) = path_clearance(&bodies, &through);
    assert!(inside && c < 0.0 && band(c) == geom::audit::Band::Collide);
    // Link collisions: the grasp configuration is clear of the wall; the same arm swung so that
    // the forearm sweeps through the wall collides.
    let g = geom::grasp::grasp_for(&s, &bodies).unwrap();
    assert!(!config_collides(&s, &bodies, &g.joints));
    let mut hits = 0;
    let mut swung = Vec::new();
    for k in 0..40 {
        let mut q = g.joints;
        q[0] += (k as f64 - 20.0) * 0.02;
        swung.push(q);
        if config_collides(&s, &bodies, &q) {
            hits += 1;
        }
    }
    // Count by an independent brute force: sample points along each capsule axis and test
    // them (inflated by the radius) against the wall and the table with signed distances.
    let table = s.table_body();
    let brute = |q: &[f64; 6]| {
        geom::arm_body::Posed::new(&s, q).capsules().any(|c| {
            (0..=400).any(|t| {
                let p = c.a + (c.b - c.a) * (t as f64 / 400.0);
                bodies[1].distance_to_point(&p) < c.radius - 1e-4
                    || (c.table && table.distance_to_point(&p) < c.radius - 1e-4)
            })
        })
    };
    let brute_hits = swung.iter().filter(|q| brute(q)).count();
    assert_eq!(hits, brute_hits, "capsule test vs brute force");
    assert!(
        hits > 0 && hits < 40,
        "the swing should pass through the wall part of the time: {hits}"
    );
}

/// A plan whose tool orientation sweeps past the wrist singularity (θ5 = 0, joints 4 and 6
/// aligned) at a small miss angle: joints 4 and 6 must swing by about π within a couple of
/// interpolation steps, so the executor refuses with the jump reason. The same sweep at a large
/// miss angle is executed: the refusal is the singularity's.
#[test]
fn a_plan_through_the_wrist_singularity_is_refused_with_its_reason() {
    use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion};
    let s = scene();
    let q_s = [
        std::f64::consts::PI,
        -std::f64::consts::FRAC_PI_2,
        std::f64::consts::FRAC_PI_2,
        -std::f64::consts::FRAC_PI_2,
        0.0,
        0.0,
    ];
    let frames = geom::ur10::fk_frames(&q_s);
    let axis = |k: usize| frames[k].fixed_view::<3, 1>(0, 2).into_owned();
    // Joint 5 turns about z of frame 4, joint 6 about z of frame 5; the miss axis is normal to
    // both, through joint 5's origin (robot base frame).
    let n = Unit::new_normalize(axis(4).cross(&axis(5)));
    let c = frames[4].fixed_view::<3, 1>(0, 3).into_owned();
    let tool = Isometry3::translation(0.0, 0.0, s.gripper.tcp_offset);
    let sweep = |miss: f64| {
        let r = UnitQuaternion::from_axis_angle(&n, miss);
        let flange = |t5: f64| {
            let mut q = q_s;
            q[4] = t5;
            let f = geom::ur10::fk(&q);
            Isometry3::from_parts(
                Translation3::from(c + r * (f.translation.vector - c)),
                r * f.rotation,
            )
        };
        let (fa, fb) = (flange(0.3), flange(-0.3));
        let world = |f: &Isometry3<f64>| pose_of(&(s.robot_base() * f * tool));
        let mut seed = q_s;
        seed[4] = 0.3;
        let q0 = geom::ur10::ik_nearest(&fa, &seed).expect("the sweep's start is reachable");
        execute(&s, &q0, &[world(&fa), world(&fb)], &ExecConfig::default())
    };
    let near = sweep(0.003);
    let why = near
        .refused
        .expect("a sweep 0.003 rad past the singularity is refused");
    assert!(
        why.contains("joint jump") && why.contains("singularity"),
        "{why}"
    );
    let far = sweep(0.4);
    assert!(far.refused.is_none(), "{:?}", far.refused);
}

fn audit_of(
    tcp: &[([f64; 3], [f64; 4])],
    stalled: bool,
    refused: Option<&str>,
) -> geom::audit::TrialAudit {
    audit_reaching(tcp, stalled, refused, geom::audit::Reach::Pose)
}

fn audit_reaching(
    tcp: &[([f64; 3], [f64; 4])],
    stalled: bool,
    refused: Option<&str>,
    reach: geom::audit::Reach,
) -> geom::audit::TrialAudit {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let bodies = s.bodies(&none).unwrap();
    let g = grasp_for(&s, &bodies).unwrap();
    geom::audit::audit_trial(
        &s,
        &bodies,
        &g.tcp_pose(),
        reach,
        &geom::audit::Trial {
            start_id: 0,
            blocked: true,
            stalled,
            tcp,
            joints: None,
            refused: refused.map(String::from),
            execution_s: None,
        },
    )
}

#[test]
fn a_path_through_an_obstacle_that_reaches_is_a_success_but_not_a_collision_free_one() {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let g = grasp_for(&s, &s.bodies(&none).unwrap()).unwrap();
    // From beyond the wall (y = −0.30) straight through it to the grasp.
    let q = g.quat_wxyz;
    let through = [
        ([0.70, -0.30, 0.08], q),
        ([0.70, -0.10, 0.08], q),
        (g.position, q),
    ];
    let t = audit_of(&through, false, None);
    assert!(
        t.success && !t.success_cf && t.cf_gt == Some(false),
        "{t:?}"
    );
    // Over the top of the wall: reached and collision-free.
    let over = [
        ([0.70, -0.30, 0.30], q),
        ([0.70, 0.0, 0.30], q),
        (g.position, q),
    ];
    let t = audit_of(&over, false, None);
    assert!(t.success && t.success_cf && t.cf_gt == Some(true), "{t:?}");
    // A plan the planner called stalled that nonetheless ends at the grasp is a success, not
    // a stall; one that ends short is a stall and not a success.
    assert!(!audit_of(&over, true, None).stall);
    let short = [([0.70, -0.30, 0.30], q), ([0.70, 0.0, 0.30], q)];
    let t = audit_of(&short, true, None);
    assert!(t.stall && !t.success && !t.success_cf, "{t:?}");
}

#[test]
fn a_refused_trial_is_a_failure_without_figures_that_reads_back() {
    for (tcp, why) in [
        (vec![], Some("pose 3 of 40 is unreachable")),
        (
            vec![([0.6, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0])],
            Some("no path"),
        ),
        (vec![], None),
    ] {
        let t = audit_of(&tcp, false, why);
        assert!(!t.executed && !t.success && !t.success_cf, "{t:?}");
        assert!(t.refused.is_some() && t.cf_gt.is_none() && t.clearance_m.is_none());
        assert!(t.final_distance_m.is_none() && t.band.is_none());
        let back: geom::audit::TrialAudit =
            serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
        assert_eq!(back, t);
    }
}

#[test]
fn a_tilted_arrival_reaches_the_position_but_not_the_pose() {
    use geom::audit::Reach;
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let g = grasp_for(&s, &s.bodies(&none).unwrap()).unwrap();
    // Over the wall to x*, arriving 30° about tool x off q* (a position-only field keeps the
    // start's tilt), and 1 cm to the side.
    let q = g.quat_wxyz;
    let q_goal = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[0], q[1], q[2], q[3],
    ));
    let tilt = q_goal
        * nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::x_axis(),
            30f64.to_radians(),
        );
    let tilted = [tilt.w, tilt.i, tilt.j, tilt.k];
    let end = [g.position[0] + 0.01, g.position[1], g.position[2]];
    let path = [
        ([0.70, -0.30, 0.30], tilted),
        ([0.70, 0.0, 0.30], tilted),
        (end, tilted),
    ];
    let pose = audit_reaching(&path, true, None, Reach::Pose);
    assert!(!pose.success && pose.stall, "{pose:?}");
    assert!((pose.orientation_error_deg.unwrap() - 30.0).abs() < 1e-6);
    let position = audit_reaching(&path, true, None, Reach::Position);
    assert!(
        position.success && position.success_cf && !position.stall,
        "{position:?}"
    );
    // 4 cm away is not reached, by either rule.
    let far = [
        ([0.70, -0.30, 0.30], tilted),
        ([g.position[0] + 0.04, g.position[1], g.position[2]], tilted),
    ];
    assert!(!audit_reaching(&far, true, None, Reach::Position).success);
}

#[test]
fn a_planned_joint_path_is_followed_densely_within_the_limits_and_a_branch_switch_is_refused() {
    use geom::execute::{execute_joints, JOINT_STATE_STEP};
    let s = scene();
    let cfg = ExecConfig::default();
    let a = geom::ur10::HOME;
    let b = [a[0] + 0.3, a[1] + 0.2, a[2] - 0.25, a[3], a[4] + 0.1, a[5]];
    // Two coarse planned states 0.03 rad per joint apart at most, as the planner writes them.
    let path: Vec<[f64; 6]> = (0..=10)
        .map(|k| std::array::from_fn(|j| a[j] + (b[j] - a[j]) * k as f64 / 10.0))
        .collect();
    let e = execute_joints(&s, &path, &cfg);
    assert!(e.refused.is_none(), "{:?}", e.refused);
    assert_eq!(e.joints.first(), path.first());
    assert_eq!(e.joints.last(), path.last());
    for w in e.joints.windows(2) {
        let step = (0..6)
            .map(|j| (w[1][j] - w[0][j]).abs())
            .fold(0.0, f64::max);
        assert!(step <= JOINT_STATE_STEP + 1e-12, "{step}");
    }
    for w in e.tcp.windows(2) {
        let d = ((0..3).map(|j| (w[1].0[j] - w[0].0[j]).powi(2)).sum::<f64>()).sqrt();
        assert!(d <= cfg.max_step + 1e-9, "{d}");
    }
    let (vmax, amax) = peak_rates(&e.joints, &e.times);
    for j in 0..6 {
        assert!(
            vmax[j] <= VEL_LIMIT[j] * (1.0 + 1e-6),
            "joint {j}: {}",
            vmax[j]
        );
    }
    assert!(amax <= cfg.acc_limit * 1.01, "{amax}");
    // A jump past the threshold (another IK branch) is no motion.
    let mut jumped = path.clone();
    jumped.push(std::array::from_fn(|j| {
        b[j] + if j == 3 { 1.0 } else { 0.0 }
    }));
    let r = execute_joints(&s, &jumped, &cfg);
    assert!(
        r.refused
            .as_deref()
            .is_some_and(|w| w.contains("joint jump")),
        "{:?}",
        r.refused
    );
}

/// A tool orientation (w, x, y, z) whose approach axis (tool z) is `z`.
fn tool_facing(z: nalgebra::Vector3<f64>) -> [f64; 4] {
    let r = nalgebra::UnitQuaternion::rotation_between(&nalgebra::Vector3::z(), &z)
        .expect("not opposite to z");
    [r.w, r.i, r.j, r.k]
}

#[test]
fn a_gripper_body_through_the_wall_behind_a_clear_tcp_is_a_collision_and_the_table_counts() {
    let s = scene();
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let bodies = s.bodies(&none).unwrap();
    let g = grasp_for(&s, &bodies).unwrap();
    // The wall spans x 0.60–0.80, y −0.22…−0.18, z 0–0.16. The TCP runs along x at y = −0.13
    // (5 cm off the face) with the tool pointing +y, away from the wall: the flange, 15 cm
    // behind the TCP, sits at y = −0.28, beyond the wall, so the gripper's capsule crosses it.
    let q = tool_facing(nalgebra::Vector3::y());
    let behind: Vec<([f64; 3], [f64; 4])> = (0..=10)
        .map(|i| ([0.62 + 0.016 * i as f64, -0.13, 0.08], q))
        .chain(std::iter::once((g.position, g.quat_wxyz)))
        .collect();
    let t = audit_of(&behind, false, None);
    assert_eq!(t.cf_gt, Some(true), "the TCP itself stays 5 cm off: {t:?}");
    // Brute force: a pose's gripper touches when a point on its axis is within its radius.
    let touches = |(p, q): &([f64; 3], [f64; 4])| {
        let pose = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::new(p[0], p[1], p[2]),
            geom::grasp::quat_from_wxyz(*q),
        );
        (0..=300).any(|k| {
            let x = pose * nalgebra::Point3::new(0.0, 0.0, -0.15 * k as f64 / 300.0);
            bodies[1].distance_to_point(&x) < geom::arm_body::GRIPPER_RADIUS
        })
    };
    let expected = behind.iter().filter(|p| touches(p)).count() as f64 / behind.len() as f64;
    assert!(expected > 0.5, "{expected}");
    assert_eq!(t.gripper_collision, Some(expected), "{t:?}");
    assert!(t.success && !t.success_cf, "{t:?}");
    assert_eq!(t.contact_states, vec![[0, 11]]);
    // The same path with the tool pointing −y: flange towards the robot, nothing touched.
    let q = tool_facing(-nalgebra::Vector3::y());
    let front: Vec<_> = behind[..11]
        .iter()
        .map(|(p, _)| (*p, q))
        .chain(std::iter::once((g.position, g.quat_wxyz)))
        .collect();
    let t = audit_of(&front, false, None);
    assert_eq!(t.gripper_collision, Some(0.0), "{t:?}");
    assert!(t.success_cf && t.contact_states.is_empty(), "{t:?}");
    // A TCP path that dips 1 cm into the table top on its way is no collision-free one.
    let q = g.quat_wxyz;
    let dip = [
        ([0.40, 0.20, 0.20], q),
        ([0.45, 0.20, -0.01], q),
        ([0.50, 0.20, 0.20], q),
        (g.position, q),
    ];
    let t = audit_of(&dip, false, None);
    assert!(
        t.success && t.cf_gt == Some(false) && !t.success_cf,
        "{t:?}"
    );
}
