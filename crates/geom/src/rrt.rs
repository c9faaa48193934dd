//! The reconstruct-then-plan baseline's planner: RRT* over TCP position with a KD-tree (kiddo)
//! collision checker over surface samples — a point is invalid within `margin` of a sample, or
//! below `floor` — edges checked at ≤ 5 mm, cost = length + a clearance penalty, rewiring
//! radius r = min(γ (log n / n)^(1/3), η) per the RRT* theory, a fixed iteration budget (no time
//! cap: the result must not depend on the machine's speed). Also the ground-truth surface sampler
//! (uniform by area) that gives the upper-bound baseline its geometry.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::rng::Rng;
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
                // Uniform by area: each triangle gets ⌈area · density⌉ points, uniform in it.
                let Some(mesh) = b.shape.as_trimesh() else {
                    continue;
                };
                let v = mesh.vertices();
                for t in mesh.indices() {
                    let (a, bb, c) = (v[t[0] as usize], v[t[1] as usize], v[t[2] as usize]);
                    let area = (bb - a).cross(&(c - a)).norm() / 2.0;
                    for _ in 0..(area * density).ceil() as usize {
                        let (r1, r2) = (rng.uniform().sqrt(), rng.uniform());
                        let p = a.coords * (1.0 - r1)
                            + bb.coords * (r1 * (1.0 - r2))
                            + c.coords * (r1 * r2);
                        let w = b.shape_pose * Point3::from(p);
                        out.push([w.x, w.y, w.z]);
                    }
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
        self.edge_valid_from(a, None, b)
    }
    /// [`Checker::edge_valid`] with the clearance at `a` already known (RRT* keeps its nodes').
    pub fn edge_valid_from(&self, a: &Point3<f64>, clear_a: Option<f64>, b: &Point3<f64>) -> bool {
        if a.z < self.floor || b.z < self.floor {
            return false;
        }
        let len = (b - a).norm();
        let mut t = 0.0;
        loop {
            let d = match (t == 0.0, clear_a) {
                (true, Some(d)) => d,
                _ => self.clearance(&(a + (b - a) * (if len > 0.0 { t / len } else { 0.0 }))),
            };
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
    /// Samples drawn (the search's budget).
    pub iterations: usize,
    /// Steering step η (m).
    pub step: f64,
    /// γ of the rewiring radius (m).
    pub gamma: f64,
    /// The share of samples that are the goal itself.
    pub goal_bias: f64,
    /// A point is invalid within this distance (m) of a surface sample.
    pub margin: f64,
    /// A point is invalid below this height (m) above the table.
    pub floor: f64,
    /// Cost = length + clearance_weight · ∫ max(0, clearance_ref − clearance) ds.
    pub clearance_weight: f64,
    /// The clearance (m) below which the cost's penalty starts.
    pub clearance_ref: f64,
    /// Sampling box (m): its lower corner.
    pub bounds_min: [f64; 3],
    /// Sampling box (m): its upper corner.
    pub bounds_max: [f64; 3],
}
impl RrtConfig {
    /// Every field with a range, the first one out of range named.
    pub fn validate(&self) -> anyhow::Result<()> {
        use crate::checks::{at_least, non_negative, positive, require, within};
        let c = self;
        at_least("rrt.iterations", c.iterations, 1)?;
        positive("rrt.step", c.step)?;
        positive("rrt.gamma", c.gamma)?;
        within("rrt.goal_bias", c.goal_bias, 0.0, 1.0)?;
        non_negative("rrt.margin", c.margin)?;
        require(c.floor.is_finite(), "rrt.floor", "finite", c.floor)?;
        non_negative("rrt.clearance_weight", c.clearance_weight)?;
        non_negative("rrt.clearance_ref", c.clearance_ref)?;
        for i in 0..3 {
            let (lo, hi) = (c.bounds_min[i], c.bounds_max[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                anyhow::bail!(
                "rrt.bounds_min[{i}] ({lo}) must be below rrt.bounds_max[{i}] ({hi}), both finite"
            );
            }
        }
        Ok(())
    }
}

impl Default for RrtConfig {
    fn default() -> Self {
        RrtConfig {
            // The budget: at 4,000 the path cost is within 5 % of the cost at 16,000 on book
            // (4.6 % recon, 4.5 % ground truth; 5.3 % and 5.4 % at 3,000) — `npf bench plan`.
            iterations: 4000,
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

/// The edge cost with the clearance at `a` known: clearance is 1-Lipschitz, so when the
/// midpoint is surely beyond `clearance_ref` (with a 1e-9 m slack for rounding) the penalty is
/// exactly 0 and the midpoint query is skipped.
fn edge_cost_from(
    c: &Checker,
    a: &Point3<f64>,
    clear_a: f64,
    b: &Point3<f64>,
    cfg: &RrtConfig,
) -> f64 {
    let len = (b - a).norm();
    if clear_a - 0.5 * len >= cfg.clearance_ref + 1e-9 {
        return len;
    }
    edge_cost(c, a, b, cfg)
}

fn edge_cost(c: &Checker, a: &Point3<f64>, b: &Point3<f64>, cfg: &RrtConfig) -> f64 {
    let len = (b - a).norm();
    let mid = a + (b - a) * 0.5;
    len + cfg.clearance_weight * (cfg.clearance_ref - c.clearance(&mid)).max(0.0) * len
}

/// RRT* from `start` to `goal`; deterministic for a seed.
/// Tree nodes bucketed in cubic cells, for the nearest-node and radius queries of RRT*. Both
/// return exactly what a linear scan over the nodes in index order returns (the lowest index
/// among equally near nodes; the radius set in ascending index order).
struct NodeGrid {
    cell: f64,
    cells: std::collections::HashMap<[i64; 3], Vec<usize>>,
    lo: [i64; 3],
    hi: [i64; 3],
}

impl NodeGrid {
    fn new(cell: f64) -> NodeGrid {
        NodeGrid {
            cell,
            cells: Default::default(),
            lo: [i64::MAX; 3],
            hi: [i64::MIN; 3],
        }
    }
    fn key(&self, p: &Point3<f64>) -> [i64; 3] {
        [
            (p.x / self.cell).floor() as i64,
            (p.y / self.cell).floor() as i64,
            (p.z / self.cell).floor() as i64,
        ]
    }
    fn insert(&mut self, i: usize, p: &Point3<f64>) {
        let k = self.key(p);
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(k[a]);
            self.hi[a] = self.hi[a].max(k[a]);
        }
        self.cells.entry(k).or_default().push(i);
    }
    /// The node nearest `t` (squared distance, lowest index on ties).
    fn nearest(&self, pts: &[Point3<f64>], t: &Point3<f64>) -> usize {
        let c = self.key(t);
        let mut best = (usize::MAX, f64::INFINITY);
        for r in 0i64.. {
            // Far from a small tree, ring after ring of empty cells costs more than the scan.
            if ((2 * r + 1).pow(3) as usize) > 4 * pts.len() {
                return pts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (i, (p - t).norm_squared()))
                    .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
                    .0;
            }
            // Every cell at Chebyshev distance r from c.
            for dx in -r..=r {
                for dy in -r..=r {
                    for dz in -r..=r {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != r {
                            continue;
                        }
                        if let Some(v) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                            for &i in v {
                                let d = (pts[i] - t).norm_squared();
                                if d < best.1 || (d == best.1 && i < best.0) {
                                    best = (i, d);
                                }
                            }
                        }
                    }
                }
            }
            // Nodes in farther rings are at least r cells away: strictly farther than best.
            let bound = r as f64 * self.cell;
            let covered = (0..3).all(|a| c[a] - r <= self.lo[a] && c[a] + r >= self.hi[a]);
            if (best.0 != usize::MAX && best.1 < bound * bound) || covered {
                return best.0;
            }
        }
        unreachable!("the rings end once they cover every cell")
    }
    /// Nodes within `radius` (≤ the cell size) of `p`, in ascending index order.
    fn within(&self, pts: &[Point3<f64>], p: &Point3<f64>, radius: f64) -> Vec<usize> {
        let c = self.key(p);
        let mut out = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                        out.extend(v.iter().copied().filter(|&i| (pts[i] - p).norm() <= radius));
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// RRT*'s tree: its nodes, their parents and children, costs from the start and clearances, and
/// a grid over the nodes for neighbour queries.
struct Tree {
    pts: Vec<Point3<f64>>,
    parent: Vec<usize>,
    children: Vec<Vec<usize>>,
    cost: Vec<f64>,
    /// Clearance at each node: every edge check from a node starts there.
    clear: Vec<f64>,
    grid: NodeGrid,
}

impl Tree {
    fn new(checker: &Checker, root: Point3<f64>, cfg: &RrtConfig) -> Tree {
        // Cells as large as the largest rewiring radius (2 steps): radius queries look at 3³ cells.
        let mut grid = NodeGrid::new(cfg.step * 2.0);
        grid.insert(0, &root);
        Tree {
            pts: vec![root],
            parent: vec![usize::MAX],
            children: vec![Vec::new()],
            cost: vec![0.0f64],
            clear: vec![checker.clearance(&root)],
            grid,
        }
    }

    /// The cheapest valid parent for `new` among `near` (and the nearest node `near_i`).
    fn best_parent(
        &self,
        checker: &Checker,
        near: &[usize],
        near_i: usize,
        new: &Point3<f64>,
        cfg: &RrtConfig,
    ) -> (usize, f64) {
        let (pts, cost, clear) = (&self.pts, &self.cost, &self.clear);
        let mut bp = near_i;
        let mut bc = cost[near_i] + edge_cost_from(checker, &pts[near_i], clear[near_i], new, cfg);
        // The edge cost is at least the edge's length, so a candidate whose cost plus length
        // cannot beat the best is skipped before its clearance queries (same result, exactly:
        // rounding is monotonic).
        for &i in near {
            if cost[i] + (new - pts[i]).norm() >= bc {
                continue;
            }
            let c = cost[i] + edge_cost_from(checker, &pts[i], clear[i], new, cfg);
            if c < bc && checker.edge_valid_from(&pts[i], Some(clear[i]), new) {
                bp = i;
                bc = c;
            }
        }
        (bp, bc)
    }

    /// Adds `new` under `parent` at `cost`: its index.
    fn add(&mut self, new: Point3<f64>, clear: f64, parent: usize, cost: f64) -> usize {
        let ni = self.pts.len();
        self.pts.push(new);
        self.clear.push(clear);
        self.grid.insert(ni, &new);
        self.parent.push(parent);
        self.children.push(Vec::new());
        self.children[parent].push(ni);
        self.cost.push(cost);
        ni
    }

    /// Rewires every node of `near` that is reached more cheaply through node `ni`, the change
    /// of cost carried down to its descendants.
    fn rewire(&mut self, checker: &Checker, near: &[usize], ni: usize, cfg: &RrtConfig) {
        let (new, bc, clear_new) = (self.pts[ni], self.cost[ni], self.clear[ni]);
        for &i in near {
            if bc + (self.pts[i] - new).norm() >= self.cost[i] {
                continue;
            }
            let c = bc + edge_cost_from(checker, &new, clear_new, &self.pts[i], cfg);
            if c < self.cost[i] && checker.edge_valid_from(&new, Some(clear_new), &self.pts[i]) {
                let delta = self.cost[i] - c;
                let old = self.parent[i];
                self.children[old].retain(|&x| x != i);
                self.parent[i] = ni;
                self.children[ni].push(i);
                self.cost[i] = c;
                let mut stack = self.children[i].clone();
                while let Some(k) = stack.pop() {
                    self.cost[k] -= delta;
                    stack.extend(self.children[k].iter().copied());
                }
            }
        }
    }

    /// The path from the root to node `k`, then to `goal`.
    fn path_to(&self, k: usize, goal: &Point3<f64>) -> Vec<[f64; 3]> {
        let mut path = vec![[goal.x, goal.y, goal.z]];
        let mut i = k;
        while i != usize::MAX {
            path.push([self.pts[i].x, self.pts[i].y, self.pts[i].z]);
            i = self.parent[i];
        }
        path.reverse();
        path
    }
}

/// The goal with probability `goal_bias`, else a uniform point of the sampling box.
fn sample(rng: &mut Rng, cfg: &RrtConfig, goal: Point3<f64>) -> Point3<f64> {
    if rng.uniform() < cfg.goal_bias {
        goal
    } else {
        Point3::new(
            rng.range(cfg.bounds_min[0], cfg.bounds_max[0]),
            rng.range(cfg.bounds_min[1], cfg.bounds_max[1]),
            rng.range(cfg.bounds_min[2], cfg.bounds_max[2]),
        )
    }
}

pub fn rrt_star(
    checker: &Checker,
    start: [f64; 3],
    goal: [f64; 3],
    cfg: &RrtConfig,
    seed: u64,
) -> RrtResult {
    let mut rng = Rng::new(seed);
    let g = Point3::from(goal);
    let mut tree = Tree::new(checker, Point3::from(start), cfg);
    let mut best_goal: Option<(usize, f64)> = None;
    for _ in 0..cfg.iterations {
        let target = sample(&mut rng, cfg, g);
        let near_i = tree.grid.nearest(&tree.pts, &target);
        let from = tree.pts[near_i];
        let d = (target - from).norm();
        let new = if d > cfg.step {
            from + (target - from) * (cfg.step / d)
        } else {
            target
        };
        let clear_new = checker.clearance(&new);
        if !(new.z >= checker.floor && clear_new >= checker.margin)
            || !checker.edge_valid_from(&from, Some(tree.clear[near_i]), &new)
        {
            continue;
        }
        let n = tree.pts.len() as f64;
        let radius = (cfg.gamma * ((n + 1.0).ln() / (n + 1.0)).cbrt())
            .min(cfg.step * 2.0)
            .max(cfg.step);
        let near = tree.grid.within(&tree.pts, &new, radius);
        let (bp, bc) = tree.best_parent(checker, &near, near_i, &new, cfg);
        let ni = tree.add(new, clear_new, bp, bc);
        tree.rewire(checker, &near, ni, cfg);
        // Goal connection.
        if (new - g).norm() <= cfg.step && checker.edge_valid_from(&new, Some(clear_new), &g) {
            let c = tree.cost[ni] + edge_cost(checker, &new, &g, cfg);
            if best_goal.map(|(_, b)| c < b).unwrap_or(true) {
                best_goal = Some((ni, c));
            }
        }
        // Keep the goal candidate's cost current after rewiring.
        if let Some((k, _)) = best_goal {
            best_goal = Some((k, tree.cost[k] + edge_cost(checker, &tree.pts[k], &g, cfg)));
        }
    }
    match best_goal {
        None => RrtResult {
            path: None,
            cost: f64::INFINITY,
            nodes: tree.pts.len(),
        },
        Some((k, c)) => RrtResult {
            path: Some(tree.path_to(k, &g)),
            cost: c,
            nodes: tree.pts.len(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The grid's queries return exactly the linear scans' answers (RRT*'s results depend on
    /// them bit for bit), including on ties and far from a small tree.
    #[test]
    fn node_grid_queries_equal_linear_scans() {
        let mut rng = Rng::new(5);
        let mut grid = NodeGrid::new(0.1);
        let mut pts = Vec::new();
        for n in 0..600 {
            // Every tenth point repeats an earlier one: equal distances, lowest index wins.
            let p = if n % 10 == 9 {
                pts[n / 2]
            } else {
                Point3::new(
                    rng.range(0.0, 0.6),
                    rng.range(-0.3, 0.3),
                    rng.range(0.0, 0.4),
                )
            };
            grid.insert(pts.len(), &p);
            pts.push(p);
            for _ in 0..5 {
                let t = Point3::new(
                    rng.range(-1.0, 2.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-0.5, 1.0),
                );
                let linear = pts
                    .iter()
                    .enumerate()
                    .map(|(i, q)| (i, (q - t).norm_squared()))
                    .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
                    .0;
                assert_eq!(grid.nearest(&pts, &t), linear);
                let r = rng.range(0.02, 0.1);
                let within: Vec<usize> = (0..pts.len())
                    .filter(|&i| (pts[i] - p).norm() <= r)
                    .collect();
                assert_eq!(grid.within(&pts, &p, r), within);
            }
        }
    }
}
