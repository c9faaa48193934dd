//! The whole-arm planner on analytic potentials, checked against the scene's exact bodies by the
//! audit's own capsule test (parry) and against forward kinematics.

use field::arm_plan::{descend_arm, plan_arm, start_branches, ArmConfig};
use field::plan::{descend, rotation_vector_to, PlanConfig, Status};
use geom::audit::{config_collides, path_clearance};
use geom::rrt_joint::Unsearched;
use geom::scene::{Body, Role, Scene};
use nalgebra::{Point3, UnitQuaternion, Vector3};

fn wall() -> (Scene, Vec<Body>) {
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let s = Scene::parse(include_str!("../../../scenes/wall.ron"), "wall", &none).unwrap();
    let b = s.bodies(&none).unwrap();
    (s, b)
}

/// Tool straight down.
const DOWN: [f64; 4] = [0.0, 1.0, 0.0, 0.0];
/// Behind the wall (y = −0.12, x 0.55–0.95, 30 cm tall), seen from the starts.
const GOAL: ([f64; 3], [f64; 4]) = ([0.75, 0.05, 0.2], DOWN);

fn bowl(
    goal: ([f64; 3], [f64; 4]),
) -> impl Fn(&[f64; 3], &UnitQuaternion<f64>) -> ([f64; 3], [f64; 3]) {
    let q_star = geom::arm::quat_from_wxyz(goal.1);
    move |x, q| {
        let d = Vector3::new(x[0] - goal.0[0], x[1] - goal.0[1], x[2] - goal.0[2]);
        let gx = if d.norm() > 1e-12 { d / d.norm() } else { d };
        let r = rotation_vector_to(q, &q_star);
        ([gx.x, gx.y, gx.z], [r.x, r.y, r.z])
    }
}

/// The exact signed distance to the scene's obstacles, its gradient by central differences.
fn exact_distance(bodies: &[Body]) -> impl Fn(&Point3<f64>) -> (f64, Vector3<f64>) + '_ {
    let d = move |p: &Point3<f64>| {
        bodies
            .iter()
            .filter(|b| b.role == Role::Obstacle)
            .map(|b| b.distance_to_point(p))
            .fold(f64::INFINITY, f64::min)
    };
    move |p| {
        let h = 1e-5;
        let g = Vector3::from_fn(|a, _| {
            let (mut pp, mut pm) = (*p, *p);
            pp[a] += h;
            pm[a] -= h;
            (d(&pp) - d(&pm)) / (2.0 * h)
        });
        (d(p), g)
    }
}

#[test]
fn in_free_space_the_arm_reaches_and_every_joint_state_carries_the_tcp_of_its_path() {
    let (scene, _) = wall();
    let free = |_: &Point3<f64>| (f64::INFINITY, Vector3::zeros());
    let goal = ([0.7, 0.2, 0.25], DOWN);
    let start = ([0.6, 0.45, 0.4], DOWN);
    let cfg = PlanConfig::default();
    let arm = ArmConfig::default();
    let plan =
        plan_arm(&scene, &bowl(goal), &free, &start, &goal, &cfg, &arm, 0).expect("reachable");
    assert_eq!(
        plan.plan.status,
        Status::Reached,
        "{} m, {}° left",
        plan.plan.final_distance,
        plan.plan.final_angle_deg
    );
    assert_eq!(plan.joints.len(), plan.plan.path.len());
    for (q, p) in plan.joints.iter().zip(&plan.plan.path) {
        let t = geom::arm::tcp_of(&scene, q);
        assert!((t.translation.vector - Vector3::from(p.0)).norm() < 1e-9);
    }
    let first = geom::arm::tcp_of(&scene, &plan.joints[0]);
    assert!((first.translation.vector - Vector3::from(start.0)).norm() < 1e-9);
    for w in plan.joints.windows(2) {
        let step = (0..6)
            .map(|j| (w[1][j] - w[0][j]).abs())
            .fold(0.0, f64::max);
        assert!(
            step <= arm.max_joint_step + 1e-12,
            "a joint moved {step} rad in one step"
        );
    }
    // Nothing in the way: the first branch (nearest home) reaches, no retry.
    assert_eq!(plan.branch_rank, 0);
}

#[test]
fn a_potential_that_pulls_through_a_wall_never_takes_a_link_or_the_gripper_into_it() {
    let (scene, bodies) = wall();
    let dist = exact_distance(&bodies);
    let start = ([0.75, -0.4, 0.2], DOWN);
    let cfg = PlanConfig::default();
    // Not vacuous: the gripper alone descends the bowl straight through the wall.
    let plain = descend(&bowl(GOAL), &start, &GOAL, &cfg);
    let pts: Vec<Point3<f64>> = plain.path.iter().map(|p| Point3::from(p.0)).collect();
    assert!(
        path_clearance(&bodies, &pts).1,
        "the bowl's straight descent should cross the wall"
    );
    let arm = ArmConfig::default();
    let (branches, clear) = start_branches(&scene, &dist, &start, &GOAL, &arm);
    assert!(clear > 0 && !branches.is_empty());
    let plan = descend_arm(&scene, &bowl(GOAL), &dist, &branches[0], &GOAL, &cfg, &arm);
    // Reached or not (sliding up the wall and over it, it may reach), no state is in contact.
    assert!(plan.joints.len() > 50, "{} states", plan.joints.len());
    for (i, q) in plan.joints.iter().enumerate() {
        assert!(
            !config_collides(&scene, &bodies, q),
            "state {i} of {} touches the wall",
            plan.joints.len()
        );
    }
    assert!(plan.min_clearance_m > 0.0, "{}", plan.min_clearance_m);
}

#[test]
fn a_fallback_that_cannot_search_says_why_instead_of_a_bare_zero() {
    let (scene, bodies) = wall();
    let dist = exact_distance(&bodies);
    // The goal inside the wall: no descent reaches it clear, and no goal configuration is free.
    let goal = ([0.75, -0.12, 0.15], DOWN);
    let start = ([0.75, -0.4, 0.2], DOWN);
    let arm = ArmConfig::default();
    assert!(arm.fallback.is_some());
    let cfg = PlanConfig::default();
    let plan = plan_arm(&scene, &bowl(goal), &dist, &start, &goal, &cfg, &arm, 0)
        .expect("the start has joint solutions");
    let f = plan
        .fallback
        .expect("no descent reached, so the fallback ran");
    assert!(!f.found);
    assert_eq!(f.unsearched, Some(Unsearched::NoGoalFree));
    assert_eq!((f.iterations, f.nodes), (0, 0));
}
