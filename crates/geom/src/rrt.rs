//! The reconstruct-then-plan baseline's planner: RRT* over TCP position with a KD-tree (kiddo)
//! collision checker over surface samples — a point is invalid within `margin` of a sample, or
//! below `floor` — edges checked at ≤ 5 mm, cost = length + a clearance penalty, rewiring
//! radius r = min(γ (log n / n)^(1/3), η) per the RRT* theory, a fixed iteration budget (no time
//! cap: the result must not depend on the machine's speed). Also the ground-truth surface sampler
//! (uniform by area) that gives the upper-bound baseline its geometry.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::grasp::Rng;
use crate::scene::{Body, Role, Scene, Shape};

/// Surface samples of the obstacles (goal excluded), uniform by area, about `density` per m².
pub fn sample_surfaces(scene: &Scene, bodies: &[Body], density: f64, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    for (o, b) in scene.objects.iter().zip(bodies) {
        if o.role != Role::Obstacle {
            continue;
        }
        let mut push = |p: Vector3<f64>| {
            let w = b.pose * Point3::from(p);
            out.push([w.x, w.y, w.z]);
        };
        match &o.shape {
            Shape::Box { size } => {
                let h = Vector3::new(size[0], size[1], size[2]) / 2.0;
                for axis in 0..3 {
                    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                    let area = size[u] * size[v];
                    for side in [-1.0, 1.0] {
                        let n = (area * density).ceil() as usize;
                        for _ in 0..n {
                            let mut p = Vector3::zeros();
                            p[axis] = side * h[axis];
                            p[u] = rng.range(-h[u], h[u]);
                            p[v] = rng.range(-h[v], h[v]);
                            push(p);
                        }
                    }
                }
            }
            Shape::Cylinder { radius, height } => {
                let side = (2.0 * std::f64::consts::PI * radius * height * density).ceil() as usize;
                for _ in 0..side {
                    let a = rng.range(0.0, 2.0 * std::f64::consts::PI);
                    push(Vector3::new(
                        radius * a.cos(),
                        radius * a.sin(),
                        rng.range(-height / 2.0, height / 2.0),
                    ));
                }
                let cap = (std::f64::consts::PI * radius * radius * density).ceil() as usize;
                for z in [-height / 2.0, height / 2.0] {
                    for _ in 0..cap {
                        let (r, a) = (
                            radius * rng.uniform().sqrt(),
                            rng.range(0.0, 2.0 * std::f64::consts::PI),
                        );
                        push(Vector3::new(r * a.cos(), r * a.sin(), z));
                    }
                }
            }
            Shape::Sphere { radius } => {
                let n = (4.0 * std::f64::consts::PI * radius * radius * density).ceil() as usize;
                for _ in 0..n {
                    push(rng.unit_vector() * *radius);
                }
            }
            Shape::Mesh { .. } => {
                // Project random points of the bounding box onto the surface (not uniform by
                // area; meshes are not in the bundled scenes).
                let (lo, hi) = b.aabb();
                let n = (((hi - lo).norm().powi(2)) * density).ceil() as usize;
                for _ in 0..n {
                    let q = Point3::new(
                        rng.range(lo.x, hi.x),
                        rng.range(lo.y, hi.y),
                        rng.range(lo.z, hi.z),
                    );
                    let pr = b.shape.project_point(&b.shape_pose, &q, false);
                    out.push([pr.point.x, pr.point.y, pr.point.z]);
                }
            }
        }
    }
    out
}

/// Collision checking against surface samples.
pub struct Checker {
    tree: Option<ImmutableKdTree<f64, 3>>,
    pub margin: f64,
    pub floor: f64,
}

impl Checker {
    pub fn new(points: &[[f64; 3]], margin: f64, floor: f64) -> Checker {
        let tree = if points.is_empty() {
            None
        } else {
            ImmutableKdTree::new_from_slice(points).ok()
        };
        Checker {
            tree,
            margin,
            floor,
        }
    }
    /// Distance to the nearest surface sample.
    pub fn clearance(&self, p: &Point3<f64>) -> f64 {
        match &self.tree {
            Some(t) => t
                .query(&[p.x, p.y, p.z])
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
                .sqrt(),
            None => f64::INFINITY,
        }
    }
    pub fn valid(&self, p: &Point3<f64>) -> bool {
        p.z >= self.floor && self.clearance(p) >= self.margin
    }
    /// Whether the segment is valid, checked at ≤ 5 mm spacing — and where a check finds
    /// clearance d, the next d − margin of the segment is valid by the triangle inequality, so
    /// the walk skips it (the floor is linear along the segment: its ends decide it).
    pub fn edge_valid(&self, a: &Point3<f64>, b: &Point3<f64>) -> bool {
        if a.z < self.floor || b.z < self.floor {
            return false;
        }
        let len = (b - a).norm();
        let mut t = 0.0;
        loop {
            let p = a + (b - a) * (if len > 0.0 { t / len } else { 0.0 });
            let d = self.clearance(&p);
            if d < self.margin {
                return false;
            }
            if t >= len {
                return true;
            }
            t = (t + (d - self.margin).max(0.005)).min(len);
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RrtConfig {
    pub iterations: usize,
    /// Steering step η (m).
    pub step: f64,
    /// γ of the rewiring radius (m).
    pub gamma: f64,
    pub goal_bias: f64,
    pub margin: f64,
    pub floor: f64,
    /// Cost = length + clearance_weight · ∫ max(0, clearance_ref − clearance) ds.
    pub clearance_weight: f64,
    pub clearance_ref: f64,
    /// Sampling box (m).
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
}
impl Default for RrtConfig {
    fn default() -> Self {
        RrtConfig {
            iterations: 3000,
            step: 0.05,
            gamma: 0.6,
            goal_bias: 0.05,
            margin: 0.02,
            floor: 0.02,
            clearance_weight: 5.0,
            clearance_ref: 0.07,
            bounds_min: [0.2, -0.7, 0.02],
            bounds_max: [1.3, 0.7, 0.6],
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RrtResult {
    /// None when no path was found within the budget.
    pub path: Option<Vec<[f64; 3]>>,
    pub cost: f64,
    pub nodes: usize,
}

fn edge_cost(c: &Checker, a: &Point3<f64>, b: &Point3<f64>, cfg: &RrtConfig) -> f64 {
    let len = (b - a).norm();
    let mid = a + (b - a) * 0.5;
    len + cfg.clearance_weight * (cfg.clearance_ref - c.clearance(&mid)).max(0.0) * len
}

/// RRT* from `start` to `goal`; deterministic for a seed.
pub fn rrt_star(
    checker: &Checker,
    start: [f64; 3],
    goal: [f64; 3],
    cfg: &RrtConfig,
    seed: u64,
) -> RrtResult {
    let mut rng = Rng::new(seed);
    let s = Point3::from(start);
    let g = Point3::from(goal);
    let mut pts = vec![s];
    let mut parent = vec![usize::MAX];
    let mut children: Vec<Vec<usize>> = vec![Vec::new()];
    let mut cost = vec![0.0f64];
    let mut best_goal: Option<(usize, f64)> = None;
    for _ in 0..cfg.iterations {
        let target = if rng.uniform() < cfg.goal_bias {
            g
        } else {
            Point3::new(
                rng.range(cfg.bounds_min[0], cfg.bounds_max[0]),
                rng.range(cfg.bounds_min[1], cfg.bounds_max[1]),
                rng.range(cfg.bounds_min[2], cfg.bounds_max[2]),
            )
        };
        let (near_i, _) = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (p - target).norm_squared()))
            .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
        let from = pts[near_i];
        let d = (target - from).norm();
        let new = if d > cfg.step {
            from + (target - from) * (cfg.step / d)
        } else {
            target
        };
        if !checker.valid(&new) || !checker.edge_valid(&from, &new) {
            continue;
        }
        let n = pts.len() as f64;
        let radius = (cfg.gamma * ((n + 1.0).ln() / (n + 1.0)).cbrt())
            .min(cfg.step * 2.0)
            .max(cfg.step);
        let near: Vec<usize> = (0..pts.len())
            .filter(|&i| (pts[i] - new).norm() <= radius)
            .collect();
        // Best parent among the near set.
        let mut bp = near_i;
        let mut bc = cost[near_i] + edge_cost(checker, &from, &new, cfg);
        for &i in &near {
            let c = cost[i] + edge_cost(checker, &pts[i], &new, cfg);
            if c < bc && checker.edge_valid(&pts[i], &new) {
                bp = i;
                bc = c;
            }
        }
        let ni = pts.len();
        pts.push(new);
        parent.push(bp);
        children.push(Vec::new());
        children[bp].push(ni);
        cost.push(bc);
        // Rewire.
        for &i in &near {
            let c = bc + edge_cost(checker, &new, &pts[i], cfg);
            if c < cost[i] && checker.edge_valid(&new, &pts[i]) {
                let delta = cost[i] - c;
                let old = parent[i];
                children[old].retain(|&x| x != i);
                parent[i] = ni;
                children[ni].push(i);
                cost[i] = c;
                // Propagate the cost change to the descendants.
                let mut stack = children[i].clone();
                while let Some(k) = stack.pop() {
                    cost[k] -= delta;
                    stack.extend(children[k].iter().copied());
                }
            }
        }
        // Goal connection.
        if (new - g).norm() <= cfg.step && checker.edge_valid(&new, &g) {
            let c = cost[ni] + edge_cost(checker, &new, &g, cfg);
            if best_goal.map(|(_, b)| c < b).unwrap_or(true) {
                best_goal = Some((ni, c));
            }
        }
        // Keep the goal candidate's cost current after rewiring.
        if let Some((k, _)) = best_goal {
            best_goal = Some((k, cost[k] + edge_cost(checker, &pts[k], &g, cfg)));
        }
    }
    match best_goal {
        None => RrtResult {
            path: None,
            cost: f64::INFINITY,
            nodes: pts.len(),
        },
        Some((k, c)) => {
            let mut path = vec![[g.x, g.y, g.z]];
            let mut i = k;
            while i != usize::MAX {
                path.push([pts[i].x, pts[i].y, pts[i].z]);
                i = parent[i];
            }
            path.reverse();
            RrtResult {
                path: Some(path),
                cost: c,
                nodes: pts.len(),
            }
        }
    }
}
