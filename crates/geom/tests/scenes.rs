//! Scene validation (each bad scene gets its clear error), ray casts against analytic shapes,
//! grasps and starts against their definitions.

use geom::grasp::{grasp_for, segment_clearance, starts_for, tcp_of};
use geom::scene::Scene;
use nalgebra::{Point3, Vector3};

const CI: &str = include_str!("../../../scenes/ci.ron");

fn no_mesh(p: &str) -> anyhow::Result<String> {
    anyhow::bail!("no mesh {p}")
}

/// The scene checks the `scene` stage makes: the file's own, then the grasp's reach.
fn parse(text: &str) -> anyhow::Result<Scene> {
    geom::grasp::parse_reachable(text, "t.ron", &no_mesh)
}

fn err(text: &str) -> String {
    match parse(text) {
        Ok(_) => panic!("accepted a bad scene"),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn bundled_scenes_validate() {
    for (name, text) in [
        ("ci", CI),
        ("book", include_str!("../../../scenes/book.ron")),
        ("orange8", include_str!("../../../scenes/orange8.ron")),
        ("wall", include_str!("../../../scenes/wall.ron")),
        ("narrow", include_str!("../../../scenes/narrow.ron")),
        ("clutter", include_str!("../../../scenes/clutter.ron")),
        ("bridge", include_str!("../../../scenes/bridge.ron")),
        ("fence", include_str!("../../../scenes/fence.ron")),
        ("can", include_str!("../../../scenes/can.ron")),
        ("lowwall", include_str!("../../../scenes/lowwall.ron")),
        ("dense", include_str!("../../../scenes/dense.ron")),
        ("slot", include_str!("../../../scenes/slot.ron")),
        ("post", include_str!("../../../scenes/post.ron")),
        ("highwall", include_str!("../../../scenes/highwall.ron")),
        ("slantwall", include_str!("../../../scenes/slantwall.ron")),
        ("grove", include_str!("../../../scenes/grove.ron")),
        ("thicket", include_str!("../../../scenes/thicket.ron")),
    ] {
        let meshes = |p: &str| -> anyhow::Result<String> {
            let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/meshes");
            Ok(std::fs::read_to_string(dir.join(p))?)
        };
        let s = geom::grasp::parse_reachable(text, name, &meshes)
            .unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(s.name, name);
    }
}

#[test]
fn bad_scenes_get_clear_errors() {
    // Overlapping objects.
    let e = err(&CI.replace(
        "position: [0.70, -0.20, 0.08]",
        "position: [0.70, -0.03, 0.08]",
    ));
    assert!(e.contains("`block` and `wall` overlap"), "{e}");
    // Under the table.
    let e = err(&CI.replace(
        "position: [0.70, -0.20, 0.08]",
        "position: [0.70, -0.20, 0.05]",
    ));
    assert!(
        e.contains("objects.wall") && e.contains("under the table"),
        "{e}"
    );
    // Floating.
    let e = err(&CI.replace(
        "position: [0.70, -0.20, 0.08]",
        "position: [0.70, -0.20, 0.2]",
    ));
    assert!(e.contains("floats"), "{e}");
    // Off the table.
    let e = err(&CI.replace(
        "position: [0.70, -0.20, 0.08]",
        "position: [0.70, -0.55, 0.08]",
    ));
    assert!(e.contains("off the table"), "{e}");
    // Out of reach: refused by the reach check, while the scene module alone accepts the file
    // (the reach is the arm's business).
    let far = CI
        .replace(
            "size: [1.4, 1.0], center: [0.55, 0.0]",
            "size: [4.0, 1.0], center: [1.5, 0.0]",
        )
        .replace("position: [0.70, 0.0, 0.05]", "position: [2.2, 0.0, 0.05]")
        .replace(
            "position: [0.70, -0.20, 0.08]",
            "position: [2.2, -0.2, 0.08]",
        );
    let e = err(&far);
    assert!(e.contains("out of UR10 reach"), "{e}");
    Scene::parse(&far, "t.ron", &no_mesh).unwrap();
    // A camera inside an object: a huge obstacle around the orbit.
    let e = err(&CI
        .replace(
            "radius: 0.8, elevations_deg: [30.0, 60.0]",
            "radius: 0.25, elevations_deg: [10.0]",
        )
        .replace(
            "shape: Box(size: [0.20, 0.04, 0.16]), position: [0.70, -0.20, 0.08]",
            "shape: Box(size: [0.30, 0.10, 0.30]), position: [0.70, -0.26, 0.15]",
        ));
    assert!(
        e.contains("camera") && e.contains("inside object `wall`"),
        "{e}"
    );
    // A camera that does not see the goal.
    let e = err(&CI
        .replace("near: 0.3", "center: [0.2, 0.6, 0.0], near: 0.3")
        .replace("fov_deg: 50.0", "fov_deg: 5.0"));
    assert!(e.contains("does not see the goal `block`"), "{e}");
    // Two goals; zero-size; NaN; unknown field; syntax.
    let e = err(&CI.replace("role: Obstacle", "role: Goal"));
    assert!(
        e.contains("exactly one object must have role Goal, found 2"),
        "{e}"
    );
    let e = err(&CI.replace("size: [0.20, 0.04, 0.16]", "size: [0.20, 0.0, 0.16]"));
    assert!(e.contains("objects[1] (wall).shape"), "{e}");
    let e = err(&CI.replace("size: [0.20, 0.04, 0.16]", "size: [0.20, NaN, 0.16]"));
    assert!(e.contains("wall"), "{e}");
    let e = err(&CI.replace(
        "colour: [0.80, 0.12, 0.10]",
        "colour: [0.80, 0.12, 0.10], mass: 1.0",
    ));
    assert!(e.starts_with("t.ron:") && e.contains("mass"), "{e}");
    let e = err(&CI.replace("size: [0.05, 0.08, 0.10]", "size: [0.05, 0.08]"));
    assert!(e.contains("expected a list of 3 numbers, got 2"), "{e}");
    // A goal too wide for the gripper.
    let e = err(&CI.replace("size: [0.05, 0.08, 0.10]", "size: [0.12, 0.12, 0.10]"));
    assert!(e.contains("too wide for the 0.090 m gripper"), "{e}");
}

#[test]
fn ray_casts_hit_analytic_shapes_at_the_right_distance() {
    let s = parse(CI).unwrap();
    let bodies = s.bodies(&no_mesh).unwrap();
    let table = s.table_body();
    // Straight down onto the block's top (z = 0.10) from z = 1.
    let (i, t, n) = geom::render::cast(
        &bodies,
        &table,
        Point3::new(0.70, 0.0, 1.0),
        -Vector3::z(),
        10.0,
    )
    .unwrap();
    assert_eq!(i, 0);
    assert!((t - 0.90).abs() < 1e-9 && (n - Vector3::z()).norm() < 1e-9);
    // Beside everything: the table top.
    let (i, t, _) = geom::render::cast(
        &bodies,
        &table,
        Point3::new(0.3, 0.3, 1.0),
        -Vector3::z(),
        10.0,
    )
    .unwrap();
    assert_eq!(i, bodies.len());
    assert!((t - 1.0).abs() < 1e-9);
    // A cylinder (z-up, though parry's are y-up): a horizontal ray hits its side at radius.
    let cyl = CI.replace(
        "shape: Box(size: [0.20, 0.04, 0.16]), position: [0.70, -0.20, 0.08]",
        "shape: Cylinder(radius: 0.05, height: 0.16), position: [0.70, -0.20, 0.08]",
    );
    let s = parse(&cyl).unwrap();
    let bodies = s.bodies(&no_mesh).unwrap();
    let (i, t, _) = geom::render::cast(
        &bodies,
        &table,
        Point3::new(0.70, -1.0, 0.15),
        Vector3::y(),
        10.0,
    )
    .unwrap();
    assert_eq!(i, 1);
    assert!((t - (0.8 - 0.05)).abs() < 1e-9, "{t}");
    // Above its top: misses it (and the block) and hits nothing.
    assert!(geom::render::cast(
        &bodies[1..2],
        &table,
        Point3::new(0.70, -1.0, 0.17),
        Vector3::y(),
        10.0
    )
    .is_none());
}

#[test]
fn grasp_and_starts_meet_their_definitions() {
    for text in [
        CI,
        include_str!("../../../scenes/book.ron"),
        include_str!("../../../scenes/orange8.ron"),
    ] {
        let s = parse(text).unwrap();
        let bodies = s.bodies(&no_mesh).unwrap();
        let g = grasp_for(&s, &bodies).unwrap();
        // The IK joints reproduce the grasp pose.
        let tcp = tcp_of(&s, &g.joints);
        assert!((tcp.translation.vector - g.tcp_pose().translation.vector).norm() < 1e-9);
        assert!(tcp.rotation.angle_to(&g.tcp_pose().rotation) < 1e-9);
        // Top-down: tool z points down; the finger points straddle the goal.
        let z = g.tcp_pose().rotation * Vector3::z();
        assert!((z + Vector3::z()).norm() < 1e-9);
        let starts = starts_for(&s, &bodies, &g).unwrap().starts;
        assert_eq!(starts.len(), s.starts.blocked + s.starts.unblocked);
        let x = Point3::new(g.position[0], g.position[1], g.position[2]);
        for st in &starts {
            let p = Point3::new(st.position[0], st.position[1], st.position[2]);
            let clear = bodies
                .iter()
                .map(|b| b.distance_to_point(&p))
                .fold(f64::INFINITY, f64::min);
            assert!(
                clear >= s.gripper.radius,
                "start {} is {clear} m from an object",
                st.id
            );
            assert!(p.z >= s.gripper.radius);
            assert_eq!(
                st.blocked,
                segment_clearance(&bodies, &p, &x) < s.gripper.radius
            );
            let t = tcp_of(&s, &st.joints);
            assert!(
                (t.translation.vector - p.coords).norm() < 1e-9,
                "start joints reach the start"
            );
            // The arm holds it: no link or the gripper in an obstacle or the table.
            assert_eq!(
                geom::audit::config_contact(&s, &bodies, &st.joints),
                None,
                "start {}",
                st.id
            );
        }
        assert_eq!(
            starts.iter().filter(|s| s.blocked).count(),
            s.starts.blocked
        );
        // Deterministic.
        assert_eq!(starts, starts_for(&s, &bodies, &g).unwrap().starts);
    }
}

#[test]
fn signed_distance_of_bodies_is_exact_for_a_box() {
    let s = parse(CI).unwrap();
    let b = &s.bodies(&no_mesh).unwrap()[0]; // box 0.05 x 0.08 x 0.10 at (0.70, 0, 0.05)
    assert!((b.distance_to_point(&Point3::new(0.70, 0.0, 0.30)) - 0.20).abs() < 1e-9);
    assert!((b.distance_to_point(&Point3::new(0.70, 0.0, 0.05)) + 0.025).abs() < 1e-9);
}
