//! Mesh obstacles against analytic truth: a closed OBJ mesh is solid (negative signed distance
//! inside, equal to the same `Box`'s), a path through a mesh plate is not collision-free, an arm
//! link inside a mesh collides, a grasp under a low mesh plate is refused naming the link.

use geom::audit::{config_collides, path_clearance};
use geom::scene::{box_obj, parse_obj, Body, Role};
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d_f64::shape::{Cuboid, SharedShape};

/// A bridge: a plate of `thick` m on four 4 cm legs, its top at `top`, as one OBJ.
pub fn bridge_obj(span: [f64; 2], top: f64, thick: f64) -> String {
    let mut t = box_obj(
        [0.0, 0.0, top - thick / 2.0],
        [span[0], span[1], thick],
        0,
        false,
    );
    let leg = top - thick;
    let (lx, ly) = (span[0] / 2.0 - 0.02, span[1] / 2.0 - 0.02);
    for (k, (sx, sy)) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)]
        .into_iter()
        .enumerate()
    {
        t += &box_obj(
            [sx * lx, sy * ly, leg / 2.0],
            [0.04, 0.04, leg],
            8 * (k + 1),
            false,
        );
    }
    t
}

fn body(name: &str, shape: SharedShape, at: [f64; 3]) -> Body {
    let pose = Isometry3::translation(at[0], at[1], at[2]);
    Body {
        name: name.into(),
        role: Role::Obstacle,
        shape,
        pose,
        shape_pose: pose,
    }
}

#[test]
fn a_closed_cube_mesh_has_the_signed_distance_of_the_same_box_inside_and_out() {
    let size = [0.2, 0.1, 0.3];
    for inward in [false, true] {
        let mesh = parse_obj(&box_obj([0.0; 3], size, 0, inward), 1.0, "cube.obj").unwrap();
        let m = body("m", SharedShape::new(mesh), [0.5, 0.1, 0.2]);
        let b = body(
            "b",
            SharedShape::new(Cuboid::new(Vector3::from(size) / 2.0)),
            [0.5, 0.1, 0.2],
        );
        let mut inside = 0;
        let mut state = 7u64;
        for _ in 0..2000 {
            let mut u = || {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
                (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            };
            let p = Point3::new(0.5 + 0.5 * u(), 0.1 + 0.4 * u(), 0.2 + 0.6 * u());
            let (dm, db) = (m.distance_to_point(&p), b.distance_to_point(&p));
            assert!((dm - db).abs() < 1e-9, "at {p:?}: mesh {dm}, box {db}");
            assert_eq!(m.contains(&p), db < 0.0, "at {p:?}");
            inside += usize::from(db < 0.0);
        }
        assert!(inside > 100, "the sample must reach inside: {inside}");
    }
}

#[test]
fn a_segment_through_a_mesh_plate_is_not_collision_free() {
    let mesh = parse_obj(&bridge_obj([0.3, 0.2], 0.25, 0.03), 1.0, "bridge.obj").unwrap();
    let bodies = vec![body("bridge", SharedShape::new(mesh), [0.7, 0.0, 0.0])];
    // Straight down through the plate, the path's samples 5 mm apart, so some lie inside.
    let through = [Point3::new(0.7, 0.0, 0.4), Point3::new(0.7, 0.0, 0.15)];
    let (clear, inside) = path_clearance(&bodies, &through);
    assert!(inside && clear < 0.0, "clearance {clear}");
    assert!(
        (clear + 0.015).abs() < 1e-3,
        "the plate's half thickness: {clear}"
    );
    // Under the plate, between the legs: free, at 4 cm under the plate's bottom.
    let under = [Point3::new(0.65, 0.0, 0.18), Point3::new(0.75, 0.0, 0.18)];
    let (clear, inside) = path_clearance(&bodies, &under);
    assert!(!inside && (clear - 0.04).abs() < 1e-9, "clearance {clear}");
}

fn mesh_scene(objects: &str, grasp: &str) -> String {
    format!(
        r#"Scene(
    name: "m",
    table: (size: [1.4, 1.0], center: [0.55, 0.0], colour: [0.5, 0.4, 0.3]),
    robot: (position: [0.0, 0.0, 0.0]),
    objects: [{objects}],
    cameras: (count: 6, radius: 0.8, elevations_deg: [60.0], width: 16, height: 16, fov_deg: 50.0, near: 0.3, far: 1.4),
    grasp: {grasp},
    starts: (blocked: 1, unblocked: 0, seed: 3, region_min: [0.55, -0.45, 0.30], region_max: [0.85, 0.45, 0.45], max_tilt_deg: 30.0),
)"#
    )
}

const GOAL: &str = r#"(name: "block", role: Goal, shape: Box(size: [0.05, 0.08, 0.10]), position: [0.70, 0.0, 0.05], colour: [0.8, 0.1, 0.1])"#;

#[test]
fn a_grasp_under_a_low_mesh_plate_is_refused_naming_the_part_and_the_object() {
    let low = bridge_obj([0.36, 0.36], 0.16, 0.02);
    let meshes = |p: &str| -> anyhow::Result<String> {
        anyhow::ensure!(p == "bridge.obj", "no mesh {p}");
        Ok(low.clone())
    };
    let objects = format!(
        r#"{GOAL}, (name: "bridge", role: Obstacle, shape: Mesh(path: "bridge.obj", scale: 1.0), position: [0.70, 0.0, 0.0], colour: [0.3, 0.3, 0.3])"#
    );
    let err = format!(
        "{:#}",
        geom::grasp::parse_reachable(&mesh_scene(&objects, "Auto(depth: 0.02)"), "m.ron", &meshes)
            .unwrap_err()
    );
    assert!(
        err.contains("not graspable") && err.contains("gripper hits object `bridge`"),
        "{err}"
    );
    // Without the bridge the same grasp is taken.
    geom::grasp::parse_reachable(&mesh_scene(GOAL, "Auto(depth: 0.02)"), "m.ron", &meshes).unwrap();
}

#[test]
fn an_arm_link_wholly_inside_a_mesh_collides() {
    let s = geom::grasp::parse_reachable(
        &mesh_scene(GOAL, "Auto(depth: 0.02)"),
        "m.ron",
        &|_: &str| anyhow::bail!("none"),
    )
    .unwrap();
    let q = geom::ur10::HOME;
    let shoulder = s.robot_base() * Point3::from(geom::ur10::joint_origins(&q)[1]);
    // A 40 cm mesh cube round the shoulder: no triangle touches the 6 cm link capsule near it,
    // but the links start inside.
    let mesh = parse_obj(&box_obj([0.0; 3], [0.4; 3], 0, false), 1.0, "cube.obj").unwrap();
    let bodies = vec![body("cube", SharedShape::new(mesh), shoulder.coords.into())];
    assert!(config_collides(&s, &bodies, &q));
}

#[test]
fn an_object_on_another_validates_and_one_that_floats_is_refused() {
    let crate_ = r#"(name: "crate", role: Obstacle, shape: Box(size: [0.2, 0.2, 0.1]), position: [0.70, -0.30, 0.05], colour: [0.2, 0.6, 0.2])"#;
    let none = |_: &str| -> anyhow::Result<String> { anyhow::bail!("none") };
    let on = |z: f64, on: &str| {
        format!(
            r#"{GOAL}, {crate_}, (name: "cup", role: Obstacle, shape: Cylinder(radius: 0.04, height: 0.1), position: [0.70, -0.30, {z}], colour: [0.2, 0.2, 0.8]{on})"#
        )
    };
    let parse = |objects: String| {
        geom::grasp::parse_reachable(&mesh_scene(&objects, "Auto(depth: 0.02)"), "m.ron", &none)
            .map_err(|e| format!("{e:#}"))
    };
    parse(on(0.15, r#", on: "crate""#)).unwrap();
    let e = parse(on(0.15, "")).unwrap_err();
    assert!(
        e.contains("objects.cup") && e.contains("floats") && e.contains("`on`"),
        "{e}"
    );
    let e = parse(on(0.20, r#", on: "crate""#)).unwrap_err();
    assert!(e.contains("does not rest on `crate`"), "{e}");
    let e = parse(on(0.14, r#", on: "crate""#)).unwrap_err();
    assert!(
        e.contains("does not rest on") || e.contains("overlap"),
        "{e}"
    );
    let e = parse(on(0.15, r#", on: "shelf""#)).unwrap_err();
    assert!(e.contains("names no object") && e.contains("crate"), "{e}");
}

#[test]
fn ground_truth_samples_of_a_mesh_lie_on_it_uniformly_by_area() {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/bridge.ron"),
    )
    .unwrap();
    let meshes = |p: &str| -> anyhow::Result<String> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/meshes");
        Ok(std::fs::read_to_string(dir.join(p))?)
    };
    let s = geom::grasp::parse_reachable(&text, "bridge.ron", &meshes).unwrap();
    let bodies = s.bodies(&meshes).unwrap();
    let bridge = bodies.iter().find(|b| b.name == "bridge").unwrap();
    let only: Vec<Body> = vec![bridge.clone()];
    let mut scene = s.clone();
    scene.objects.retain(|o| o.name == "bridge");
    let pts = geom::rrt::sample_surfaces(&scene, &only, 20_000.0, 0);
    // The plate's area plus the legs' (closed boxes, overlaps counted): about 0.16 m².
    let area = 2.0 * (0.30 * 0.20 + 0.30 * 0.03 + 0.20 * 0.03)
        + 4.0 * (2.0 * 0.04 * 0.04 + 4.0 * 0.04 * 0.19);
    assert!(
        (pts.len() as f64 / (20_000.0 * area) - 1.0).abs() < 0.05,
        "{} samples",
        pts.len()
    );
    for p in &pts {
        let d = bridge.distance_to_point(&Point3::from(*p));
        assert!(d.abs() < 1e-9 || d < 0.0 && d > -0.021, "{p:?}: {d}");
    }
}
