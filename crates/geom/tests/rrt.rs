//! RRT* on hand-made geometry.

use geom::rrt::{rrt_star, sample_surfaces, Checker, RrtConfig};
use nalgebra::Point3;

/// A wall x = 0.5 across y ∈ [−0.5, 0.5], z ∈ [0, 0.5], with a 12 cm gap at y ∈ [0.2, 0.32].
fn wall() -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for iy in 0..=100 {
        for iz in 0..=50 {
            let (y, z) = (-0.5 + iy as f64 * 0.01, iz as f64 * 0.01);
            if !(0.2..=0.32).contains(&y) {
                pts.push([0.5, y, z]);
            }
        }
    }
    pts
}

fn cfg(iterations: usize) -> RrtConfig {
    RrtConfig {
        iterations,
        bounds_min: [0.2, -0.5, 0.02],
        bounds_max: [0.8, 0.5, 0.45],
        ..Default::default()
    }
}

#[test]
fn finds_a_path_through_a_narrow_passage_that_the_checker_accepts() {
    let c = Checker::new(&wall(), 0.02, 0.02);
    let r = rrt_star(&c, [0.3, -0.2, 0.2], [0.7, -0.2, 0.2], &cfg(4000), 1);
    let path = r.path.expect("a path through the gap");
    assert!(
        path.windows(2)
            .all(|w| c.edge_valid(&Point3::from(w[0]), &Point3::from(w[1]))),
        "a returned edge is invalid"
    );
    // It must go through the gap.
    assert!(path
        .windows(2)
        .any(|w| (w[0][0] - 0.5) * (w[1][0] - 0.5) <= 0.0 && w[0][1].max(w[1][1]) > 0.19));
}

#[test]
fn cost_decreases_with_more_iterations() {
    let c = Checker::new(&wall(), 0.02, 0.02);
    let costs: Vec<f64> = [1500, 3000, 6000]
        .iter()
        .map(|&n| rrt_star(&c, [0.3, -0.2, 0.2], [0.7, -0.2, 0.2], &cfg(n), 7).cost)
        .collect();
    assert!(costs[0].is_finite());
    assert!(costs[1] <= costs[0] && costs[2] <= costs[1], "{costs:?}");
}

#[test]
fn no_path_when_the_goal_is_walled_in() {
    // A closed wall: nothing gets through.
    let mut pts = Vec::new();
    for iy in 0..=100 {
        for iz in 0..=60 {
            pts.push([0.5, -0.5 + iy as f64 * 0.01, iz as f64 * 0.01]);
        }
    }
    let c = Checker::new(&pts, 0.02, 0.02);
    let r = rrt_star(
        &c,
        [0.3, 0.0, 0.2],
        [0.7, 0.0, 0.2],
        &RrtConfig {
            iterations: 800,
            bounds_min: [0.2, -0.5, 0.02],
            bounds_max: [0.8, 0.5, 0.58],
            ..Default::default()
        },
        3,
    );
    assert!(r.path.is_none());
}

#[test]
fn ground_truth_samples_lie_on_the_obstacle_surfaces() {
    let none = |p: &str| -> anyhow::Result<String> { anyhow::bail!("no mesh {p}") };
    let s =
        geom::scene::Scene::parse(include_str!("../../../scenes/orange8.ron"), "o", &none).unwrap();
    let bodies = s.bodies(&none).unwrap();
    let pts = sample_surfaces(&s, &bodies, 20_000.0, 1);
    assert!(pts.len() > 5000);
    for p in &pts {
        let d = bodies
            .iter()
            .filter(|b| b.role == geom::scene::Role::Obstacle)
            .map(|b| b.distance_to_point(&Point3::from(*p)).abs())
            .fold(f64::INFINITY, f64::min);
        assert!(d < 1e-9, "sample {p:?} is {d} m off the surface");
    }
}
