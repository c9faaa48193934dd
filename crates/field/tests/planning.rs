//! The descent planner on analytic potentials with known answers.

use field::plan::{
    decimate, descend, descend_with_escapes, rotation_vector_to, EscapeConfig, EscapeKind,
    GuardConfig, PlanConfig, Status,
};
use geom::rng::Rng;
use nalgebra::{Unit, UnitQuaternion, Vector3};

fn goal() -> ([f64; 3], [f64; 4]) {
    ([0.7, 0.0, 0.2], [0.0, 1.0, 0.0, 0.0])
}

fn goal_rotation() -> UnitQuaternion<f64> {
    let q = goal().1;
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// The gradients of an SE(3) bowl about the goal: φ = ‖x − x*‖ + ½ θ², θ the angle of q q*⁻¹,
/// so ∇_x φ = unit(x − x*) and ∇_r φ = r.
fn bowl_gradient() -> impl Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) {
    let (xg, _) = goal();
    let q_star = goal_rotation();
    move |x, q| {
        let d = Vector3::new(x[0] - xg[0], x[1] - xg[1], x[2] - xg[2]);
        let gx = if d.norm() > 1e-12 { d / d.norm() } else { d };
        let r = rotation_vector_to(q, &q_star);
        ([gx.x, gx.y, gx.z], [r.x, r.y, r.z])
    }
}

#[test]
fn converges_on_an_se3_bowl_from_random_starts() {
    let (xg, _) = goal();
    let q_star = goal_rotation();
    let grad = bowl_gradient();
    let mut rng = Rng::new(4);
    for _ in 0..20 {
        let x = [
            xg[0] + rng.range(-0.4, 0.4),
            xg[1] + rng.range(-0.4, 0.4),
            xg[2] + rng.range(-0.1, 0.3),
        ];
        let q = UnitQuaternion::from_axis_angle(
            &Unit::new_normalize(rng.unit_vector()),
            rng.range(0.0, 2.5),
        ) * q_star;
        let r = descend(
            &grad,
            &(x, [q.w, q.i, q.j, q.k]),
            &goal(),
            &PlanConfig::default(),
        );
        assert_eq!(r.status, Status::Reached, "{r:?}");
        assert!(r.final_distance < 0.005 && r.final_angle_deg < 2.0);
    }
}

#[test]
fn with_turn_within_the_orientation_holds_until_that_distance_and_still_converges() {
    let (xg, _) = goal();
    let q_star = goal_rotation();
    let grad = bowl_gradient();
    let cfg = PlanConfig {
        turn_within_m: Some(0.15),
        ..PlanConfig::default()
    };
    let q0 = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.7) * q_star;
    let start = ([xg[0] - 0.5, xg[1] + 0.2, xg[2]], [q0.w, q0.i, q0.j, q0.k]);
    let r = descend(&grad, &start, &goal(), &cfg);
    assert_eq!(r.status, Status::Reached, "{r:?}");
    assert!(r.final_distance < 0.005 && r.final_angle_deg < 2.0);
    // Every pose farther than 15 cm from x* keeps the start's orientation (up to the
    // quaternion's renormalisation).
    let far: Vec<_> = r
        .path
        .iter()
        .filter(|p| Vector3::from(p.0).metric_distance(&Vector3::from(xg)) > 0.15)
        .collect();
    assert!(far.len() > 20, "{} far poses", far.len());
    assert!(
        far.iter().all(|p| p.1 == start.1),
        "the gripper turned far from x*"
    );
    // The plan counts the steps the gate held: one per step taken from a pose farther than
    // 15 cm (every pose of the path but the last is a step's origin).
    let held = r.path[..r.path.len() - 1]
        .iter()
        .filter(|p| Vector3::from(p.0).metric_distance(&Vector3::from(xg)) > 0.15)
        .count();
    assert_eq!(r.rescues.gated_steps, held);
    assert!(r.rescues.escapes.is_empty() && r.rescues.guarded_steps == 0);
    let ungated = descend(&grad, &start, &goal(), &PlanConfig::default());
    assert!(ungated.rescues.is_empty(), "{:?}", ungated.rescues);
}

#[test]
fn reports_stall_at_a_spurious_minimum() {
    let (xg, qg) = goal();
    let trap = [0.4, 0.3, 0.2];
    // A gradient field with a second stationary point (a local minimum) at `trap`.
    let grad = |x: &[f64; 3], _: &UnitQuaternion<f64>| {
        let dt = Vector3::new(x[0] - trap[0], x[1] - trap[1], x[2] - trap[2]);
        let dg = Vector3::new(x[0] - xg[0], x[1] - xg[1], x[2] - xg[2]);
        let g = dt * dg.norm_squared() + dg * dt.norm_squared();
        ([g.x, g.y, g.z], [0.0; 3])
    };
    let start = ([0.42, 0.32, 0.21], qg);
    let r = descend(&grad, &start, &goal(), &PlanConfig::default());
    assert_eq!(
        r.status,
        Status::Stall,
        "{:?} after {} iterations at {:?}",
        r.status,
        r.iterations,
        r.path.last()
    );
}

#[test]
fn waypoints_stay_within_tolerance_of_the_dense_path() {
    let path: Vec<([f64; 3], [f64; 4])> = (0..400)
        .map(|i| {
            let t = i as f64 / 399.0;
            let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), t * 1.5);
            ([t, (t * 6.0).sin() * 0.1, 0.2], [q.w, q.i, q.j, q.k])
        })
        .collect();
    let tol = 0.005;
    let w = decimate(&path, tol, 2f64.to_radians());
    assert!(
        w.len() < path.len() / 4 && w.len() > 5,
        "{} waypoints",
        w.len()
    );
    assert_eq!(w.first(), path.first());
    assert_eq!(w.last(), path.last());
    // Every dense point lies within tol of the polyline through the waypoints.
    for p in &path {
        let pv = Vector3::from(p.0);
        let best = w
            .windows(2)
            .map(|s| {
                let (a, b) = (Vector3::from(s[0].0), Vector3::from(s[1].0));
                let ab = b - a;
                let t = ((pv - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
                (a + ab * t - pv).norm()
            })
            .fold(f64::INFINITY, f64::min);
        assert!(best <= tol + 1e-12, "{best}");
    }
}

/// The three-point potential φ(x, q) = Σ_k ψ(x + R o_k) of the analytic goal basin
/// ψ(p) = k (p − x*)ᵀ A (p − x*), A = R*(1.1 tr(M) I − M)R*ᵀ / (1.1 tr(M)), M = Σ_k o_k o_kᵀ:
/// ∇_x φ = Σ_k ∇ψ(p_k), ∇_r φ = Σ_k (R o_k) × ∇ψ(p_k), written here independently of the
/// model's code.
fn three_point_gradient(
    offsets: [[f64; 3]; 3],
    goal: &([f64; 3], [f64; 4]),
) -> impl Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) {
    let (xg, qg) = *goal;
    let q_star =
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qg[0], qg[1], qg[2], qg[3]));
    let m: nalgebra::Matrix3<f64> = offsets
        .iter()
        .map(|o| Vector3::from(*o) * Vector3::from(*o).transpose())
        .sum();
    let r = q_star.to_rotation_matrix().into_inner();
    let a = r * (nalgebra::Matrix3::identity() * 1.1 * m.trace() - m) * r.transpose()
        / (1.1 * m.trace());
    let xg = Vector3::from(xg);
    move |x, q| {
        let (mut gx, mut gr) = (Vector3::zeros(), Vector3::zeros());
        for o in &offsets {
            let arm = q * Vector3::from(*o);
            let g = a * (Vector3::from(*x) + arm - xg) * (2.0 * STIFFNESS);
            gx += g;
            gr += arm.cross(&g);
        }
        ([gx.x, gx.y, gx.z], [gr.x, gr.y, gr.z])
    }
}

/// The basin's scale: slopes of a few units at 10 cm, where a trained field has them.
const STIFFNESS: f64 = 100.0;

/// A start 0.35 m from x*, rotated by `deg` about the goal's tool axis `axis` (0 = x, 1 = y, 2 = z).
fn tilted_start(axis: usize, deg: f64) -> ([f64; 3], [f64; 4]) {
    let (xg, qg) = goal();
    let q_star =
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qg[0], qg[1], qg[2], qg[3]));
    let tool_axis = q_star * Vector3::ith(axis, 1.0);
    let q =
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(tool_axis), deg.to_radians()) * q_star;
    (
        [xg[0] - 0.2, xg[1] + 0.2, xg[2] + 0.2],
        [q.w, q.i, q.j, q.k],
    )
}

/// The model's `palm_and_tips` set for a 9 cm grasp: the palm 5.4 cm behind the tips, centred
/// on the TCP.
const PALM_AND_TIPS: [[f64; 3]; 3] = [
    [0.0, 0.0, -0.036],
    [0.0, 0.045, 0.018],
    [0.0, -0.045, 0.018],
];

#[test]
fn starts_tilted_40_degrees_about_each_tool_axis_converge_to_within_one_degree() {
    let cfg = PlanConfig {
        eps_pos: 0.002,
        eps_rot_deg: 1.0,
        ..PlanConfig::default()
    };
    let grad = three_point_gradient(PALM_AND_TIPS, &goal());
    for axis in 0..3 {
        for deg in [40.0, -40.0] {
            let r = descend(&grad, &tilted_start(axis, deg), &goal(), &cfg);
            assert_eq!(
                r.status,
                Status::Reached,
                "tool axis {axis}, {deg}°: {:?} at {:.4} m, {:.2}°",
                r.status,
                r.final_distance,
                r.final_angle_deg
            );
            assert!(r.final_angle_deg <= 1.0 && r.final_distance <= 0.002);
        }
    }
}

#[test]
fn collinear_gripper_points_leave_a_tilt_about_the_finger_line_uncorrected() {
    // The paper's set: the centre at the TCP, on the line of the finger tips (tool y).
    let collinear = [[0.0; 3], [0.0, 0.045, 0.0], [0.0, -0.045, 0.0]];
    let grad = three_point_gradient(collinear, &goal());
    let r = descend(
        &grad,
        &tilted_start(1, 40.0),
        &goal(),
        &PlanConfig::default(),
    );
    assert_ne!(r.status, Status::Reached);
    assert!(r.final_distance < 0.005, "{:.4} m", r.final_distance);
    assert!(
        (r.final_angle_deg - 40.0).abs() < 1.0,
        "{:.2}°",
        r.final_angle_deg
    );
}

/// φ = ‖x − x*‖ + ½θ² − A·exp(−‖x − t‖² / 2σ²): the SE(3) bowl with a dip at `t`, 25 cm
/// from x*, deep enough (A/σ > e^½) to hold a local minimum, and a rim round it that descent
/// from inside cannot cross. Returns (φ, ∇ₓφ, ∇ᵣφ).
fn bowl_with_a_dip(x: &[f64; 3], q: &UnitQuaternion<f64>) -> (f64, [f64; 3], [f64; 3]) {
    let (xg, qg) = goal();
    let q_star =
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qg[0], qg[1], qg[2], qg[3]));
    let t = Vector3::new(xg[0] - 0.25, xg[1], xg[2]);
    let (a, sigma) = (0.08, 0.03);
    let p = Vector3::from(*x);
    let d = p - Vector3::from(xg);
    let e = p - t;
    let dip = a * (-e.norm_squared() / (2.0 * sigma * sigma)).exp();
    let r = rotation_vector_to(q, &q_star);
    let phi = d.norm() + 0.5 * r.norm_squared() - dip;
    let gx = d / d.norm().max(1e-12) + e * (dip / (sigma * sigma));
    (phi, [gx.x, gx.y, gx.z], [r.x, r.y, r.z])
}

#[test]
fn a_stall_in_a_dip_escapes_by_a_jump_to_lower_potential_and_then_reaches() {
    let (xg, qg) = goal();
    let grad = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (_, gx, gr) = bowl_with_a_dip(x, q);
        (gx, gr)
    };
    let value = |x: &[f64; 3], q: &UnitQuaternion<f64>| bowl_with_a_dip(x, q).0;
    let start = ([xg[0] - 0.4, xg[1] + 0.01, xg[2]], qg);
    let cfg = PlanConfig::default();
    let plain = descend(&grad, &start, &goal(), &cfg);
    assert_eq!(plain.status, Status::Stall, "{:?}", plain.path.last());
    assert!(
        (plain.final_distance - 0.25).abs() < 0.03,
        "stalls in the dip: {}",
        plain.final_distance
    );
    // Leaving the dip climbs its rim: a jump allowed to rise 0.1 escapes, one allowed none
    // does not (and the plan is then the plain descent's).
    let esc = EscapeConfig {
        max_rise: 0.1,
        ..Default::default()
    };
    let r = descend_with_escapes(&grad, &value, &start, &goal(), &cfg, &esc);
    assert_eq!(r.status, Status::Reached, "{:?}", r.path.last());
    assert!(r.final_distance < cfg.eps_pos && r.final_angle_deg < cfg.eps_rot_deg);
    // The dense path starts as the plain descent did and stays dense through the jump.
    assert_eq!(r.path[..plain.path.len()], plain.path[..]);
    let densest = cfg.max_step.max(esc.check_step);
    for w in r.path.windows(2) {
        let step = (Vector3::from(w[1].0) - Vector3::from(w[0].0)).norm();
        assert!(step <= densest + 1e-9, "{step}");
    }
    // The plan says it was rescued: one jump, taken where the plain descent stalled, from the
    // dip's φ to a lower one, over a rise within the allowance — each figure against φ itself.
    assert!(plain.rescues.is_empty());
    assert_eq!(
        plain.first_stall(),
        Some((plain.final_distance, plain.final_angle_deg))
    );
    assert_eq!(r.first_stall(), plain.first_stall());
    assert_eq!(r.status, Status::Reached);
    let [taken] = &r.rescues.escapes[..] else {
        panic!("one escape: {:?}", r.rescues)
    };
    assert!(
        matches!(taken.kind, EscapeKind::Jump { m } if esc.radii.contains(&m)),
        "{taken:?}"
    );
    assert_eq!(taken.after_iterations, plain.iterations);
    assert_eq!(&taken.at, plain.path.last().unwrap());
    let at = |p: &([f64; 3], [f64; 4])| {
        let q = nalgebra::Quaternion::new(p.1[0], p.1[1], p.1[2], p.1[3]);
        value(&p.0, &UnitQuaternion::from_quaternion(q))
    };
    assert_eq!(taken.phi_from, at(plain.path.last().unwrap()));
    let landed = &r.path[plain.path.len() - 1
        + ((match taken.kind {
            EscapeKind::Jump { m } => m,
            EscapeKind::Turn { .. } => unreachable!(),
        } / esc.check_step)
            .ceil() as usize)];
    assert!(
        (taken.phi_to - at(landed)).abs() < 1e-12,
        "{taken:?} vs {}",
        at(landed)
    );
    assert!(taken.phi_to < taken.phi_from && taken.rise > 0.0 && taken.rise <= esc.max_rise);
    let rimless = EscapeConfig {
        max_rise: 0.0,
        ..Default::default()
    };
    let held = descend_with_escapes(&grad, &value, &start, &goal(), &cfg, &rimless);
    assert_eq!(held.status, Status::Stall);
    assert_eq!(held.path, plain.path);
    assert!(held.rescues.escapes.is_empty() && held.first_stall().is_some());
    let off = EscapeConfig {
        tries: 0,
        ..Default::default()
    };
    assert_eq!(
        descend_with_escapes(&grad, &value, &start, &goal(), &cfg, &off).path,
        plain.path
    );
}

/// Signed distance (m) in the x-y plane to a slab x ∈ [0.45, 0.5], y ∈ [−0.15, 0.15] (any z),
/// with its gradient.
fn slab_sdf(p: &[f64; 3]) -> (f64, [f64; 3]) {
    let (c, h) = ([0.475, 0.0], [0.025, 0.15]);
    let q = [(p[0] - c[0]).abs() - h[0], (p[1] - c[1]).abs() - h[1]];
    let sign = [(p[0] - c[0]).signum(), (p[1] - c[1]).signum()];
    let outside = (q[0].max(0.0).powi(2) + q[1].max(0.0).powi(2)).sqrt();
    if outside > 0.0 {
        let g = [
            q[0].max(0.0) / outside * sign[0],
            q[1].max(0.0) / outside * sign[1],
            0.0,
        ];
        (outside, g)
    } else if q[0] > q[1] {
        (q[0], [sign[0], 0.0, 0.0])
    } else {
        (q[1], [0.0, sign[1], 0.0])
    }
}

/// The clearance head's target shape on the slab: ρ = clamp(1 − sdf / 0.1, 0, 1)², with ∇ρ.
fn slab_rho(p: &[f64; 3]) -> (f64, [f64; 3]) {
    let (d, g) = slab_sdf(p);
    let t = (1.0 - d / 0.1).clamp(0.0, 1.0);
    let slope = if d > 0.0 && d < 0.1 {
        -2.0 * t / 0.1
    } else {
        0.0
    };
    (t * t, g.map(|v| v * slope))
}

#[test]
fn the_guard_removes_only_the_climb_into_the_margin_and_only_away_from_the_goal() {
    let guard = GuardConfig {
        above: 0.5,
        outside_m: 0.1,
    };
    let into = [-1.0, 0.5, 0.0]; // descent (−gx) moves along +x, up ∇ρ̂ = +x
    let up_rho = [2.0, 0.0, 0.0];
    assert_eq!(guard.apply(into, 0.8, up_rho, 0.3), [0.0, 0.5, 0.0]);
    // Below the threshold, near the goal, or moving away from the hull: untouched.
    assert_eq!(guard.apply(into, 0.4, up_rho, 0.3), into);
    assert_eq!(guard.apply(into, 0.8, up_rho, 0.05), into);
    let away = [1.0, 0.5, 0.0];
    assert_eq!(guard.apply(away, 0.8, up_rho, 0.3), away);
    for bad in [(0.0, 0.1), (1.0, 0.1), (0.5, -0.1), (0.5, f64::NAN)] {
        let e = GuardConfig {
            above: bad.0,
            outside_m: bad.1,
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("guard: above"), "{e}");
    }
}

#[test]
fn a_guarded_descent_slides_round_a_slab_that_the_bowl_leads_straight_through() {
    // The goal lies beyond the slab's end in y, the start behind it: the straight line crosses
    // the slab at y ≈ 0.1.
    let goal = ([0.7, 0.25, 0.2], goal().1);
    let start = ([0.2, -0.05, 0.2], goal.1);
    let bowl = |x: &[f64; 3], _: &UnitQuaternion<f64>| {
        let d = Vector3::new(x[0] - goal.0[0], x[1] - goal.0[1], x[2] - goal.0[2]);
        let g = if d.norm() > 1e-12 { d / d.norm() } else { d };
        ([g.x, g.y, g.z], [0.0; 3])
    };
    let guard = GuardConfig {
        above: 0.5,
        outside_m: 0.1,
    };
    let guarded = |x: &[f64; 3], q: &UnitQuaternion<f64>| {
        let (gx, gr) = bowl(x, q);
        let (rho, grad_rho) = slab_rho(x);
        let to_goal = (0..3)
            .map(|j| (x[j] - goal.0[j]).powi(2))
            .sum::<f64>()
            .sqrt();
        (guard.apply(gx, rho, grad_rho, to_goal), gr)
    };
    let closest = |r: &field::plan::PlanResult| {
        r.path
            .iter()
            .map(|p| slab_sdf(&p.0).0)
            .fold(f64::INFINITY, f64::min)
    };
    let cfg = PlanConfig::default();
    let plain = descend(&bowl, &start, &goal, &cfg);
    assert_eq!(plain.status, Status::Reached);
    assert!(
        closest(&plain) < -0.02,
        "the bowl goes through: {}",
        closest(&plain)
    );
    let r = descend(&guarded, &start, &goal, &cfg);
    assert_eq!(r.status, Status::Reached, "{:?}", r.status);
    assert!(
        closest(&r) > 0.0,
        "the guarded path entered the slab: {}",
        closest(&r)
    );
}

#[test]
fn every_planner_setting_out_of_range_is_refused_by_name_and_the_defaults_are_valid() {
    PlanConfig::default().validate().unwrap();
    // What a position-only field plans with: success by position alone.
    PlanConfig {
        eps_rot_deg: f64::INFINITY,
        c: 0.0,
        ..PlanConfig::default()
    }
    .validate()
    .unwrap();
    let d = PlanConfig::default;
    let bad = [
        ("lr", PlanConfig { lr: 0.0, ..d() }),
        (
            "rot_lr",
            PlanConfig {
                rot_lr: f64::NAN,
                ..d()
            },
        ),
        ("ema", PlanConfig { ema: 1.0, ..d() }),
        (
            "momentum",
            PlanConfig {
                momentum: -0.1,
                ..d()
            },
        ),
        (
            "max_step",
            PlanConfig {
                max_step: f64::INFINITY,
                ..d()
            },
        ),
        (
            "max_rot_step_deg",
            PlanConfig {
                max_rot_step_deg: 0.0,
                ..d()
            },
        ),
        (
            "shrink_02",
            PlanConfig {
                shrink_02: 1.5,
                ..d()
            },
        ),
        (
            "shrink_01",
            PlanConfig {
                shrink_01: 0.0,
                ..d()
            },
        ),
        (
            "eps_pos",
            PlanConfig {
                eps_pos: -1.0,
                ..d()
            },
        ),
        (
            "eps_rot_deg",
            PlanConfig {
                eps_rot_deg: 0.0,
                ..d()
            },
        ),
        ("c", PlanConfig { c: -0.1, ..d() }),
        (
            "max_iters",
            PlanConfig {
                max_iters: 0,
                ..d()
            },
        ),
        (
            "stall_window",
            PlanConfig {
                stall_window: 0,
                ..d()
            },
        ),
        (
            "stall_progress",
            PlanConfig {
                stall_progress: f64::NAN,
                ..d()
            },
        ),
        (
            "waypoint_tol",
            PlanConfig {
                waypoint_tol: 0.0,
                ..d()
            },
        ),
        (
            "waypoint_rot_tol_deg",
            PlanConfig {
                waypoint_rot_tol_deg: -2.0,
                ..d()
            },
        ),
        (
            "turn_within_m",
            PlanConfig {
                turn_within_m: Some(0.0),
                ..d()
            },
        ),
    ];
    for (name, cfg) in bad {
        let e = cfg.validate().unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("planner.{name} must be")),
            "{name}: {e}"
        );
    }
}

/// Per step of a path: (translation m, turn rad).
fn steps_of(path: &[([f64; 3], [f64; 4])]) -> Vec<(f64, f64)> {
    let q = |p: &[f64; 4]| {
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(p[0], p[1], p[2], p[3]))
    };
    path.windows(2)
        .map(|w| {
            let dx = Vector3::from(w[1].0) - Vector3::from(w[0].0);
            (dx.norm(), q(&w[1].1).angle_to(&q(&w[0].1)))
        })
        .collect()
}

#[test]
fn a_together_clip_keeps_the_step_along_the_damped_gradient_and_an_each_clip_turns_far_more_per_metre(
) {
    use field::plan::StepClip;
    // Constant gradients, as far from x* on a distilled field: ∇_x φ at 10 per metre (the
    // position bound binds at 1), ∇_r φ at 0.07 (below the rotation bound's 0.116).
    let (gx, gr) = (10.0, 0.07);
    let axis = Vector3::new(0.0, 0.6, 0.8);
    let grad = move |_: &[f64; 3], _: &UnitQuaternion<f64>| {
        ([gx, 0.0, 0.0], [gr * axis.x, gr * axis.y, gr * axis.z])
    };
    let (xg, qg) = goal();
    let start = ([xg[0] + 2.0, xg[1], xg[2]], qg);
    let plan = |clip| {
        let cfg = PlanConfig {
            clip,
            max_iters: 40,
            ..PlanConfig::default()
        };
        descend(&grad, &start, &goal(), &cfg)
    };
    let base = PlanConfig::default();
    // The damped step's own turn per metre: rot_lr ‖∇_r φ‖ / (lr ‖∇_x φ‖) = 0.21 rad/m.
    let along = base.rot_lr * gr / (base.lr * gx);
    let bound = base.max_step;
    let together = steps_of(&plan(StepClip::Together).path);
    assert_eq!(together.len(), 40);
    for (i, &(dx, dr)) in together.iter().enumerate() {
        assert!((dx - bound).abs() < 1e-12, "step {i}: {dx} m");
        assert!(
            (dr / dx - along).abs() < 1e-6 * along,
            "step {i}: {} rad/m, not {along}",
            dr / dx
        );
    }
    // Each: the translation is cut to its bound and the rotation's momentum is not, so from
    // the third step on the turn is at its own bound, 2° a centimetre: 17 times −∇φ's.
    let each = steps_of(&plan(StepClip::Each).path);
    let turn_bound = base.max_rot_step_deg.to_radians();
    for (i, &(dx, dr)) in each.iter().enumerate().skip(2) {
        assert!((dx - bound).abs() < 1e-12, "step {i}: {dx} m");
        assert!((dr - turn_bound).abs() < 1e-9, "step {i}: {dr} rad");
    }
    assert!(turn_bound / bound / along > 16.0);

    // Where the rotation's bound binds, both shrink by its factor; where neither binds, the
    // two clips take the same steps.
    let turn = move |_: &[f64; 3], _: &UnitQuaternion<f64>| ([0.2, 0.0, 0.0], [0.0, 0.0, 1.0]);
    let cfg = PlanConfig {
        clip: StepClip::Together,
        max_iters: 1,
        ..PlanConfig::default()
    };
    let (dx, dr) = steps_of(&descend(&turn, &start, &goal(), &cfg).path)[0];
    let f = base.max_rot_step_deg.to_radians() / base.rot_lr;
    assert!(
        (dr - base.max_rot_step_deg.to_radians()).abs() < 1e-12,
        "{dr}"
    );
    assert!((dx - base.lr * 0.2 * f).abs() < 1e-12, "{dx} m");
    let gentle = |_: &[f64; 3], _: &UnitQuaternion<f64>| ([0.2, 0.0, 0.1], [0.01, 0.02, 0.0]);
    let each = PlanConfig {
        max_iters: 30,
        ..PlanConfig::default()
    };
    let together = PlanConfig {
        clip: StepClip::Together,
        ..each.clone()
    };
    assert_eq!(
        descend(&gentle, &start, &goal(), &each).path,
        descend(&gentle, &start, &goal(), &together).path
    );
}
